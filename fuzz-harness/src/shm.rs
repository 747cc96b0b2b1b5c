//! Target `shm_sample`: a shared-memory sample as the learner's segment ingest and the
//! teacher's label server read it, header and payload: the actor id in the sample's
//! user header, the protobuf message in its payload. What a peer on the same host can
//! write into an iceoryx2 sample, it can write into both.

use std::sync::atomic::AtomicBool;
use std::sync::OnceLock;
use std::time::Duration;

use bytes::Bytes;
use descrl_transport::shm::{ingest_sample, read_request};
use descrl_transport::{Ingest, SegmentReceiver};

use crate::segment::{check_segment, receivers};
use crate::window::check_request;

/// An ingest per receiver (no gate: the header check is what is fuzzed here), with a
/// queue of one that every input empties again.
fn ingests() -> &'static [(Ingest, SegmentReceiver)] {
    static INGESTS: OnceLock<Vec<(Ingest, SegmentReceiver)>> = OnceLock::new();
    INGESTS.get_or_init(|| {
        receivers()
            .iter()
            .map(|r| Ingest::new(r.spec.clone(), None, 1))
            .collect()
    })
}

/// Byte 0 picks the reader (even: the segment ingest of receiver `b / 2`; odd: the
/// label server), bytes 1..9 are the user header (the sending actor's id, little
/// endian), the rest the payload.
pub fn shm_sample(data: &[u8]) {
    if data.len() < 9 {
        return;
    }
    let header = u64::from_le_bytes(data[1..9].try_into().expect("8 bytes"));
    let payload = &data[9..];
    if data[0] % 2 == 1 {
        match read_request(header, payload) {
            Ok((actor, req)) => {
                assert_eq!(actor, header, "a request answered to another actor");
                check_request(&req);
            }
            Err(u) => assert!(u.actor_id == header && !u.reason.is_empty()),
        }
        return;
    }
    let ingests = ingests();
    let (ingest, queue) = &ingests[(data[0] / 2) as usize % ingests.len()];
    let receiver = &receivers()[(data[0] / 2) as usize % ingests.len()];
    let stop = AtomicBool::new(false);
    let ack = ingest_sample(header, Bytes::copy_from_slice(payload), ingest, &stop);
    assert_eq!(ack.actor_id, header, "an ack addressed to another actor");
    let queued = queue.recv_timeout(Duration::ZERO);
    if ack.accepted {
        let rec = queued.expect("an accepted sample is queued");
        assert_eq!(
            rec.segment.actor_id, header,
            "a segment accepted from another actor than its header names"
        );
        check_segment(&rec.segment, receiver);
    } else {
        assert!(queued.is_none(), "a refused sample was queued");
        assert!(!ack.reason.is_empty(), "a refusal without a reason");
    }
}

/// Real segments with their actor's header, and real label requests.
pub fn seeds() -> anyhow::Result<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    for (i, s) in crate::seeds::segments().iter().enumerate() {
        let mut v = vec![2 * i as u8];
        v.extend(s.actor_id.to_le_bytes());
        v.extend(prost::Message::encode_to_vec(s));
        out.push(v);
    }
    for r in crate::seeds::label_requests()? {
        let mut v = vec![1u8];
        v.extend(r.actor_id.to_le_bytes());
        v.extend(prost::Message::encode_to_vec(&r));
        out.push(v);
    }
    Ok(out)
}
