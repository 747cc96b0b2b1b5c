//! What a training run reports: the scalars appended to `metrics.jsonl` after every
//! update and evaluation, the Prometheus gauges, the terminal progress line, the
//! collapse warning, and `summary.json` at the end.

use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::time::Instant;

use anyhow::Context;
use descrl_proto::v1::EpisodeSummary;
use descrl_rl::ppo::Trainer;
use descrl_rl::{RunConfig, UpdateStats};
use serde_json::json;

use crate::run_dir::RunDir;

/// Episodes in the moving window of returns (the CartPole criterion: last 20).
pub const RETURN_WINDOW: usize = 20;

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
    /// Lengths of the training episodes that ended since the last update.
    update_lengths: (u64, u64),
    collapse: crate::collapse::CollapseWatch,
    /// Labelled and trained steps over the run (label coverage, runs that train on
    /// descriptions).
    coverage: (u64, u64),
    /// Late labels (labels-only segments) trained on, in labelled steps.
    late_labelled: u64,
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
            update_lengths: (0, 0),
            collapse: crate::collapse::CollapseWatch::new(collapse.0, collapse.1),
            coverage: (0, 0),
            late_labelled: 0,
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

    /// After an update: JSONL line, gauges, the collapse watch, maybe a terminal line.
    pub fn update(
        &mut self,
        trainer: &Trainer,
        stats: &UpdateStats,
        extra: serde_json::Value,
    ) -> anyhow::Result<()> {
        let c = trainer.counters;
        let t = self.elapsed_s();
        let ret = self.mean_return();
        if let (Some(target), Some(r), None) = (self.target, ret, self.reached) {
            if self.returns.len() >= RETURN_WINDOW && r >= target {
                self.reached = Some((t, c.env_steps));
            }
        }
        let (len_sum, len_n) = std::mem::take(&mut self.update_lengths);
        let now = Figures {
            time_s: t,
            env_steps_per_s: (c.env_steps - self.start_steps) as f64 / t.max(1e-9),
            mean_return: ret,
            success: mean(&self.successes),
            episode_length: (len_n > 0).then(|| len_sum as f64 / len_n as f64),
            coverage: label_coverage(trainer, stats),
        };
        let line = json!({
            "time_s": t,
            "updates": c.updates,
            "env_steps": c.env_steps,
            "policy_version": c.policy_version,
            "env_steps_per_s": now.env_steps_per_s,
            "episodes": self.episodes,
            "mean_return_20": ret,
            "success_20": now.success,
            "spl_20": mean(&self.spls),
            "episode_length": now.episode_length,
            "label_coverage": now.coverage,
            "stats": stats,
            "extra": extra,
        });
        writeln!(self.jsonl, "{line}")?;
        export_gauges(trainer, stats, &now);
        if now.coverage.is_some() {
            self.coverage.0 += stats.labelled_steps;
            self.coverage.1 += stats.batch_steps;
        }
        self.late_labelled += stats.late_labelled_steps;
        if stats.non_finite {
            metrics::counter!("descrl_updates_skipped_total", "reason" => "non_finite_gradient")
                .increment(1);
            tracing::warn!(
                updates = c.updates,
                minibatch_steps = stats.minibatches_run,
                "a non-finite gradient ended the update before its step; the weights are the last good ones"
            );
        }
        if self.collapse.observe(stats.stop_prob_start) {
            self.warn_collapse(c.updates, stats.stop_prob_start.unwrap_or(f64::NAN));
        }
        let due = self
            .last_print
            .is_none_or(|p| p.elapsed().as_secs_f64() >= self.every_s);
        if due {
            self.last_print = Some(Instant::now());
            let no_success = !trainer.config.env.task.is_navigation();
            eprintln!(
                "{}",
                terminal_line(trainer, self.episodes, stats, &now, no_success)
            );
        }
        Ok(())
    }

    /// The collapse warning: a counter, a log event and a line a user sees.
    fn warn_collapse(&self, updates: u64, p: f64) {
        metrics::counter!("descrl_collapse_warnings_total").increment(1);
        tracing::warn!(
            updates,
            stop_prob_start = p,
            run = self.collapse.run(),
            "collapse: the policy calls STOP at episode starts"
        );
        eprintln!(
            "descrl-learner: WARNING: collapse into STOP: π(STOP) at episode starts {p:.2} \
             for {} updates in a row (update {updates}); the agent ends episodes at step 1",
            self.collapse.run(),
        );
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
            "late_labelled_steps": self.late_labelled,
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

/// The figures of one update that the line, the gauges and the terminal share.
struct Figures {
    time_s: f64,
    env_steps_per_s: f64,
    /// Over the last [`RETURN_WINDOW`] training episodes.
    mean_return: Option<f32>,
    success: Option<f32>,
    /// Mean length of the training episodes that ended since the last update.
    episode_length: Option<f64>,
    /// Labelled / trained steps, for runs that train on descriptions.
    coverage: Option<f64>,
}

/// The update's figures as Prometheus counters and gauges.
fn export_gauges(trainer: &Trainer, stats: &UpdateStats, now: &Figures) {
    let c = trainer.counters;
    metrics::counter!("descrl_updates_total").absolute(c.updates);
    metrics::counter!("descrl_env_steps_total").absolute(c.env_steps);
    metrics::gauge!("descrl_policy_version").set(c.policy_version as f64);
    metrics::gauge!("descrl_env_steps_per_second").set(now.env_steps_per_s);
    metrics::gauge!("descrl_loss_policy").set(stats.policy_loss);
    metrics::gauge!("descrl_loss_value").set(stats.value_loss);
    metrics::gauge!("descrl_loss_entropy").set(stats.entropy);
    if let Some(ce) = stats.ce_loss {
        metrics::gauge!("descrl_loss_ce").set(ce);
    }
    if let (Some(il), Some(acc)) = (stats.il_loss, stats.il_accuracy) {
        metrics::gauge!("descrl_loss_il").set(il);
        metrics::gauge!("descrl_il_accuracy").set(acc);
    }
    metrics::counter!("descrl_instructions_cut_total")
        .absolute(descrl_model::encoder::instruction::instructions_cut());
    for (task, l) in &stats.aux_losses {
        metrics::gauge!("descrl_loss_aux", "task" => task.clone()).set(*l);
    }
    if let (Some(loc), Some(cat)) = (stats.goal_location_loss, stats.goal_category_loss) {
        metrics::gauge!("descrl_loss_goal", "part" => "location").set(loc);
        metrics::gauge!("descrl_loss_goal", "part" => "category").set(cat);
    }
    metrics::counter!("descrl_labelled_steps_total").increment(stats.labelled_steps);
    if let Some(c) = now.coverage {
        metrics::gauge!("descrl_label_coverage").set(c);
    }
    metrics::gauge!("descrl_grad_norm").set(stats.grad_norm);
    metrics::gauge!("descrl_learning_rate").set(stats.lr);
    metrics::gauge!("descrl_approx_kl").set(stats.approx_kl);
    metrics::gauge!("descrl_actor_kl").set(stats.actor_kl);
    metrics::gauge!("descrl_clip_fraction").set(stats.clip_fraction);
    metrics::gauge!("descrl_explained_variance").set(stats.explained_variance);
    metrics::gauge!("descrl_return_std").set(stats.return_std);
    metrics::gauge!("descrl_advantage_std").set(stats.advantage_std);
    if let Some(l) = now.episode_length {
        metrics::gauge!("descrl_train_episode_length_mean").set(l);
    }
    if let Some(p) = stats.stop_prob_start {
        metrics::gauge!("descrl_stop_prob", "at" => "episode_start").set(p);
    }
    if let Some(p) = stats.stop_prob {
        metrics::gauge!("descrl_stop_prob", "at" => "all_steps").set(p);
    }
    if let Some(r) = now.mean_return {
        metrics::gauge!("descrl_episode_return_mean").set(f64::from(r));
    }
}

/// The terminal progress line of an update (SR only for navigation).
fn terminal_line(
    trainer: &Trainer,
    episodes: u64,
    stats: &UpdateStats,
    now: &Figures,
    no_success: bool,
) -> String {
    let c = trainer.counters;
    let mut msg = format!(
        "[{:>7.1}s] update {:>5}  steps {:>9}  {:>7.0} steps/s  episodes {:>6}",
        now.time_s, c.updates, c.env_steps, now.env_steps_per_s, episodes
    );
    if let Some(r) = now.mean_return {
        msg += &format!("  return(20) {r:>7.2}");
    }
    if let Some(s) = now.success.filter(|_| !no_success) {
        msg += &format!("  SR(20) {s:.2}");
    }
    if let Some(l) = now.episode_length {
        msg += &format!("  len {l:>5.1}");
    }
    if trainer.config.il.rl_weight() > 0.0 {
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
    } else {
        // Imitation alone: PPO's terms are not trained on, only the entropy says
        // how sure the policy is.
        msg += &format!("  H {:.3}", stats.entropy);
    }
    if let Some(p) = stats.stop_prob_start {
        msg += &format!("  P(stop|start) {p:.2}");
    }
    if let Some(ce) = stats.ce_loss {
        msg += &format!("  ce {ce:.3}");
    }
    if let (Some(il), Some(acc)) = (stats.il_loss, stats.il_accuracy) {
        msg += &format!("  il {il:.3} (oracle's action {:.0}%)", acc * 100.0);
        let il_cfg = &trainer.config.il;
        if il_cfg.beta > 0.0 || il_cfg.beta_final > 0.0 {
            msg += &format!("  β {:.2}", trainer.config.il_beta(c.policy_version));
        }
    }
    if let Some(c) = now.coverage {
        msg += &format!("  labelled {:.0}%", c * 100.0);
        if stats.late_labelled_steps > 0 {
            msg += &format!(" + {} late", stats.late_labelled_steps);
        }
    }
    for (task, l) in &stats.aux_losses {
        msg += &format!("  {task} {l:.3}");
    }
    if let Some(loc) = stats.goal_location_loss {
        msg += &format!("  goal {loc:.3}");
    }
    msg
}

/// A batch the update refused (`PpoError::Untrainable`): counted, logged, dropped;
/// training goes on with the next one.
pub fn refused_batch(why: &str, segments: usize) {
    metrics::counter!("descrl_updates_skipped_total", "reason" => "untrainable_batch").increment(1);
    metrics::counter!("descrl_segments_dropped_total", "reason" => "untrainable")
        .increment(segments as u64);
    tracing::warn!(
        segments,
        "{why}; the batch is dropped, nothing was trained on it"
    );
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

/// The return target of the run's task (CartPole-v1: 475), for the time-to-target figure.
pub fn return_target(config: &RunConfig) -> Option<f32> {
    (config.env.task == descrl_sim::task::TaskKind::CartPole).then_some(475.0)
}
