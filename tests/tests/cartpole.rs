//! CartPole-v1 through the whole distributed path, short: a learner and 2 actors,
//! once over iceoryx2 and once over gRPC. The full 500k-step run with 3 seeds is
//! `scripts/cartpole-distributed.sh` (its output is in the README).

use std::time::Duration;

use descrl_e2e::{actor, repo_root, summary, Learner};

fn run(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/cartpole.toml");
    let steps = 61_440;
    let mut learner = Learner::start(
        &config,
        dir.path(),
        &[
            "--total-env-steps",
            &steps.to_string(),
            "--set",
            "learner.checkpoint_every=0",
            "--set",
            "ppo.lr_schedule=\"constant\"",
        ],
        None,
    );
    let _a0 = actor(learner.port, transport, 0, dir.path(), &[]);
    let _a1 = actor(learner.port, transport, 1, dir.path(), &[]);
    let code = learner.service.wait_timeout(Duration::from_secs(600));
    assert_eq!(
        code,
        Some(0),
        "learner log:\n{}",
        learner.service.log_text()
    );
    let s = summary(dir.path());
    assert!(s["env_steps"].as_u64().unwrap() >= steps, "{s}");
    let ret = s["mean_return_20"].as_f64().unwrap();
    // A random policy averages ~22; PPO is far above that after 60k steps.
    assert!(
        ret > 100.0,
        "{transport}: mean return over the last 20 episodes {ret}: {s}"
    );
    let accepted = s["extra"]["segments_accepted"].as_u64().unwrap();
    assert!(accepted >= steps / 256, "{s}");
}

/// One test, the two transports one after the other (2 cores: a run each at a time).
#[test]
fn cartpole_learns_over_shared_memory_and_over_grpc() {
    run("shm");
    run("grpc");
}
