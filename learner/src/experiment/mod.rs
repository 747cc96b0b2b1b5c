//! `descrl-learner experiment`: one of the paper's tables as a file. An experiment
//! (TOML) lists the table's rows (a config and its overrides), the seeds, the step
//! budget and the evaluation; `run` trains every row × seed with the real services
//! (`deploy/local.sh`: learner, actors, the teacher when the row trains on
//! descriptions) and scores each final checkpoint on the same episodes; `report`
//! writes the table with 95 % bootstrap intervals over seeds and each row's
//! difference from the baseline row, and the learning curves.
//!
//! ```toml
//! name = "savnav-tiny"
//! seeds = [1, 2, 3, 4, 5]
//! steps = 300000
//! baseline = "SAVi"             # the row the others are compared with
//!
//! [eval]                        # the same episodes for every row and seed
//! name = "Unheard"              # the table's title for it (optional)
//! split = "val"
//! episodes = 500
//! seed = 1
//!
//! [[extra_eval]]                # the same final checkpoints scored again
//! name = "Heard"
//! set = ['eval.sounds="heard"']
//!
//! [[row]]
//! name = "Random"
//! config = "configs/savnav-tiny.toml"
//! random = true                 # scored once, not trained
//!
//! [[row]]
//! name = "SAVi"
//! config = "configs/savnav-tiny.toml"
//! set = ['model.preset_overrides.memory.kind="smt"']
//! steps = 400000                # this row's own budget
//!
//! [[row]]
//! name = "P-DescRL, N_SD 1"
//! config = "configs/pdescrl-tiny.toml"
//! set = ["model.preset_overrides.decoder.shared_layers=1"]
//! pt = true                     # step 1 (PT) for this row's own network first
//!
//! [pretrain]                    # how: one dataset for every PT row, then per row
//! steps = 3000
//!
//! [[row]]
//! name = "SAVi + goal pre-training"
//! config = "configs/pdescrl-tiny.toml"
//! set = ['descrl.variant="none"', "model.preset_overrides.goal_descriptor.enabled=true"]
//! goal_pt = true                # SAVi's category pre-training first (`[goal_pretrain]`)
//!
//! [[row]]
//! name = "P-DescRL, VLM"
//! config = "configs/pdescrl-tiny.toml"
//! teacher = { backend = "vlm", url = "http://127.0.0.1:8080/v1", model = "gemma-3-270m" }
//! ```
//!
//! Each run lives in `OUT/<row>/s<seed>/` (a run directory plus `harness.json`, what
//! made it, and `final/eval.jsonl`, its score; each `[[extra_eval]]` scores into
//! `final-<name>/`). Finished runs are never run again nor touched (an evaluation
//! added to the file later only adds its directory); an interrupted one resumes from
//! its newest checkpoint; a run whose learner failed stays failed (reported, never
//! averaged in) until `--retry-failed` moves it aside. A row with `pt = true` has its
//! step-1 weights made once, in `OUT/<row>/pt/`, from one dataset of the experiment
//! (`OUT/pt-data/`), and every seed of it starts from them. A row with `goal_pt =
//! true` has its goal descriptor's category classifier pre-trained once, in
//! `OUT/<row>/goal-pt/` (`descrl-learner pretrain-goal`, from the row's PT weights
//! when it has them), and its seeds start from that. A row's `teacher` says who
//! labels its windows (default: the shipped ADGenerator).

mod keep;
mod report;
mod run;
mod stats;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use descrl_rl::config::{ModelKind, RunConfig, Variant};
use serde::Deserialize;

/// `descrl-learner experiment`.
#[derive(clap::Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    command: ExperimentCommand,
}

#[derive(clap::Subcommand)]
enum ExperimentCommand {
    /// Train and score every run that has not finished (resuming interrupted ones).
    Run(run::RunArgs),
    /// Write the table (Markdown) and the learning curves (PNG) of the finished runs.
    Report(report::ReportArgs),
    /// Copy the finished runs' records (no checkpoints) to a directory to commit, from
    /// which a copy goes on elsewhere.
    Keep(keep::KeepArgs),
}

/// The experiment file and where its runs live.
#[derive(clap::Args, Clone)]
pub struct Target {
    /// The experiment file (TOML).
    pub file: PathBuf,
    /// Where the runs live (default: runs/experiments/<name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl Target {
    /// The experiment, checked, and its output directory.
    pub fn load(&self) -> anyhow::Result<(Experiment, PathBuf)> {
        let exp = Experiment::load(&self.file)?;
        let out = self
            .out
            .clone()
            .unwrap_or_else(|| Path::new("runs/experiments").join(&exp.name));
        Ok((exp, out))
    }
}

pub fn command(args: &ExperimentArgs) -> anyhow::Result<()> {
    match &args.command {
        ExperimentCommand::Run(a) => run::command(a),
        ExperimentCommand::Report(a) => report::command(a),
        ExperimentCommand::Keep(a) => keep::command(a),
    }
}

/// An experiment file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    /// Seeds of every trained row (a row's `seeds` overrides them).
    pub seeds: Vec<u64>,
    /// Env steps of every trained row (a row's `steps` overrides them).
    pub steps: u64,
    /// The row every other row is compared with (by name).
    #[serde(default)]
    pub baseline: Option<String>,
    #[serde(default)]
    pub eval: EvalSpec,
    /// More evaluations of the same final checkpoints (heard sounds, the test split),
    /// each with a name; the report has a table for each.
    #[serde(default, rename = "extra_eval")]
    pub extra_evals: Vec<EvalSpec>,
    #[serde(rename = "row")]
    pub rows: Vec<Row>,
    /// Step 1 (PT) of the rows with `pt = true`.
    #[serde(default)]
    pub pretrain: PretrainSpec,
    /// SAVi's goal pre-training of the rows with `goal_pt = true`.
    #[serde(default)]
    pub goal_pretrain: GoalPretrainSpec,
}

/// How the rows with `goal_pt = true` get their goal descriptor's category
/// classifier: `descrl-learner pretrain-goal` on the row's own network (SAVi trains
/// it first and freezes it in step 2).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoalPretrainSpec {
    /// Optimiser steps, one fresh segment of train-scene steps each.
    pub steps: u64,
    /// Seed of the episodes and of the classifier's weights.
    pub seed: u64,
}

impl Default for GoalPretrainSpec {
    fn default() -> Self {
        // `descrl-learner pretrain-goal`'s defaults.
        GoalPretrainSpec {
            steps: 300,
            seed: 1,
        }
    }
}

/// Who labels a row's windows when it trains on descriptions (`deploy/local.sh
/// --teacher`): the ADGenerator (default) or a VLM behind an OpenAI-compatible
/// endpoint, which the user serves (e.g. llama-server).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TeacherSpec {
    /// adgen or vlm.
    pub backend: String,
    /// adgen: the ADGenerator checkpoint (default: the shipped models/adgen-tiny).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<PathBuf>,
    /// vlm: the endpoint's base URL (`.../v1`). Not part of a run's spec: where the
    /// server listens does not change what it answers.
    #[serde(default, skip_serializing)]
    pub url: Option<String>,
    /// vlm: the model name the endpoint serves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// vlm: scene-text (default) or images.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input: Option<String>,
    /// More `descrl-teacher serve` arguments (e.g. ["--vlm-concurrency", "2"]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub args: Vec<String>,
}

impl TeacherSpec {
    /// `deploy/local.sh` flags that start this teacher.
    pub fn launcher_args(&self) -> Vec<String> {
        let mut a = vec!["--teacher".to_string(), self.backend.clone()];
        let mut flag = |name: &str, v: &Option<String>| {
            if let Some(v) = v {
                a.extend([name.to_string(), v.clone()]);
            }
        };
        flag(
            "--teacher-checkpoint",
            &self.checkpoint.as_ref().map(|p| p.display().to_string()),
        );
        flag("--vlm-url", &self.url);
        flag("--vlm-model", &self.model);
        flag("--vlm-input", &self.input);
        for arg in &self.args {
            a.extend(["--teacher-arg".to_string(), arg.clone()]);
        }
        a
    }

    fn validate(&self) -> anyhow::Result<()> {
        match self.backend.as_str() {
            "adgen" => {
                if self.url.is_some() || self.model.is_some() || self.input.is_some() {
                    bail!("teacher.backend = \"adgen\" takes no url, model or input (those are the VLM's)");
                }
            }
            "vlm" => {
                if self.url.is_none() || self.model.is_none() {
                    bail!("teacher.backend = \"vlm\" needs url (the endpoint, e.g. \"http://127.0.0.1:8080/v1\") and model");
                }
                if self.checkpoint.is_some() {
                    bail!("teacher.checkpoint is the ADGenerator's; a VLM teacher takes none");
                }
                if let Some(i) = &self.input {
                    if !matches!(i.as_str(), "scene-text" | "images") {
                        bail!("teacher.input = {i:?}: allowed: scene-text, images");
                    }
                }
            }
            b => bail!("teacher.backend = {b:?}: allowed: adgen, vlm"),
        }
        Ok(())
    }
}

/// How the rows with `pt = true` get their step-1 (PT) weights: one dataset for all
/// of them (`descrl-teacher build-dataset` with the shipped ADGenerator: oracle
/// episodes of the train scenes, and a held-out set of the val scenes), then
/// `descrl-learner pretrain` for each row's own network.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainSpec {
    /// The config whose task, sensors and windows the dataset is for (default: the
    /// first PT row's config).
    pub config: Option<PathBuf>,
    /// Its overrides (default: none; not the row's).
    pub set: Vec<String>,
    /// Training samples of the dataset.
    pub samples: usize,
    /// Held-out samples.
    pub val_samples: usize,
    /// Optimiser steps of each row's pretraining.
    pub steps: u64,
    /// Seed of the episodes and of each row's PT weights (one PT per row, shared by
    /// its seeds, as the shipped weights are by every seed of the main job).
    pub seed: u64,
}

impl Default for PretrainSpec {
    fn default() -> Self {
        // scripts/pretrain-tiny.sh's values (the shipped models/pdescrl-tiny-pt).
        PretrainSpec {
            config: None,
            set: Vec::new(),
            samples: 20_000,
            val_samples: 2_000,
            steps: 3_000,
            seed: 1,
        }
    }
}

/// How every final checkpoint is scored: the same episodes for all.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSpec {
    /// What the report calls it ("Unheard", "Test"); required for an extra
    /// evaluation, whose directory it names. Not part of a run's spec: renaming the
    /// table's evaluation does not make its runs another experiment's.
    #[serde(skip_serializing)]
    pub name: String,
    /// val or test (an extra evaluation may also score train: the training scenes,
    /// VLN's val seen).
    pub split: String,
    pub episodes: usize,
    /// The episode set's seed (`run.seed` of the evaluation).
    pub seed: u64,
    /// More overrides for the evaluation (e.g. `eval.greedy=true`).
    pub set: Vec<String>,
}

impl Default for EvalSpec {
    fn default() -> Self {
        EvalSpec {
            name: String::new(),
            split: "val".into(),
            episodes: 500,
            seed: 1,
            set: Vec::new(),
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Row {
    pub name: String,
    pub config: PathBuf,
    /// `--set KEY=VALUE` overrides of the config.
    #[serde(default)]
    pub set: Vec<String>,
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    /// The Random baseline: scored once on the episodes, never trained.
    #[serde(default)]
    pub random: bool,
    /// Step 1 (PT) for this row's network before its seeds train (`[pretrain]`).
    #[serde(default)]
    pub pt: bool,
    /// SAVi's pre-training of the goal descriptor's category classifier before its
    /// seeds train (`[goal_pretrain]`; after PT when the row has both).
    #[serde(default)]
    pub goal_pt: bool,
    /// Who labels its windows (default: the shipped ADGenerator).
    #[serde(default)]
    pub teacher: Option<TeacherSpec>,
}

/// One run: a row's seed (or the Random row's single evaluation).
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    pub row: usize,
    /// None for a Random row.
    pub seed: Option<u64>,
    pub steps: u64,
    pub dir: PathBuf,
}

impl Experiment {
    pub fn load(path: &Path) -> anyhow::Result<Experiment> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read experiment file {}", path.display()))?;
        let exp: Experiment =
            toml::from_str(&text).with_context(|| format!("experiment file {}", path.display()))?;
        exp.validate()
            .with_context(|| format!("experiment file {}", path.display()))?;
        Ok(exp)
    }

    /// The table's task (its first row's): it picks the metrics of the report.
    pub fn task(&self) -> Option<descrl_sim::task::TaskKind> {
        self.rows
            .first()
            .and_then(|r| r.run_config().ok())
            .map(|c| c.env.task)
    }

    /// Names, seeds, budgets, the split and every row's config (loaded with its
    /// overrides), so a mistake is found before hours of training, not after.
    fn validate(&self) -> anyhow::Result<()> {
        if self.rows.is_empty() {
            bail!("no [[row]]: an experiment needs at least one");
        }
        if !matches!(self.eval.split.as_str(), "val" | "test") {
            bail!(
                "eval.split = {:?}: allowed: val, test (held-out scenes)",
                self.eval.split
            );
        }
        if self.eval.episodes == 0 {
            bail!("eval.episodes must be >= 1");
        }
        let mut eval_slugs = vec![slug(&self.eval.name)];
        for ev in &self.extra_evals {
            let s = slug(&ev.name);
            if s.is_empty() {
                bail!("[[extra_eval]] needs a name with a letter or digit (it names its directory, final-<name>)");
            }
            if eval_slugs.contains(&s) {
                bail!(
                    "[[extra_eval]] {:?}: another evaluation has the same name (or directory final-{s})",
                    ev.name
                );
            }
            eval_slugs.push(s);
            if !matches!(ev.split.as_str(), "train" | "val" | "test") {
                bail!(
                    "[[extra_eval]] {:?}: split = {:?}: allowed: train, val, test",
                    ev.name,
                    ev.split
                );
            }
            if ev.episodes == 0 {
                bail!("[[extra_eval]] {:?}: episodes must be >= 1", ev.name);
            }
        }
        let mut slugs = Vec::new();
        for row in &self.rows {
            let slug = slug(&row.name);
            if slug.is_empty() {
                bail!("row name {:?}: needs a letter or digit", row.name);
            }
            if slugs.contains(&slug) {
                bail!(
                    "row {:?}: another row has the same name (or directory {slug})",
                    row.name
                );
            }
            slugs.push(slug);
            let seeds = row.seeds.as_ref().unwrap_or(&self.seeds);
            if !row.random && seeds.is_empty() {
                bail!("row {:?}: no seeds", row.name);
            }
            let mut sorted = seeds.clone();
            sorted.sort_unstable();
            sorted.dedup();
            if sorted.len() != seeds.len() {
                bail!("row {:?}: a seed is listed twice in {seeds:?}", row.name);
            }
            if !row.random && row.steps.unwrap_or(self.steps) == 0 {
                bail!("row {:?}: steps must be >= 1", row.name);
            }
            row.run_config()
                .with_context(|| format!("row {:?}", row.name))?;
            if let Some(t) = &row.teacher {
                t.validate()
                    .with_context(|| format!("row {:?}", row.name))?;
                if !row.needs_teacher()? {
                    bail!(
                        "row {:?}: it has a teacher but trains on no descriptions \
                         (descrl.variant is none or ppo.ce_coef is 0): drop teacher",
                        row.name
                    );
                }
            }
            if row.goal_pt {
                self.validate_goal_pt(row)?;
            }
        }
        self.validate_pretrain()?;
        if let Some(b) = &self.baseline {
            if !self.rows.iter().any(|r| &r.name == b) {
                let names: Vec<&str> = self.rows.iter().map(|r| r.name.as_str()).collect();
                bail!(
                    "baseline = {b:?}: no row of that name; rows: {}",
                    names.join(", ")
                );
            }
        }
        Ok(())
    }

    /// The dataset config of step 1 and its overrides, when a row has `pt = true`.
    pub fn pretrain_config(&self) -> Option<(PathBuf, Vec<String>)> {
        let first = self.rows.iter().find(|r| r.pt)?;
        let config = self.pretrain.config.clone().unwrap_or(first.config.clone());
        Some((config, self.pretrain.set.clone()))
    }

    /// A PT row trains on descriptions, takes no other start weights, and describes
    /// the windows the dataset holds.
    fn validate_pretrain(&self) -> anyhow::Result<()> {
        let Some((config, set)) = self.pretrain_config() else {
            return Ok(());
        };
        let p = &self.pretrain;
        if p.samples == 0 || p.val_samples == 0 || p.steps == 0 {
            bail!("[pretrain]: samples, val_samples and steps must be >= 1");
        }
        let data = RunConfig::load(&config, &set)
            .with_context(|| format!("[pretrain] config {}", config.display()))?;
        for row in self.rows.iter().filter(|r| r.pt) {
            let name = &row.name;
            if row.random {
                bail!("row {name:?}: a Random row has no weights to pretrain (drop pt)");
            }
            if row.sets_init_from() {
                bail!("row {name:?}: pt = true makes its start weights; drop its run.init_from");
            }
            let c = row.run_config()?;
            if c.descrl.variant == Variant::None {
                bail!("row {name:?}: pt = true needs an ADPredictor to pretrain (descrl.variant is none)");
            }
            let (want, got) = (
                (data.env.task, data.descrl.variant, data.descrl.k),
                (c.env.task, c.descrl.variant, c.descrl.k),
            );
            if want != got {
                bail!(
                    "row {name:?}: its (task, descrl.variant, descrl.k) {got:?} is not the PT \
                     dataset's {want:?} ([pretrain] config {}): one dataset serves every PT row",
                    config.display()
                );
            }
        }
        Ok(())
    }

    /// A goal-pretraining row has a goal descriptor with its own audio CNN to train,
    /// and no other start weights.
    fn validate_goal_pt(&self, row: &Row) -> anyhow::Result<()> {
        let name = &row.name;
        if row.random {
            bail!("row {name:?}: a Random row has no goal descriptor to pretrain (drop goal_pt)");
        }
        if row.sets_init_from() {
            bail!("row {name:?}: goal_pt = true makes its start weights; drop its run.init_from");
        }
        let c = row.run_config()?;
        let gd = c.policy_config()?.goal_descriptor;
        if c.model.kind != ModelKind::Policy || !gd.enabled {
            bail!(
                "row {name:?}: goal_pt = true needs the goal descriptor \
                 (model.preset_overrides.goal_descriptor.enabled=true)"
            );
        }
        if gd.share_audio {
            bail!(
                "row {name:?}: goal_pt = true needs the goal descriptor's own audio CNN \
                 (goal_descriptor.share_audio = false)"
            );
        }
        if self.goal_pretrain.steps == 0 {
            bail!("[goal_pretrain]: steps must be >= 1");
        }
        Ok(())
    }

    /// Every evaluation: the table's (`[eval]`) first, then the extra ones.
    pub fn evals(&self) -> impl Iterator<Item = &EvalSpec> {
        std::iter::once(&self.eval).chain(&self.extra_evals)
    }

    /// Every run, row by row, seed by seed.
    pub fn jobs(&self, out: &Path) -> Vec<Job> {
        let mut jobs = Vec::new();
        for (i, row) in self.rows.iter().enumerate() {
            let dir = out.join(slug(&row.name));
            if row.random {
                jobs.push(Job {
                    row: i,
                    seed: None,
                    steps: 0,
                    dir: dir.join("random"),
                });
                continue;
            }
            for &seed in row.seeds.as_ref().unwrap_or(&self.seeds) {
                jobs.push(Job {
                    row: i,
                    seed: Some(seed),
                    steps: row.steps.unwrap_or(self.steps),
                    dir: dir.join(format!("s{seed}")),
                });
            }
        }
        jobs
    }
}

impl Row {
    pub fn run_config(&self) -> anyhow::Result<RunConfig> {
        RunConfig::load(&self.config, &self.set)
            .with_context(|| format!("config {}", self.config.display()))
    }

    /// Whether its overrides set its start weights (`run.init_from`), which PT and the
    /// goal pre-training make themselves.
    fn sets_init_from(&self) -> bool {
        self.set
            .iter()
            .any(|s| s.trim_start().starts_with("run.init_from"))
    }

    /// Whether the row trains on descriptions, and so needs the teacher.
    pub fn needs_teacher(&self) -> anyhow::Result<bool> {
        let c = self.run_config()?;
        Ok(!self.random && c.descrl.variant != Variant::None && c.ppo.ce_coef > 0.0)
    }
}

impl EvalSpec {
    /// The title of its table in the report.
    pub fn title(&self) -> String {
        if self.name.is_empty() {
            format!("{} split", self.split)
        } else {
            self.name.clone()
        }
    }
}

/// Where evaluation `i` of `Experiment::evals` writes a run's score: `final` for the
/// table's, `final-<name>` for an extra one.
pub fn eval_dir(exp: &Experiment, i: usize) -> String {
    match i {
        0 => "final".to_string(),
        i => format!("final-{}", slug(&exp.extra_evals[i - 1].name)),
    }
}

/// A row name as a directory name: lower case, runs of other characters as one '-'.
pub fn slug(name: &str) -> String {
    let mut s = String::new();
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('-') && !s.is_empty() {
            s.push('-');
        }
    }
    s.trim_end_matches('-').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn write_experiment(dir: &Path, body: &str) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let path = dir.join("exp.toml");
        std::fs::write(&path, body).unwrap();
        path
    }

    fn repo_config() -> String {
        // Tests run in the crate directory; the configs live one up.
        format!("{}/../configs/cartpole.toml", env!("CARGO_MANIFEST_DIR"))
    }

    #[test]
    fn rows_become_jobs_with_their_own_seeds_and_budgets() {
        let dir = std::env::temp_dir().join(format!("descrl-exp-jobs-{}", std::process::id()));
        let cfg = repo_config();
        let path = write_experiment(
            &dir,
            &format!(
                "name = \"t\"\nseeds = [1, 2]\nsteps = 1000\nbaseline = \"PPO\"\n\
                 [[row]]\nname = \"Random\"\nconfig = \"{cfg}\"\nrandom = true\n\
                 [[row]]\nname = \"PPO\"\nconfig = \"{cfg}\"\n\
                 [[row]]\nname = \"PPO, lr 1e-3\"\nconfig = \"{cfg}\"\nset = [\"ppo.lr=1e-3\"]\nsteps = 500\nseeds = [3]\n"
            ),
        );
        let exp = Experiment::load(&path).unwrap();
        let jobs = exp.jobs(Path::new("out"));
        let got: Vec<(usize, Option<u64>, u64, String)> = jobs
            .iter()
            .map(|j| (j.row, j.seed, j.steps, j.dir.display().to_string()))
            .collect();
        assert_eq!(
            got,
            vec![
                (0, None, 0, "out/random/random".into()),
                (1, Some(1), 1000, "out/ppo/s1".into()),
                (1, Some(2), 1000, "out/ppo/s2".into()),
                (2, Some(3), 500, "out/ppo-lr-1e-3/s3".into()),
            ]
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn mistakes_are_found_at_load_and_named() {
        let dir = std::env::temp_dir().join(format!("descrl-exp-bad-{}", std::process::id()));
        let cfg = repo_config();
        let cases = [
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\nbaseline = \"X\"\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "no row of that name"),
            (format!("name = \"t\"\nseeds = [1, 1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "listed twice"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n[[row]]\nname = \"a\"\nconfig = \"{cfg}\"\n"), "same name"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nset = [\"ppo.nope=1\"]\n"), "row \"A\""),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[eval]\nsplit = \"train\"\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "allowed: val, test"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[extra_eval]]\nsplit = \"test\"\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "needs a name"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[eval]\nname = \"Heard\"\n[[extra_eval]]\nname = \"heard\"\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "same name"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[extra_eval]]\nname = \"X\"\nsplit = \"dev\"\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n"), "allowed: train, val, test"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\npt = true\n"), "needs an ADPredictor"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nrandom = true\npt = true\n"), "no weights to pretrain"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nset = ['run.init_from=\"x\"']\npt = true\n"), "drop its run.init_from"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\ngoal_pt = true\n"), "needs the goal descriptor"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nteacher = {{ backend = \"x\" }}\n"), "allowed: adgen, vlm"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nteacher = {{ backend = \"vlm\", model = \"m\" }}\n"), "needs url"),
            (format!("name = \"t\"\nseeds = [1]\nsteps = 10\n[[row]]\nname = \"A\"\nconfig = \"{cfg}\"\nteacher = {{ backend = \"adgen\" }}\n"), "trains on no descriptions"),
            ("name = \"t\"\nseeds = [1]\nsteps = 10\n".to_string(), "row"),
        ];
        for (body, want) in cases {
            let path = write_experiment(&dir, &body);
            let err = format!("{:#}", Experiment::load(&path).unwrap_err());
            assert!(err.contains(want), "{want:?} not in {err:?}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_shipped_experiment_files_load() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let dir = std::env::temp_dir().join(format!("descrl-exp-shipped-{}", std::process::id()));
        // Their configs are named from the repository root.
        let load = |path: &Path| {
            let text = std::fs::read_to_string(path).unwrap().replace(
                "config = \"configs/",
                &format!("config = \"{}/configs/", root.display()),
            );
            Experiment::load(&write_experiment(&dir, &text))
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()))
        };
        let mut seen = 0;
        for entry in std::fs::read_dir(root.join("experiments")).unwrap() {
            // experiments/results/ holds kept runs (`experiment keep`), not files.
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            assert!(!load(&path).jobs(Path::new("out")).is_empty());
            seen += 1;
        }
        assert!(seen >= 8, "{seen} experiment files");
        let table4 = load(&root.join("experiments/table4-savnav-tiny.toml"));
        assert_eq!(
            table4.rows.len(),
            11,
            "Random, SAVi, 6 auxiliary tasks, 3 DescRL"
        );
        let table5 = load(&root.join("experiments/table5-savnav-tiny.toml"));
        let vlm = table5.rows.last().unwrap();
        let args = vlm.teacher.as_ref().expect("a VLM row").launcher_args();
        assert_eq!(args[..2], ["--teacher", "vlm"]);
        assert!(args.contains(&"--vlm-url".to_string()), "{args:?}");
        let table3 = load(&root.join("experiments/table3-savnav-tiny.toml"));
        let titles: Vec<String> = table3.evals().map(EvalSpec::title).collect();
        assert_eq!(titles, ["Unheard", "Heard"]);
        assert_eq!(eval_dir(&table3, 1), "final-heard");
        let table1 = load(&root.join("experiments/table1-objnav-tiny.toml"));
        assert_eq!(table1.task(), Some(descrl_sim::task::TaskKind::ObjNav));
        assert_eq!(table1.rows.iter().filter(|r| r.pt).count(), 2);
        let vln = load(&root.join("experiments/vln-tiny.toml"));
        let splits: Vec<&str> = vln.evals().map(|e| e.split.as_str()).collect();
        assert_eq!(splits, ["val", "train", "test"]);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn row_names_make_plain_directory_names() {
        assert_eq!(slug("P-DescRL + PT"), "p-descrl-pt");
        assert_eq!(slug("SAVi (stage 1)"), "savi-stage-1");
        assert_eq!(slug("  w/ N_SD = 2 "), "w-n-sd-2");
    }
}
