//! Task rules on real scenes: rewards, success, SWS, where the success bonus is paid.

use std::sync::Arc;

use descrl_sim::env::NavEnv;
use descrl_sim::episode::{generate_episode, Episode};
use descrl_sim::graph::{Action, AgentState};
use descrl_sim::house::HouseConfig;
use descrl_sim::oracle;
use descrl_sim::rng::SimRng;
use descrl_sim::scene::Scene;
use descrl_sim::sound::SoundSplit;
use descrl_sim::task::{SuccessBonus, TaskConfig, TaskKind};
use rand::SeedableRng;

fn setup(task: TaskKind, seed: u64) -> (Arc<Scene>, Arc<TaskConfig>, Episode) {
    let scene = Arc::new(Scene::generate(&HouseConfig::default(), seed).unwrap());
    let config = Arc::new(TaskConfig::default());
    let mut rng = SimRng::seed_from_u64(seed);
    let episode = generate_episode(&scene, task, &config, SoundSplit::Heard, 0, &mut rng).unwrap();
    (scene, config, episode)
}

/// The oracle's return on SAVNav: slack per action, Δd telescoping to d0, and the
/// bonus when `bonus(final node)` says so.
fn oracle_return_matches(success_bonus: SuccessBonus, bonus: impl Fn(&Episode, u32) -> bool) {
    for seed in 0..10 {
        let (scene, config, episode) = setup(TaskKind::SavNav, seed);
        let config = Arc::new(TaskConfig {
            success_bonus,
            ..(*config).clone()
        });
        let mut env = NavEnv::new(scene.clone(), config.clone(), episode.clone()).unwrap();
        let mut total = 0.0;
        let mut last = 0.0;
        while !env.is_done() {
            let out = env.step(env.oracle_action(), 0).unwrap();
            total += out.reward;
            last = out.reward;
        }
        let m = env.metrics();
        assert_eq!(m.success, 1.0);
        let paid = if bonus(&episode, env.state().node) {
            10.0
        } else {
            0.0
        };
        let expected = -0.01 * m.steps as f32 + episode.geodesic + paid;
        assert!(
            (total - expected).abs() < 1e-3,
            "seed {seed}: {total} vs {expected}"
        );
        assert!((last - (-0.01 + paid)).abs() < 1e-5);
    }
}

#[test]
fn savnav_reward_pays_the_bonus_only_on_the_source_node_by_default() {
    assert_eq!(
        TaskConfig::default().success_bonus,
        SuccessBonus::SourceNode
    );
    oracle_return_matches(SuccessBonus::SourceNode, |e, node| {
        Some(node) == e.source_node
    });
}

#[test]
fn savnav_reward_with_success_bonus_pays_every_success() {
    // The oracle stops at the nearest view point, often not the source node: it
    // succeeds, so it is paid (the source-node rule pays it nothing on most of these).
    oracle_return_matches(SuccessBonus::Success, |_, _| true);
}

#[test]
fn the_nearest_view_point_is_often_not_the_source_node() {
    // What `success_bonus = "success"` changes: the shortest path ends at the nearest
    // view point, and in many episodes that is not SAVi's source node.
    let mut elsewhere = 0;
    for seed in 0..10 {
        let (scene, config, episode) = setup(TaskKind::SavNav, seed);
        let mut env = NavEnv::new(scene, config, episode.clone()).unwrap();
        while !env.is_done() {
            env.step(env.oracle_action(), 0).unwrap();
        }
        elsewhere += (Some(env.state().node) != episode.source_node) as u32;
    }
    assert!(
        elsewhere >= 2,
        "{elsewhere} of 10 oracle stops away from the source node"
    );
}

#[test]
fn stopping_away_from_the_goal_fails_and_a_collision_does_not_move() {
    let (scene, config, episode) = setup(TaskKind::SavNav, 4);
    let mut env = NavEnv::new(scene.clone(), config, episode.clone()).unwrap();
    // Find a heading that faces a wall or an object from the start, if any.
    let blocked = (0..4u8).find(|&h| scene.graph.neighbour(episode.start.node, h).is_none());
    if let Some(h) = blocked {
        while env.state().heading != h {
            env.step(Action::TurnRight, 0).unwrap();
        }
        let before = env.state();
        let out = env.step(Action::MoveForward, 0).unwrap();
        assert_eq!(env.state(), before);
        assert!((out.reward + 0.01).abs() < 1e-6, "no progress, only slack");
        assert_eq!(env.metrics().collisions, 1);
    }
    let out = env.step(Action::Stop, 0).unwrap();
    assert!(out.terminated);
    let m = env.metrics();
    assert_eq!(m.success, 0.0);
    assert_eq!(m.spl, 0.0);
    assert!((m.dtg - episode.geodesic).abs() < 1e-6);
    assert!(env.step(Action::Stop, 0).is_err(), "episode ended");
}

#[test]
fn sws_is_one_only_when_the_sound_stopped_before_stop_was_chosen() {
    let (scene, config, mut episode) = setup(TaskKind::SavNav, 2);
    // A sound of 1 step: the oracle's episode is longer, so it ends in silence.
    episode.sound.as_mut().unwrap().duration = Some(1);
    let mut env = NavEnv::new(scene.clone(), config.clone(), episode.clone()).unwrap();
    assert!(!env.is_silent());
    env.step(env.oracle_action(), 0).unwrap();
    assert!(env.is_silent());
    while !env.is_done() {
        env.step(env.oracle_action(), 0).unwrap();
    }
    assert_eq!(env.metrics().sws, 1.0);
    // A sound longer than the episode: SWS 0 though the episode succeeds.
    episode.sound.as_mut().unwrap().duration = Some(400);
    let mut env = NavEnv::new(scene, config, episode).unwrap();
    while !env.is_done() {
        env.step(env.oracle_action(), 0).unwrap();
    }
    assert_eq!(env.metrics().success, 1.0);
    assert_eq!(env.metrics().sws, 0.0);
}

#[test]
fn episodes_end_after_max_steps() {
    let (scene, _, episode) = setup(TaskKind::ObjNav, 1);
    let config = Arc::new(TaskConfig {
        max_steps: 7,
        ..TaskConfig::default()
    });
    let mut env = NavEnv::new(scene, config, episode).unwrap();
    for i in 0..7 {
        let out = env.step(Action::TurnLeft, 0).unwrap();
        assert_eq!(out.truncated, i == 6);
        assert!(!out.terminated);
    }
    assert!(env.is_done());
    assert_eq!(env.metrics().success, 0.0);
}

#[test]
fn vln_succeeds_within_three_metres_of_the_path_end() {
    let (scene, config, episode) = setup(TaskKind::Vln, 3);
    assert!(episode
        .instruction
        .as_ref()
        .is_some_and(|i| i.split_whitespace().count() > 3));
    let dist = scene.distances(&episode.goal_nodes);
    // Follow the reference path but stop two moves early: NE = 2 m < 3 m is a success.
    let path = oracle::lookahead(&scene.graph, &dist, episode.start, 10_000);
    let moves_total = path
        .iter()
        .filter(|(a, _)| *a == Action::MoveForward)
        .count();
    if moves_total < 3 {
        return;
    }
    let mut env = NavEnv::new(scene.clone(), config, episode).unwrap();
    let mut moves = 0;
    for (a, _) in &path {
        if *a == Action::MoveForward {
            if moves == moves_total - 2 {
                break;
            }
            moves += 1;
        }
        env.step(*a, 0).unwrap();
    }
    env.step(Action::Stop, 0).unwrap();
    let m = env.metrics();
    assert!((m.ne - 2.0).abs() < 1e-6, "ne {}", m.ne);
    assert_eq!(m.success, 1.0);
    // Stopping short walks L < d0, and SPL = d0 / max(d0, L) = 1.
    assert_eq!(m.spl, 1.0);
}

#[test]
fn determinism_same_seed_same_house_and_episode() {
    let a = setup(TaskKind::SavNav, 9);
    let b = setup(TaskKind::SavNav, 9);
    assert_eq!(a.0.house, b.0.house);
    assert_eq!(a.2, b.2);
    let start = AgentState {
        node: 0,
        heading: 0,
    };
    assert_eq!(
        oracle::lookahead(&a.0.graph, &a.0.distances(&a.2.goal_nodes), start, 50),
        oracle::lookahead(&b.0.graph, &b.0.distances(&b.2.goal_nodes), start, 50)
    );
}
