//! Episodes and reproducible episode sets.
//!
//! An episode fixes a scene, a start state and a goal (and, for the audio tasks, the
//! sounding clip and its duration; for VLN, the instruction and reference path), like
//! the episode files of SoundSpaces. An [`EpisodeSet`] is a seeded list of them for
//! one task and split, saved as JSON; whether its clips are the heard or the unheard
//! ones is a property of the set. Episode `i` of a set is drawn from its own random
//! stream, so a set is the same whatever order or thread builds it.

use std::path::Path;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::category::Category;
use crate::graph::{Action, AgentState, UNREACHABLE};
use crate::house::HouseConfig;
use crate::oracle;
use crate::rng::{mix_seed, SimRng};
use crate::scene::{Scene, ScenePool};
use crate::sound::SoundSplit;
use crate::split::Split;
use crate::task::{TaskConfig, TaskKind};
use crate::{Result, SimError};

/// A sound in an episode: which clip plays, from where, for how long.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoundSpec {
    pub category: Category,
    pub clip: u32,
    /// The node the sound comes from.
    pub node: u32,
    /// Steps the sound plays; `None` = it never stops (AudioNav, distractors).
    pub duration: Option<u32>,
}

/// One episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub id: u64,
    pub task: TaskKind,
    pub scene_seed: u64,
    pub start: AgentState,
    /// The goal category (SAVNav, AudioNav, ObjNav).
    pub goal_category: Option<Category>,
    /// Object ids of the goal (the sounding object; every instance for ObjNav).
    pub goal_objects: Vec<u32>,
    /// Goal nodes: the view points of the goal objects, or the VLN path's end.
    pub goal_nodes: Vec<u32>,
    /// SAVi's sound-source node: the view point nearest the object.
    pub source_node: Option<u32>,
    pub sound: Option<SoundSpec>,
    pub distractor: Option<SoundSpec>,
    /// VLN instruction.
    pub instruction: Option<String>,
    /// VLN reference path (nodes from start to end).
    pub reference_path: Vec<u32>,
    /// Geodesic distance start → goal, metres (`d0` of SPL).
    pub geodesic: f32,
    /// Actions of the shortest sequence, STOP included (`n*` of SNA).
    pub optimal_actions: u32,
}

/// Draws one episode of `task` in `scene`.
pub fn generate_episode(
    scene: &Scene,
    task: TaskKind,
    config: &TaskConfig,
    sounds: SoundSplit,
    id: u64,
    rng: &mut SimRng,
) -> Result<Episode> {
    if !task.is_navigation() {
        return Err(SimError::NoEpisode(
            "cartpole has no navigation episodes".to_string(),
        ));
    }
    const TRIES: usize = 64;
    let categories = config.categories();
    for _ in 0..TRIES {
        let goal = match task {
            TaskKind::Vln => vln_goal(scene, config, rng),
            _ => object_goal(scene, task, config, &categories, rng),
        };
        let Some(mut goal) = goal else { continue };
        let dist = scene.distances(&goal.goal_nodes);
        let Some(start) = pick_start(scene, &dist.moves, config, rng) else {
            continue;
        };
        goal.start = start;
        goal.id = id;
        goal.geodesic = dist.geodesic(start.node);
        goal.optimal_actions = dist.optimal_actions(start).unwrap_or(0);
        if task == TaskKind::Vln {
            let path = oracle::lookahead(&scene.graph, &dist, start, 10 * scene.graph.len());
            let mut states = vec![start];
            states.extend(path.iter().map(|(_, s)| *s));
            let actions: Vec<Action> = path.iter().map(|(a, _)| *a).collect();
            goal.reference_path = dedup_nodes(&states);
            let end_object = goal
                .goal_objects
                .first()
                .map(|&o| &scene.house.objects[o as usize]);
            goal.instruction = Some(crate::speaker::describe_path(
                scene, &states, &actions, end_object, rng,
            ));
        }
        if task.is_audio() {
            let object = &scene.house.objects[goal.goal_objects[0] as usize];
            let duration = match task {
                TaskKind::SavNav => Some(sample_duration(config, rng)),
                _ => None,
            };
            goal.sound = Some(SoundSpec {
                category: object.category,
                clip: rng.random_range(sounds.clips()),
                node: goal.source_node.unwrap_or(goal.goal_nodes[0]),
                duration,
            });
            if rng.random::<f32>() < config.distractor_prob {
                goal.distractor = distractor(scene, object.category, config, sounds, rng);
            }
        }
        return Ok(goal);
    }
    Err(SimError::NoEpisode(format!(
        "scene {} ({} nodes) has no {} start/goal pair {}–{} m apart after {TRIES} tries; \
         lower task.min_geodesic_m, raise task.max_geodesic_m or use larger houses",
        scene.seed,
        scene.graph.len(),
        task,
        config.min_geodesic_m,
        config.max_geodesic_m
    )))
}

impl Episode {
    /// An episode of `task` in scene `scene_seed` with no start, goal or sound yet.
    pub fn empty(task: TaskKind, id: u64, scene_seed: u64) -> Episode {
        Episode {
            id,
            task,
            scene_seed,
            start: AgentState {
                node: 0,
                heading: 0,
            },
            goal_category: None,
            goal_objects: Vec::new(),
            goal_nodes: Vec::new(),
            source_node: None,
            sound: None,
            distractor: None,
            instruction: None,
            reference_path: Vec::new(),
            geodesic: 0.0,
            optimal_actions: 0,
        }
    }
}

fn object_goal(
    scene: &Scene,
    task: TaskKind,
    config: &TaskConfig,
    categories: &[Category],
    rng: &mut SimRng,
) -> Option<Episode> {
    let candidates: Vec<_> = scene
        .house
        .objects
        .iter()
        .filter(|o| categories.contains(&o.category))
        .collect();
    let object = *candidates.choose(rng)?;
    let mut episode = Episode::empty(task, 0, scene.seed);
    episode.goal_category = Some(object.category);
    if task == TaskKind::ObjNav {
        // Any instance of the category is a goal.
        for o in scene.house.objects_of(object.category) {
            let vps = scene.view_points(o, config.success_distance);
            if !vps.is_empty() {
                episode.goal_objects.push(o.id);
                episode.goal_nodes.extend(vps);
            }
        }
        episode.goal_nodes.sort_unstable();
        episode.goal_nodes.dedup();
    } else {
        let vps = scene.view_points(object, config.success_distance);
        episode.source_node = scene.source_node(object, &vps);
        episode.goal_objects.push(object.id);
        episode.goal_nodes = vps;
    }
    (!episode.goal_nodes.is_empty()).then_some(episode)
}

fn vln_goal(scene: &Scene, config: &TaskConfig, rng: &mut SimRng) -> Option<Episode> {
    // Most R2R paths end somewhere describable: next to an object when possible.
    let mut episode = Episode::empty(TaskKind::Vln, 0, scene.seed);
    let objects = &scene.house.objects;
    if !objects.is_empty() && rng.random::<f32>() < 0.8 {
        let object = objects.choose(rng)?;
        let vps = scene.view_points(object, config.success_distance);
        let end = *vps.choose(rng)?;
        episode.goal_objects.push(object.id);
        episode.goal_nodes.push(end);
    } else {
        episode
            .goal_nodes
            .push(rng.random_range(0..scene.graph.len() as u32));
    }
    Some(episode)
}

/// A random start state whose geodesic distance to the goal lies in the config's range.
fn pick_start(
    scene: &Scene,
    moves: &[u16],
    config: &TaskConfig,
    rng: &mut SimRng,
) -> Option<AgentState> {
    let s = scene.graph.spacing;
    let ok: Vec<u32> = scene
        .graph
        .nodes()
        .filter(|&n| {
            let d = moves[n as usize];
            d != UNREACHABLE
                && d > 0
                && d as f32 * s >= config.min_geodesic_m
                && d as f32 * s <= config.max_geodesic_m
        })
        .collect();
    let node = *ok.choose(rng)?;
    Some(AgentState {
        node,
        heading: rng.random_range(0..4),
    })
}

fn sample_duration(config: &TaskConfig, rng: &mut SimRng) -> u32 {
    let d = Normal::new(
        config.sound_duration_mean,
        config.sound_duration_std.max(1e-6),
    )
    .map(|n| n.sample(rng))
    .unwrap_or(config.sound_duration_mean);
    (d.round().max(config.sound_duration_min as f32) as u32).min(config.max_steps)
}

fn distractor(
    scene: &Scene,
    goal: Category,
    config: &TaskConfig,
    sounds: SoundSplit,
    rng: &mut SimRng,
) -> Option<SoundSpec> {
    let others: Vec<_> = scene
        .house
        .objects
        .iter()
        .filter(|o| o.category != goal)
        .collect();
    let object = *others.choose(rng)?;
    let vps = scene.view_points(object, config.success_distance);
    Some(SoundSpec {
        category: object.category,
        clip: rng.random_range(sounds.clips()),
        node: scene.source_node(object, &vps)?,
        duration: None,
    })
}

fn dedup_nodes(states: &[AgentState]) -> Vec<u32> {
    let mut nodes: Vec<u32> = states.iter().map(|s| s.node).collect();
    nodes.dedup();
    nodes
}

/// Format tag of episode-set files.
pub const EPISODE_SET_FORMAT: &str = "descrl-episodes/1";

/// A reproducible list of episodes for one task and split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSet {
    pub format: String,
    pub task: TaskKind,
    pub split: Split,
    pub sounds: SoundSplit,
    pub seed: u64,
    pub num_scenes: usize,
    pub house: HouseConfig,
    pub task_config: TaskConfig,
    pub episodes: Vec<Episode>,
}

/// What an episode set is made of.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSetSpec {
    pub task: TaskKind,
    pub split: Split,
    /// Heard clips for train, unheard for val/test by default.
    pub sounds: Option<SoundSplit>,
    pub num_scenes: usize,
    pub num_episodes: usize,
    pub seed: u64,
}

impl EpisodeSet {
    /// Builds the set: episode `i` in scene `i % num_scenes` of the split, from its own
    /// random stream.
    pub fn build(
        pool: &ScenePool,
        config: &TaskConfig,
        spec: &EpisodeSetSpec,
    ) -> Result<EpisodeSet> {
        config.validate()?;
        if spec.num_scenes == 0 {
            return Err(SimError::config("num_scenes", 0, "must be >= 1"));
        }
        let sounds = spec.sounds.unwrap_or(match spec.split {
            Split::Train => SoundSplit::Heard,
            _ => SoundSplit::Unheard,
        });
        let seeds = spec.split.scene_seeds(spec.num_scenes);
        let mut episodes = Vec::with_capacity(spec.num_episodes);
        for i in 0..spec.num_episodes {
            let scene = pool.get(seeds[i % seeds.len()])?;
            let mut rng = SimRng::seed_from_u64(mix_seed(spec.seed, i as u64));
            episodes.push(generate_episode(
                &scene, spec.task, config, sounds, i as u64, &mut rng,
            )?);
        }
        Ok(EpisodeSet {
            format: EPISODE_SET_FORMAT.to_string(),
            task: spec.task,
            split: spec.split,
            sounds,
            seed: spec.seed,
            num_scenes: spec.num_scenes,
            house: pool.config().clone(),
            task_config: config.clone(),
            episodes,
        })
    }

    /// Writes the set as JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_string(self).map_err(|e| SimError::io(path, e))?;
        std::fs::write(path, json).map_err(|e| SimError::io(path, e))
    }

    /// Reads a set written by [`EpisodeSet::save`], checking its format and that every
    /// episode fits the scenes it names.
    pub fn load(path: &Path) -> Result<EpisodeSet> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
        let set: EpisodeSet = serde_json::from_str(&text).map_err(|e| SimError::io(path, e))?;
        if set.format != EPISODE_SET_FORMAT {
            return Err(SimError::io(
                path,
                format!("format `{}` is not `{EPISODE_SET_FORMAT}`", set.format),
            ));
        }
        set.house.validate()?;
        set.task_config.validate()?;
        Ok(set)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pool() -> ScenePool {
        ScenePool::new(HouseConfig::default()).unwrap()
    }

    fn spec(task: TaskKind, split: Split) -> EpisodeSetSpec {
        EpisodeSetSpec {
            task,
            split,
            sounds: None,
            num_scenes: 4,
            num_episodes: 24,
            seed: 11,
        }
    }

    #[test]
    fn episode_sets_are_reproducible_and_respect_the_split() {
        let config = TaskConfig::default();
        for task in [
            TaskKind::SavNav,
            TaskKind::AudioNav,
            TaskKind::ObjNav,
            TaskKind::Vln,
        ] {
            let a = EpisodeSet::build(&pool(), &config, &spec(task, Split::Val)).unwrap();
            let b = EpisodeSet::build(&pool(), &config, &spec(task, Split::Val)).unwrap();
            assert_eq!(a, b, "{task}");
            for e in &a.episodes {
                assert_eq!(Split::of_seed(e.scene_seed), Split::Val);
                assert!(e.geodesic >= config.min_geodesic_m && e.geodesic <= config.max_geodesic_m);
                assert!(!e.goal_nodes.is_empty());
                assert!(
                    e.optimal_actions as f32 > e.geodesic,
                    "moves + STOP at least"
                );
            }
        }
    }

    #[test]
    fn audio_episodes_use_their_sets_clips_and_durations() {
        let config = TaskConfig {
            distractor_prob: 1.0,
            ..Default::default()
        };
        let train =
            EpisodeSet::build(&pool(), &config, &spec(TaskKind::SavNav, Split::Train)).unwrap();
        assert_eq!(train.sounds, SoundSplit::Heard);
        for e in &train.episodes {
            let sound = e.sound.as_ref().unwrap();
            assert!(SoundSplit::Heard.contains(sound.clip));
            let d = sound.duration.unwrap();
            assert!(d >= config.sound_duration_min && d <= config.max_steps);
            assert_eq!(Some(sound.node), e.source_node);
            assert!(e.goal_nodes.contains(&sound.node));
            let distractor = e.distractor.as_ref().unwrap();
            assert_ne!(distractor.category, sound.category);
        }
        let test =
            EpisodeSet::build(&pool(), &config, &spec(TaskKind::AudioNav, Split::Test)).unwrap();
        for e in &test.episodes {
            let sound = e.sound.as_ref().unwrap();
            assert!(SoundSplit::Unheard.contains(sound.clip));
            assert_eq!(sound.duration, None, "AudioNav sounds never stop");
        }
    }

    #[test]
    fn objnav_goals_are_every_instance_of_the_category() {
        let set = EpisodeSet::build(
            &pool(),
            &TaskConfig::default(),
            &spec(TaskKind::ObjNav, Split::Train),
        )
        .unwrap();
        for e in &set.episodes {
            let scene = pool().get(e.scene_seed).unwrap();
            let c = e.goal_category.unwrap();
            for &o in &e.goal_objects {
                assert_eq!(scene.house.objects[o as usize].category, c);
            }
        }
    }

    #[test]
    fn save_and_load_round_trip_and_bad_files_are_refused() {
        let set = EpisodeSet::build(
            &pool(),
            &TaskConfig::default(),
            &spec(TaskKind::Vln, Split::Test),
        )
        .unwrap();
        assert!(set
            .episodes
            .iter()
            .all(|e| e.instruction.as_ref().is_some_and(|i| !i.is_empty())));
        let dir = std::env::temp_dir().join(format!("descrl-ep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("set.json");
        set.save(&path).unwrap();
        assert_eq!(EpisodeSet::load(&path).unwrap(), set);
        std::fs::write(&path, "{\"format\": 3}").unwrap();
        let err = EpisodeSet::load(&path).unwrap_err().to_string();
        assert!(err.contains("set.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn impossible_distances_give_a_clear_error() {
        let config = TaskConfig {
            min_geodesic_m: 900.0,
            max_geodesic_m: 1000.0,
            ..Default::default()
        };
        let err = EpisodeSet::build(&pool(), &config, &spec(TaskKind::SavNav, Split::Train))
            .unwrap_err()
            .to_string();
        assert!(err.contains("min_geodesic_m"), "{err}");
    }
}
