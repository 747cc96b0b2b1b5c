//! The synchronous loop: one process steps `actor.num_envs × segments_per_update`
//! envs (as that many actors would), then updates, then steps again — the same
//! rollout and update code as the distributed run, with no overlap of acting and
//! learning. The distributed run's speed is measured against this.

use std::sync::atomic::Ordering;
use std::time::Instant;

use descrl_rl::ppo::PpoError;
use descrl_rl::rollout::Collector;
use serde_json::json;

use crate::run_dir::{self, Start};
use crate::schedule;
use crate::RunArgs;

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    let Start {
        run_dir,
        mut trainer,
        stop,
        deadline,
    } = run_dir::start(args, &config, "learner-sync")?;
    let mut collectors = collectors(&config, &trainer.agent)?;
    let (mut schedule, mut progress) = schedule::reporting(args, &config, &run_dir, &trainer)?;
    let (mut act_s, mut learn_s) = (0.0, 0.0);
    while trainer.counters.env_steps < config.run.total_env_steps
        && !stop.load(Ordering::Relaxed)
        && !deadline.passed()
    {
        let t = Instant::now();
        let version = trainer.counters.policy_version;
        let mut segments = Vec::with_capacity(collectors.len());
        for (i, c) in collectors.iter_mut().enumerate() {
            c.set_oracle_mix(config.oracle_mix(version));
            segments.push(c.collect(&trainer.agent, i as u64 + 1, version)?);
        }
        act_s += t.elapsed().as_secs_f64();
        for s in &segments {
            progress.episodes(&s.episodes);
            progress.lag(0);
        }
        let t = Instant::now();
        let stats = match trainer.update(&segments) {
            Ok(stats) => stats,
            Err(PpoError::Untrainable(why)) => {
                crate::report::refused_batch(&why, segments.len());
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let dt = t.elapsed().as_secs_f64();
        learn_s += dt;
        metrics::histogram!("descrl_update_seconds").record(dt);
        progress.update(
            &trainer,
            &stats,
            json!({"act_s": act_s, "learn_s": learn_s}),
        )?;
        schedule.after_update(&trainer, &run_dir, &mut progress)?;
    }
    schedule.at_end(&trainer, &run_dir, &mut progress)?;
    let summary = progress.summary(
        &trainer,
        &run_dir,
        json!({"mode": "sync", "act_s": act_s, "learn_s": learn_s}),
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    eprintln!("descrl-learner: run directory {}", run_dir.root.display());
    Ok(())
}

/// One collector per actor the config's update takes (`learner.segments_per_update`),
/// each with `actor.num_envs` envs, as that many actors would step them.
pub(crate) fn collectors(
    config: &descrl_rl::RunConfig,
    agent: &descrl_rl::Agent,
) -> anyhow::Result<Vec<Collector>> {
    if config.env.backend == descrl_rl::config::EnvBackend::Remote {
        anyhow::bail!(
            "env.backend = \"remote\": the synchronous loop steps embedded envs only; \
             train remote envs with `descrl-learner train` and actors (deploy/local.sh)"
        );
    }
    (0..config.learner.segments_per_update as u64)
        .map(|i| {
            let env = config.vec_env(i + 1)?;
            let seed = descrl_sim::rng::mix_seed(config.run.seed, 7000 + i);
            Ok(Collector::new(env, config.actor.segment_steps, seed, agent))
        })
        .collect()
}
