//! Segments over iceoryx2, the learner's side: the [`ShmIngest`] thread reads
//! `P/segments`, puts each segment through the shared ingest and acks it to its actor.
//!
//! The learner decodes each segment in place: its tensors' `Bytes` point into the
//! actor's shared-memory sample, which goes back to the actor's pool when the learner
//! drops the segment (an actor cannot write a sample it has sent, so what was
//! validated is what the learner reads). Copying a segment out cost the learner as
//! much as the actor's encoding, and it was the slower side. So that a learner holding
//! segments never starves an actor of samples, it holds at most
//! [`ShmConfig::window`] of each actor's samples at once; past that, a segment is
//! copied out into a reused buffer ([`ReceiveBuffers`]) and its sample returned at
//! once.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use bytes::{Buf, Bytes};
use descrl_proto::v1::{Ack, AckCode, Segment};
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use prost::Message;

use super::segments::{ack_service, held_per_actor, segment_service};
use super::{event_service, open_node_of, publish, shm_err, wait_events, ShmConfig};
use crate::ingest::{Ingest, Via};
use crate::interface::TransportError;

/// The learner's side runs on `ipc_threadsafe`: the samples it holds are dropped on
/// the learner's thread, not the ingest thread that received them. Both variants
/// share one shared-memory layout, so actors stay on plain `ipc`.
type Learner = ipc_threadsafe::Service;

/// The learner's shared-memory ingest: a thread that reads `P/segments`, puts each
/// segment through the shared [`Ingest`], and acks it to its actor. If the reading
/// fails after start-up, the error is logged and the thread sets itself up again a
/// second later, so that the learner's shared-memory actors are not cut off while
/// its gRPC actors go on.
pub struct ShmIngest {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), TransportError>>>,
}

impl ShmIngest {
    /// Starts the thread; returns once the subscriber exists (errors of start-up
    /// come back here).
    pub fn spawn(cfg: ShmConfig, ingest: Ingest) -> Result<Self, TransportError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = flume::bounded(1);
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("shm-ingest".into())
            .spawn(move || supervise(&cfg, &ingest, &flag, ready_tx))
            .map_err(|e| shm_err("spawn ingest thread", e))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(ShmIngest {
                stop,
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => Err(TransportError::Closed("shared-memory ingest thread")),
            },
        }
    }

    /// Stops the thread and returns its outcome.
    pub fn stop(mut self) -> Result<(), TransportError> {
        self.stop.store(true, Ordering::Release);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(TransportError::Closed(
                "shared-memory ingest thread (panicked)",
            )),
            None => Ok(()),
        }
    }
}

impl Drop for ShmIngest {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct AckPort {
    publisher: Publisher<Learner, [u8], ()>,
    notifier: Notifier<Learner>,
    _service: PortFactory<Learner, [u8], ()>,
}

/// Runs the ingest until it is stopped, setting it up again after a failure. Only the
/// first set-up reports to `ready`; a failed set-up after that is retried too.
fn supervise(
    cfg: &ShmConfig,
    ingest: &Ingest,
    stop: &AtomicBool,
    ready: flume::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let mut ready = Some(ready);
    loop {
        match run_ingest(cfg, ingest, stop, ready.take()) {
            Err(e) if !stop.load(Ordering::Acquire) => {
                tracing::error!(error = %e, "shared-memory ingest failed; setting it up again in 1 s");
                metrics::counter!("descrl_shm_ingest_restarts_total").increment(1);
                std::thread::sleep(Duration::from_secs(1));
            }
            outcome => return outcome,
        }
    }
}

fn run_ingest(
    cfg: &ShmConfig,
    ingest: &Ingest,
    stop: &AtomicBool,
    ready: Option<flume::Sender<Result<(), TransportError>>>,
) -> Result<(), TransportError> {
    let setup = || -> Result<_, TransportError> {
        let node = open_node_of::<Learner>("descrl-learner-ingest")?;
        let service = segment_service(&node, cfg)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("segment subscriber", e))?;
        let listener = event_service(&node, cfg, "segments.wake")?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("segment listener", e))?;
        Ok((node, service, subscriber, listener))
    };
    let (node, _service, subscriber, listener) = match (setup(), ready) {
        (Ok(parts), ready) => {
            if let Some(ready) = ready {
                let _ = ready.send(Ok(()));
            }
            parts
        }
        (Err(e), Some(ready)) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
        (Err(e), None) => return Err(e),
    };
    let mut acks: HashMap<u64, AckPort> = HashMap::new();
    let mut holds = Holds::new(held_per_actor(cfg), cfg.max_actors);
    let buffers = ReceiveBuffers::default();
    while !stop.load(Ordering::Acquire) {
        wait_events(&listener, Duration::from_millis(50), "wait for segments")?;
        loop {
            let drained = drain(&subscriber, &mut holds, &buffers)?;
            if drained.is_empty() {
                break;
            }
            for (actor, bytes) in fair_order(drained) {
                let ack = ingest_sample(actor, bytes, ingest, stop);
                if ack.code() == AckCode::Unavailable {
                    return Ok(());
                }
                if let Err(e) = send_ack(&node, cfg, &mut acks, actor, &ack) {
                    tracing::warn!(actor, error = %e, "could not ack a shared-memory segment");
                }
            }
        }
    }
    Ok(())
}

/// Every sample waiting now, with its actor: held in place while the actor's window
/// allows, else copied out (the sample goes back to the actor's pool at once).
///
/// The ingest takes a round's samples all at once because iceoryx2's `receive` looks
/// at its publishers in a fixed order and returns the first one's sample: taken one at
/// a time while the learner's queue makes each offer wait, an actor that always has
/// a sample ready kept the others' at the door until they were stale.
fn drain(
    subscriber: &Subscriber<Learner, [u8], u64>,
    holds: &mut Holds,
    buffers: &ReceiveBuffers,
) -> Result<Vec<(u64, Bytes)>, TransportError> {
    let mut drained = Vec::new();
    while let Some(sample) = subscriber
        .receive()
        .map_err(|e| shm_err("receive segment", e))?
    {
        let actor = *sample.user_header();
        let bytes = match holds.try_hold(&sample) {
            Some(held) => Bytes::from_owner(HeldSample {
                sample: Some(sample),
                held,
            }),
            None => {
                let copy = buffers.copy_out(sample.payload());
                drop(sample);
                copy
            }
        };
        drained.push((actor, bytes));
    }
    Ok(drained)
}

/// `items` (each with its actor) in turns: every actor's first, then every actor's
/// second, and so on, actors in the order they first appear and each actor's own in
/// its order.
fn fair_order<T>(items: Vec<(u64, T)>) -> Vec<(u64, T)> {
    let mut queues: Vec<(u64, VecDeque<T>)> = Vec::new();
    for (actor, item) in items {
        match queues.iter_mut().find(|(a, _)| *a == actor) {
            Some((_, q)) => q.push_back(item),
            None => queues.push((actor, VecDeque::from([item]))),
        }
    }
    let mut out = Vec::new();
    while !queues.is_empty() {
        queues.retain_mut(|(actor, q)| match q.pop_front() {
            Some(item) => {
                out.push((*actor, item));
                true
            }
            None => false,
        });
    }
    out
}

/// One shared-memory sample: `actor` from its user header, `bytes` its payload. Decodes
/// the segment, checks it came from the actor the header names, and offers it to the
/// ingest; the ack goes to the header's actor (the only address a sample has).
pub fn ingest_sample(actor: u64, bytes: Bytes, ingest: &Ingest, stop: &AtomicBool) -> Ack {
    let ack = match Segment::decode(bytes.clone()) {
        Ok(seg) if seg.actor_id != actor => ingest.undecodable(format!(
            "segment {}: actor_id: expected {actor} (the sender), got {}",
            seg.segment_id, seg.actor_id
        )),
        Ok(seg) => ingest.offer_blocking(seg, Via::Shm, stop),
        Err(e) => ingest.undecodable(format!(
            "segment from actor {actor}: cannot decode {} bytes: {e}",
            bytes.remaining()
        )),
    };
    Ack {
        actor_id: actor,
        ..ack
    }
}

fn send_ack(
    node: &Node<Learner>,
    cfg: &ShmConfig,
    acks: &mut HashMap<u64, AckPort>,
    actor: u64,
    ack: &Ack,
) -> Result<(), TransportError> {
    let port = match acks.entry(actor) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(v) => v.insert(open_ack_port(node, cfg, actor)?),
    };
    publish(&port.publisher, ack, (), "ack")?;
    port.notifier
        .notify()
        .map_err(|e| shm_err("notify actor", e))?;
    Ok(())
}

fn open_ack_port(
    node: &Node<Learner>,
    cfg: &ShmConfig,
    actor: u64,
) -> Result<AckPort, TransportError> {
    let service = ack_service(node, cfg, actor)?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| shm_err("ack publisher", e))?;
    let notifier = event_service(node, cfg, &format!("acks/{actor}.wake"))?
        .notifier_builder()
        .create()
        .map_err(|e| shm_err("ack notifier", e))?;
    Ok(AckPort {
        publisher,
        notifier,
        _service: service,
    })
}

/// How many samples of each publisher (actor) the learner holds in place. Only the
/// ingest thread adds to a count; whoever drops a held segment's last part takes one
/// off.
struct Holds {
    per_publisher: HashMap<UniquePublisherId, Arc<AtomicUsize>>,
    limit: usize,
    max_actors: usize,
}

impl Holds {
    fn new(limit: usize, max_actors: usize) -> Self {
        Holds {
            per_publisher: HashMap::new(),
            limit,
            max_actors,
        }
    }

    /// Counts `sample` as held and returns its publisher's count, or `None` when that
    /// publisher's samples held are at the limit.
    fn try_hold(&mut self, sample: &Sample<Learner, [u8], u64>) -> Option<Arc<AtomicUsize>> {
        if self.per_publisher.len() > 2 * self.max_actors {
            // Actors come and go: forget publishers none of whose samples are held.
            self.per_publisher
                .retain(|_, held| held.load(Ordering::Acquire) > 0);
        }
        let held = self.per_publisher.entry(sample.origin()).or_default();
        if held.load(Ordering::Acquire) >= self.limit {
            return None;
        }
        held.fetch_add(1, Ordering::AcqRel);
        Some(held.clone())
    }
}

/// A segment's sample, held in place while any part of the segment lives.
struct HeldSample {
    /// `Some` until dropped; taken out first so the count drops after the sample.
    sample: Option<Sample<Learner, [u8], u64>>,
    held: Arc<AtomicUsize>,
}

impl AsRef<[u8]> for HeldSample {
    fn as_ref(&self) -> &[u8] {
        self.sample.as_ref().map_or(&[], |s| s.payload())
    }
}

impl Drop for HeldSample {
    fn drop(&mut self) {
        // Return the sample first: the ingest thread may hold another of this
        // publisher's as soon as the count drops.
        drop(self.sample.take());
        self.held.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Most bytes of idle receive buffers [`ReceiveBuffers`] keeps for reuse: a learner
/// batch of small segments, or a few of the largest.
const IDLE_BUFFER_BYTES: usize = 64 << 20;

/// The buffers segments are copied into out of shared memory (when their actor's
/// samples held in place are used up), reused once the learner drops every part of
/// a segment.
///
/// A fresh allocation per segment costs more than the copy itself: glibc hands
/// segments of 1 MiB and up out of freshly mapped pages (a page fault and a zeroed
/// page per 4 KiB) and consolidates its free lists for the smaller ones. A buffer that
/// comes back is mapped and warm. Idle buffers are capped at [`IDLE_BUFFER_BYTES`]
/// so a burst of large segments does not pin memory for good.
#[derive(Clone, Default)]
struct ReceiveBuffers {
    idle: Arc<Mutex<IdleBuffers>>,
}

#[derive(Default)]
struct IdleBuffers {
    buffers: Vec<Vec<u8>>,
    bytes: usize,
}

/// A receive buffer on loan to a [`Bytes`]; goes back to its pool on drop.
struct Loaned {
    buffer: Vec<u8>,
    pool: ReceiveBuffers,
}

impl AsRef<[u8]> for Loaned {
    fn as_ref(&self) -> &[u8] {
        &self.buffer
    }
}

impl Drop for Loaned {
    fn drop(&mut self) {
        self.pool.give_back(std::mem::take(&mut self.buffer));
    }
}

impl ReceiveBuffers {
    /// A copy of `payload` in a reused buffer (a new one when none is big enough).
    fn copy_out(&self, payload: &[u8]) -> Bytes {
        let mut buffer = self.take(payload.len());
        buffer.extend_from_slice(payload);
        Bytes::from_owner(Loaned {
            buffer,
            pool: self.clone(),
        })
    }

    /// An empty buffer with room for `len` bytes.
    fn take(&self, len: usize) -> Vec<u8> {
        let reused = {
            let mut idle = self.lock();
            let found = idle.buffers.iter().rposition(|b| b.capacity() >= len);
            found.map(|i| {
                let b = idle.buffers.swap_remove(i);
                idle.bytes -= b.capacity();
                b
            })
        };
        reused.unwrap_or_else(|| Vec::with_capacity(len))
    }

    fn give_back(&self, mut buffer: Vec<u8>) {
        buffer.clear();
        let mut idle = self.lock();
        if idle.bytes + buffer.capacity() <= IDLE_BUFFER_BYTES {
            idle.bytes += buffer.capacity();
            idle.buffers.push(buffer);
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, IdleBuffers> {
        // A panic while holding the lock leaves the list valid: keep using it.
        self.idle.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fair_order_takes_the_actors_in_turns_and_keeps_each_ones_order() {
        let items = vec![(7, 'a'), (7, 'b'), (7, 'c'), (3, 'x'), (9, 'p'), (3, 'y')];
        assert_eq!(
            fair_order(items),
            vec![(7, 'a'), (3, 'x'), (9, 'p'), (7, 'b'), (3, 'y'), (7, 'c')]
        );
        assert!(fair_order(Vec::<(u64, u8)>::new()).is_empty());
    }

    /// Held samples are counted per publisher up to the limit; the count drops only
    /// once the last `Bytes` of a held segment is gone.
    #[test]
    fn holds_count_per_publisher_and_free_a_slot_when_the_last_part_drops() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let cfg = ShmConfig::new(format!("descrl-unit/holds-{}-{nanos}", std::process::id()));
        let node = open_node_of::<Learner>("descrl-unit-holds").expect("node");
        let service = segment_service(&node, &cfg).expect("service");
        let subscriber = service.subscriber_builder().create().expect("subscriber");
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(64)
            .create()
            .expect("publisher");
        let send = |byte: u8| {
            let mut sample = publisher.loan_slice(8).expect("loan");
            sample.payload_mut().fill(byte);
            sample.send().expect("send");
        };
        let mut holds = Holds::new(2, cfg.max_actors);
        let mut held = Vec::new();
        for byte in 1..=3 {
            send(byte);
            let sample = subscriber.receive().expect("ok").expect("a sample");
            match holds.try_hold(&sample) {
                Some(count) => held.push(Bytes::from_owner(HeldSample {
                    sample: Some(sample),
                    held: count,
                })),
                None => assert_eq!(byte, 3, "only the third is past the limit"),
            }
        }
        assert_eq!(held.len(), 2);
        let part = held[0].slice(2..4);
        drop(held.remove(0));
        send(4);
        let sample = subscriber.receive().expect("ok").expect("a sample");
        assert!(
            holds.try_hold(&sample).is_none(),
            "a part of the first segment still lives"
        );
        drop(sample);
        assert_eq!(&part[..], &[1, 1]);
        drop(part);
        send(5);
        let sample = subscriber.receive().expect("ok").expect("a sample");
        assert!(
            holds.try_hold(&sample).is_some(),
            "the first one's slot is free"
        );
        assert_eq!(&held[0][..], &[2; 8]);
    }
}
