//! A run's directory and how a training run starts: the metrics endpoint, the
//! directory with its `config.toml`, the trainer (fresh, from `run.init_from`, or
//! resumed from the newest good checkpoint), the stop flag, the wall-clock budget; and
//! the checkpoints it writes there.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use descrl_model::DeviceSpec;
use descrl_rl::ppo::Trainer;
use descrl_rl::{checkpoint, Agent, RunConfig};

/// The run directory's files.
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn create(root: &Path, config: &RunConfig) -> anyhow::Result<RunDir> {
        std::fs::create_dir_all(root)
            .with_context(|| format!("cannot create the run directory {}", root.display()))?;
        std::fs::write(root.join("config.toml"), config.to_toml())
            .with_context(|| format!("cannot write {}", root.join("config.toml").display()))?;
        Ok(RunDir {
            root: root.to_path_buf(),
        })
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
}

/// What both loops set up first.
pub struct Start {
    pub run_dir: RunDir,
    pub trainer: Trainer,
    /// Set by SIGINT / SIGTERM.
    pub stop: Arc<AtomicBool>,
    /// `--max-wall-min`: when the run ends however far it got.
    pub deadline: Deadline,
}

/// The wall-clock budget of a run (`--max-wall-min`).
#[derive(Clone, Copy)]
pub struct Deadline(Option<Instant>);

impl Deadline {
    pub fn passed(&self) -> bool {
        self.0.is_some_and(|d| Instant::now() >= d)
    }
}

/// Metrics endpoint (when asked), run directory, trainer (resumed when asked),
/// torch threads, and the stop flag on SIGINT/SIGTERM.
pub fn start(args: &crate::RunArgs, config: &RunConfig, service: &str) -> anyhow::Result<Start> {
    if let Some(addr) = args.metrics_addr {
        crate::metrics_export::install(addr, service)?;
    }
    // Checked before anything is written: a fresh run never lands on another one.
    if !args.resume {
        if let Some(newest) = checkpoint::list(&args.run_dir.join("checkpoints")).last() {
            anyhow::bail!(
                "the run directory {} already holds checkpoints (newest {}): give --resume to \
                 continue that run, or a new --run-dir; nothing was changed",
                args.run_dir.display(),
                newest.display()
            );
        }
    }
    let run_dir = RunDir::create(&args.run_dir, config)?;
    let trainer = trainer(config, &run_dir, args.resume)?;
    tch::set_num_threads(config.learner.torch_threads);
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    let deadline = Deadline(
        args.max_wall_min
            .map(|m| Instant::now() + std::time::Duration::from_secs_f64(m * 60.0)),
    );
    Ok(Start {
        run_dir,
        trainer,
        stop,
        deadline,
    })
}

/// A trainer for `config`, resumed from the newest good checkpoint if asked.
pub fn trainer(config: &RunConfig, run_dir: &RunDir, resume: bool) -> anyhow::Result<Trainer> {
    tch::manual_seed(config.run.seed as i64);
    let agent = new_agent(config)?;
    let mut trainer = Trainer::new(agent, config.clone());
    if resume {
        let (loaded, refused) = checkpoint::latest(&run_dir.checkpoints());
        for r in &refused {
            tracing::error!("{r}");
            eprintln!("descrl-learner: {r}");
        }
        match loaded {
            Some(l) => {
                check_resumed_config(&l.state.config, config, &l.dir)?;
                l.restore(&mut trainer)?;
                tracing::info!(
                    checkpoint = %l.dir.display(),
                    updates = trainer.counters.updates,
                    env_steps = trainer.counters.env_steps,
                    "resumed"
                );
                eprintln!(
                    "descrl-learner: resumed from {} (update {}, {} env steps)",
                    l.dir.display(),
                    trainer.counters.updates,
                    trainer.counters.env_steps
                );
            }
            None => {
                tracing::warn!(dir = %run_dir.checkpoints().display(), "--resume: no usable checkpoint, starting fresh");
                init_weights(config, &mut trainer)?;
            }
        }
    } else {
        init_weights(config, &mut trainer)?;
    }
    Ok(trainer)
}

/// Sections a resumed run may not change: they make another network or another task
/// (the weights would be trained on something else than they were).
const FIXED_ON_RESUME: [&str; 4] = ["model.", "env.", "descrl.variant", "run.seed"];

/// Compares the config a checkpoint was written with to the one resuming it: a change
/// of the network, the task or the seed is refused, naming each key; other changes
/// (the step budget, learning rate, evaluation) are allowed and logged.
pub fn check_resumed_config(saved: &str, config: &RunConfig, dir: &Path) -> anyhow::Result<()> {
    let old: toml::Value = toml::from_str(saved)
        .with_context(|| format!("{}: the config it holds does not parse", dir.display()))?;
    let new: toml::Value = toml::from_str(&config.to_toml()).context("the run config")?;
    let (mut a, mut b) = (Vec::new(), Vec::new());
    flatten("", &old, &mut a);
    flatten("", &new, &mut b);
    let old: std::collections::BTreeMap<_, _> = a.into_iter().collect();
    let new: std::collections::BTreeMap<_, _> = b.into_iter().collect();
    let mut keys: Vec<&String> = old.keys().chain(new.keys()).collect();
    keys.sort();
    keys.dedup();
    let none = "(unset)".to_string();
    let changed: Vec<String> = keys
        .into_iter()
        .filter(|k| old.get(*k) != new.get(*k))
        .map(|k| {
            format!(
                "{k}: {} -> {}",
                old.get(k).unwrap_or(&none),
                new.get(k).unwrap_or(&none)
            )
        })
        .collect();
    let (fixed, free): (Vec<_>, Vec<_>) = changed
        .into_iter()
        .partition(|c| FIXED_ON_RESUME.iter().any(|p| c.starts_with(p)));
    if !fixed.is_empty() {
        anyhow::bail!(
            "--resume from {}: the run config changes what the checkpoint was trained as \
             ({}); resume with the run's config, or start a new --run-dir",
            dir.display(),
            fixed.join("; ")
        );
    }
    for c in &free {
        tracing::warn!(change = %c, "--resume with a changed config value");
        eprintln!("descrl-learner: resuming with {c}");
    }
    Ok(())
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut Vec<(String, String)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

/// `run.init_from` (step 2 after PT): the pretrained weights, when the run names them.
fn init_weights(config: &RunConfig, trainer: &mut Trainer) -> anyhow::Result<()> {
    if let Some(dir) = &config.run.init_from {
        descrl_rl::pretrain::init_from(&mut trainer.agent, std::path::Path::new(dir))?;
        eprintln!("descrl-learner: initial weights from {dir}");
        tracing::info!(init_from = %dir, "initial weights loaded");
    }
    Ok(())
}

/// A fresh agent for the config's task and model, on `model.device`.
pub fn new_agent(config: &RunConfig) -> anyhow::Result<Agent> {
    let device = config
        .model
        .device
        .parse::<DeviceSpec>()?
        .resolve()
        .context("model.device")?;
    Ok(Agent::for_run(config, device)?)
}

/// Writes a checkpoint and logs where.
pub fn checkpoint(trainer: &Trainer, run_dir: &RunDir) -> anyhow::Result<()> {
    let t = Instant::now();
    let dir = checkpoint::save(
        &run_dir.checkpoints(),
        trainer,
        trainer.config.learner.keep_checkpoints,
    )?;
    metrics::histogram!("descrl_checkpoint_seconds").record(t.elapsed().as_secs_f64());
    tracing::info!(path = %dir.display(), updates = trainer.counters.updates, "checkpoint written");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resume_that_changes_the_network_task_or_seed_is_refused_and_others_pass() {
        let base = RunConfig::load(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join("configs/cartpole.toml"),
            &[],
        )
        .unwrap();
        let saved = base.to_toml();
        let dir = Path::new("ckpt-00000010");
        check_resumed_config(&saved, &base, dir).unwrap();
        let with = |set: &str| {
            RunConfig::load(
                &Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("..")
                    .join("configs/cartpole.toml"),
                &[set.to_string()],
            )
            .unwrap()
        };
        // The step budget and the learning rate may change.
        check_resumed_config(&saved, &with("run.total_env_steps=999999"), dir).unwrap();
        check_resumed_config(&saved, &with("ppo.lr=1e-3"), dir).unwrap();
        for (set, key) in [("run.seed=77", "run.seed"), ("model.hidden=[8]", "model.")] {
            let e = check_resumed_config(&saved, &with(set), dir)
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("new --run-dir"), "{set}: {e}");
        }
    }
}
