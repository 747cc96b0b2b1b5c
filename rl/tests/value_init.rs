//! The critic starts at V ≈ 0 on real SAVNav observations, for every shipped tiny
//! config, for several seeds, and after step 2 loads the PT weights.
//!
//! Why it matters: STOP is terminal, so its advantage is r − V(s) while a move's is
//! r + γV(s') − V(s). With the critic's old init (orthogonal, gain 1, on features that
//! are not tanh-bounded) the first values were one seed-dependent constant of −12 to +8
//! over every state: a negative one paid STOP a fake bonus of up to +12 at every step
//! (π(STOP | episode start) 0.26 → 0.6 in 8 updates), a positive one taught the agent
//! never to stop (training episodes of 100+ steps), and either way the runs ended in
//! the collapse into STOP or near it (README, "What the collapse into STOP was").

use std::path::{Path, PathBuf};

use descrl_rl::rollout::Collector;
use descrl_rl::{obs_spec, Agent, RunConfig};
use tch::Device;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config(file: &str, extra: &[&str]) -> RunConfig {
    let mut overrides: Vec<String> = ["env.num_scenes=4", "actor.num_envs=8"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    overrides.extend(extra.iter().map(|s| s.to_string()));
    RunConfig::load(&repo().join("configs").join(file), &overrides).expect("shipped config")
}

/// Mean and largest |V| over a 16-step segment of 8 envs acting with the fresh agent.
fn values_on_rollout(config: &RunConfig, agent: &Agent) -> (f64, f64) {
    let env = config.vec_env(1).unwrap();
    let mut c = Collector::new(env, 16, 3, agent);
    let seg = c.collect(agent, 1, 1).unwrap();
    let v = descrl_proto::tensor::to_f32(seg.values.as_ref().unwrap(), "values").unwrap();
    let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    let max = v.iter().map(|x| f64::from(x.abs())).fold(0.0, f64::max);
    (mean, max)
}

fn agent(config: &RunConfig, seed: i64) -> Agent {
    tch::manual_seed(seed);
    Agent::new(config, &obs_spec(config), 4, Device::Cpu).unwrap()
}

/// Returns of the tiny SAVNav episodes are about ±2 (a 10 on success); a fresh critic
/// must not be off by more than a fraction of that anywhere.
const MAX_ABS_V: f64 = 0.5;

#[test]
fn fresh_critic_starts_near_zero_for_every_shipped_tiny_config() {
    let _torch = descrl_model::fixtures::torch_lock();
    let smt1 = [
        "model.preset_overrides.memory.kind=\"smt\"",
        "model.preset_overrides.memory.memory_size=1",
    ];
    let cases = [
        (
            "savnav-tiny.toml (AV-Nav GRU)",
            config("savnav-tiny.toml", &[]),
        ),
        (
            "savnav-tiny.toml + SMT memory 1 (SAVi stage 1)",
            config("savnav-tiny.toml", &smt1),
        ),
        ("pdescrl-tiny.toml", config("pdescrl-tiny.toml", &[])),
        ("objnav-tiny.toml (GRU)", config("objnav-tiny.toml", &[])),
    ];
    for (name, config) in &cases {
        for seed in 1..=4 {
            let agent = agent(config, seed);
            let (mean, max) = values_on_rollout(config, &agent);
            assert!(
                max < MAX_ABS_V,
                "{name}, seed {seed}: fresh critic V mean {mean:+.2}, max |V| {max:.2} (want < {MAX_ABS_V})"
            );
        }
    }
}

#[test]
fn step_two_from_pt_weights_keeps_a_fresh_critic() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = config("pdescrl-tiny.toml", &[]);
    let pt = repo().join("models/pdescrl-tiny-pt");
    for seed in 1..=3 {
        let mut agent = agent(&config, seed);
        let before = agent.weights_bytes().unwrap();
        descrl_rl::pretrain::init_from(&mut agent, &pt).expect("shipped PT weights load");
        assert_ne!(before, agent.weights_bytes().unwrap(), "PT weights loaded");
        let (mean, max) = values_on_rollout(&config, &agent);
        assert!(
            max < MAX_ABS_V,
            "seed {seed} from PT: V mean {mean:+.2}, max |V| {max:.2} (want < {MAX_ABS_V})"
        );
    }
}

/// The shipped PT weights have no goal descriptor; a config that adds one starts from
/// them with the goal descriptor's layers fresh and everything else loaded, while a
/// layer that is in the file with another shape is refused and nothing changes.
#[test]
fn pt_weights_initialise_a_network_that_adds_the_goal_descriptor() {
    let _torch = descrl_model::fixtures::torch_lock();
    let with_goal = config(
        "pdescrl-tiny.toml",
        &["model.preset_overrides.goal_descriptor.enabled=true"],
    );
    let pt = repo().join("models/pdescrl-tiny-pt");
    let pt_weights = std::fs::read(pt.join(descrl_rl::pretrain::MODEL)).unwrap();
    let mut a = agent(&with_goal, 1);
    let fresh_before = a.weights_bytes().unwrap();
    let fresh = a
        .init_weights_bytes(&pt_weights, &descrl_rl::pretrain::RL_HEADS)
        .expect("PT weights fit the shared layers");
    assert!(!fresh.is_empty());
    for name in &fresh {
        assert!(
            name.starts_with("goal_descriptor.")
                || name.starts_with("goal_proj.")
                || name.starts_with("ad_predictor.goal_proj."),
            "only the goal descriptor's layers stay fresh: {name}"
        );
    }
    assert_ne!(
        fresh_before,
        a.weights_bytes().unwrap(),
        "the shared layers loaded"
    );
    // The plain config's own layers all load: nothing is left fresh.
    let mut plain = agent(&config("pdescrl-tiny.toml", &[]), 1);
    let none = plain
        .init_weights_bytes(&pt_weights, &descrl_rl::pretrain::RL_HEADS)
        .unwrap();
    assert!(none.is_empty(), "{none:?}");
    // Another width: the layers are there with other shapes.
    let wide = config(
        "pdescrl-tiny.toml",
        &["model.preset_overrides.ad_predictor.word_dim=24"],
    );
    let mut w = agent(&wide, 1);
    let before = w.weights_bytes().unwrap();
    let e = w
        .init_weights_bytes(&pt_weights, &descrl_rl::pretrain::RL_HEADS)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shape"), "{e}");
    assert_eq!(before, w.weights_bytes().unwrap(), "nothing changed");
}
