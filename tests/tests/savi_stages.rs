//! SAVi's two stages through the service: stage 1 (SMT memory 1, encoders training) in
//! the synchronous loop, then stage 2 from its run directory (memory 4, encoders
//! frozen) with one actor over gRPC and one over iceoryx2. The actors ship each
//! segment with the cached memory entries of the last 3 steps per env; the learner
//! takes them (none refused) and trains.

use std::time::Duration;

use descrl_e2e::{actor, bin, metric_value, repo_root, summary, wait_until, Learner, Service};

/// The small SAVNav settings both stages share.
const SMALL: &[&str] = &[
    "--set",
    "actor.num_envs=2",
    "--set",
    "actor.segment_steps=16",
    "--set",
    "learner.segments_per_update=1",
    "--set",
    "ppo.minibatches=1",
    "--set",
    "ppo.epochs=1",
    "--set",
    "eval.every=0",
    "--set",
    "env.num_scenes=4",
    "--set",
    "model.preset_overrides.memory.kind=\"smt\"",
    "--set",
    "model.preset_overrides.goal_descriptor.enabled=true",
];

#[test]
fn stage_two_trains_on_cached_memory_from_stage_one() {
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/savnav-tiny.toml");
    let stage1 = dir.path().join("stage1");
    let mut args: Vec<String> = vec![
        "sync".into(),
        "--config".into(),
        config.display().to_string(),
        "--run-dir".into(),
        stage1.display().to_string(),
        "--total-env-steps".into(),
        "64".into(),
        "--set".into(),
        "model.preset_overrides.memory.memory_size=1".into(),
    ];
    args.extend(SMALL.iter().map(|s| s.to_string()));
    std::fs::create_dir_all(&stage1).unwrap();
    let mut s1 = Service::start(
        "stage1",
        &bin("descrl-learner"),
        &args,
        stage1.join("learner.log"),
    );
    assert_eq!(
        s1.wait_timeout(Duration::from_secs(300)),
        Some(0),
        "stage 1:\n{}",
        s1.log_text()
    );
    assert!(summary(&stage1)["env_steps"].as_u64().unwrap() >= 64);

    let stage2 = dir.path().join("stage2");
    let init = format!("run.init_from=\"{}\"", stage1.display());
    let mut extra: Vec<&str> = SMALL.to_vec();
    extra.extend([
        "--total-env-steps",
        "100000000",
        "--set",
        "learner.checkpoint_every=0",
        "--set",
        "actor.max_segments_per_version=0",
        "--set",
        "model.preset_overrides.memory.memory_size=4",
        "--set",
        "model.preset_overrides.freeze_encoders=true",
        "--set",
        &init,
    ]);
    let learner = Learner::start(&config, &stage2, &extra, None);
    let _a0 = actor(learner.port, "grpc", 0, &stage2, &[]);
    let _a1 = actor(learner.port, "shm", 1, &stage2, &[]);
    let updates = || metric_value(&learner.metrics(), "descrl_updates_total", "").unwrap_or(0.0);
    assert!(
        wait_until(Duration::from_secs(240), || updates() >= 6.0),
        "stage 2 did not train:\n{}",
        learner.service.log_text()
    );
    let m = learner.metrics();
    let received = |via: &str| {
        metric_value(
            &m,
            "descrl_segments_received_total",
            &format!("via=\"{via}\""),
        )
        .unwrap_or(0.0)
    };
    assert!(
        received("grpc") >= 1.0 && received("shm") >= 1.0,
        "both transports carry stage-2 segments:\n{m}"
    );
    // The actors run unthrottled here, so segments older than `max_policy_lag` are
    // dropped as `stale` by design; any other reason means the cached memory (or a
    // field beside it) failed validation.
    assert!(
        !m.lines()
            .any(|l| l.starts_with("descrl_segments_rejected_total")
                && !l.contains("reason=\"stale\"")
                && !l.ends_with(" 0")),
        "segments refused:\n{m}\n{}",
        learner.service.log_text()
    );
    let log = learner.service.log_text();
    assert!(log.contains("initial weights from"), "{log}");
}
