//! Periodic evaluation on fixed val/test episode sets: SR, SPL, SNA, DTG, SWS (and NE)
//! as means over the set, and one JSON line per episode in
//! `<run>/eval/<split>-<updates>.jsonl`.
//!
//! Every env of the evaluation plays its own stride of the set (env i: episodes i,
//! i + N, ...), so the mean is over exactly the set's episodes, long ones included.
//!
//! The same sets also score the paper's Random baseline (§4, baselines): uniform over
//! MoveForward / TurnLeft / TurnRight, and Stop once within `success_distance` of
//! the goal (it is told the distance, as in the paper); on VLN, R2R's Random (a
//! random heading, then five forward moves and STOP; the paper's §4.1). VLN adds the
//! oracle success rate (OSR); its val seen split is `train` (new paths in the
//! training scenes).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use descrl_rl::checkpoint;
use descrl_rl::rollout::{act, reset_done};
use descrl_rl::{Agent, RunConfig};
use descrl_sim::episode::{EpisodeSet, EpisodeSetSpec};
use descrl_sim::graph::{Action, NUM_ACTIONS};
use descrl_sim::metrics::AggregateMetrics;
use descrl_sim::rng::SimRng;
use descrl_sim::scene::ScenePool;
use descrl_sim::sound::SoundSplit;
use descrl_sim::split::Split;
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use rand::{Rng, SeedableRng};
use tch::Tensor;

use crate::run_dir::RunDir;

/// Who acts in an evaluation.
#[derive(Clone, Copy)]
pub enum EvalPolicy<'a> {
    /// The agent, greedy or sampling as `eval.greedy` says.
    Agent(&'a Agent),
    /// The paper's Random baseline.
    Random,
}

impl EvalPolicy<'_> {
    pub fn name(&self) -> &'static str {
        match self {
            EvalPolicy::Agent(_) => "agent",
            EvalPolicy::Random => "random",
        }
    }
}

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
                sounds: config.eval.sounds,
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

    /// The clips the episodes of `split` play.
    pub fn sounds(&self, split: Split) -> Option<SoundSplit> {
        self.sets
            .iter()
            .find(|(s, _)| *s == split)
            .map(|(_, set)| set.sounds)
    }

    /// Runs every set with `agent`; returns the means per split.
    pub fn run(
        &self,
        policy: EvalPolicy,
        config: &RunConfig,
        run_dir: &RunDir,
        updates: u64,
    ) -> anyhow::Result<Vec<(Split, AggregateMetrics)>> {
        let mut out = Vec::new();
        for (split, set) in &self.sets {
            let m = run_set(policy, config, set.clone(), run_dir, updates, *split)?;
            let s = split.name();
            for (k, v) in [
                ("sr", m.sr),
                ("spl", m.spl),
                ("sna", m.sna),
                ("dtg", m.dtg),
                ("sws", m.sws),
                ("ne", m.ne),
                ("osr", m.osr),
            ] {
                metrics::gauge!(format!("descrl_eval_{k}"), "split" => s).set(f64::from(v));
            }
            // VLN is read as R2R reports it: NE, SR, SPL and the oracle SR.
            if config.env.task == descrl_sim::task::TaskKind::Vln {
                eprintln!(
                    "eval {s} ({}) after update {updates}: NE {:.2}  SR {:.3}  SPL {:.3}  OSR {:.3}  ({} episodes, {:.1} actions)",
                    policy.name(),
                    m.ne,
                    m.sr,
                    m.spl,
                    m.osr,
                    m.episodes,
                    m.steps
                );
            } else {
                eprintln!(
                    "eval {s} ({}) after update {updates}: SR {:.3}  SPL {:.3}  SNA {:.3}  DTG {:.2}  SWS {:.3}  ({} episodes)",
                    policy.name(),
                    m.sr,
                    m.spl,
                    m.sna,
                    m.dtg,
                    m.sws,
                    m.episodes
                );
            }
            out.push((*split, m));
        }
        Ok(out)
    }
}

fn run_set(
    policy: EvalPolicy,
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
    let mut state: Option<Tensor> = match policy {
        EvalPolicy::Agent(agent) => agent.initial_state(n as i64),
        EvalPolicy::Random => None,
    };
    let mut rng = SimRng::seed_from_u64(descrl_sim::rng::mix_seed(config.run.seed, updates));
    let mut reports = Vec::with_capacity(total);
    let dir = run_dir.root.join("eval");
    std::fs::create_dir_all(&dir)?;
    let file = match policy {
        EvalPolicy::Agent(_) => format!("{}-{updates:08}.jsonl", split.name()),
        EvalPolicy::Random => format!("{}-random.jsonl", split.name()),
    };
    let mut log = std::fs::File::create(dir.join(file))?;
    let success_m = config.env.task_config.success_distance;
    let vln = config.env.task == descrl_sim::task::TaskKind::Vln;
    let mut walks: Vec<Option<RandomWalk>> = vec![None; n];
    while done.iter().zip(&quota).any(|(d, q)| d < q) {
        let actions = match policy {
            EvalPolicy::Agent(agent) => {
                let acted = act(
                    agent,
                    env.obs(),
                    state.as_ref(),
                    config.eval.greedy,
                    &mut rng,
                )?;
                state = acted.hidden;
                acted.actions
            }
            EvalPolicy::Random if vln => (0..n)
                .map(|i| r2r_random_action(&env, i, &mut walks[i], &mut rng))
                .collect::<anyhow::Result<Vec<i64>>>()?,
            EvalPolicy::Random => (0..n)
                .map(|i| random_action(&env, i, success_m, &mut rng))
                .collect::<anyhow::Result<Vec<i64>>>()?,
        };
        let out = env.step(&actions)?;
        let mut ended = vec![false; n];
        for i in 0..n {
            if out.terminated[i] || out.truncated[i] {
                ended[i] = true;
                walks[i] = None;
                if let Some(r) = &out.reports[i] {
                    if done[i] < quota[i] {
                        writeln!(log, "{}", serde_json::to_string(r)?)?;
                        reports.push(r.metrics);
                    }
                }
                done[i] += 1;
            }
        }
        state = state.map(|h| reset_done(&h, &ended));
    }
    Ok(AggregateMetrics::of(&reports))
}

/// Env `i` as a navigation env, which the Random baselines need.
fn random_nav_env(env: &VecEnv, i: usize) -> anyhow::Result<&descrl_sim::env::NavEnv> {
    env.nav_env(i)
        .context("the Random baseline needs a navigation task (not CartPole)")
}

/// Where R2R's Random baseline stands in its episode: turns left to its random
/// heading, forward moves still to make, and the node it was on.
#[derive(Debug, Clone, Copy)]
struct RandomWalk {
    turns: u8,
    forwards: u8,
    tries: u8,
    node: u32,
}

/// Successful forward moves of R2R's Random baseline.
const R2R_RANDOM_FORWARDS: u8 = 5;

/// VLN's Random baseline (R2R, Anderson et al. 2018; the paper's §4.1): turn to a
/// random heading (one of the four), then walk forward until five moves have
/// succeeded (at most twice as many tries, when walls are in the way), then STOP.
fn r2r_random_action(
    env: &VecEnv,
    i: usize,
    walk: &mut Option<RandomWalk>,
    rng: &mut SimRng,
) -> anyhow::Result<i64> {
    let node = random_nav_env(env, i)?.state().node;
    let w = walk.get_or_insert_with(|| RandomWalk {
        turns: rng.random_range(0..4),
        forwards: R2R_RANDOM_FORWARDS,
        tries: 2 * R2R_RANDOM_FORWARDS,
        node,
    });
    if w.turns > 0 {
        w.turns -= 1;
        return Ok(Action::TurnLeft as i64);
    }
    if node != w.node {
        w.forwards = w.forwards.saturating_sub(1);
        w.node = node;
    }
    if w.forwards == 0 || w.tries == 0 {
        return Ok(Action::Stop as i64);
    }
    w.tries -= 1;
    Ok(Action::MoveForward as i64)
}

/// The Random baseline's action for env `i`: Stop within `success_m` (geodesic) of
/// the goal, else uniform over MoveForward, TurnLeft, TurnRight.
fn random_action(env: &VecEnv, i: usize, success_m: f32, rng: &mut SimRng) -> anyhow::Result<i64> {
    let nav = random_nav_env(env, i)?;
    let d = nav.distances();
    let moves = d.moves[nav.state().node as usize];
    if moves != descrl_sim::graph::UNREACHABLE && f32::from(moves) * d.spacing < success_m {
        Ok(Action::Stop as i64)
    } else {
        Ok(rng.random_range(1..NUM_ACTIONS as i64))
    }
}

/// `descrl-learner eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// Run config; with --checkpoint it defaults to the checkpoint's own config.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config field: --set eval.episodes=200 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// A checkpoint directory (ckpt-XXXXXXXX) or a run directory (its newest good
    /// checkpoint).
    #[arg(long, conflicts_with = "random", required_unless_present = "random")]
    pub checkpoint: Option<PathBuf>,
    /// The Random baseline instead of a checkpoint.
    #[arg(long)]
    pub random: bool,
    /// Directory for eval/<split>-*.jsonl.
    #[arg(long)]
    pub out: PathBuf,
}

/// Loads the checkpoint (or takes the Random baseline), evaluates, prints JSON lines.
pub fn command(args: &EvalArgs) -> anyhow::Result<()> {
    let loaded = match &args.checkpoint {
        None => None,
        Some(path) => Some(load_checkpoint(path)?),
    };
    let config = match (&args.config, &loaded) {
        (Some(path), _) => RunConfig::load(path, &args.overrides)
            .with_context(|| format!("config {}", path.display()))?,
        (None, Some(l)) => RunConfig::from_toml_with(&l.state.config, &args.overrides)
            .with_context(|| format!("the config inside {}", l.dir.display()))?,
        (None, None) => anyhow::bail!("--random needs --config"),
    };
    if !config.env.task.is_navigation() {
        anyhow::bail!(
            "eval scores the embedded navigation tasks; {} has no episode sets",
            config.env.task
        );
    }
    let evaluator = Evaluator::new(&config)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let run_dir = RunDir {
        root: args.out.clone(),
    };
    let (agent, updates, source) = match &loaded {
        Some(l) => {
            let mut agent = crate::run_dir::new_agent(&config)?;
            agent
                .load_weights_bytes(l.model_bytes())
                .with_context(|| format!("the weights of {}", l.dir.display()))?;
            (
                Some(agent),
                l.state.counters.updates,
                l.dir.display().to_string(),
            )
        }
        None => (None, 0, "random".to_string()),
    };
    let policy = match &agent {
        Some(a) => EvalPolicy::Agent(a),
        None => EvalPolicy::Random,
    };
    for (split, m) in evaluator.run(policy, &config, &run_dir, updates)? {
        println!(
            "{}",
            serde_json::json!({
                "policy": policy.name(),
                "source": source,
                "updates": updates,
                "split": split.name(),
                "sounds": evaluator.sounds(split).map(SoundSplit::name),
                "episodes": m.episodes,
                "sr": m.sr, "spl": m.spl, "sna": m.sna, "dtg": m.dtg, "sws": m.sws,
                "ne": m.ne, "osr": m.osr,
                "steps": m.steps, "episode_return": m.episode_return,
            })
        );
    }
    Ok(())
}

/// A checkpoint directory, or the newest good one of a run directory.
pub(crate) fn load_checkpoint(path: &Path) -> anyhow::Result<checkpoint::Loaded> {
    if path.join("state.json").exists() {
        return Ok(checkpoint::read(path)?);
    }
    let root = if path.join("checkpoints").is_dir() {
        path.join("checkpoints")
    } else {
        path.to_path_buf()
    };
    let (loaded, refused) = checkpoint::latest(&root);
    for r in &refused {
        eprintln!("descrl-learner: {r}");
    }
    loaded.with_context(|| {
        format!(
            "no readable checkpoint in {} (give a ckpt-XXXXXXXX directory or a run directory)",
            root.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(overrides: &[&str]) -> anyhow::Result<RunConfig> {
        let path = format!("{}/../configs/savnav-tiny.toml", env!("CARGO_MANIFEST_DIR"));
        let mut ov: Vec<String> = vec!["eval.episodes=6".into()];
        ov.extend(overrides.iter().map(|s| s.to_string()));
        Ok(RunConfig::load(Path::new(&path), &ov)?)
    }

    #[test]
    fn eval_sounds_picks_the_heard_or_unheard_clips() {
        let unheard = Evaluator::new(&config(&[]).unwrap()).unwrap();
        assert_eq!(
            unheard.sounds(Split::Val),
            Some(SoundSplit::Unheard),
            "the default"
        );
        let heard = Evaluator::new(&config(&["eval.sounds=\"heard\""]).unwrap()).unwrap();
        assert_eq!(heard.sounds(Split::Val), Some(SoundSplit::Heard));
        for (ev, want) in [(&unheard, SoundSplit::Unheard), (&heard, SoundSplit::Heard)] {
            for e in &ev.sets[0].1.episodes {
                let clip = e.sound.as_ref().expect("a SAVNav sound").clip;
                assert!(want.clips().contains(&clip), "clip {clip} not {want:?}");
            }
        }
        let err = format!("{:#}", config(&["eval.sounds=\"loud\""]).unwrap_err());
        assert!(err.contains("heard") && err.contains("unheard"), "{err}");
    }
}
