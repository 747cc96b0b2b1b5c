//! Vectorized stepping: determinism across thread counts, auto-reset, bad input.

use rand::{Rng, SeedableRng};

use descrl_sim::cartpole::CartPoleConfig;
use descrl_sim::env::EpisodeReport;
use descrl_sim::house::HouseConfig;
use descrl_sim::obs::Buffer;
use descrl_sim::rng::SimRng;
use descrl_sim::task::{TaskConfig, TaskKind};
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use descrl_sim::SimError;

fn make(task: TaskKind, threads: usize, auto_reset: bool) -> VecEnv {
    let config = VecEnvConfig {
        task,
        num_envs: 12,
        threads,
        seed: 42,
        num_scenes: 6,
        auto_reset,
        ..VecEnvConfig::default()
    };
    VecEnv::new(
        config,
        HouseConfig::preset("small").unwrap(),
        TaskConfig::default(),
        CartPoleConfig::default(),
    )
    .unwrap()
}

/// Steps with a seeded random policy; returns every observation buffer, reward and report.
fn trajectory(
    task: TaskKind,
    threads: usize,
    steps: usize,
) -> (Vec<Buffer>, Vec<f32>, Vec<EpisodeReport>) {
    let mut envs = make(task, threads, true);
    let mut rng = SimRng::seed_from_u64(3);
    let mut obs = Vec::new();
    let mut rewards = Vec::new();
    let mut reports = Vec::new();
    let n_actions = envs.num_actions() as i64;
    for _ in 0..steps {
        let actions: Vec<i64> = (0..envs.num_envs())
            .map(|_| {
                if rng.random::<f32>() < 0.05 {
                    0
                } else {
                    rng.random_range(0..n_actions)
                }
            })
            .collect();
        let batch = envs.step(&actions).unwrap();
        rewards.extend_from_slice(&batch.rewards);
        reports.extend(batch.reports.iter().flatten().cloned());
        obs.extend(envs.obs().buffers.iter().cloned());
    }
    (obs, rewards, reports)
}

#[test]
fn same_seed_same_trajectories_whatever_the_thread_count() {
    for task in [
        TaskKind::SavNav,
        TaskKind::ObjNav,
        TaskKind::Vln,
        TaskKind::CartPole,
    ] {
        let one = trajectory(task, 1, 150);
        let three = trajectory(task, 3, 150);
        assert_eq!(one.1, three.1, "{task}: rewards");
        assert_eq!(one.2, three.2, "{task}: episode reports");
        assert_eq!(one.0, three.0, "{task}: observations");
        assert!(
            !one.2.is_empty(),
            "{task}: some episodes ended and auto-reset"
        );
    }
}

#[test]
fn bad_actions_and_batch_sizes_are_refused_whole() {
    let mut envs = make(TaskKind::SavNav, 2, true);
    let before = envs.obs().clone();
    let mut actions = vec![1i64; 12];
    actions[5] = 7;
    let err = envs.step(&actions).unwrap_err();
    assert!(
        matches!(err, SimError::ActionOutOfRange { action: 7, .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("0 = STOP, 1 = MOVE_FORWARD"),
        "{err}"
    );
    assert_eq!(envs.obs(), &before, "nothing changed");
    let err = envs.step(&[1, 1]).unwrap_err().to_string();
    assert!(err.contains("got 2 actions for 12 envs"), "{err}");
    let mut cp = make(TaskKind::CartPole, 1, true);
    let err = cp.step(&[2; 12]).unwrap_err().to_string();
    assert!(err.contains("push left"), "{err}");
}

#[test]
fn step_after_the_end_without_auto_reset_is_an_error_until_reset() {
    let mut envs = make(TaskKind::SavNav, 1, false);
    let batch = envs.step(&[0; 12]).unwrap();
    assert!(
        batch.terminated.iter().all(|&t| t),
        "STOP ends every episode"
    );
    assert!(batch.reports.iter().all(|r| r.is_some()));
    let err = envs.step(&[1; 12]).unwrap_err();
    assert_eq!(err, SimError::EpisodeEnded { env: 0 });
    assert!(err.to_string().contains("call reset first"));
    for i in 0..12 {
        envs.reset_env(i).unwrap();
    }
    envs.step(&[1; 12]).unwrap();
    let mut cp = make(TaskKind::CartPole, 1, false);
    let mut ended = false;
    for _ in 0..600 {
        match cp.step(&[1; 12]) {
            Ok(_) => {}
            Err(SimError::EpisodeEnded { .. }) => {
                ended = true;
                break;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(ended, "pushing right always makes the pole fall");
}

#[test]
fn observations_follow_the_spec() {
    let envs = make(TaskKind::ObjNav, 1, true);
    let spec = envs.spec().clone();
    for f in &spec.fields {
        let n = f.numel() * envs.num_envs();
        let len = match envs.obs().get(&f.name).unwrap() {
            Buffer::U8(v) => v.len(),
            Buffer::F32(v) => v.len(),
            Buffer::I64(v) => v.len(),
        };
        assert_eq!(len, n, "{}", f.name);
    }
    // The ObjNav goal category is given as one-hot, and matches the privileged index.
    let one_hot = envs.obs().get("category").unwrap().as_f32().unwrap();
    let index = envs.obs().get("goal_category").unwrap().as_i64().unwrap();
    for e in 0..envs.num_envs() {
        let row = &one_hot[e * 21..(e + 1) * 21];
        assert_eq!(row.iter().sum::<f32>(), 1.0);
        assert_eq!(row[index[e] as usize], 1.0);
    }
    let policy = spec.policy_view();
    assert!(policy.index("oracle_action").is_none());
    assert!(policy.index("pose").is_some());
}

#[test]
fn following_the_oracle_observation_succeeds_with_spl_one() {
    let mut envs = make(TaskKind::SavNav, 2, true);
    let mut reports = Vec::new();
    for _ in 0..400 {
        let oracle = envs
            .obs()
            .get("oracle_action")
            .unwrap()
            .as_i64()
            .unwrap()
            .to_vec();
        let batch = envs.step(&oracle).unwrap();
        reports.extend(batch.reports.iter().flatten().cloned());
    }
    assert!(reports.len() >= 12);
    for r in &reports {
        assert_eq!(r.metrics.success, 1.0);
        assert!((r.metrics.spl - 1.0).abs() < 1e-6);
        assert!((r.metrics.sna - 1.0).abs() < 1e-6);
        assert_eq!(r.metrics.dtg, 0.0);
        assert_eq!(r.actions.last(), Some(&descrl_sim::graph::Action::Stop));
    }
}

#[test]
fn the_embedded_vector_env_refuses_an_external_task_and_says_where_it_runs() {
    let config = VecEnvConfig {
        task: TaskKind::External,
        ..VecEnvConfig::default()
    };
    let e = VecEnv::new(
        config,
        HouseConfig::preset("tiny").unwrap(),
        TaskConfig::default(),
        CartPoleConfig::default(),
    )
    .err()
    .expect("an external task has no embedded simulator");
    let m = e.to_string();
    assert!(m.contains("task") && m.contains("Simulator service"), "{m}");
    assert_eq!(TaskKind::from_name("external").unwrap(), TaskKind::External);
    assert!(!TaskKind::External.is_navigation());
}
