//! What both training loops share: the run directory, the trainer (fresh or resumed),
//! the scalars appended to `metrics.jsonl`, the terminal progress line, Prometheus
//! gauges, and `summary.json` at the end.

use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use descrl_model::DeviceSpec;
use descrl_proto::v1::EpisodeSummary;
use descrl_rl::ppo::Trainer;
use descrl_rl::{checkpoint, Agent, RunConfig, UpdateStats};
use serde_json::json;

/// Episodes in the moving window of returns (the CartPole criterion: last 20).
pub const RETURN_WINDOW: usize = 20;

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

/// After an update: a checkpoint every `learner.checkpoint_every` updates and the
/// evaluation when due; with `last`, both unconditionally (end of the run).
pub fn after_update(
    trainer: &Trainer,
    run_dir: &RunDir,
    progress: &mut Progress,
    evaluator: &Option<crate::eval::Evaluator>,
    last: bool,
) -> anyhow::Result<()> {
    let updates = trainer.counters.updates;
    let every = trainer.config.learner.checkpoint_every;
    let ckpt_due = every > 0 && updates.is_multiple_of(every);
    let eval_every = trainer.config.eval.every;
    let eval_due = eval_every > 0 && updates.is_multiple_of(eval_every);
    if !last {
        progress.after_update_at = Some(updates);
        if ckpt_due {
            checkpoint(trainer, run_dir)?;
        }
        maybe_eval(evaluator, trainer, run_dir, progress, false)?;
        if ckpt_due || eval_due {
            // What the evaluation's envs and the last 50 updates' peaks left free goes
            // back (freed memory otherwise stays: `keep_freed_tensor_memory`).
            descrl_model::device::release_freed_memory();
        }
        return Ok(());
    }
    // At the end, skip what the call after the same update already did (it would
    // write the same checkpoint or evaluation twice).
    let done_here = progress.after_update_at == Some(updates);
    if !(done_here && ckpt_due) {
        checkpoint(trainer, run_dir)?;
    }
    if !(done_here && eval_due) {
        maybe_eval(evaluator, trainer, run_dir, progress, true)?;
    }
    Ok(())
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

/// `run.init_from` (step 2 after PT): the pretrained weights, when the run names them.
fn init_weights(config: &RunConfig, trainer: &mut Trainer) -> anyhow::Result<()> {
    if let Some(dir) = &config.run.init_from {
        descrl_rl::pretrain::init_from(&mut trainer.agent, std::path::Path::new(dir))?;
        eprintln!("descrl-learner: initial weights from {dir}");
        tracing::info!(init_from = %dir, "initial weights loaded");
    }
    Ok(())
}

/// Progress figures and their outputs.
pub struct Progress {
    jsonl: File,
    start: Instant,
    last_print: Option<Instant>,
    every_s: f64,
    returns: VecDeque<f32>,
    successes: VecDeque<f32>,
    spls: VecDeque<f32>,
    pub episodes: u64,
    /// Wall seconds and env steps when the mean return over the window first reached
    /// the target.
    pub reached: Option<(f64, u64)>,
    target: Option<f32>,
    lags: Vec<u64>,
    start_steps: u64,
    last_eval: Option<serde_json::Value>,
    /// Update count of the last in-loop [`after_update`].
    after_update_at: Option<u64>,
    /// Lengths of the training episodes that ended since the last update.
    update_lengths: (u64, u64),
    collapse: crate::collapse::CollapseWatch,
    /// Labelled and trained steps over the run (label coverage, runs that train on
    /// descriptions).
    coverage: (u64, u64),
}

impl Progress {
    pub fn new(
        run_dir: &RunDir,
        every_s: f64,
        target: Option<f32>,
        start_steps: u64,
        collapse: (f64, u64),
    ) -> anyhow::Result<Progress> {
        let path = run_dir.root.join("metrics.jsonl");
        let jsonl = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(Progress {
            jsonl,
            start: Instant::now(),
            last_print: None,
            every_s,
            returns: VecDeque::new(),
            successes: VecDeque::new(),
            spls: VecDeque::new(),
            episodes: 0,
            reached: None,
            target,
            lags: Vec::new(),
            start_steps,
            last_eval: None,
            after_update_at: None,
            update_lengths: (0, 0),
            collapse: crate::collapse::CollapseWatch::new(collapse.0, collapse.1),
            coverage: (0, 0),
        })
    }

    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Records finished episodes.
    pub fn episodes(&mut self, eps: &[EpisodeSummary]) {
        for e in eps {
            push_window(&mut self.returns, e.episode_return);
            push_window(&mut self.successes, e.success);
            push_window(&mut self.spls, e.spl);
            self.update_lengths.0 += u64::from(e.length);
            self.update_lengths.1 += 1;
            self.episodes += 1;
            metrics::counter!("descrl_episodes_total").increment(1);
        }
    }

    /// Records the policy lag of a segment that went into an update.
    pub fn lag(&mut self, lag: u64) {
        self.lags.push(lag);
        metrics::histogram!("descrl_policy_lag_versions").record(lag as f64);
    }

    pub fn mean_return(&self) -> Option<f32> {
        mean(&self.returns)
    }

    /// After an update: JSONL line, gauges, maybe a terminal line.
    pub fn update(
        &mut self,
        trainer: &Trainer,
        stats: &UpdateStats,
        extra: serde_json::Value,
    ) -> anyhow::Result<()> {
        let c = trainer.counters;
        let t = self.elapsed_s();
        let fps = (c.env_steps - self.start_steps) as f64 / t.max(1e-9);
        let ret = self.mean_return();
        if let (Some(target), Some(r), None) = (self.target, ret, self.reached) {
            if self.returns.len() >= RETURN_WINDOW && r >= target {
                self.reached = Some((t, c.env_steps));
            }
        }
        let (len_sum, len_n) = std::mem::take(&mut self.update_lengths);
        let episode_length = (len_n > 0).then(|| len_sum as f64 / len_n as f64);
        let coverage = label_coverage(trainer, stats);
        let line = json!({
            "time_s": t,
            "updates": c.updates,
            "env_steps": c.env_steps,
            "policy_version": c.policy_version,
            "env_steps_per_s": fps,
            "episodes": self.episodes,
            "mean_return_20": ret,
            "success_20": mean(&self.successes),
            "spl_20": mean(&self.spls),
            "episode_length": episode_length,
            "label_coverage": coverage,
            "stats": stats,
            "extra": extra,
        });
        writeln!(self.jsonl, "{line}")?;
        metrics::counter!("descrl_updates_total").absolute(c.updates);
        metrics::counter!("descrl_env_steps_total").absolute(c.env_steps);
        metrics::gauge!("descrl_policy_version").set(c.policy_version as f64);
        metrics::gauge!("descrl_env_steps_per_second").set(fps);
        metrics::gauge!("descrl_loss_policy").set(stats.policy_loss);
        metrics::gauge!("descrl_loss_value").set(stats.value_loss);
        metrics::gauge!("descrl_loss_entropy").set(stats.entropy);
        if let Some(ce) = stats.ce_loss {
            metrics::gauge!("descrl_loss_ce").set(ce);
        }
        for (task, l) in &stats.aux_losses {
            metrics::gauge!("descrl_loss_aux", "task" => task.clone()).set(*l);
        }
        if let (Some(loc), Some(cat)) = (stats.goal_location_loss, stats.goal_category_loss) {
            metrics::gauge!("descrl_loss_goal", "part" => "location").set(loc);
            metrics::gauge!("descrl_loss_goal", "part" => "category").set(cat);
        }
        metrics::counter!("descrl_labelled_steps_total").increment(stats.labelled_steps);
        if let Some(c) = coverage {
            metrics::gauge!("descrl_label_coverage").set(c);
            self.coverage.0 += stats.labelled_steps;
            self.coverage.1 += stats.batch_steps;
        }
        metrics::gauge!("descrl_grad_norm").set(stats.grad_norm);
        metrics::gauge!("descrl_learning_rate").set(stats.lr);
        metrics::gauge!("descrl_approx_kl").set(stats.approx_kl);
        metrics::gauge!("descrl_actor_kl").set(stats.actor_kl);
        metrics::gauge!("descrl_clip_fraction").set(stats.clip_fraction);
        metrics::gauge!("descrl_explained_variance").set(stats.explained_variance);
        metrics::gauge!("descrl_return_std").set(stats.return_std);
        metrics::gauge!("descrl_advantage_std").set(stats.advantage_std);
        if let Some(l) = episode_length {
            metrics::gauge!("descrl_train_episode_length_mean").set(l);
        }
        if let Some(p) = stats.stop_prob_start {
            metrics::gauge!("descrl_stop_prob", "at" => "episode_start").set(p);
        }
        if let Some(p) = stats.stop_prob {
            metrics::gauge!("descrl_stop_prob", "at" => "all_steps").set(p);
        }
        if self.collapse.observe(stats.stop_prob_start) {
            metrics::counter!("descrl_collapse_warnings_total").increment(1);
            let p = stats.stop_prob_start.unwrap_or(f64::NAN);
            tracing::warn!(
                updates = c.updates,
                stop_prob_start = p,
                run = self.collapse.run(),
                "collapse: the policy calls STOP at episode starts"
            );
            eprintln!(
                "descrl-learner: WARNING: collapse into STOP: π(STOP) at episode starts {p:.2} \
                 for {} updates in a row (update {}); the agent ends episodes at step 1",
                self.collapse.run(),
                c.updates
            );
        }
        if let Some(r) = ret {
            metrics::gauge!("descrl_episode_return_mean").set(f64::from(r));
        }
        let due = self
            .last_print
            .is_none_or(|p| p.elapsed().as_secs_f64() >= self.every_s);
        if due {
            self.last_print = Some(Instant::now());
            let mut msg = format!(
                "[{:>7.1}s] update {:>5}  steps {:>9}  {:>7.0} steps/s  episodes {:>6}",
                t, c.updates, c.env_steps, fps, self.episodes
            );
            if let Some(r) = ret {
                msg += &format!("  return(20) {r:>7.2}");
            }
            if let Some(s) = mean(&self.successes)
                .filter(|_| trainer.config.env.task != descrl_sim::task::TaskKind::CartPole)
            {
                msg += &format!("  SR(20) {s:.2}");
            }
            if let Some(l) = episode_length {
                msg += &format!("  len {l:>5.1}");
            }
            msg += &format!(
                "  pi {:+.3}  v {:.3}  H {:.3}  kl {:.3}  clip {:.2}  ev {:+.2}",
                stats.policy_loss,
                stats.value_loss,
                stats.entropy,
                stats.approx_kl,
                stats.clip_fraction,
                stats.explained_variance
            );
            msg += &format!("  kl(actor) {:.3}", stats.actor_kl);
            if let Some(p) = stats.stop_prob_start {
                msg += &format!("  P(stop|start) {p:.2}");
            }
            if let Some(ce) = stats.ce_loss {
                msg += &format!("  ce {ce:.3}");
            }
            if let Some(c) = coverage {
                msg += &format!("  labelled {:.0}%", c * 100.0);
            }
            for (task, l) in &stats.aux_losses {
                msg += &format!("  {task} {l:.3}");
            }
            if let Some(loc) = stats.goal_location_loss {
                msg += &format!("  goal {loc:.3}");
            }
            eprintln!("{msg}");
        }
        Ok(())
    }

    /// Appends an evaluation result to `metrics.jsonl`.
    pub fn eval_line(
        &mut self,
        trainer: &Trainer,
        results: &[(
            descrl_sim::split::Split,
            descrl_sim::metrics::AggregateMetrics,
        )],
    ) -> anyhow::Result<()> {
        let c = trainer.counters;
        let evals: serde_json::Map<String, serde_json::Value> = results
            .iter()
            .map(|(s, m)| {
                (
                    s.name().to_string(),
                    serde_json::to_value(m).unwrap_or_default(),
                )
            })
            .collect();
        let line = json!({
            "time_s": self.elapsed_s(),
            "updates": c.updates,
            "env_steps": c.env_steps,
            "eval": evals,
        });
        writeln!(self.jsonl, "{line}")?;
        self.last_eval = Some(line);
        Ok(())
    }

    /// `summary.json`: totals, speed, lag, the target time.
    pub fn summary(
        &self,
        trainer: &Trainer,
        run_dir: &RunDir,
        extra: serde_json::Value,
    ) -> anyhow::Result<serde_json::Value> {
        let mut lags = self.lags.clone();
        lags.sort_unstable();
        let t = self.elapsed_s();
        let c = trainer.counters;
        let s = json!({
            "run": trainer.config.run.name,
            "seed": trainer.config.run.seed,
            "updates": c.updates,
            "env_steps": c.env_steps,
            "wall_s": t,
            "env_steps_per_s": (c.env_steps - self.start_steps) as f64 / t.max(1e-9),
            "episodes": self.episodes,
            "mean_return_20": self.mean_return(),
            "success_20": mean(&self.successes),
            "policy_lag_median": lags.get(lags.len() / 2),
            "policy_lag_max": lags.last(),
            "label_coverage": (self.coverage.1 > 0)
                .then(|| self.coverage.0 as f64 / self.coverage.1 as f64),
            "reached_target": self.target,
            "reached_target_wall_s": self.reached.map(|r| r.0),
            "reached_target_env_steps": self.reached.map(|r| r.1),
            "last_eval": self.last_eval,
            "extra": extra,
        });
        std::fs::write(
            run_dir.root.join("summary.json"),
            serde_json::to_vec_pretty(&s)?,
        )?;
        Ok(s)
    }
}

/// Labelled steps / trained steps of an update, for runs that train on descriptions.
fn label_coverage(trainer: &Trainer, stats: &UpdateStats) -> Option<f64> {
    let p = &trainer.config.ppo;
    (p.ce_coef > 0.0 && trainer.agent.has_ad_predictor() && stats.batch_steps > 0)
        .then(|| stats.labelled_steps as f64 / stats.batch_steps as f64)
}

fn push_window(w: &mut VecDeque<f32>, v: f32) {
    if w.len() == RETURN_WINDOW {
        w.pop_front();
    }
    w.push_back(v);
}

fn mean(w: &VecDeque<f32>) -> Option<f32> {
    (!w.is_empty()).then(|| w.iter().sum::<f32>() / w.len() as f32)
}

/// Evaluates when due (`eval.every` updates, or `force` at the end).
pub fn maybe_eval(
    evaluator: &Option<crate::eval::Evaluator>,
    trainer: &Trainer,
    run_dir: &RunDir,
    progress: &mut Progress,
    force: bool,
) -> anyhow::Result<()> {
    let Some(ev) = evaluator else {
        return Ok(());
    };
    let every = trainer.config.eval.every;
    if force || (every > 0 && trainer.counters.updates.is_multiple_of(every)) {
        let results = ev.run(
            crate::eval::EvalPolicy::Agent(&trainer.agent),
            &trainer.config,
            run_dir,
            trainer.counters.updates,
        )?;
        progress.eval_line(trainer, &results)?;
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
    let spec = descrl_rl::obs_spec(config);
    Ok(Agent::new(
        config,
        &spec,
        descrl_rl::num_actions(config),
        device,
    )?)
}

/// The evaluator (when `eval.every` > 0) and the progress reporter of a run, its
/// counts starting from where `trainer` is.
pub fn reporting(
    args: &crate::RunArgs,
    config: &RunConfig,
    run_dir: &RunDir,
    trainer: &Trainer,
) -> anyhow::Result<(Option<crate::eval::Evaluator>, Progress)> {
    let evaluator = evaluator(config)?;
    let progress = Progress::new(
        run_dir,
        args.progress_every_s,
        return_target(config),
        trainer.counters.env_steps,
        (
            config.learner.collapse_stop_prob,
            config.learner.collapse_updates,
        ),
    )?;
    Ok((evaluator, progress))
}

/// The evaluator of the run, when `eval.every` > 0.
fn evaluator(config: &RunConfig) -> anyhow::Result<Option<crate::eval::Evaluator>> {
    if config.eval.every == 0 {
        return Ok(None);
    }
    Ok(Some(crate::eval::Evaluator::new(config)?))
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

/// The return target of the run's task (CartPole-v1: 475), for the time-to-target figure.
pub fn return_target(config: &RunConfig) -> Option<f32> {
    (config.env.task == descrl_sim::task::TaskKind::CartPole).then_some(475.0)
}
