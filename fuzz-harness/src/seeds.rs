//! Seed inputs made from real messages: segments that the real rollout code collected
//! from the embedded simulator with each shipped config's network, observation
//! windows cut from those segments' frames, the shipped configs' text, and VLM answers
//! recorded from a real `llama-server` (`fuzz/seeds/vlm_response/`).
//!
//! The segments are short (T = 4, N = 2: `actor.segment_steps` and `actor.num_envs`
//! overridden, and the receiving spec with them) so that libFuzzer mutates kilobytes,
//! not megabytes; every field, shape rule and dtype is the config's own.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result};
use descrl_proto::v1::{LabelRequest, LabelSlots, Segment, WindowMode};
use descrl_rl::rollout::Collector;
use descrl_rl::{Agent, RunConfig};
use descrl_sim::speaker::tokenize;
use descrl_transport::tensor::{from_f32, from_i64, from_u8, observation_window, to_f32, to_i64};
use prost::Message;

/// A shipped config as a fuzz receiver and seed source.
pub struct ConfigSeed {
    pub name: &'static str,
    pub file: &'static str,
    pub overrides: &'static [&'static str],
}

/// The configs whose segments the learner is fuzzed with: every network kind the
/// shipped configs train (MLP, GRU, SMT of memory 1, SMT of memory 16 with labels).
pub const CONFIGS: &[ConfigSeed] = &[
    ConfigSeed {
        name: "cartpole",
        file: "configs/cartpole.toml",
        overrides: &[],
    },
    ConfigSeed {
        name: "savnav-tiny",
        file: "configs/savnav-tiny.toml",
        overrides: &[],
    },
    ConfigSeed {
        name: "savi-stage1",
        file: "configs/savnav-tiny.toml",
        overrides: &[
            "model.preset_overrides.memory.kind=\"smt\"",
            "model.preset_overrides.memory.memory_size=1",
        ],
    },
    ConfigSeed {
        name: "pdescrl-tiny",
        file: "configs/pdescrl-tiny.toml",
        overrides: &["descrl.soft_top_k=3"],
    },
];

/// Short segments of few envs, so seeds stay small.
const SMALL: &[&str] = &[
    "actor.segment_steps=4",
    "actor.num_envs=2",
    "learner.max_envs=2",
];

/// The repository's root (configs and models are read from it).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the harness sits in the repository")
        .to_path_buf()
}

/// A shipped config with the seeds' overrides, and its network.
pub fn load(c: &ConfigSeed) -> Result<(RunConfig, Agent)> {
    let overrides: Vec<String> = c
        .overrides
        .iter()
        .chain(SMALL)
        .map(|s| s.to_string())
        .collect();
    let config = RunConfig::load(&repo_root().join(c.file), &overrides)
        .with_context(|| format!("config {}", c.name))?;
    let agent = Agent::for_run(&config, tch::Device::Cpu)?;
    Ok((config, agent))
}

/// One real segment per [`CONFIGS`] entry (the third the collector made, so that
/// episodes have ended in some), with label slots for the config that trains on
/// descriptions.
pub fn segments() -> &'static [Segment] {
    static SEGMENTS: OnceLock<Vec<Segment>> = OnceLock::new();
    SEGMENTS.get_or_init(|| {
        CONFIGS
            .iter()
            .map(|c| collect(c).expect("a shipped config collects a segment"))
            .collect()
    })
}

fn collect(c: &ConfigSeed) -> Result<Segment> {
    let (config, agent) = load(c)?;
    let env = config.vec_env(1)?;
    let mut collector = Collector::new(env, config.actor.segment_steps, 11, &agent);
    let mut seg = collector.collect(&agent, 1, 1)?;
    for id in 1..3 {
        collector.set_next_segment_id(id);
        seg = collector.collect(&agent, 1, 1)?;
    }
    let spec = descrl_rl::segment_spec(&config, &agent);
    if let Some(ls) = spec.labels {
        seg.labels = Some(labels(&seg, ls)?);
    }
    Ok(seg)
}

/// Label slots as the actor fills them: every other step labelled with a sentence of
/// the vocabulary, soft targets one-hot on the word with two zero alternatives.
fn labels(seg: &Segment, ls: descrl_transport::LabelSpec) -> Result<LabelSlots> {
    let (t, n, l) = (
        seg.steps as usize,
        seg.num_envs as usize,
        ls.max_tokens as usize,
    );
    let sentence = tokenize("turn left and walk forward to the sofa.", l);
    let mut ids = vec![0i64; t * n * l];
    let mut mask = vec![0u8; t * n * l];
    for step in (0..t).step_by(2) {
        for env in 0..n {
            let at = (step * n + env) * l;
            for (j, &id) in sentence.iter().enumerate() {
                if id != descrl_sim::speaker::PAD {
                    ids[at + j] = id;
                    mask[at + j] = 1;
                }
            }
        }
    }
    let (soft_ids, soft_probs) = match ls.soft_top_k {
        None => (None, None),
        Some(k) => {
            let k = k as usize;
            let mut sid = vec![0i64; t * n * l * k];
            let mut sp = vec![0f32; t * n * l * k];
            for (i, &id) in ids.iter().enumerate() {
                sid[i * k] = id;
                sp[i * k] = mask[i] as f32;
            }
            (
                Some(from_i64(&[t, n, l, k], &sid)?),
                Some(from_f32(&[t, n, l, k], &sp)?),
            )
        }
    };
    Ok(LabelSlots {
        token_ids: Some(from_i64(&[t, n, l], &ids)?),
        mask: Some(from_u8(&[t, n, l], &mask)?),
        soft_ids,
        soft_probs,
    })
}

/// Observation windows of env 0 of the descriptions config's segment, as the actor
/// sends them: its past frames, the same with a padded first frame, and a future one.
pub fn label_requests() -> Result<Vec<LabelRequest>> {
    let i = CONFIGS
        .iter()
        .position(|c| c.name == "pdescrl-tiny")
        .expect("the descriptions config is a seed config");
    let seg = &segments()[i];
    let field = |name: &str| {
        seg.observations
            .iter()
            .find(|f| f.name == name)
            .and_then(|f| f.tensor.as_ref())
            .with_context(|| format!("the segment has no {name}"))
    };
    let (rgb, depth, semantic) = (field("rgb")?, field("depth")?, field("semantic")?);
    let (t, n) = (seg.steps as usize, seg.num_envs as usize);
    let r = rgb.shape[2] as usize;
    let (px, env) = (r * r, 0);
    let frames = |bytes: &[u8], per: usize| -> Vec<u8> {
        (0..t)
            .flat_map(|s| bytes[(s * n + env) * per..(s * n + env + 1) * per].to_vec())
            .collect()
    };
    let depth_v = to_f32(depth, "depth")?;
    let depth_env: Vec<f32> = (0..t)
        .flat_map(|s| depth_v[(s * n + env) * px..(s * n + env + 1) * px].to_vec())
        .collect();
    let actions = to_i64(seg.actions.as_ref().context("actions")?, "actions")?;
    let actions_env: Vec<i64> = (0..t).map(|s| actions[s * n + env]).collect();
    let rgb_env = frames(&rgb.bytes, px * 3);
    let semantic_env = frames(&semantic.bytes, px);
    let past = observation_window(
        r,
        &rgb_env,
        &depth_env,
        &semantic_env,
        &actions_env,
        WindowMode::Past,
    )?;
    let mut padded = past.clone();
    let mut m = vec![1u8; t];
    m[0] = 0;
    padded.frame_mask = Some(from_u8(&[t], &m)?);
    let future = observation_window(
        r,
        &rgb_env,
        &depth_env,
        &semantic_env,
        &actions_env,
        WindowMode::Future,
    )?;
    Ok([past, padded, future]
        .into_iter()
        .enumerate()
        .map(|(k, w)| LabelRequest {
            request_id: k as u64 + 1,
            actor_id: 1,
            segment_id: seg.segment_id,
            step: (t - 1) as u32,
            env: env as u32,
            window: Some(w),
            soft_top_k: 3 * (k as u32 % 2),
            deadline_unix_ms: 0,
        })
        .collect())
}

/// The seed inputs of target `name`.
pub fn inputs(name: &str) -> Result<Vec<Vec<u8>>> {
    Ok(match name {
        "segment" => segments()
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let mut v = vec![i as u8];
                v.extend(s.encode_to_vec());
                v
            })
            .collect(),
        // Structured targets read bytes through `arbitrary`: an empty input is the
        // unedited real message, short ones a few edits.
        "segment_edits" | "weight_chunks" => vec![
            vec![],
            vec![0],
            vec![1, 2, 3, 4, 5, 6, 7, 8],
            vec![3, 0, 0, 0, 0, 9, 9, 9, 1, 1, 1, 1],
            (0u8..64).collect(),
        ],
        "tensor" => {
            let mut out = Vec::new();
            for s in segments() {
                for t in s.observations.iter().filter_map(|f| f.tensor.as_ref()) {
                    out.push(t.encode_to_vec());
                }
                for t in [&s.actions, &s.rewards, &s.terminated]
                    .into_iter()
                    .flatten()
                {
                    out.push(t.encode_to_vec());
                }
            }
            out
        }
        "simulator" => crate::simulator::seeds(),
        "label_response" => crate::label::seeds()?,
        "shm_sample" => crate::shm::seeds()?,
        "label_request" => label_requests()?
            .iter()
            .map(Message::encode_to_vec)
            .collect(),
        "vlm_response" => {
            let dir = repo_root().join("fuzz/seeds/vlm_response");
            let mut files: Vec<_> = std::fs::read_dir(&dir)
                .with_context(|| format!("{}", dir.display()))?
                .collect::<std::io::Result<_>>()?;
            files.sort_by_key(|e| e.path());
            files
                .iter()
                .map(|e| std::fs::read(e.path()))
                .collect::<std::io::Result<_>>()?
        }
        "config" => {
            let mut out = Vec::new();
            for file in ["cartpole", "savnav-tiny", "pdescrl-tiny", "savnav-paper"] {
                let text = std::fs::read(repo_root().join(format!("configs/{file}.toml")))?;
                out.push(text.clone());
                let mut with_sets = text;
                with_sets.extend_from_slice(
                    b"\n---\nppo.lr=3e-4\nrun.seed=2\nmodel.preset_overrides.memory.memory_size=4\n",
                );
                out.push(with_sets);
            }
            out
        }
        other => anyhow::bail!("no fuzz target {other}"),
    })
}
