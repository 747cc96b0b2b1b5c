//! `descrl-learner describe`: the trained agent plays episodes and says, at every
//! step, what its ADPredictor predicts it is doing (paper §4.5, failure analysis).
//!
//! Per episode it writes one JSON line (`episodes.jsonl`: the report with its
//! metrics, and per step the pose, the action and the description) and a top-down
//! map (`episode-NNN.png`) with the path and the descriptions under it, one line per
//! step where the description changed.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use descrl_model::decoding::DecodeStrategy;
use descrl_rl::rollout::{act_with_forward, reset_done};
use descrl_rl::RunConfig;
use descrl_sim::env::EpisodeReport;
use descrl_sim::episode::{Episode, EpisodeSet, EpisodeSetSpec};
use descrl_sim::graph::Action;
use descrl_sim::rng::SimRng;
use descrl_sim::scene::{Scene, ScenePool};
use descrl_sim::speaker::detokenize;
use descrl_sim::split::Split;
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use descrl_viz::map::{render_map, MapOverlay, MapStyle};
use rand::SeedableRng;

/// How descriptions are decoded.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Decoding {
    Greedy,
    /// Top-k sampling (--top-k) at --temperature.
    TopK,
    /// Nucleus sampling (--top-p) at --temperature, within --top-k when given.
    TopP,
}

/// `descrl-learner describe`.
#[derive(clap::Args)]
pub struct DescribeArgs {
    /// A checkpoint directory (ckpt-XXXXXXXX) or a run directory (its newest good
    /// checkpoint); its network must have an ADPredictor (a VLN agent without one
    /// still plays: its maps show the instruction and the path).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Episodes to play.
    #[arg(long, default_value_t = 5)]
    pub episodes: usize,
    /// Split the episodes come from: val or test.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Where episodes.jsonl and the maps go.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Decoding::Greedy)]
    pub decoding: Decoding,
    #[arg(long, default_value_t = 10)]
    pub top_k: i64,
    #[arg(long, default_value_t = 0.95)]
    pub top_p: f64,
    /// Sampling temperature τ (> 0; the paper's SAVNav analysis: 2.0).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f64,
    /// Pick the most likely action (default: sample, as in training).
    #[arg(long)]
    pub greedy_actions: bool,
    /// Seed of the episode set and of the sampling.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Override a field of the checkpoint's config (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl DescribeArgs {
    fn strategy(&self) -> anyhow::Result<DecodeStrategy> {
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            anyhow::bail!("--temperature must be > 0, got {}", self.temperature);
        }
        Ok(match self.decoding {
            Decoding::Greedy => DecodeStrategy::Greedy,
            Decoding::TopK => {
                if self.top_k < 1 {
                    anyhow::bail!("--top-k must be >= 1, got {}", self.top_k);
                }
                DecodeStrategy::Sample {
                    top_k: Some(self.top_k),
                    top_p: None,
                    temperature: self.temperature,
                }
            }
            Decoding::TopP => {
                if !(self.top_p > 0.0 && self.top_p <= 1.0) {
                    anyhow::bail!("--top-p must lie in (0, 1], got {}", self.top_p);
                }
                DecodeStrategy::Sample {
                    top_k: Some(self.top_k).filter(|&k| k > 0),
                    top_p: Some(self.top_p),
                    temperature: self.temperature,
                }
            }
        })
    }
}

/// One step as the episode log keeps it.
#[derive(serde::Serialize)]
struct Step {
    t: usize,
    node: u32,
    heading: u8,
    action: &'static str,
    description: String,
}

/// Plays `--episodes` val/test episodes with the checkpoint's policy and writes each
/// with its ADPredictor's descriptions: a line in `episodes.jsonl`, a captioned map.
pub fn command(args: &DescribeArgs) -> anyhow::Result<()> {
    let strategy = args.strategy()?;
    let split = Split::from_name(&args.split)
        .map_err(|e| anyhow::anyhow!("--split {}: {e} (allowed: val, test)", args.split))?;
    if args.episodes == 0 {
        anyhow::bail!("--episodes must be >= 1");
    }
    let (config, agent) = describer(args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut env = episode_env(&config, split, args)?;
    let mut rng = SimRng::seed_from_u64(args.seed);
    tch::manual_seed(args.seed as i64);
    let mut state = agent.initial_state(1);
    let log_path = args.out.join("episodes.jsonl");
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let mut steps: Vec<Step> = Vec::new();
    let mut played = 0;
    while played < args.episodes {
        let nav = env.nav_env(0).context("a navigation env")?;
        let (scene, episode, pose) = (nav.scene().clone(), nav.episode().clone(), nav.state());
        let (acted, fwd) = act_with_forward(
            &agent,
            env.obs(),
            state.as_ref(),
            args.greedy_actions,
            &mut rng,
        )?;
        let words = agent
            .describe(&fwd, &strategy)?
            .and_then(|mut d| d.pop())
            .unwrap_or_default();
        let action = Action::from_index(acted.actions[0], "navigation")?;
        steps.push(Step {
            t: steps.len(),
            node: pose.node,
            heading: pose.heading,
            action: action.name(),
            description: detokenize(&words),
        });
        state = acted.hidden;
        let out = env.step(&acted.actions)?;
        if !(out.terminated[0] || out.truncated[0]) {
            continue;
        }
        state = state.map(|h| reset_done(&h, &[true]));
        let report = out.reports[0]
            .clone()
            .context("a finished episode's report")?;
        let played_episode = Played {
            index: played,
            scene: &scene,
            episode: &episode,
            report,
            steps: &steps,
        };
        played_episode.write(&args.out, &mut log)?;
        steps.clear();
        played += 1;
    }
    println!("episode log: {}", log_path.display());
    Ok(())
}

/// The run config inside the checkpoint (with `--set`) and its agent, which must be
/// a navigation policy with an ADPredictor.
fn describer(args: &DescribeArgs) -> anyhow::Result<(RunConfig, descrl_rl::Agent)> {
    let loaded = crate::eval::load_checkpoint(&args.checkpoint)?;
    let config = RunConfig::from_toml_with(&loaded.state.config, &args.overrides)
        .with_context(|| format!("the config inside {}", loaded.dir.display()))?;
    if !config.env.task.is_navigation() {
        anyhow::bail!("describe plays navigation episodes; this run's task has none");
    }
    let mut agent = crate::run_dir::new_agent(&config)?;
    agent
        .load_weights_bytes(loaded.model_bytes())
        .with_context(|| format!("the weights of {}", loaded.dir.display()))?;
    // A VLN agent without one still plays, and its maps show the instruction.
    if agent.ad_dims().is_none() && config.env.task != descrl_sim::task::TaskKind::Vln {
        anyhow::bail!(
            "the checkpoint's network has no ADPredictor (model.preset_overrides.ad_predictor.enabled = false): nothing to describe with"
        );
    }
    Ok((config, agent))
}

/// One env over the split's episode set drawn from `--seed`.
fn episode_env(config: &RunConfig, split: Split, args: &DescribeArgs) -> anyhow::Result<VecEnv> {
    let pool = ScenePool::new(config.house()?)?;
    let set = Arc::new(EpisodeSet::build(
        &pool,
        &config.env.task_config,
        &EpisodeSetSpec {
            task: config.env.task,
            split,
            sounds: None,
            num_scenes: config.eval.num_scenes,
            num_episodes: args.episodes,
            seed: args.seed,
        },
    )?);
    Ok(VecEnv::from_set(
        VecEnvConfig {
            task: config.env.task,
            num_envs: 1,
            threads: 1,
            seed: args.seed,
            split,
            num_scenes: config.eval.num_scenes,
            auto_reset: true,
            sounds: None,
            obs: config.env.obs.clone(),
        },
        set,
    )?)
}

/// A finished episode with the description of every step.
struct Played<'a> {
    index: usize,
    scene: &'a Scene,
    episode: &'a Episode,
    report: EpisodeReport,
    steps: &'a [Step],
}

impl Played<'_> {
    /// The caption: the metrics, then each step where the description changed. VLN:
    /// the instruction first, and R2R's metrics.
    fn caption(&self) -> Vec<String> {
        let m = &self.report.metrics;
        let described = self.steps.iter().any(|s| !s.description.is_empty());
        let mut caption = Vec::new();
        if let Some(instruction) = &self.episode.instruction {
            caption.push(format!(
                "NE {:.1} m  SR {:.0}  SPL {:.2}  OSR {:.0}  steps {}  -  the instruction:",
                m.ne, m.success, m.spl, m.oracle_success, m.steps
            ));
            // One line: the map wraps it to its width.
            caption.push(instruction.clone());
            if described {
                caption.push("the ADPredictor at each step where its description changed:".into());
            }
        } else {
            caption.push(format!(
                "SR {:.0}  SPL {:.2}  SNA {:.2}  DTG {:.1} m  steps {}  -  the ADPredictor at each step where its description changed:",
                m.success, m.spl, m.sna, m.dtg, m.steps
            ));
        }
        if !described {
            return caption;
        }
        let mut last = String::new();
        for s in self.steps {
            if s.description != last {
                caption.push(format!(
                    "t={:<3} {:<12} \"{}\"",
                    s.t, s.action, s.description
                ));
                last = s.description.clone();
            }
        }
        caption
    }

    /// The map (`episode-NNN.png` in `out`), the log line, and the lines on stdout.
    fn write(mut self, out: &Path, log: &mut std::fs::File) -> anyhow::Result<()> {
        let played = self.index;
        self.report.descriptions = self
            .steps
            .iter()
            .map(|s| (s.t as u32, s.description.clone()))
            .collect();
        let caption = self.caption();
        let (scene, episode, report) = (self.scene, self.episode, &self.report);
        let m = &report.metrics;
        let outcome = if m.success > 0.5 {
            "success"
        } else {
            "failure"
        };
        let goal = episode
            .goal_category
            .map(|c| c.words())
            .unwrap_or_else(|| "goal".into());
        let task = if episode.instruction.is_some() {
            "follow the instruction".to_string()
        } else {
            format!("find the {goal}")
        };
        let overlay = MapOverlay {
            title: format!(
                "episode {played} - scene {} - {task} - {outcome}",
                scene.seed
            ),
            start: Some(episode.start),
            path: report.path.clone(),
            goal_view_points: episode.goal_nodes.clone(),
            goal_objects: episode.goal_objects.clone(),
            distractor_objects: Vec::new(),
            caption,
        };
        let png = out.join(format!("episode-{played:03}.png"));
        render_map(scene, &overlay, &MapStyle::default()).write_png(&png)?;
        writeln!(
            log,
            "{}",
            serde_json::json!({
                "episode": played,
                "scene": scene.seed,
                "goal": goal,
                "report": report,
                "steps": self.steps,
                "map": png.file_name().map(|f| f.to_string_lossy().to_string()),
            })
        )?;
        println!(
            "episode {played}: {outcome} in {} steps (SPL {:.2}), map {}",
            self.steps.len(),
            m.spl,
            png.display()
        );
        for line in &overlay.caption[1..] {
            println!("  {line}");
        }
        Ok(())
    }
}
