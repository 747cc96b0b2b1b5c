//! SAVi's pre-training of the goal descriptor's category classifier: it learns the
//! goal's category from audible spectrograms, moves nothing but the goal descriptor's
//! audio CNN and category head, leaves step 2's freezing as it was, and its output is
//! what `run.init_from` loads.

use std::path::{Path, PathBuf};

use descrl_rl::goal_pretrain::{
    pretrain_goal_category, save, GoalPretrainOptions, GoalPretrainReport, TRAINED,
};
use descrl_rl::{obs_spec, pretrain, Agent, RunConfig};
use tch::{Device, Tensor};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config(extra: &[&str]) -> RunConfig {
    let mut overrides: Vec<String> = [
        "env.num_scenes=4",
        "actor.num_envs=4",
        "actor.segment_steps=16",
        "model.preset_overrides.goal_descriptor.enabled=true",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    overrides.extend(extra.iter().map(|s| s.to_string()));
    RunConfig::load(&repo().join("configs/pdescrl-tiny.toml"), &overrides).expect("shipped config")
}

fn agent(config: &RunConfig) -> Agent {
    tch::manual_seed(3);
    Agent::new(config, &obs_spec(config), 4, Device::Cpu).unwrap()
}

fn snapshot(agent: &Agent) -> Vec<(String, Tensor, bool)> {
    agent
        .all_variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy(), t.requires_grad()))
        .collect()
}

#[test]
fn the_category_classifier_learns_and_nothing_else_moves() {
    let _torch = descrl_model::fixtures::torch_lock();
    let config = config(&[]);
    let mut agent = agent(&config);
    let before = snapshot(&agent);
    let options = GoalPretrainOptions {
        steps: 30,
        eval_every: 15,
        val_segments: 4,
        lr: 3e-3,
        ..Default::default()
    };
    let points =
        pretrain_goal_category(&mut agent, &config, &options, |p| eprintln!("{p:?}")).unwrap();
    let (first, last) = (&points[0], points.last().unwrap());
    assert_eq!(points.len(), 3);
    assert!(first.val_steps > 40, "{first:?}");
    // Chance over 21 categories: CE ln 21 = 3.04, accuracy 0.048 (measured here:
    // 3.09 -> 2.61, accuracy 0.03 -> 0.25 over the 30 steps).
    assert!(
        last.val_ce < first.val_ce - 0.3 && last.val_accuracy > 0.15,
        "held-out CE {:.3} -> {:.3}, accuracy {:.3} -> {:.3}",
        first.val_ce,
        last.val_ce,
        first.val_accuracy,
        last.val_accuracy
    );
    let after = snapshot(&agent);
    let mut moved = Vec::new();
    for ((name, a, ga), (_, b, gb)) in before.iter().zip(&after) {
        assert_eq!(ga, gb, "{name}: its requires_grad came back changed");
        if !a.equal(b) {
            moved.push(name.clone());
        }
    }
    assert!(
        moved
            .iter()
            .all(|n| TRAINED.iter().any(|p| n.starts_with(p))),
        "moved outside the goal descriptor: {moved:?}"
    );
    for p in TRAINED {
        assert!(
            moved.iter().any(|n| n.starts_with(p)),
            "nothing under {p} moved: {moved:?}"
        );
    }
    // The config freezes the head for step 2, and it stays frozen.
    assert!(before
        .iter()
        .any(|(n, _, g)| n.starts_with("goal_descriptor.category.") && !g));

    // What it writes, run.init_from loads: the trained head in a fresh network.
    let out = std::env::temp_dir().join(format!("descrl-goal-pt-{}", std::process::id()));
    let report = GoalPretrainReport {
        format: "descrl-goal-pretrain/1".into(),
        options,
        init: None,
        points,
        model_crc32: 0,
        config: config.to_toml(),
    };
    save(&out, &config, &agent, report).unwrap();
    let mut fresh = self::agent(&config);
    pretrain::init_from(&mut fresh, &out).unwrap();
    let head = |a: &Agent| {
        a.all_variables()
            .into_iter()
            .find(|(n, _)| n == "goal_descriptor.category.weight")
            .unwrap()
            .1
    };
    assert!(head(&fresh).equal(&head(&agent)));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_network_it_cannot_pretrain_is_refused_by_name() {
    let _torch = descrl_model::fixtures::torch_lock();
    let options = GoalPretrainOptions {
        steps: 1,
        ..Default::default()
    };
    let none = config(&["model.preset_overrides.goal_descriptor.enabled=false"]);
    let err = pretrain_goal_category(&mut agent(&none), &none, &options, |_| {}).unwrap_err();
    assert!(format!("{err:#}").contains("no goal descriptor"), "{err:#}");
    let shared = config(&["model.preset_overrides.goal_descriptor.share_audio=true"]);
    let err = pretrain_goal_category(&mut agent(&shared), &shared, &options, |_| {}).unwrap_err();
    assert!(format!("{err:#}").contains("share_audio"), "{err:#}");
}
