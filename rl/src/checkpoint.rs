//! Learner checkpoints: atomic, checksummed, the last K kept.
//!
//! A checkpoint is a directory `ckpt-<updates, 8 digits>/` under the run's
//! `checkpoints/` holding `model.safetensors` (every variable by name),
//! `optimizer.safetensors` (Adam's `m.<name>` / `v.<name>`), `state.json`
//! (counters, Adam's step, the run config as TOML, a CRC-32 of each file) and
//! `model.json` (what network the weights are for, resolved: for readers outside Rust,
//! e.g. the Python package's `descrl.checkpoint`). It is
//! written under a temporary name, every file fsynced, then renamed into place and the
//! parent fsynced: a crash leaves either the whole checkpoint or none. Loading checks
//! the CRCs; a corrupt or unreadable checkpoint is refused with a message saying what
//! was wrong, and the previous one is used.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::agent::{safetensors_to_tensors, tensors_to_safetensors};
use crate::ppo::{Counters, Trainer};

pub const FORMAT: &str = "descrl-checkpoint/1";
const MODEL: &str = "model.safetensors";
const OPTIM: &str = "optimizer.safetensors";
const STATE: &str = "state.json";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("checkpoint {path} is corrupt: {reason}")]
    Corrupt { path: String, reason: String },
    #[error("checkpoint {path} does not fit this run: {reason}")]
    Mismatch { path: String, reason: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// What `state.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub format: String,
    pub counters: Counters,
    pub adam_step: i64,
    pub seed: u64,
    /// The run config as TOML.
    pub config: String,
    /// CRC-32 of `model.safetensors` and `optimizer.safetensors`.
    pub model_crc32: u32,
    pub optimizer_crc32: u32,
    pub created_unix_ms: u64,
}

/// A checkpoint read from disk and checked.
pub struct Loaded {
    pub dir: PathBuf,
    pub state: CheckpointState,
    model: Vec<u8>,
    optimizer: Vec<(String, Tensor)>,
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = File::create(path).map_err(|e| io(path, e))?;
    f.write_all(bytes).map_err(|e| io(path, e))?;
    f.sync_all().map_err(|e| io(path, e))
}

fn sync_dir(dir: &Path) -> Result<(), CheckpointError> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| io(dir, e))
}

/// Checkpoint directories under `root`, oldest first.
pub fn list(root: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = fs::read_dir(root)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("ckpt-"))
        })
        .collect();
    dirs.sort();
    dirs
}

/// Writes the trainer's checkpoint under `root`, then keeps only the newest `keep`.
pub fn save(root: &Path, trainer: &Trainer, keep: usize) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(root).map_err(|e| io(root, e))?;
    let name = format!("ckpt-{:08}", trainer.counters.updates);
    let fin = root.join(&name);
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    }
    fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    let model = trainer
        .agent
        .weights_bytes()
        .map_err(|e| io(&tmp.join(MODEL), e))?;
    let mut moments = Vec::new();
    for (n, m, v) in &trainer.adam.moments {
        moments.push((format!("m.{n}"), m.shallow_clone()));
        moments.push((format!("v.{n}"), v.shallow_clone()));
    }
    let optim = tensors_to_safetensors(&moments).map_err(|e| io(&tmp.join(OPTIM), e))?;
    let state = CheckpointState {
        format: FORMAT.to_string(),
        counters: trainer.counters,
        adam_step: trainer.adam.step,
        seed: trainer.config.run.seed,
        config: trainer.config.to_toml(),
        model_crc32: crc32fast::hash(&model),
        optimizer_crc32: crc32fast::hash(&optim),
        created_unix_ms: crate::rollout::unix_ms(),
    };
    write_synced(&tmp.join(MODEL), &model)?;
    write_synced(&tmp.join(OPTIM), &optim)?;
    let json = serde_json::to_vec_pretty(&state).map_err(|e| io(&tmp.join(STATE), e))?;
    write_synced(&tmp.join(STATE), &json)?;
    let described = crate::agent::model_json(&trainer.config, &trainer.agent)
        .map_err(|e| io(&tmp.join(crate::agent::MODEL_JSON), e))?;
    write_synced(&tmp.join(crate::agent::MODEL_JSON), &described)?;
    sync_dir(&tmp)?;
    if fin.exists() {
        fs::remove_dir_all(&fin).map_err(|e| io(&fin, e))?;
    }
    fs::rename(&tmp, &fin).map_err(|e| io(&fin, e))?;
    sync_dir(root)?;
    // The one just written is never pruned, whatever the others' names say (a
    // directory with checkpoints of higher update numbers than this run's).
    let others: Vec<PathBuf> = list(root).into_iter().filter(|p| *p != fin).collect();
    let keep_others = keep.saturating_sub(1);
    if others.len() > keep_others {
        for old in &others[..others.len() - keep_others] {
            if let Err(e) = fs::remove_dir_all(old) {
                tracing::warn!(path = %old.display(), error = %e, "cannot remove an old checkpoint");
            }
        }
    }
    Ok(fin)
}

/// Reads and checks one checkpoint directory.
pub fn read(dir: &Path) -> Result<Loaded, CheckpointError> {
    let corrupt = |reason: String| CheckpointError::Corrupt {
        path: dir.display().to_string(),
        reason,
    };
    let state_bytes = fs::read(dir.join(STATE)).map_err(|e| io(&dir.join(STATE), e))?;
    let state: CheckpointState = serde_json::from_slice(&state_bytes)
        .map_err(|e| corrupt(format!("{STATE} does not parse: {e}")))?;
    if state.format != FORMAT {
        return Err(corrupt(format!(
            "format `{}`, this build reads `{FORMAT}`",
            state.format
        )));
    }
    let model = fs::read(dir.join(MODEL)).map_err(|e| io(&dir.join(MODEL), e))?;
    if crc32fast::hash(&model) != state.model_crc32 {
        return Err(corrupt(format!(
            "{MODEL}: CRC-32 {:08x}, {STATE} says {:08x}",
            crc32fast::hash(&model),
            state.model_crc32
        )));
    }
    let optim = fs::read(dir.join(OPTIM)).map_err(|e| io(&dir.join(OPTIM), e))?;
    if crc32fast::hash(&optim) != state.optimizer_crc32 {
        return Err(corrupt(format!(
            "{OPTIM}: CRC-32 {:08x}, {STATE} says {:08x}",
            crc32fast::hash(&optim),
            state.optimizer_crc32
        )));
    }
    let optimizer = safetensors_to_tensors(&optim).map_err(|e| corrupt(e.to_string()))?;
    Ok(Loaded {
        dir: dir.to_path_buf(),
        state,
        model,
        optimizer,
    })
}

/// The newest checkpoint under `root` that reads and checks; the refusals of newer
/// broken ones come back as messages (the caller logs them).
pub fn latest(root: &Path) -> (Option<Loaded>, Vec<String>) {
    let mut refused = Vec::new();
    for dir in list(root).into_iter().rev() {
        match read(&dir) {
            Ok(l) => return (Some(l), refused),
            Err(e) => refused.push(format!("{e}; trying the previous checkpoint")),
        }
    }
    (None, refused)
}

impl Loaded {
    /// The model's weights as safetensors bytes (for [`crate::Agent::load_weights_bytes`]).
    pub fn model_bytes(&self) -> &[u8] {
        &self.model
    }

    /// Puts the weights, Adam's moments and step, and the counters into `trainer`.
    /// Nothing changes if any part does not fit.
    pub fn restore(&self, trainer: &mut Trainer) -> Result<(), CheckpointError> {
        let mismatch = |reason: String| CheckpointError::Mismatch {
            path: self.dir.display().to_string(),
            reason,
        };
        let map: std::collections::BTreeMap<&str, &Tensor> = self
            .optimizer
            .iter()
            .map(|(n, t)| (n.as_str(), t))
            .collect();
        for (n, m, _) in &trainer.adam.moments {
            for key in [format!("m.{n}"), format!("v.{n}")] {
                let t = map
                    .get(key.as_str())
                    .ok_or_else(|| mismatch(format!("optimizer state `{key}` missing")))?;
                if t.size() != m.size() {
                    return Err(mismatch(format!(
                        "optimizer state `{key}` has another shape"
                    )));
                }
            }
        }
        trainer
            .agent
            .load_weights_bytes(&self.model)
            .map_err(|e| mismatch(e.to_string()))?;
        tch::no_grad(|| {
            for (n, m, v) in trainer.adam.moments.iter_mut() {
                m.copy_(map[format!("m.{n}").as_str()]);
                v.copy_(map[format!("v.{n}").as_str()]);
            }
        });
        trainer.adam.step = self.state.adam_step;
        trainer.counters = self.state.counters;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::Collector;
    use crate::{obs_spec, Agent, RunConfig};
    use descrl_proto::v1::Segment;
    use descrl_sim::house::HouseConfig;
    use descrl_sim::vec_env::VecEnv;

    fn trainer(config: &RunConfig) -> Trainer {
        tch::manual_seed(3);
        let agent = Agent::new(config, &obs_spec(config), 2, tch::Device::Cpu).unwrap();
        Trainer::new(agent, config.clone())
    }

    fn segments(config: &RunConfig, t: &Trainer, n: usize) -> Vec<Segment> {
        let env = VecEnv::new(
            config.vec_env_config(0),
            HouseConfig::preset("tiny").unwrap(),
            config.env.task_config.clone(),
            config.env.cartpole,
        )
        .unwrap();
        let mut c = Collector::new(env, config.actor.segment_steps, 9, &t.agent);
        (0..n).map(|_| c.collect(&t.agent, 1, 0).unwrap()).collect()
    }

    #[test]
    fn pruning_never_removes_the_checkpoint_just_written() {
        let _torch = descrl_model::fixtures::torch_lock();
        let config = RunConfig::default();
        let dir = tempfile::tempdir().unwrap();
        // Checkpoints of a longer run sort after this one's.
        for n in [300, 400] {
            std::fs::create_dir_all(dir.path().join(format!("ckpt-{n:08}"))).unwrap();
        }
        let t = trainer(&config);
        let written = save(dir.path(), &t, 2).unwrap();
        assert!(written.join(STATE).is_file());
        let left = list(dir.path());
        assert_eq!(left.len(), 2, "{left:?}");
        assert!(left.contains(&written), "{left:?}");
        let written = save(dir.path(), &t, 1).unwrap();
        assert_eq!(list(dir.path()), vec![written]);
    }

    #[test]
    fn resume_continues_exactly_and_a_corrupt_checkpoint_falls_back() {
        let _torch = descrl_model::fixtures::torch_lock();
        let mut config = RunConfig::default();
        config.actor.segment_steps = 32;
        let dir = tempfile::tempdir().unwrap();
        let mut a = trainer(&config);
        let segs = segments(&config, &a, 4);
        a.update(&segs[0..2]).unwrap();
        save(dir.path(), &a, 3).unwrap();
        a.update(&segs[2..4]).unwrap();
        let after_a = a.agent.weights_bytes().unwrap();

        // A fresh trainer resumed from the checkpoint, given the same segments, ends
        // with the same weights bit for bit.
        let mut b = trainer(&config);
        tch::manual_seed(99); // other init: the restore must overwrite it
        let (loaded, refused) = latest(dir.path());
        assert!(refused.is_empty(), "{refused:?}");
        loaded.unwrap().restore(&mut b).unwrap();
        assert_eq!(b.counters.updates, 1);
        b.update(&segs[2..4]).unwrap();
        assert_eq!(b.agent.weights_bytes().unwrap(), after_a);

        // Save the second state, corrupt it: refused with a reason, the first is used.
        let newest = save(dir.path(), &a, 3).unwrap();
        let model = newest.join(MODEL);
        let mut bytes = std::fs::read(&model).unwrap();
        let i = bytes.len() - 3;
        bytes[i] ^= 0x55;
        std::fs::write(&model, bytes).unwrap();
        let (loaded, refused) = latest(dir.path());
        assert_eq!(refused.len(), 1);
        assert!(
            refused[0].contains("corrupt") && refused[0].contains("CRC-32"),
            "{}",
            refused[0]
        );
        assert_eq!(loaded.unwrap().state.counters.updates, 1);
        // A state.json that does not parse is refused too.
        std::fs::write(newest.join(STATE), b"{ not json").unwrap();
        let (_, refused) = latest(dir.path());
        assert!(refused[0].contains("does not parse"), "{}", refused[0]);
    }

    #[test]
    fn only_the_last_k_are_kept_and_no_temporary_is_left() {
        let _torch = descrl_model::fixtures::torch_lock();
        let config = RunConfig::default();
        let dir = tempfile::tempdir().unwrap();
        let mut t = trainer(&config);
        for u in 0..5 {
            t.counters.updates = u;
            save(dir.path(), &t, 2).unwrap();
        }
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        let mut names = names;
        names.sort();
        assert_eq!(names, vec!["ckpt-00000003", "ckpt-00000004"]);
    }
}
