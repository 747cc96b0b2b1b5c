//! Periodic evaluation on fixed val/test episode sets: SR, SPL, SNA, DTG, SWS (and NE)
//! as means over the set, and one JSON line per episode in
//! `<run>/eval/<split>-<updates>.jsonl`.
//!
//! Every env of the evaluation plays its own stride of the set (env i: episodes i,
//! i + N, ...), so the mean is over exactly the set's episodes, long ones included.

use std::io::Write;
use std::sync::Arc;

use descrl_rl::rollout::{act, reset_done};
use descrl_rl::{Agent, RunConfig};
use descrl_sim::episode::{EpisodeSet, EpisodeSetSpec};
use descrl_sim::metrics::AggregateMetrics;
use descrl_sim::rng::SimRng;
use descrl_sim::scene::ScenePool;
use descrl_sim::split::Split;
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use rand::SeedableRng;
use tch::Tensor;

use crate::progress::RunDir;

/// The episode sets of a run, built once.
pub struct Evaluator {
    sets: Vec<(Split, Arc<EpisodeSet>)>,
}

impl Evaluator {
    pub fn new(config: &RunConfig) -> anyhow::Result<Evaluator> {
        let pool = ScenePool::new(config.house()?)?;
        let mut sets = Vec::new();
        for &split in &config.eval.splits {
            let spec = EpisodeSetSpec {
                task: config.env.task,
                split,
                sounds: None,
                num_scenes: config.eval.num_scenes,
                num_episodes: config.eval.episodes,
                seed: config.run.seed,
            };
            sets.push((
                split,
                Arc::new(EpisodeSet::build(&pool, &config.env.task_config, &spec)?),
            ));
        }
        Ok(Evaluator { sets })
    }

    /// Runs every set with `agent`; returns the means per split.
    pub fn run(
        &self,
        agent: &Agent,
        config: &RunConfig,
        run_dir: &RunDir,
        updates: u64,
    ) -> anyhow::Result<Vec<(Split, AggregateMetrics)>> {
        let mut out = Vec::new();
        for (split, set) in &self.sets {
            let m = run_set(agent, config, set.clone(), run_dir, updates, *split)?;
            let s = split.name();
            for (k, v) in [
                ("sr", m.sr),
                ("spl", m.spl),
                ("sna", m.sna),
                ("dtg", m.dtg),
                ("sws", m.sws),
            ] {
                metrics::gauge!(format!("descrl_eval_{k}"), "split" => s).set(f64::from(v));
            }
            eprintln!(
                "eval {s} after update {updates}: SR {:.3}  SPL {:.3}  SNA {:.3}  DTG {:.2}  SWS {:.3}  ({} episodes)",
                m.sr, m.spl, m.sna, m.dtg, m.sws, m.episodes
            );
            out.push((*split, m));
        }
        Ok(out)
    }
}

fn run_set(
    agent: &Agent,
    config: &RunConfig,
    set: Arc<EpisodeSet>,
    run_dir: &RunDir,
    updates: u64,
    split: Split,
) -> anyhow::Result<AggregateMetrics> {
    let total = set.episodes.len();
    let n = config.eval.num_envs.min(total).max(1);
    let env_config = VecEnvConfig {
        task: config.env.task,
        num_envs: n,
        threads: 1,
        seed: config.run.seed,
        split,
        num_scenes: config.eval.num_scenes,
        auto_reset: true,
        sounds: None,
        obs: config.env.obs.clone(),
    };
    let mut env = VecEnv::from_set(env_config, set)?;
    let quota: Vec<usize> = (0..n).map(|i| (total - i).div_ceil(n)).collect();
    let mut done = vec![0usize; n];
    let mut state: Option<Tensor> = agent.initial_state(n as i64);
    let mut rng = SimRng::seed_from_u64(descrl_sim::rng::mix_seed(config.run.seed, updates));
    let mut reports = Vec::with_capacity(total);
    let dir = run_dir.root.join("eval");
    std::fs::create_dir_all(&dir)?;
    let mut log = std::fs::File::create(dir.join(format!("{}-{updates:08}.jsonl", split.name())))?;
    while done.iter().zip(&quota).any(|(d, q)| d < q) {
        let acted = act(
            agent,
            env.obs(),
            state.as_ref(),
            config.eval.greedy,
            &mut rng,
        )?;
        let out = env.step(&acted.actions)?;
        let mut ended = vec![false; n];
        for i in 0..n {
            if out.terminated[i] || out.truncated[i] {
                ended[i] = true;
                if let Some(r) = &out.reports[i] {
                    if done[i] < quota[i] {
                        writeln!(log, "{}", serde_json::to_string(r)?)?;
                        reports.push(r.metrics);
                    }
                }
                done[i] += 1;
            }
        }
        state = acted.hidden.map(|h| reset_done(&h, &ended));
    }
    Ok(AggregateMetrics::of(&reports))
}
