//! When a training run checkpoints and evaluates: every `learner.checkpoint_every` and
//! `eval.every` updates, and once more at the end unless the last update already did.

use descrl_rl::ppo::Trainer;
use descrl_rl::RunConfig;

use crate::eval::{EvalPolicy, Evaluator};
use crate::report::{return_target, Progress};
use crate::run_dir::{checkpoint, RunDir};

/// The run's evaluator (when `eval.every` > 0) and what the last in-loop call did.
pub struct Schedule {
    evaluator: Option<Evaluator>,
    /// Update count of the last in-loop [`Schedule::after_update`].
    done_at: Option<u64>,
}

/// The schedule and the progress reporter of a run, its counts starting from where
/// `trainer` is.
pub fn reporting(
    args: &crate::RunArgs,
    config: &RunConfig,
    run_dir: &RunDir,
    trainer: &Trainer,
) -> anyhow::Result<(Schedule, Progress)> {
    let evaluator = match config.eval.every {
        0 => None,
        _ => Some(Evaluator::new(config)?),
    };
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
    Ok((
        Schedule {
            evaluator,
            done_at: None,
        },
        progress,
    ))
}

/// Whether the update count `updates` is a multiple of `every` (0: never).
fn due(every: u64, updates: u64) -> bool {
    every > 0 && updates.is_multiple_of(every)
}

impl Schedule {
    /// After an update: a checkpoint every `learner.checkpoint_every` updates and the
    /// evaluation every `eval.every`.
    pub fn after_update(
        &mut self,
        trainer: &Trainer,
        run_dir: &RunDir,
        progress: &mut Progress,
    ) -> anyhow::Result<()> {
        let updates = trainer.counters.updates;
        let ckpt_due = due(trainer.config.learner.checkpoint_every, updates);
        let eval_due = due(trainer.config.eval.every, updates);
        self.done_at = Some(updates);
        if ckpt_due {
            checkpoint(trainer, run_dir)?;
        }
        if eval_due {
            self.evaluate(trainer, run_dir, progress)?;
        }
        if ckpt_due || eval_due {
            // What the evaluation's envs and the last 50 updates' peaks left free goes
            // back (freed memory otherwise stays: `keep_freed_tensor_memory`).
            descrl_model::device::release_freed_memory();
        }
        Ok(())
    }

    /// At the end of the run: the checkpoint and the evaluation, unless the call after
    /// the same update already wrote them.
    pub fn at_end(
        &mut self,
        trainer: &Trainer,
        run_dir: &RunDir,
        progress: &mut Progress,
    ) -> anyhow::Result<()> {
        let updates = trainer.counters.updates;
        let done_here = self.done_at == Some(updates);
        if !(done_here && due(trainer.config.learner.checkpoint_every, updates)) {
            checkpoint(trainer, run_dir)?;
        }
        if !(done_here && due(trainer.config.eval.every, updates)) {
            self.evaluate(trainer, run_dir, progress)?;
        }
        Ok(())
    }

    /// Runs the evaluation (when the run has one) and appends its line.
    fn evaluate(
        &self,
        trainer: &Trainer,
        run_dir: &RunDir,
        progress: &mut Progress,
    ) -> anyhow::Result<()> {
        let Some(ev) = &self.evaluator else {
            return Ok(());
        };
        let results = ev.run(
            EvalPolicy::Agent(&trainer.agent),
            &trainer.config,
            run_dir,
            trainer.counters.updates,
        )?;
        progress.eval_line(trainer, &results)
    }
}
