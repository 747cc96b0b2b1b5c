//! Every fuzz target on its seed inputs (real messages) and on every input kept in
//! `fuzz/regressions/<target>/`: the crashes fuzzing found, each fixed. A kept input
//! that panics again fails here, in `scripts/test`, without a fuzzer.

use descrl_fuzz_harness::{run, seeds, TARGETS};

#[test]
fn every_target_takes_its_seeds() {
    for target in TARGETS {
        let inputs = seeds::inputs(target).unwrap();
        assert!(!inputs.is_empty(), "{target} has no seeds");
        for input in &inputs {
            run(target, input);
        }
    }
}

#[test]
fn real_segments_pass_validation_as_they_are() {
    // The seeds are what the learner accepts: otherwise the fuzzer would start from
    // refusals and rarely reach the batch code behind validation.
    for (receiver, seg) in descrl_fuzz_harness::receivers()
        .iter()
        .zip(seeds::segments())
    {
        descrl_transport::validate::validate_segment(seg, &receiver.spec)
            .unwrap_or_else(|e| panic!("{}: {e}", receiver.name));
    }
}

#[test]
fn real_windows_pass_the_teachers_check() {
    let spec = descrl_fuzz_harness::adgen_window_spec();
    for req in seeds::label_requests().unwrap() {
        descrl_teacher::service::window::decode(req.window.as_ref().unwrap(), spec).unwrap();
    }
}

#[test]
fn kept_crash_inputs_no_longer_crash() {
    let root = seeds::repo_root().join("fuzz/regressions");
    let mut replayed = 0;
    for target in TARGETS {
        let Ok(dir) = std::fs::read_dir(root.join(target)) else {
            continue;
        };
        for entry in dir {
            let path = entry.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            eprintln!("replaying {target} {}", path.display());
            run(target, &data);
            replayed += 1;
        }
    }
    eprintln!("{replayed} kept inputs replayed");
}

#[test]
fn a_real_segment_over_shared_memory_is_accepted_under_its_actors_header_only() {
    use descrl_transport::shm::ingest_sample;
    use prost::Message;
    let stop = std::sync::atomic::AtomicBool::new(false);
    for (receiver, seg) in descrl_fuzz_harness::receivers()
        .iter()
        .zip(seeds::segments())
    {
        let (ingest, queue) = descrl_transport::Ingest::new(receiver.spec.clone(), None, 2);
        let bytes = bytes::Bytes::from(seg.encode_to_vec());
        let ack = ingest_sample(seg.actor_id, bytes.clone(), &ingest, &stop);
        assert!(ack.accepted, "{}: {}", receiver.name, ack.reason);
        assert!(queue.recv_timeout(std::time::Duration::ZERO).is_some());
        let ack = ingest_sample(seg.actor_id + 1, bytes, &ingest, &stop);
        assert!(
            !ack.accepted && ack.reason.contains("the sender"),
            "{}",
            ack.reason
        );
        assert_eq!(
            ack.actor_id,
            seg.actor_id + 1,
            "the refusal goes to the header's actor"
        );
        assert!(queue.recv_timeout(std::time::Duration::ZERO).is_none());
    }
}
