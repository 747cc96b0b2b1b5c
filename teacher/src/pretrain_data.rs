//! `build-dataset`: the step-1 (PT) dataset (paper §3.3, "Step 1"). Oracle episodes
//! from random starts to random goals (the run's task and sensors, any split), each
//! window described by the phase-1 ADGenerator, stored with the agent's observation
//! at that step ([`descrl_rl::pretrain_set`]).
//!
//! The agent follows the shortest path, so the frames of a future window (F-DescRL)
//! are the episode's own next frames: every window is a slice of the recorded
//! episode — past `V_{t-k..t}`, future `V_{t..t+k}`, past-future `V_{t-k..t+k}` —
//! with the action taken at each frame, as the actor sends them.
//!
//! Shard `i` is made from its own seed (`mix(seed, i)`): envs, episode draws and the
//! sampled steps depend on nothing else, so an interrupted build resumes by building
//! the shards that are missing or whose CRC fails.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::WindowMode;
use descrl_rl::config::Variant;
use descrl_rl::pretrain_set::{self, BuildSpec, Manifest, Shard, ShardInfo};
use descrl_rl::RunConfig;
use descrl_sim::obs::{names, Buffer, DType, FieldSpec};
use descrl_sim::rng::{mix_seed, SimRng};
use descrl_sim::split::Split;
use descrl_sim::vec_env::VecEnv;
use descrl_transport::tensor::{to_f32, to_i64};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use tch::Device;

use crate::service::adgen::{AdgenBackend, Backend};
use crate::service::window::Window;

/// What `build-dataset` was asked for.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub split: Split,
    pub samples: usize,
    pub shard_samples: usize,
    pub stride: usize,
    pub num_envs: usize,
    pub soft_top_k: usize,
    pub seed: u64,
    /// Windows labelled per ADGenerator batch.
    pub label_batch: usize,
}

/// What a build did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BuildReport {
    pub samples: usize,
    pub shards: usize,
    /// Shards found whole and kept.
    pub kept: usize,
    /// Shards built now (missing, or refused by their CRC).
    pub built: usize,
    /// Of those, shards that were there but corrupt.
    pub rebuilt_corrupt: usize,
    pub episodes: usize,
    /// Windows whose description had a word outside the ADPredictor's vocabulary.
    pub refused_labels: usize,
    pub bytes: u64,
    pub elapsed_s: f64,
}

/// One finished oracle episode.
struct Episode {
    id: i64,
    /// Per step: each stored field's values.
    obs: Vec<Vec<Buffer>>,
    rgb: Vec<Vec<u8>>,
    depth: Vec<Vec<f32>>,
    semantic: Vec<Vec<u8>>,
    actions: Vec<i64>,
}

impl Episode {
    fn new(id: i64) -> Episode {
        Episode {
            id,
            obs: Vec::new(),
            rgb: Vec::new(),
            depth: Vec::new(),
            semantic: Vec::new(),
            actions: Vec::new(),
        }
    }

    /// The window of step `t` (frames `from..=to`).
    fn window(&self, t: usize, k: usize, variant: Variant, resolution: usize) -> Window {
        let last = self.actions.len() - 1;
        let (from, to, mode) = match variant {
            Variant::Future => (t, (t + k).min(last), WindowMode::Future),
            Variant::PastFuture => (
                t.saturating_sub(k),
                (t + k).min(last),
                WindowMode::PastFuture,
            ),
            _ => (t.saturating_sub(k), t, WindowMode::Past),
        };
        let frames = to - from + 1;
        Window {
            frames,
            resolution,
            rgb: self.rgb[from..=to].concat(),
            depth: self.depth[from..=to].concat(),
            semantic: self.semantic[from..=to].concat(),
            actions: self.actions[from..=to].to_vec(),
            mask: vec![true; frames],
            mode,
            frame_keys: Vec::new(),
            key: 0,
        }
        .keyed()
    }
}

/// Where each field sits in the env's observation batch.
struct Layout {
    /// (index in the batch, spec) of each stored field.
    stored: Vec<(usize, FieldSpec)>,
    rgb: usize,
    depth: usize,
    semantic: usize,
    resolution: usize,
}

fn slice_of(b: &Buffer, env: usize, per: usize) -> Buffer {
    let r = env * per..(env + 1) * per;
    match b {
        Buffer::U8(v) => Buffer::U8(v[r].to_vec()),
        Buffer::F32(v) => Buffer::F32(v[r].to_vec()),
        Buffer::I64(v) => Buffer::I64(v[r].to_vec()),
    }
}

fn append(into: &mut Buffer, from: &Buffer) {
    match (into, from) {
        (Buffer::U8(a), Buffer::U8(b)) => a.extend_from_slice(b),
        (Buffer::F32(a), Buffer::F32(b)) => a.extend_from_slice(b),
        (Buffer::I64(a), Buffer::I64(b)) => a.extend_from_slice(b),
        _ => unreachable!("fields keep their dtype"),
    }
}

/// The stored fields (the policy's inputs) and the window fields of `config`.
fn layout(config: &RunConfig) -> anyhow::Result<Layout> {
    let spec = descrl_rl::obs_spec(config);
    let find = |name: &str, dtype: DType| {
        spec.fields
            .iter()
            .position(|f| f.name == name && f.dtype == dtype)
            .with_context(|| {
                format!(
                    "build-dataset needs the `{name}` sensor for the ADGenerator's windows: set env.obs.sensors.{name} = true"
                )
            })
    };
    let rgb = find(names::RGB, DType::U8)?;
    let resolution = spec.fields[rgb].shape[0];
    Ok(Layout {
        stored: spec
            .fields
            .iter()
            .enumerate()
            .filter(|(_, f)| !f.privileged)
            .map(|(i, f)| (i, f.clone()))
            .collect(),
        rgb,
        depth: find(names::DEPTH, DType::F32)?,
        semantic: find(names::SEMANTIC, DType::U8)?,
        resolution,
    })
}

/// The build spec of `config` with `options`.
fn build_spec(
    config: &RunConfig,
    lay: &Layout,
    options: &BuildOptions,
    generator_crc32: u32,
) -> anyhow::Result<BuildSpec> {
    let variant = config.descrl.variant;
    if variant == Variant::None {
        anyhow::bail!(
            "descrl.variant is none: build-dataset describes past, future or past_future windows; set --set descrl.variant=past (or future, past_future)"
        );
    }
    let pc = config.policy_config()?;
    if !pc.ad_predictor.enabled {
        anyhow::bail!(
            "the config has no ADPredictor (model.preset_overrides.ad_predictor.enabled = true): its vocabulary and label length decide the dataset's labels"
        );
    }
    for (name, v) in [
        ("--samples", options.samples),
        ("--shard-samples", options.shard_samples),
        ("--stride", options.stride),
        ("--num-envs", options.num_envs),
        ("--label-batch", options.label_batch),
    ] {
        if v == 0 {
            anyhow::bail!("{name} must be >= 1");
        }
    }
    let num_scenes = match options.split {
        Split::Train => config.env.num_scenes,
        _ => config.eval.num_scenes,
    };
    Ok(BuildSpec {
        split: format!("{:?}", options.split).to_lowercase(),
        variant: variant.name().to_string(),
        k: config.descrl.k,
        stride: options.stride,
        shard_samples: options.shard_samples,
        soft_top_k: options.soft_top_k,
        seed: options.seed,
        max_len: pc.ad_predictor.max_len as usize,
        vocab_size: pc.ad_predictor.vocab_size as usize,
        num_envs: options.num_envs,
        num_scenes,
        generator_crc32,
        env: toml::to_string(&config.env).context("the [env] section as TOML")?,
        fields: lay.stored.iter().map(|(_, f)| f.clone()).collect(),
    })
}

/// Labels `windows` and appends each accepted one, with its step's observation, to
/// `shard`; returns how many labels were refused.
fn label_into(
    backend: &mut AdgenBackend,
    pending: &mut Vec<(Window, Vec<Buffer>, i64, i64)>,
    shard: &mut Shard,
    vocab: usize,
) -> anyhow::Result<usize> {
    if pending.is_empty() {
        return Ok(0);
    }
    let refs: Vec<&Window> = pending.iter().map(|p| &p.0).collect();
    let k = shard.soft_k;
    let answers = backend.label(&refs, &DecodeStrategy::Greedy, k)?;
    let (l, mut refused) = (shard.max_len, 0);
    for ((_, obs, episode, step), answer) in pending.drain(..).zip(answers) {
        let d = answer.map_err(|e| anyhow::anyhow!("the ADGenerator refused a window: {e}"))?;
        let tokens = &d.token_ids;
        let soft = d.soft_targets.as_ref().and_then(|s| {
            let ids = to_i64(s.ids.as_ref()?, "soft_targets.ids").ok()?;
            let probs = to_f32(s.probs.as_ref()?, "soft_targets.probs").ok()?;
            Some((ids, probs))
        });
        let bad = |t: &i64| *t < 0 || *t as usize >= vocab;
        if tokens.iter().any(bad) || soft.as_ref().is_some_and(|(i, _)| i.iter().any(bad)) {
            refused += 1;
            continue;
        }
        let mut ids = vec![descrl_model::vocab::PAD; l];
        for (slot, &t) in ids.iter_mut().zip(tokens) {
            *slot = t;
        }
        shard.ids.extend_from_slice(&ids);
        if k > 0 {
            let (mut si, mut sp) = (vec![0i64; l * k], vec![0f32; l * k]);
            for (j, &t) in tokens.iter().take(l).enumerate() {
                match &soft {
                    Some((i, p)) if i.len() == tokens.len() * k => {
                        si[j * k..(j + 1) * k].copy_from_slice(&i[j * k..(j + 1) * k]);
                        sp[j * k..(j + 1) * k].copy_from_slice(&p[j * k..(j + 1) * k]);
                    }
                    // No distribution: the hard target, one-hot.
                    _ => {
                        si[j * k] = t;
                        sp[j * k] = 1.0;
                    }
                }
            }
            shard.soft_ids.extend_from_slice(&si);
            shard.soft_probs.extend_from_slice(&sp);
        }
        for ((_, b), v) in shard.fields.iter_mut().zip(&obs) {
            append(b, v);
        }
        shard.episode.push(episode);
        shard.step.push(step);
        shard.n += 1;
    }
    Ok(refused)
}

/// Builds shard `index`: runs oracle episodes until it holds its samples.
fn build_shard(
    config: &RunConfig,
    lay: &Layout,
    spec: &BuildSpec,
    manifest: &Manifest,
    index: usize,
    backend: &mut AdgenBackend,
    options: &BuildOptions,
) -> anyhow::Result<(Shard, usize, usize)> {
    let want = manifest.samples_of(index);
    let variant = config.descrl.variant;
    let shard_seed = mix_seed(spec.seed, index as u64);
    let mut env_config = config.vec_env_config(0);
    env_config.seed = shard_seed;
    env_config.num_envs = spec.num_envs;
    env_config.threads = env_config.threads.min(spec.num_envs).max(1);
    env_config.split = options.split;
    env_config.num_scenes = spec.num_scenes;
    env_config.auto_reset = true;
    let mut env = VecEnv::new(
        env_config,
        config.house()?,
        config.env.task_config.clone(),
        config.env.cartpole,
    )?;
    let mut rng = SimRng::seed_from_u64(mix_seed(shard_seed, 1));
    let per: Vec<usize> = env
        .spec()
        .fields
        .iter()
        .map(|f| f.shape.iter().product())
        .collect();
    let n = env.num_envs();
    let mut next_id = (index as i64) << 32;
    let mut running: Vec<Episode> = (0..n)
        .map(|_| {
            next_id += 1;
            Episode::new(next_id)
        })
        .collect();
    let mut shard = Shard::new(&spec.fields, spec.max_len, spec.soft_top_k);
    let mut pending = Vec::new();
    let (mut episodes, mut refused) = (0, 0);
    let max_steps = 10_000 + 100 * want;
    for _ in 0..max_steps {
        if shard.n >= want {
            break;
        }
        let obs = env.obs();
        let mut actions = Vec::with_capacity(n);
        for (i, ep) in running.iter_mut().enumerate() {
            let nav = env
                .nav_env(i)
                .context("build-dataset needs a navigation task (savnav, audionav, objnav, vln)")?;
            let a = nav.oracle_action() as i64;
            actions.push(a);
            ep.obs.push(
                lay.stored
                    .iter()
                    .map(|(j, _)| slice_of(&obs.buffers[*j], i, per[*j]))
                    .collect(),
            );
            let take_u8 = |j: usize| match slice_of(&obs.buffers[j], i, per[j]) {
                Buffer::U8(v) => v,
                _ => unreachable!("checked u8"),
            };
            ep.rgb.push(take_u8(lay.rgb));
            ep.semantic.push(take_u8(lay.semantic));
            ep.depth
                .push(match slice_of(&obs.buffers[lay.depth], i, per[lay.depth]) {
                    Buffer::F32(v) => v,
                    _ => unreachable!("checked f32"),
                });
            ep.actions.push(a);
        }
        let step = env.step(&actions)?;
        let done: Vec<bool> = step
            .terminated
            .iter()
            .zip(&step.truncated)
            .map(|(a, b)| *a || *b)
            .collect();
        for (i, d) in done.into_iter().enumerate() {
            if !d {
                continue;
            }
            next_id += 1;
            let ep = std::mem::replace(&mut running[i], Episode::new(next_id));
            episodes += 1;
            let offset = rng.random_range(0..spec.stride);
            for t in (offset..ep.actions.len()).step_by(spec.stride) {
                let w = ep.window(t, spec.k, variant, lay.resolution);
                pending.push((w, ep.obs[t].clone(), ep.id, t as i64));
                if pending.len() >= options.label_batch {
                    refused += label_into(backend, &mut pending, &mut shard, spec.vocab_size)?;
                }
            }
        }
    }
    refused += label_into(backend, &mut pending, &mut shard, spec.vocab_size)?;
    if shard.n < want {
        anyhow::bail!(
            "shard {index}: {} of {want} samples after {max_steps} steps (are the ADGenerator's words the ADPredictor's? {refused} labels refused)",
            shard.n
        );
    }
    shard.truncate(want);
    Ok((shard, episodes, refused))
}

/// Builds (or finishes) the dataset in `out`, labelling with the ADGenerator in
/// `generator`; `on_shard` hears of each shard built.
pub fn build(
    config: &RunConfig,
    generator: &Path,
    out: &Path,
    options: &BuildOptions,
    device: Device,
    mut on_shard: impl FnMut(&ShardInfo, usize),
) -> anyhow::Result<BuildReport> {
    let start = Instant::now();
    let model_file = generator.join("model.safetensors");
    let weights = std::fs::read(&model_file)
        .with_context(|| format!("cannot read the ADGenerator {}", model_file.display()))?;
    let lay = layout(config)?;
    let spec = build_spec(config, &lay, options, crc32fast::hash(&weights))?;
    let mut backend = AdgenBackend::load(generator, device)
        .with_context(|| format!("the ADGenerator checkpoint {}", generator.display()))?;
    let ws = backend.spec();
    if ws.resolution != lay.resolution {
        anyhow::bail!(
            "the ADGenerator reads {r}×{r} frames, the config's camera gives {c}×{c}: set env.obs.sensors.camera.resolution = {r}",
            r = ws.resolution,
            c = lay.resolution
        );
    }
    let frames = match config.descrl.variant {
        Variant::PastFuture => 2 * spec.k + 1,
        _ => spec.k + 1,
    };
    if frames > ws.max_frames {
        anyhow::bail!(
            "descrl.k = {} makes windows of {frames} frames; the ADGenerator takes at most {}",
            spec.k,
            ws.max_frames
        );
    }
    let mut manifest = match Manifest::load(out)? {
        Some(m) => {
            if m.spec != spec || m.target_samples != options.samples {
                anyhow::bail!(
                    "{} holds a dataset built with other settings ({}); use another --out, or the same config and flags to finish it",
                    out.display(),
                    differences(&m, &spec, options.samples)
                );
            }
            m
        }
        None => Manifest::new(spec.clone(), options.samples),
    };
    let mut report = BuildReport {
        shards: manifest.shard_count(),
        ..BuildReport::default()
    };
    // Keep whole shards; forget the ones that fail their CRC.
    let before = manifest.shards.len();
    manifest
        .shards
        .retain(|s| match pretrain_set::verify_shard(out, s) {
            Ok(()) => true,
            Err(e) => {
                eprintln!("descrl-teacher: {e}; building it again");
                false
            }
        });
    report.rebuilt_corrupt = before - manifest.shards.len();
    report.kept = manifest.shards.len();
    manifest.save(out)?;
    for index in 0..manifest.shard_count() {
        if manifest.shards.iter().any(|s| s.index == index) {
            continue;
        }
        let (shard, episodes, refused) =
            build_shard(config, &lay, &spec, &manifest, index, &mut backend, options)?;
        let info = pretrain_set::write_shard(out, index, &shard, episodes)?;
        report.built += 1;
        report.episodes += episodes;
        report.refused_labels += refused;
        on_shard(&info, manifest.shard_count());
        manifest.shards.push(info);
        manifest.shards.sort_by_key(|s| s.index);
        manifest.save(out)?;
    }
    report.samples = manifest.samples();
    report.bytes = manifest.shards.iter().map(|s| s.bytes).sum();
    report.elapsed_s = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Which settings differ between a manifest and a new build.
fn differences(m: &Manifest, spec: &BuildSpec, samples: usize) -> String {
    let a = serde_json::to_value(&m.spec).unwrap_or_default();
    let b = serde_json::to_value(spec).unwrap_or_default();
    let mut out: Vec<String> = Vec::new();
    if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
        for (k, v) in a {
            if b.get(k) != Some(v) {
                out.push(k.clone());
            }
        }
    }
    if m.target_samples != samples {
        out.push(format!("samples {} ≠ {samples}", m.target_samples));
    }
    out.join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(len: usize) -> Episode {
        let mut e = Episode::new(1);
        for t in 0..len {
            e.rgb.push(vec![t as u8; 3]);
            e.depth.push(vec![t as f32]);
            e.semantic.push(vec![t as u8]);
            e.actions.push(t as i64 % 4);
        }
        e
    }

    #[test]
    fn windows_are_slices_of_the_episode() {
        let e = episode(10);
        let past = e.window(5, 3, Variant::Past, 1);
        assert_eq!(past.depth, vec![2.0, 3.0, 4.0, 5.0]);
        assert_eq!(past.mode, WindowMode::Past);
        // Near the start fewer frames.
        assert_eq!(e.window(1, 3, Variant::Past, 1).frames, 2);
        let fut = e.window(5, 3, Variant::Future, 1);
        assert_eq!(fut.depth, vec![5.0, 6.0, 7.0, 8.0]);
        assert_eq!(fut.actions, vec![1, 2, 3, 0]);
        // Near the end the path runs out.
        assert_eq!(e.window(8, 3, Variant::Future, 1).depth, vec![8.0, 9.0]);
        let pf = e.window(5, 3, Variant::PastFuture, 1);
        assert_eq!(pf.frames, 7);
        assert_eq!(pf.mode, WindowMode::PastFuture);
        assert_eq!(pf.rgb.len(), 7 * 3);
    }
}
