//! The iceoryx2 transport end to end: real services with unique names per test.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use bytes::Bytes;
use descrl_proto::v1::{AckCode, ConfigFormat, RegisterRequest};
use descrl_proto::PROTOCOL_VERSION;
use descrl_transport::fixture::{segment_for, spec_of_size};
use descrl_transport::shm::{
    self, ShmConfig, ShmIngest, ShmSegmentSender, ShmWeightPublisher, ShmWeightSubscriber,
};
use descrl_transport::tensor::from_i64;
use descrl_transport::{
    Ingest, Registry, RunInfo, SegmentGate, SegmentSender, TransportError, WeightPublisher,
    WeightSubscriber, Weights,
};

fn unique(test: &str) -> String {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("descrl-test/{test}-{}-{nanos}", std::process::id())
}

fn config(prefix: &str) -> ShmConfig {
    ShmConfig {
        timeout: Duration::from_secs(10),
        initial_slice_bytes: 16 << 10,
        ..ShmConfig::new(prefix)
    }
}

/// A registry with one registered actor; returns it, the actor id and an ingest.
fn learner_side(
    capacity: usize,
) -> (
    Arc<Registry>,
    u64,
    Ingest,
    descrl_transport::SegmentReceiver,
) {
    let spec = spec_of_size(64 << 10, 4, 2);
    let registry = Arc::new(Registry::new(RunInfo {
        run_config: String::new(),
        config_format: ConfigFormat::Json,
        obs_spec: Default::default(),
        segment_steps: 4,
        max_envs: 2,
        default_envs: 0,
        shm_prefix: String::new(),
        max_policy_lag: None,
    }));
    let actor = registry
        .register(&RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            num_envs: 2,
            ..Default::default()
        })
        .expect("registers")
        .actor_id;
    let gate: Arc<dyn SegmentGate> = registry.clone();
    let (ingest, rx) = Ingest::new(spec, Some(gate), capacity);
    (registry, actor, ingest, rx)
}

#[test]
fn segments_flow_grow_past_the_first_slice_and_a_bad_one_is_refused() {
    let cfg = config(&unique("flow"));
    let (_reg, actor, ingest, rx) = learner_side(16);
    let spec = ingest.spec().clone();
    let server = ShmIngest::spawn(cfg.clone(), ingest).expect("ingest starts");
    let mut tx = ShmSegmentSender::new(cfg, actor).expect("sender opens");
    // 64 KiB segments: four times the 16 KiB first slice, so the publisher grows.
    for id in 0..6 {
        tx.send(segment_for(&spec, actor, id).expect("fixture"))
            .expect("sent");
    }
    let mut bad = segment_for(&spec, actor, 6).expect("fixture");
    bad.actions = Some(from_i64(&[2, 4], &[0; 8]).expect("tensor"));
    tx.send(bad).expect("sent");
    let mut acks = Vec::new();
    while acks.len() < 7 {
        acks.push(
            tx.recv_ack(Duration::from_secs(10))
                .expect("ok")
                .expect("ack in time"),
        );
    }
    assert!(acks[..6].iter().all(|a| a.accepted), "{acks:?}");
    assert_eq!(acks[6].code(), AckCode::InvalidArgument);
    assert_eq!(
        acks[6].reason,
        format!("segment 6 from actor {actor}: actions: expected shape [4, 2], got [2, 4]")
    );
    for id in 0..6 {
        let r = rx.recv_timeout(Duration::from_secs(5)).expect("queued");
        assert_eq!(r.segment.segment_id, id);
        assert_eq!(r.segment, segment_for(&spec, actor, id).expect("fixture"));
    }
    server.stop().expect("stops cleanly");
}

/// The learner may keep segments as long as it likes. It holds the first `window`
/// of an actor's in place (in shared memory) and copies the rest out, so the actor
/// keeps sending while none is consumed, past every sample its publisher has; held
/// ones stay intact while the actor's slice grows and after the ingest has stopped.
#[test]
fn held_segments_stay_intact_while_the_actor_sends_on_grows_and_the_ingest_stops() {
    use descrl_proto::v1::EpisodeSummary;
    let cfg = ShmConfig {
        // Room for the 64 KiB segments, not for the one with many episodes.
        initial_slice_bytes: 96 << 10,
        ..config(&unique("held"))
    };
    let (_reg, actor, ingest, rx) = learner_side(64);
    let spec = ingest.spec().clone();
    let server = ShmIngest::spawn(cfg.clone(), ingest).expect("ingest starts");
    let mut tx = ShmSegmentSender::new(cfg.clone(), actor).expect("sender opens");
    // More than the publisher's samples: window buffered + window held + 2.
    let before_growth = 2 * cfg.window as u64 + 4;
    let mut sent = Vec::new();
    for id in 0..before_growth + 3 {
        let mut seg = segment_for(&spec, actor, id).expect("fixture");
        if id == before_growth {
            // About 200 KiB of episode summaries: the publisher grows its slice.
            seg.episodes = (0..6000)
                .map(|i| EpisodeSummary {
                    env_index: i % 2,
                    step: i % 4,
                    episode_return: i as f32,
                    length: i,
                    success: 1.0,
                    spl: 0.5,
                    sna: 0.25,
                    dtg: 2.0,
                    sws: 0.125,
                    truncated: i % 3 == 0,
                })
                .collect();
        }
        tx.send(seg.clone())
            .expect("sent while the learner holds every segment");
        sent.push(seg);
    }
    let mut acked = Vec::new();
    while acked.len() < sent.len() {
        let ack = tx
            .recv_ack(Duration::from_secs(10))
            .expect("ok")
            .expect("ack in time");
        assert!(ack.accepted, "{ack:?}");
        acked.push(ack.segment_id);
    }
    assert_eq!(acked, (0..sent.len() as u64).collect::<Vec<_>>());
    drop(tx);
    server.stop().expect("stops cleanly");
    for want in &sent {
        let got = rx.recv_timeout(Duration::from_secs(5)).expect("queued");
        assert_eq!(&got.segment, want, "segment {}", want.segment_id);
    }
}

/// Back-pressure: with the learner's queue full and its ingest blocked on it, the
/// sender stops after `window` un-acked segments (the subscriber's buffer) and waits,
/// past its ack timeout, as long as the learner is alive; it goes on, losing none, once
/// the learner reads again.
#[test]
fn a_full_learner_queue_blocks_the_sender_after_a_window_and_loses_nothing() {
    let cfg = ShmConfig {
        timeout: Duration::from_millis(400),
        ..config(&unique("backpressure"))
    };
    let (_reg, actor, ingest, rx) = learner_side(1);
    let spec = ingest.spec().clone();
    let server = ShmIngest::spawn(cfg.clone(), ingest).expect("ingest starts");
    let seg = move |id| segment_for(&spec, actor, id).expect("fixture");
    // 0 fills the queue, 1 blocks the ingest, `window` - 1 more wait in the buffer.
    let fits = cfg.window as u64 + 1;
    // The sender is not `Send`: the actor side lives in its own thread.
    let (said, heard) = std::sync::mpsc::channel::<&str>();
    let actor_cfg = cfg.clone();
    let actor_seg = seg.clone();
    let actor_side = std::thread::spawn(move || {
        let mut tx = ShmSegmentSender::new(actor_cfg, actor).expect("sender opens");
        for id in 0..fits {
            tx.send(actor_seg(id)).expect("room in the window");
        }
        said.send("window full").unwrap();
        tx.send(actor_seg(fits))
            .expect("the learner read one: room again");
        said.send("sent").unwrap();
        let mut acks = Vec::new();
        while acks.len() < fits as usize + 1 {
            match tx.recv_ack(Duration::from_secs(5)).expect("ok") {
                Some(a) => acks.push((a.segment_id, a.accepted)),
                None => break,
            }
        }
        acks
    });
    assert_eq!(
        heard.recv_timeout(Duration::from_secs(10)),
        Ok("window full")
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        heard.try_recv().is_err(),
        "the sender must wait for a live learner, past its 400 ms ack timeout"
    );
    let first = rx.recv_timeout(Duration::from_secs(5)).expect("queued");
    assert_eq!(first.segment.segment_id, 0);
    assert_eq!(heard.recv_timeout(Duration::from_secs(10)), Ok("sent"));
    for id in 1..=fits {
        let got = rx.recv_timeout(Duration::from_secs(5)).expect("queued");
        assert_eq!(got.segment, seg(id));
    }
    let acks = actor_side.join().expect("no panic");
    assert_eq!(acks, (0..=fits).map(|id| (id, true)).collect::<Vec<_>>());
    server.stop().expect("stops");
}

#[test]
fn sender_started_before_the_learner_waits_for_it() {
    let cfg = config(&unique("late-learner"));
    let (_reg, actor, ingest, rx) = learner_side(4);
    let spec = ingest.spec().clone();
    let cfg2 = cfg.clone();
    let actor_thread = std::thread::spawn(move || -> Result<u64, TransportError> {
        let mut tx = ShmSegmentSender::new(cfg2, actor)?;
        tx.send(segment_for(&spec, actor, 0).expect("fixture"))?;
        let ack = tx.recv_ack(Duration::from_secs(10))?;
        Ok(ack.map(|a| a.segment_id).unwrap_or(u64::MAX))
    });
    std::thread::sleep(Duration::from_millis(300));
    let server = ShmIngest::spawn(cfg, ingest).expect("ingest starts");
    let acked = actor_thread.join().expect("no panic").expect("send works");
    assert_eq!(acked, 0);
    assert!(rx.recv_timeout(Duration::from_secs(5)).is_some());
    server.stop().expect("stops");
}

#[test]
fn weights_reach_a_subscriber_that_comes_up_after_the_publisher() {
    let cfg = config(&unique("weights"));
    let mut publisher = ShmWeightPublisher::new(cfg.clone()).expect("publisher");
    let big: Vec<u8> = (0..(1 << 20) + 3).map(|i| (i % 253) as u8).collect();
    let v1 = Weights {
        version: 1,
        format: "raw".into(),
        bytes: Bytes::from(big),
    };
    publisher.publish(&v1).expect("published");
    let mut sub = ShmWeightSubscriber::new(cfg, 1, 0).expect("subscriber");
    let got = sub
        .latest(Duration::from_secs(5))
        .expect("ok")
        .expect("v1 from history");
    assert_eq!(got, v1);
    let v2 = Weights {
        version: 2,
        format: "raw".into(),
        bytes: Bytes::from_static(b"v2"),
    };
    publisher.publish(&v2).expect("published");
    assert_eq!(sub.latest(Duration::from_secs(5)).expect("ok"), Some(v2));
    assert_eq!(sub.latest(Duration::from_millis(50)).expect("ok"), None);
}

#[test]
fn a_full_shm_dir_is_reported_before_mapping() {
    let err = shm::check_shm_space("/dev/shm", u64::MAX / 2).expect_err("cannot have that much");
    let msg = err.to_string();
    assert!(msg.starts_with("/dev/shm has "), "{msg}");
    assert!(msg.contains("--shm-size"), "{msg}");
}

const CHILD_ENV: &str = "DESCRL_SHM_CHILD_PREFIX";
const CHILD_ACTOR_ENV: &str = "DESCRL_SHM_CHILD_ACTOR";
const LEARNER_CHILD_ENV: &str = "DESCRL_SHM_CHILD_LEARNER_PREFIX";

/// Starts this test binary as a child running only `test`, with `env`; returns it
/// once it has printed `ready`.
fn start_child(test: &str, env: &[(&str, String)]) -> std::process::Child {
    let exe = std::env::current_exe().expect("test binary");
    let mut child = Command::new(exe)
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .stdout(Stdio::piped())
        .spawn()
        .expect("child starts");
    let stdout = child.stdout.take().expect("piped");
    let ready = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .any(|l| l.contains("ready"));
    assert!(ready, "child `{test}` never got ready");
    child
}

/// Runs only as the child of `resources_of_a_killed_actor_are_cleaned_up`: opens a
/// sender (mapping shared memory), says so, then waits to be killed.
#[test]
fn child_holds_a_publisher_until_killed() {
    let Ok(prefix) = std::env::var(CHILD_ENV) else {
        return;
    };
    let _tx = ShmSegmentSender::new(config(&prefix), 1).expect("child sender");
    println!("ready");
    std::thread::sleep(Duration::from_secs(60));
}

/// Runs only as the child of `a_held_segment_outlives_its_killed_actor`: sends one
/// segment as the given actor, says so once it is acked, then waits to be killed.
#[test]
fn child_sends_a_segment_until_killed() {
    let (Ok(prefix), Ok(actor)) = (std::env::var(CHILD_ENV), std::env::var(CHILD_ACTOR_ENV)) else {
        return;
    };
    let actor: u64 = actor.parse().expect("actor id");
    let spec = spec_of_size(64 << 10, 4, 2);
    let mut tx = ShmSegmentSender::new(config(&prefix), actor).expect("child sender");
    tx.send(segment_for(&spec, actor, 0).expect("fixture"))
        .expect("sent");
    let ack = tx.recv_ack(Duration::from_secs(10)).expect("ok");
    assert!(
        ack.is_some_and(|a| a.accepted),
        "child's segment not accepted"
    );
    println!("ready");
    std::thread::sleep(Duration::from_secs(60));
}

/// A segment the learner holds in the actor's shared memory stays readable after the
/// actor is killed and its resources are cleaned up.
#[test]
fn a_held_segment_outlives_its_killed_actor() {
    let prefix = unique("held-crash");
    let cfg = config(&prefix);
    let (_reg, actor, ingest, rx) = learner_side(4);
    let spec = ingest.spec().clone();
    let server = ShmIngest::spawn(cfg, ingest).expect("ingest starts");
    let mut child = start_child(
        "child_sends_a_segment_until_killed",
        &[(CHILD_ENV, prefix), (CHILD_ACTOR_ENV, actor.to_string())],
    );
    child.kill().expect("SIGKILL");
    child.wait().expect("reaped");
    shm::cleanup_dead_nodes().expect("lists nodes");
    let got = rx.recv_timeout(Duration::from_secs(5)).expect("queued");
    assert_eq!(got.segment, segment_for(&spec, actor, 0).expect("fixture"));
    drop(got);
    server.stop().expect("stops");
}

/// Runs only as the child of `resources_of_a_killed_learner_are_cleaned_up`: runs
/// the learner's ingest (its subscriber mapped), says so, then waits to be killed.
#[test]
fn child_runs_an_ingest_until_killed() {
    let Ok(prefix) = std::env::var(LEARNER_CHILD_ENV) else {
        return;
    };
    let (_reg, _actor, ingest, _rx) = learner_side(4);
    let _server = ShmIngest::spawn(config(&prefix), ingest).expect("child ingest");
    println!("ready");
    std::thread::sleep(Duration::from_secs(60));
}

/// A killed learner's ingest node is cleaned up like an actor's, and a new learner
/// takes the segment service's one subscriber slot.
#[test]
fn resources_of_a_killed_learner_are_cleaned_up() {
    let prefix = unique("learner-crash");
    let child = start_child(
        "child_runs_an_ingest_until_killed",
        &[(LEARNER_CHILD_ENV, prefix.clone())],
    );
    kill_and_check_cleaned_up(child, "descrl-learner-ingest");
    services_work_again(&prefix);
}

/// SIGKILLs `child`, cleans up dead nodes and checks that none named `node` is left.
/// Other tests of this binary may clean it first (node creation cleans dead nodes
/// too); either way none may be left afterwards.
fn kill_and_check_cleaned_up(mut child: std::process::Child, node: &str) {
    child.kill().expect("SIGKILL");
    child.wait().expect("reaped");
    shm::cleanup_dead_nodes().expect("lists nodes");
    let dead = shm::dead_nodes().expect("lists nodes");
    assert!(
        !dead.iter().any(|n| n == node),
        "the killed child's node `{node}` is still there: {dead:?}"
    );
}

/// After a crash the services under `prefix` open again: a new ingest and sender
/// carry a segment and its ack.
fn services_work_again(prefix: &str) {
    let cfg = config(prefix);
    let (_reg, actor, ingest, rx) = learner_side(4);
    let spec = ingest.spec().clone();
    let server = ShmIngest::spawn(cfg.clone(), ingest).expect("ingest after crash");
    let mut tx = ShmSegmentSender::new(cfg, actor).expect("sender after crash");
    tx.send(segment_for(&spec, actor, 0).expect("fixture"))
        .expect("sent");
    let ack = tx
        .recv_ack(Duration::from_secs(10))
        .expect("ok")
        .expect("ack");
    assert!(ack.accepted, "{ack:?}");
    assert!(rx.recv_timeout(Duration::from_secs(5)).is_some());
    server.stop().expect("stops");
}

#[test]
fn resources_of_a_killed_actor_are_cleaned_up() {
    let prefix = unique("crash");
    let child = start_child(
        "child_holds_a_publisher_until_killed",
        &[(CHILD_ENV, prefix.clone())],
    );
    kill_and_check_cleaned_up(child, "descrl-actor-1");
    // The same services (same prefix) open and work again. (Actor ids now start from
    // the clock, so the new actor's id differs from the killed child's.)
    services_work_again(&prefix);
}

/// Label requests and answers over iceoryx2: nothing goes out without a teacher;
/// with one, each actor's requests arrive under its id and it gets its own answers
/// back; a large window grows the slice.
#[test]
fn label_requests_and_answers_travel_per_actor() {
    use descrl_proto::v1::{LabelRequest, LabelResponse, ObservationWindow};
    use descrl_transport::shm::{ShmLabelClient, ShmLabelServer};
    let cfg = config(&unique("labels"));
    let mut a = ShmLabelClient::new(&cfg, 7).unwrap();
    let req = |id: u64, bytes: usize| LabelRequest {
        request_id: id,
        actor_id: 0,
        window: Some(ObservationWindow {
            actions: Some(from_i64(&[bytes], &vec![1; bytes]).unwrap()),
            ..Default::default()
        }),
        ..Default::default()
    };
    assert!(!a.teacher_present());
    assert!(!a.send(&req(1, 4)).unwrap(), "no teacher: nothing sent");

    let mut server = ShmLabelServer::new(cfg.clone()).unwrap();
    let mut b = ShmLabelClient::new(&cfg, 8).unwrap();
    assert!(a.teacher_present() && b.teacher_present());
    assert!(a.send(&req(2, 4)).unwrap());
    // 1 MiB of actions: past the initial slice.
    assert!(b.send(&req(3, 1 << 17)).unwrap());
    let mut got = Vec::new();
    let start = std::time::Instant::now();
    while got.len() < 2 && start.elapsed() < Duration::from_secs(5) {
        got.extend(server.recv(Duration::from_millis(50)).unwrap());
    }
    let got: Vec<(u64, LabelRequest)> = got.into_iter().map(|r| r.unwrap()).collect();
    assert_eq!(got.len(), 2);
    assert_eq!((got[0].0, got[0].1.request_id), (7, 2));
    assert_eq!((got[1].0, got[1].1.request_id), (8, 3));
    for (actor, r) in &got {
        let answer = LabelResponse {
            request_id: r.request_id,
            ok: true,
            ..Default::default()
        };
        server.answer(*actor, &answer).unwrap();
    }
    let wait = |c: &mut ShmLabelClient| {
        let start = std::time::Instant::now();
        loop {
            let v = c.drain().unwrap();
            if !v.is_empty() || start.elapsed() > Duration::from_secs(5) {
                return v;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let ids = |v: Vec<LabelResponse>| v.iter().map(|r| r.request_id).collect::<Vec<_>>();
    assert_eq!(ids(wait(&mut a)), vec![2]);
    assert_eq!(ids(wait(&mut b)), vec![3]);
}
