//! Imitation of the oracle (VLN, `il.*`): what the actors record and what the learner
//! trains on.
//!
//! - a mixed (DAgger) rollout's labels are the oracle's actions at the states the
//!   agent reached, whatever it did there; with β = 1 (teacher forcing) the actors
//!   execute exactly those labels;
//! - L_IL falls to near zero on a fixed batch (the agents can fit the oracle);
//! - a segment without the oracle's actions is refused for an IL run, with a message
//!   that names the field, and no weight moves.

use std::path::{Path, PathBuf};

use descrl_rl::ppo::Trainer;
use descrl_rl::rollout::{Collector, OracleMix, StepHook, ORACLE_ACTION};
use descrl_rl::{Agent, RunConfig};
use descrl_sim::vec_env::BatchEnv;
use tch::Device;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn vln(extra: &[&str]) -> RunConfig {
    let mut overrides: Vec<String> = [
        "env.num_scenes=4",
        "actor.num_envs=4",
        "actor.segment_steps=32",
        "learner.segments_per_update=1",
        "run.total_env_steps=100000000",
        "ppo.lr_schedule=\"constant\"",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    overrides.extend(extra.iter().map(|s| s.to_string()));
    RunConfig::load(&repo().join("configs/vln-tiny.toml"), &overrides).expect("vln config")
}

/// Per step and env: the oracle's action as the env computes it, and what was done.
#[derive(Default)]
struct Seen {
    oracle: Vec<Vec<i64>>,
    taken: Vec<Vec<i64>>,
}

impl StepHook for Seen {
    fn before_step(
        &mut self,
        _segment: u64,
        _step: usize,
        env: &dyn BatchEnv,
        actions: &[i64],
        _state: Option<&tch::Tensor>,
    ) -> Result<(), String> {
        let oracle = (0..env.num_envs())
            .map(|i| env.nav_env(i).expect("navigation env").oracle_action() as i64)
            .collect();
        self.oracle.push(oracle);
        self.taken.push(actions.to_vec());
        Ok(())
    }
    fn after_step(&mut self, _done: &[bool]) {}
}

fn field_i64(seg: &descrl_proto::v1::Segment, name: &str) -> Option<Vec<i64>> {
    seg.observations
        .iter()
        .find(|o| o.name == name)
        .and_then(|o| o.tensor.as_ref())
        .map(|t| descrl_proto::tensor::to_i64(t, name).unwrap())
}

fn rollout(
    config: &RunConfig,
    agent: &Agent,
    beta: f64,
    seed: u64,
) -> (descrl_proto::v1::Segment, Seen) {
    let env = config.vec_env(1).unwrap();
    let mut c = Collector::new(env, config.actor.segment_steps, seed, agent);
    c.set_oracle_mix(Some(OracleMix { beta }));
    let mut seen = Seen::default();
    let seg = c.collect_with(agent, 1, 0, Some(&mut seen)).unwrap();
    (seg, seen)
}

#[test]
fn dagger_labels_are_the_oracles_actions_whatever_the_policy_did() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = vln(&[]);
    tch::manual_seed(1);
    let agent = Agent::for_run(&config, Device::Cpu).unwrap();
    // Teacher forcing: every executed action is the oracle's, and so is every label.
    let (seg, seen) = rollout(&config, &agent, 1.0, 7);
    let labels = field_i64(&seg, ORACLE_ACTION).expect("the segment carries the oracle's actions");
    let actions = descrl_proto::tensor::to_i64(seg.actions.as_ref().unwrap(), "actions").unwrap();
    let oracle: Vec<i64> = seen.oracle.concat();
    assert_eq!(
        labels, oracle,
        "labels are the env's oracle actions, step by step"
    );
    assert_eq!(
        actions, oracle,
        "β = 1: the actors execute the oracle's actions"
    );
    // DAgger half way: the policy acts on about half the steps, and off the oracle's
    // path; the labels are still the oracle's from wherever the agent stands.
    let (seg, seen) = rollout(&config, &agent, 0.5, 8);
    let labels = field_i64(&seg, ORACLE_ACTION).unwrap();
    let actions = descrl_proto::tensor::to_i64(seg.actions.as_ref().unwrap(), "actions").unwrap();
    let oracle: Vec<i64> = seen.oracle.concat();
    assert_eq!(labels, oracle);
    assert_eq!(actions, seen.taken.concat());
    let differ = actions.iter().zip(&labels).filter(|(a, o)| a != o).count();
    assert!(
        differ > actions.len() / 10,
        "the untrained policy should leave the oracle's path often: {differ} of {}",
        actions.len()
    );
    // The behaviour's log-probabilities: where the oracle's action was taken they are
    // at least ln β.
    let logp = descrl_proto::tensor::to_f32(seg.log_probs.as_ref().unwrap(), "log_probs").unwrap();
    for ((a, o), l) in actions.iter().zip(&labels).zip(&logp) {
        assert!(l.is_finite() && *l <= 1e-6);
        if a == o {
            assert!(
                *l >= 0.5f32.ln() - 1e-5,
                "oracle action kept with log-prob {l}"
            );
        }
    }
}

#[test]
fn imitation_loss_falls_to_near_zero_on_a_fixed_batch() {
    let _torch = descrl_model::fixtures::torch_lock();
    // Inflection weighting (VLN-CE's 3.2) reweighs the steps; it still fits them all.
    for (preset, iota) in [("seq2seq", 1.0), ("cross_modal", 1.0), ("seq2seq", 3.2)] {
        let config = vln(&[
            &format!("model.preset=\"{preset}\""),
            &format!("il.inflection_weight={iota}"),
            "ppo.lr=2e-3",
            "ppo.epochs=1",
            "ppo.minibatches=1",
        ]);
        tch::manual_seed(2);
        let agent = Agent::for_run(&config, Device::Cpu).unwrap();
        let (seg, _) = rollout(&config, &agent, 1.0, 9);
        let mut trainer = Trainer::new(agent, config.clone());
        let first = trainer.update(std::slice::from_ref(&seg)).unwrap();
        let mut last = first.clone();
        for _ in 0..150 {
            last = trainer.update(std::slice::from_ref(&seg)).unwrap();
        }
        let (l0, l1) = (first.il_loss.unwrap(), last.il_loss.unwrap());
        assert!(
            l1 < 0.05 && l1 < l0 / 10.0,
            "{preset} (inflection weight {iota}): L_IL {l0:.3} -> {l1:.3} after 150 steps on one batch"
        );
        assert!(
            last.il_accuracy.unwrap() > 0.98,
            "{preset}: {:?}",
            last.il_accuracy
        );
    }
}

#[test]
fn a_segment_without_oracle_actions_is_refused_for_an_imitation_run() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = vln(&[]);
    // The actors' envs without the privileged fields: no oracle_action.
    let bare = vln(&[
        "env.obs.privileged=false",
        "il.coef=0.0",
        "il.beta=0.0",
        "il.beta_final=0.0",
    ]);
    tch::manual_seed(3);
    let agent = Agent::for_run(&bare, Device::Cpu).unwrap();
    let env = bare.vec_env(1).unwrap();
    let mut c = Collector::new(env, bare.actor.segment_steps, 4, &agent);
    let seg = c.collect(&agent, 1, 0).unwrap();
    assert!(field_i64(&seg, ORACLE_ACTION).is_none());
    let before = agent.weights_bytes().unwrap();
    let mut trainer = Trainer::new(agent, config);
    let err = trainer.update(&[seg]).unwrap_err().to_string();
    assert!(
        err.contains(ORACLE_ACTION) && err.contains("env.obs.privileged"),
        "{err}"
    );
    assert_eq!(
        trainer.agent.weights_bytes().unwrap(),
        before,
        "no weight moved"
    );
    assert_eq!(trainer.counters.updates, 0);
}

/// IL + RL: PPO's terms on the VLN reward beside L_IL (the paper's agents are
/// fine-tuned so), on a DAgger rollout whose log-probabilities are the behaviour's.
#[test]
fn imitation_and_ppo_train_together() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = vln(&["il.rl_coef=1.0", "ppo.epochs=1", "ppo.minibatches=1"]);
    tch::manual_seed(5);
    let agent = Agent::for_run(&config, Device::Cpu).unwrap();
    let (seg, _) = rollout(&config, &agent, 0.5, 11);
    let mut trainer = Trainer::new(agent, config);
    let first = trainer.update(std::slice::from_ref(&seg)).unwrap();
    let mut last = first.clone();
    for _ in 0..30 {
        last = trainer.update(std::slice::from_ref(&seg)).unwrap();
    }
    for s in [&first, &last] {
        assert!(s.policy_loss.is_finite() && s.value_loss.is_finite() && s.grad_norm.is_finite());
    }
    assert!(
        last.il_loss.unwrap() < first.il_loss.unwrap(),
        "L_IL {:?} -> {:?}",
        first.il_loss,
        last.il_loss
    );
    assert!(
        last.value_loss < first.value_loss,
        "the critic learns the VLN returns"
    );
}
