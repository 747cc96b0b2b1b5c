//! Faults and bad input against real services on loopback: bad segments, a protocol
//! mismatch, an actor killed with SIGKILL, the learner killed and resumed (with its
//! newest checkpoint corrupted), learner and actor stopped and continued.

use std::time::Duration;

use descrl_e2e::{actor, checkpoints, metric_value, repo_root, wait_until, Learner};
use descrl_proto::v1::learner_client::LearnerClient;
use descrl_proto::v1::{AckCode, DataPlane, HealthRequest, NamedTensor, RegisterRequest, Segment};
use descrl_transport::tensor::{from_f32, from_i64, from_u8};

fn cartpole() -> std::path::PathBuf {
    repo_root().join("configs/cartpole.toml")
}

/// A well-formed CartPole segment (T = 128, N = 2) of `actor_id`.
fn segment(actor_id: u64, segment_id: u64) -> Segment {
    let (t, n) = (128usize, 2usize);
    let tn = [t, n];
    Segment {
        actor_id,
        segment_id,
        policy_version: 0,
        steps: t as u32,
        num_envs: n as u32,
        observations: vec![NamedTensor {
            name: "state".into(),
            tensor: Some(from_f32(&[t, n, 4], &vec![0.01; t * n * 4]).unwrap()),
        }],
        embeddings: vec![],
        actions: Some(from_i64(&tn, &vec![1; t * n]).unwrap()),
        log_probs: Some(from_f32(&tn, &vec![-0.69; t * n]).unwrap()),
        values: Some(from_f32(&tn, &vec![1.0; t * n]).unwrap()),
        rewards: Some(from_f32(&tn, &vec![1.0; t * n]).unwrap()),
        terminated: Some(from_u8(&tn, &vec![0; t * n]).unwrap()),
        truncated: Some(from_u8(&tn, &vec![0; t * n]).unwrap()),
        initial_state: vec![],
        bootstrap_value: Some(from_f32(&[n], &vec![1.0; n]).unwrap()),
        truncation_values: None,
        labels: None,
        created_unix_ms: 0,
        episodes: vec![],
        labels_only: false,
    }
}

#[test]
fn bad_segments_and_a_protocol_mismatch_are_refused_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    // One segment per update would train on the good one: ask for 4 so the model
    // can only change if a bad segment got in.
    let learner = Learner::start(
        &cartpole(),
        dir.path(),
        &["--no-shm", "--set", "learner.segments_per_update=4"],
        None,
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut client = LearnerClient::connect(format!("http://127.0.0.1:{}", learner.port))
            .await
            .unwrap();
        // Another protocol version: refused at Register, both versions named.
        let status = client
            .register(RegisterRequest {
                protocol_version: 99,
                actor_name: "old".into(),
                num_envs: 2,
                data_plane: DataPlane::Grpc as i32,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(status.code(), tonic::Code::FailedPrecondition);
        let m = status.message();
        assert!(
            m.contains("99") && m.contains(&descrl_proto::PROTOCOL_VERSION.to_string()),
            "{m}"
        );

        let reg = client
            .register(RegisterRequest {
                protocol_version: descrl_proto::PROTOCOL_VERSION,
                actor_name: "tester".into(),
                num_envs: 2,
                data_plane: DataPlane::Grpc as i32,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let id = reg.actor_id;
        let mut bad = Vec::new();
        // Wrong shape.
        let mut s = segment(id, 0);
        s.observations[0].tensor = Some(from_f32(&[128, 2, 5], &vec![0.0; 128 * 2 * 5]).unwrap());
        bad.push((s, "observations", "shape"));
        // A NaN reward.
        let mut s = segment(id, 1);
        let mut r = vec![1.0f32; 256];
        r[17] = f32::NAN;
        s.rewards = Some(from_f32(&[128, 2], &r).unwrap());
        bad.push((s, "rewards", "non_finite"));
        // Wrong dtype: actions as f32.
        let mut s = segment(id, 2);
        s.actions = Some(from_f32(&[128, 2], &vec![1.0; 256]).unwrap());
        bad.push((s, "actions", "dtype"));
        // A policy version from the future.
        let mut s = segment(id, 3);
        s.policy_version = 1_000;
        bad.push((s, "policy_version", "future_version"));
        // An actor that never registered.
        bad.push((segment(4242, 4), "not registered", "unregistered_actor"));
        let good = segment(id, 5);

        let expected: Vec<(&str, &str)> = bad.iter().map(|(_, f, k)| (*f, *k)).collect();
        let mut stream: Vec<Segment> = bad.into_iter().map(|(s, _, _)| s).collect();
        stream.push(good);
        // The stream speaks for the registration (its session in the metadata).
        let mut push = tonic::Request::new(tokio_stream_iter(stream));
        let md = push.metadata_mut();
        md.insert(
            descrl_security::ACTOR_ID_KEY,
            id.to_string().parse().unwrap(),
        );
        md.insert(
            descrl_security::SESSION_KEY,
            reg.session_key.parse().unwrap(),
        );
        let mut acks = client.push_segments(push).await.unwrap().into_inner();
        for (field, _) in &expected {
            let ack = acks.message().await.unwrap().expect("an ack per segment");
            assert!(!ack.accepted, "{ack:?}");
            assert_eq!(ack.code, AckCode::InvalidArgument as i32, "{ack:?}");
            assert!(
                ack.reason.contains(field),
                "reason names `{field}`: {}",
                ack.reason
            );
        }
        let ack = acks
            .message()
            .await
            .unwrap()
            .expect("ack of the good segment");
        assert!(
            ack.accepted,
            "the stream stays open and a good segment gets in: {ack:?}"
        );

        let health = client.health(HealthRequest {}).await.unwrap().into_inner();
        assert_eq!(health.updates, 0, "no update ran");
        assert_eq!(
            health.policy_version, 1,
            "the model is untouched (initial weights are version 1)"
        );
    });
    // Each refusal is counted under its reason.
    let text = learner.metrics();
    for kind in [
        "shape",
        "non_finite",
        "dtype",
        "future_version",
        "unregistered_actor",
    ] {
        let v = metric_value(
            &text,
            "descrl_segments_rejected_total",
            &format!("reason=\"{kind}\""),
        );
        assert_eq!(v, Some(1.0), "reason {kind}:\n{text}");
    }
}

/// The segments as a stream for `push_segments`.
fn tokio_stream_iter(items: Vec<Segment>) -> impl tokio_stream::Stream<Item = Segment> {
    tokio_stream::iter(items)
}

#[test]
fn an_actor_with_another_protocol_version_exits_with_both_versions() {
    let dir = tempfile::tempdir().unwrap();
    let learner = Learner::start(&cartpole(), dir.path(), &["--no-shm"], None);
    let mut a = actor(
        learner.port,
        "grpc",
        0,
        dir.path(),
        &["--protocol-version", "7"],
    );
    let code = a.wait_timeout(Duration::from_secs(30));
    assert_eq!(code, Some(1), "{}", a.log_text());
    let log = a.log_text();
    assert!(
        log.contains('7') && log.contains(&descrl_proto::PROTOCOL_VERSION.to_string()),
        "{log}"
    );
    assert!(log.contains("protocol"), "{log}");
}

/// iceoryx2's dead-node clean-up is machine-wide: a learner of one test would clean
/// (and count) the node of an actor another test killed. Tests that kill processes
/// using shared memory take this lock and run one at a time.
static KILLS: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn updates(learner: &Learner) -> f64 {
    metric_value(&learner.metrics(), "descrl_updates_total", "").unwrap_or(0.0)
}

/// A CartPole learner that writes no checkpoints.
fn cartpole_learner(dir: &std::path::Path) -> Learner {
    Learner::start(
        &cartpole(),
        dir,
        &["--set", "learner.checkpoint_every=0"],
        None,
    )
}

/// Waits (up to 120 s) for `n` updates; fails with the learner's log.
fn wait_for_updates(learner: &Learner, n: f64) {
    assert!(
        wait_until(Duration::from_secs(120), || updates(learner) >= n),
        "no updates:\n{}",
        learner.service.log_text()
    );
}

#[test]
fn an_actor_killed_with_sigkill_is_counted_and_training_goes_on() {
    let _one_at_a_time = KILLS.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let learner = cartpole_learner(dir.path());
    let victim = actor(learner.port, "shm", 0, dir.path(), &[]);
    let _other = actor(learner.port, "grpc", 1, dir.path(), &[]);
    wait_for_updates(&learner, 5.0);
    victim.signal("KILL");
    let before = updates(&learner);
    assert!(
        wait_until(Duration::from_secs(120), || updates(&learner)
            >= before + 10.0),
        "training stopped after the kill:\n{}",
        learner.service.log_text()
    );
    // The dead actor's shared-memory node was found and cleaned (counted).
    assert!(
        wait_until(Duration::from_secs(30), || metric_value(
            &learner.metrics(),
            "descrl_shm_dead_nodes_total",
            ""
        )
        .is_some_and(|v| v >= 1.0)),
        "{}",
        learner.metrics()
    );
}

/// Stopped and continued (job control, a debugger, a paused benchmark): on Linux a
/// timed semaphore wait then fails with EINTR although no handler ran. That once
/// ended the learner's shared-memory ingest thread silently; its actors then found
/// no subscriber and re-registered every 30 s while gRPC actors went on.
#[test]
fn learner_and_actor_stopped_and_continued_go_on_over_shared_memory() {
    let _one_at_a_time = KILLS.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let learner = cartpole_learner(dir.path());
    let shm = actor(learner.port, "shm", 0, dir.path(), &[]);
    let via_shm = |l: &Learner| {
        metric_value(
            &l.metrics(),
            "descrl_segments_received_total",
            "via=\"shm\"",
        )
        .unwrap_or(0.0)
    };
    wait_for_updates(&learner, 3.0);
    for _ in 0..3 {
        learner.service.signal("STOP");
        shm.signal("STOP");
        std::thread::sleep(Duration::from_millis(700));
        shm.signal("CONT");
        learner.service.signal("CONT");
        std::thread::sleep(Duration::from_millis(300));
    }
    let before = via_shm(&learner);
    assert!(
        wait_until(Duration::from_secs(60), || via_shm(&learner)
            >= before + 5.0),
        "no shared-memory segments after stop/continue ({before} before):\n{}\n{}",
        learner.service.log_text(),
        shm.log_text()
    );
    assert!(
        !shm.log_text().contains("lost the learner"),
        "the actor lost the learner:\n{}",
        shm.log_text()
    );
}

#[test]
fn the_learner_killed_and_resumed_goes_on_from_its_checkpoint_and_actors_reconnect() {
    let _one_at_a_time = KILLS.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let port = descrl_e2e::free_port();
    let args = ["--set", "learner.checkpoint_every=4"];
    let mut first = Learner::start(&cartpole(), dir.path(), &args, Some(port));
    let a0 = actor(port, "shm", 0, dir.path(), &[]);
    let a1 = actor(port, "grpc", 1, dir.path(), &[]);
    assert!(
        wait_until(Duration::from_secs(180), || updates(&first) >= 13.0),
        "{}",
        first.service.log_text()
    );
    first.service.signal("KILL");
    first.service.wait_timeout(Duration::from_secs(10));
    // Corrupt the newest checkpoint: it must be refused and the one before used.
    let ckpts = checkpoints(&dir.path().join("checkpoints"));
    assert!(ckpts.len() >= 2, "{ckpts:?}");
    let newest = ckpts.last().unwrap();
    let model = newest.join("model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&model, bytes).unwrap();
    let previous = &ckpts[ckpts.len() - 2];
    let previous_updates: u64 = previous
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .trim_start_matches("ckpt-")
        .parse()
        .unwrap();

    let second = Learner::start(
        &cartpole(),
        dir.path(),
        &["--resume", args[0], args[1]],
        Some(port),
    );
    assert!(
        wait_until(Duration::from_secs(30), || second
            .service
            .log_text()
            .contains("resumed from")),
        "{}",
        second.service.log_text()
    );
    let log = second.service.log_text();
    assert!(
        log.contains("corrupt"),
        "the corrupt checkpoint is refused:\n{log}"
    );
    assert!(
        log.contains(&format!("(update {previous_updates},")),
        "resumed from the previous checkpoint ({previous_updates}):\n{log}"
    );
    // The actors find the new learner by themselves and training continues.
    assert!(
        wait_until(Duration::from_secs(180), || updates(&second)
            >= previous_updates as f64 + 6.0),
        "no training after the restart:\nlearner:\n{}\nactor0:\n{}\nactor1:\n{}",
        second.service.log_text(),
        a0.log_text(),
        a1.log_text()
    );
    for a in [&a0, &a1] {
        assert!(
            wait_until(Duration::from_secs(60), || a
                .log_text()
                .contains("re-registered")),
            "{}",
            a.log_text()
        );
    }
}
