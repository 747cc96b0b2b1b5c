//! The speaker dataset for phase 1 (docs/ARCHITECTURE.md §4.6), and the instruction vocabulary.
//!
//! A sample is a shortest-path episode (random start state, a goal node that is a
//! view point of a random object or a random node, the oracle's path between them)
//! with an R2R-style instruction written from privileged scene facts: the rooms the
//! path leaves and enters, its turns, long straight runs, doors, objects passed close
//! by, and where it ends ("Walk out of the bedroom, turn left and stop next to the sink
//! in the kitchen."). The ADGenerator is pre-trained on these (paper §3, phase 1), and
//! the VLN task gives the same instructions to the agent.
//!
//! - `facts`: what is true of a path (legs, rooms, objects passed, doors);
//! - `grammar`: the wording, with enough random variation that memorising a few
//!   templates is not enough;
//! - `lexicon`: every literal word the grammar can emit;
//! - `vocab`: the fixed word vocabulary derived from it, and the tokenizer.
//!
//! Not here: rendering the frames of a sample (the sensors do that from `states`), or
//! training anything.

mod facts;
mod grammar;
mod lexicon;
#[cfg(test)]
mod tests;
mod vocab;

use std::io::{BufRead, BufWriter, Write};
use std::path::Path;
use std::sync::Arc;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::graph::{Action, AgentState, UNREACHABLE};
use crate::house::Object;
use crate::oracle;
use crate::rng::{mix_seed, SimRng};
use crate::scene::{Scene, ScenePool};
use crate::{Result, SimError};

pub use vocab::{
    detokenize, tokenize, vocab_size, vocabulary, word_id, BOS, EOS, FIRST_WORD_ID, PAD, UNK,
    UNK_TEXT,
};

/// Radius (metres) within which a node is a view point of the goal object; the
/// success distance of the navigation tasks.
const VIEW_POINT_RADIUS: f32 = 1.0;
/// Goals tried per sample before giving up on a scene.
const MAX_GOAL_TRIES: usize = 64;
/// Random stream of the speaker dataset (mixed with the dataset seed).
const STREAM: u64 = 0x0073_7065_616b_6572;

/// How speaker samples are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeakerConfig {
    /// Fewest forward moves on a sample's shortest path (default 6).
    pub min_moves: u32,
    /// Most forward moves on a sample's shortest path (default 30).
    pub max_moves: u32,
    /// Chance that the goal is a view point of an object, so the instruction can end
    /// "stop next to the sink"; otherwise it is a random node (default 0.8).
    pub goal_near_object_prob: f32,
}

impl Default for SpeakerConfig {
    fn default() -> Self {
        SpeakerConfig {
            min_moves: 6,
            max_moves: 30,
            goal_near_object_prob: 0.8,
        }
    }
}

impl SpeakerConfig {
    /// Checks every field; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<()> {
        if self.min_moves == 0 {
            return Err(SimError::config(
                "speaker.min_moves",
                0,
                "must be >= 1 (a path with no move has nothing to describe)",
            ));
        }
        if self.max_moves < self.min_moves {
            return Err(SimError::config(
                "speaker.max_moves",
                self.max_moves,
                "must be >= speaker.min_moves",
            ));
        }
        if self.max_moves >= UNREACHABLE as u32 {
            return Err(SimError::config(
                "speaker.max_moves",
                self.max_moves,
                "must be < 65535 (the largest geodesic distance in moves)",
            ));
        }
        if !(0.0..=1.0).contains(&self.goal_near_object_prob) {
            return Err(SimError::config(
                "speaker.goal_near_object_prob",
                self.goal_near_object_prob,
                "must be in [0, 1]",
            ));
        }
        Ok(())
    }
}

/// One speaker sample: an oracle episode and its instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeakerSample {
    /// Index of the sample in its dataset.
    pub id: u64,
    pub scene_seed: u64,
    pub start: AgentState,
    pub goal_node: u32,
    /// Id of the object the path ends next to (`house.objects[id]`), if any.
    pub goal_object: Option<u32>,
    /// The state in which each action is taken: the start first, one per action (the
    /// last is on the goal node, where STOP is taken).
    pub states: Vec<AgentState>,
    /// The oracle's actions; the last is STOP.
    pub actions: Vec<Action>,
    pub instruction: String,
    /// Room types passed, in order (snake_case; a room re-entered appears again).
    pub rooms: Vec<String>,
}

/// The R2R-style instruction for following `path` (the states in order, from the
/// oracle; `actions[i]` is taken in `path[i]`, and `path` may end with or without the
/// state after the last action) in `scene`. `goal_object` is what the path ends next to,
/// if any. Random choices from `rng` vary the wording; the facts stated are those of
/// the path.
pub fn describe_path(
    scene: &Scene,
    path: &[AgentState],
    actions: &[Action],
    goal_object: Option<&Object>,
    rng: &mut SimRng,
) -> String {
    match facts::extract(scene, path, actions, goal_object) {
        Some(f) => grammar::realize(scene, &f, goal_object, rng),
        // No state at all: the only true instruction is to stay.
        None => vocab::sentence_case(lexicon::END_HERE[2]) + lexicon::FULL_STOP,
    }
}

/// `n` samples from the scenes `scene_seeds` (round-robin from an offset drawn from
/// `seed`), deterministic in `seed` whatever the number of threads.
pub fn generate(
    pool: &ScenePool,
    scene_seeds: &[u64],
    config: &SpeakerConfig,
    n: usize,
    seed: u64,
) -> Result<Vec<SpeakerSample>> {
    config.validate()?;
    if n == 0 {
        return Ok(Vec::new());
    }
    if scene_seeds.is_empty() {
        return Err(SimError::config(
            "speaker.scene_seeds",
            "[]",
            "give at least one scene seed",
        ));
    }
    let scenes: Vec<Arc<Scene>> = scene_seeds
        .iter()
        .map(|&s| pool.get(s))
        .collect::<Result<_>>()?;
    let base = mix_seed(seed, STREAM);
    let offset = (base % scenes.len() as u64) as usize;
    (0..n)
        .into_par_iter()
        .map(|i| {
            let scene = &scenes[(offset + i) % scenes.len()];
            let mut rng = SimRng::seed_from_u64(mix_seed(base, i as u64));
            sample(scene, config, i as u64, &mut rng)
        })
        .collect()
}

/// Draws one sample from `scene`.
fn sample(
    scene: &Scene,
    config: &SpeakerConfig,
    id: u64,
    rng: &mut SimRng,
) -> Result<SpeakerSample> {
    let graph = &scene.graph;
    let house = &scene.house;
    let nodes: Vec<u32> = graph.nodes().collect();
    let range = config.min_moves as u16..=config.max_moves as u16;
    for _ in 0..MAX_GOAL_TRIES {
        let (goal, goal_object) = if rng.random::<f32>() < config.goal_near_object_prob {
            let Some(object) = house.objects.choose(rng) else {
                continue;
            };
            match scene.view_points(object, VIEW_POINT_RADIUS).choose(rng) {
                Some(&g) => (g, Some(object)),
                None => continue,
            }
        } else {
            match nodes.choose(rng) {
                Some(&g) => (g, None),
                None => break,
            }
        };
        let dist = scene.distances(&[goal]);
        let starts: Vec<u32> = nodes
            .iter()
            .copied()
            .filter(|&n| range.contains(&dist.moves[n as usize]))
            .collect();
        let Some(&node) = starts.choose(rng) else {
            continue;
        };
        let start = AgentState {
            node,
            heading: rng.random_range(0..4),
        };
        // Actions are at most moves + 2 turns per move + STOP; the bound is generous.
        let k = 3 * config.max_moves as usize + 8;
        let steps = oracle::lookahead(graph, &dist, start, k);
        let mut states = vec![start];
        states.extend(steps.iter().map(|&(_, s)| s));
        states.pop();
        let actions: Vec<Action> = steps.iter().map(|&(a, _)| a).collect();
        if actions.last() != Some(&Action::Stop) || states.last().map(|s| s.node) != Some(goal) {
            return Err(SimError::NoEpisode(format!(
                "scene {}: the oracle did not reach goal node {goal} from {start:?} in {k} actions",
                scene.seed
            )));
        }
        let instruction = describe_path(scene, &states, &actions, goal_object, rng);
        let mut rooms: Vec<String> = Vec::new();
        let mut last = None;
        for s in &states {
            let r = facts::room_of(scene, s.node);
            if last != Some(r) {
                rooms.push(house.rooms[r as usize].kind.name().to_string());
                last = Some(r);
            }
        }
        return Ok(SpeakerSample {
            id,
            scene_seed: scene.seed,
            start,
            goal_node: goal,
            goal_object: goal_object.map(|o| o.id),
            states,
            actions,
            instruction,
            rooms,
        });
    }
    Err(SimError::NoEpisode(format!(
        "scene {}: no start {}..={} moves from a goal after {MAX_GOAL_TRIES} goals; \
         lower speaker.min_moves / raise speaker.max_moves or use bigger houses",
        scene.seed, config.min_moves, config.max_moves
    )))
}

/// Writes samples as JSONL, one sample a line.
pub fn write_jsonl(samples: &[SpeakerSample], path: &Path) -> Result<()> {
    let file = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
    let mut w = BufWriter::new(file);
    for s in samples {
        serde_json::to_writer(&mut w, s).map_err(|e| SimError::io(path, e))?;
        w.write_all(b"\n").map_err(|e| SimError::io(path, e))?;
    }
    w.flush().map_err(|e| SimError::io(path, e))
}

/// Reads samples written by [`write_jsonl`]; the error names the line that failed.
pub fn read_jsonl(path: &Path) -> Result<Vec<SpeakerSample>> {
    let file = std::fs::File::open(path).map_err(|e| SimError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|e| SimError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let sample = serde_json::from_str(&line)
            .map_err(|e| SimError::io(path, format!("line {}: {e}", i + 1)))?;
        out.push(sample);
    }
    Ok(out)
}
