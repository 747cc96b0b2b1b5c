//! `descrl-learner experiment report`: the table of an experiment's finished runs,
//! each cell a mean over seeds with its 95 % bootstrap interval, each row's difference
//! from the baseline row, and the learning curves (mean over seeds) as a PNG.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;

use super::run::{score, state, State};
use super::stats::{bootstrap_diff, bootstrap_mean, Interval};
use super::{EvalSpec, Experiment, Job, Target};
use crate::plot;
use descrl_sim::task::TaskKind;
use descrl_viz::curves::{Baseline, Run};

/// `descrl-learner experiment report`.
#[derive(clap::Args)]
pub struct ReportArgs {
    #[command(flatten)]
    pub target: Target,
    /// Also a table of every seed's value of each metric.
    #[arg(long)]
    pub per_seed: bool,
    /// The Markdown file (default: OUT/report.md; also printed).
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// The learning curves' PNG (default: OUT/curves.png).
    #[arg(long)]
    pub curves: Option<PathBuf>,
}

/// A metric of the table: key of the evaluation line, column title, digits.
type Metric = (&'static str, &'static str, usize);

/// The navigation tasks' metrics (the paper's Tables 3 and 4).
const NAV_METRICS: [Metric; 5] = [
    ("sr", "SR", 3),
    ("spl", "SPL", 3),
    ("sna", "SNA", 3),
    ("dtg", "DTG (m)", 2),
    ("sws", "SWS", 3),
];

/// ObjNav's (the paper's Table 1; SWS, success while silent, is SAVNav's alone).
const OBJNAV_METRICS: [Metric; 4] = [
    ("sr", "SR", 3),
    ("spl", "SPL", 3),
    ("sna", "SNA", 3),
    ("dtg", "DTG (m)", 2),
];

/// VLN's, as R2R reports them (SR and SPL first: the per-seed table and the curves
/// read those two).
const VLN_METRICS: [Metric; 4] = [
    ("sr", "SR", 3),
    ("spl", "SPL", 3),
    ("ne", "NE (m)", 2),
    ("osr", "OSR", 3),
];

/// The metrics of `exp`'s task.
fn metrics_of(exp: &Experiment) -> &'static [Metric] {
    match exp.task() {
        Some(TaskKind::Vln) => &VLN_METRICS,
        Some(TaskKind::ObjNav) => &OBJNAV_METRICS,
        _ => &NAV_METRICS,
    }
}

/// One row's results: per finished seed, the metrics' values.
pub struct RowResult {
    pub name: String,
    /// (seed, values in the order of the task's metrics); no seed for a Random row.
    pub seeds: Vec<(Option<u64>, Vec<f64>)>,
    pub planned: usize,
    pub failed: Vec<(Option<u64>, String)>,
    pub dirs: Vec<PathBuf>,
}

impl RowResult {
    fn values(&self, m: usize) -> Vec<f64> {
        self.seeds.iter().map(|(_, v)| v[m]).collect()
    }
}

/// Every evaluation's rows (`Experiment::evals`' order): each run's state and score.
pub fn collect(exp: &Experiment, out: &Path) -> anyhow::Result<Vec<Vec<RowResult>>> {
    let runs: Vec<(Job, State)> = exp
        .jobs(out)
        .into_iter()
        .map(|job| {
            let s = state(exp, &job)?;
            Ok((job, s))
        })
        .collect::<anyhow::Result<_>>()?;
    (0..=exp.extra_evals.len())
        .map(|i| collect_eval(exp, &runs, i))
        .collect()
}

/// The rows of evaluation `i` from every run and its state: a finished run not yet
/// scored by an extra evaluation counts as planned, not finished, in that one's table.
fn collect_eval(
    exp: &Experiment,
    runs: &[(Job, State)],
    i: usize,
) -> anyhow::Result<Vec<RowResult>> {
    let mut rows: Vec<RowResult> = exp
        .rows
        .iter()
        .map(|r| RowResult {
            name: r.name.clone(),
            seeds: Vec::new(),
            planned: 0,
            failed: Vec::new(),
            dirs: Vec::new(),
        })
        .collect();
    let metrics = metrics_of(exp);
    for (job, state) in runs {
        let row = &mut rows[job.row];
        row.planned += 1;
        match state {
            State::Finished => {
                let Some(line) = score(exp, &job.dir, i) else {
                    if i == 0 {
                        anyhow::bail!("{}: a finished run without its score", job.dir.display());
                    }
                    continue;
                };
                let values = metrics
                    .iter()
                    .map(|(k, _, _)| line[*k].as_f64().unwrap_or(f64::NAN))
                    .collect();
                row.seeds.push((job.seed, values));
                row.dirs.push(job.dir.clone());
            }
            State::Failed(reason) => row.failed.push((job.seed, reason.clone())),
            _ => {}
        }
    }
    Ok(rows)
}

fn cell(i: Interval, n: usize, digits: usize) -> String {
    if n == 1 {
        format!("{:.digits$}", i.mean)
    } else {
        format!("{:.digits$} [{:.digits$}, {:.digits$}]", i.mean, i.lo, i.hi)
    }
}

fn runs_cell(r: &RowResult) -> String {
    let mut s = format!("{} of {}", r.seeds.len(), r.planned);
    if !r.failed.is_empty() {
        let _ = write!(s, " ({} failed)", r.failed.len());
    }
    s
}

/// The difference of `row` from `base` for metric `m`: paired over the seeds both
/// have when they share at least two, else unpaired.
fn difference(row: &RowResult, base: &RowResult, m: usize) -> Option<(Interval, bool)> {
    if row.seeds.is_empty() || base.seeds.is_empty() {
        return None;
    }
    let shared: Vec<(f64, f64)> = row
        .seeds
        .iter()
        .filter_map(|(s, v)| {
            let b = base.seeds.iter().find(|(bs, _)| bs == s)?;
            Some((v[m], b.1[m]))
        })
        .collect();
    if shared.len() >= 2 && base.seeds.len() > 1 {
        let (a, b): (Vec<f64>, Vec<f64>) = shared.into_iter().unzip();
        return Some((bootstrap_diff(&a, &b, true), true));
    }
    Some((
        bootstrap_diff(&row.values(m), &base.values(m), false),
        false,
    ))
}

/// The Markdown of the report: a table per evaluation (the table's, then the extra
/// ones), with its difference table and, on request, its per-seed values; then the
/// failed runs.
pub fn markdown(exp: &Experiment, evals: &[Vec<RowResult>], per_seed: bool) -> String {
    let mut md = format!("## {}\n\n", exp.name);
    for (i, (ev, rows)) in exp.evals().zip(evals).enumerate() {
        // A heading when there are several tables, or when the one is named.
        if !exp.extra_evals.is_empty() || !ev.name.is_empty() {
            let gap = if i == 0 { "" } else { "\n" };
            let _ = write!(md, "{gap}### {}\n\n", ev.title());
        }
        md.push_str(&eval_markdown(exp, ev, rows, per_seed));
    }
    let failed: Vec<String> = evals[0]
        .iter()
        .flat_map(|r| {
            r.failed
                .iter()
                .map(move |(s, why)| format!("- {}{}: {why}", r.name, seed_name(*s)))
        })
        .collect();
    if !failed.is_empty() {
        let _ = write!(
            md,
            "\nFailed runs (not averaged in):\n\n{}\n",
            failed.join("\n")
        );
    }
    md
}

/// One evaluation's tables.
fn eval_markdown(exp: &Experiment, ev: &EvalSpec, rows: &[RowResult], per_seed: bool) -> String {
    let sets = if ev.set.is_empty() {
        String::new()
    } else {
        format!(" with `{}`", ev.set.join("`, `"))
    };
    let mut md = format!(
        "{} split, {} episodes (episode set of seed {}){sets}, the same for every run. \
         Each cell: mean over seeds [95 % bootstrap interval].\n\n",
        ev.split, ev.episodes, ev.seed
    );
    let metrics = metrics_of(exp);
    let heads: Vec<&str> = metrics.iter().map(|m| m.1).collect();
    let _ = writeln!(md, "| row | runs | {} |", heads.join(" | "));
    let _ = writeln!(md, "|---|---|{}", "---|".repeat(metrics.len()));
    for r in rows {
        let cells: Vec<String> = (0..metrics.len())
            .map(|m| match r.seeds.len() {
                0 => "–".to_string(),
                n => cell(bootstrap_mean(&r.values(m)), n, metrics[m].2),
            })
            .collect();
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            r.name,
            runs_cell(r),
            cells.join(" | ")
        );
    }
    if let Some(base) = exp
        .baseline
        .as_ref()
        .and_then(|b| rows.iter().find(|r| &r.name == b))
    {
        let _ = writeln!(
            md,
            "\nDifference from {} (mean [95 % bootstrap interval]; paired by seed where both rows have it):\n",
            base.name
        );
        let _ = writeln!(md, "| row | {} | paired |", heads.join(" | "));
        let _ = writeln!(md, "|---|{}---|", "---|".repeat(metrics.len()));
        for r in rows.iter().filter(|r| r.name != base.name) {
            let diffs: Vec<Option<(Interval, bool)>> =
                (0..metrics.len()).map(|m| difference(r, base, m)).collect();
            let cells: Vec<String> = diffs
                .iter()
                .zip(metrics)
                .map(|(d, &(_, _, digits))| match d {
                    Some((i, _)) => format!(
                        "{:+.digits$} [{:+.digits$}, {:+.digits$}]",
                        i.mean, i.lo, i.hi
                    ),
                    None => "–".into(),
                })
                .collect();
            let paired = match diffs[0] {
                Some((_, true)) => "yes",
                Some((_, false)) => "no",
                None => "–",
            };
            let _ = writeln!(md, "| {} | {} | {paired} |", r.name, cells.join(" | "));
        }
    }
    if per_seed {
        md.push_str(&per_seed_table(rows));
    }
    md
}

/// " seed 3", or nothing for the Random row.
fn seed_name(seed: Option<u64>) -> String {
    seed.map(|s| format!(" seed {s}")).unwrap_or_default()
}

fn per_seed_table(rows: &[RowResult]) -> String {
    let mut md =
        String::from("\nPer seed (SR, SPL):\n\n| row | seed | SR | SPL |\n|---|---|---|---|\n");
    for r in rows {
        let seed = |s: &Option<u64>| s.map_or("–".to_string(), |s| s.to_string());
        for (s, v) in &r.seeds {
            let _ = writeln!(
                md,
                "| {} | {} | {:.3} | {:.3} |",
                r.name,
                seed(s),
                v[0],
                v[1]
            );
        }
        for (s, _) in &r.failed {
            let _ = writeln!(md, "| {} | {} | failed | failed |", r.name, seed(s));
        }
    }
    md
}

/// The curves: each trained row's mean over its finished seeds, the Random rows flat.
fn curves(exp: &Experiment, rows: &[RowResult], path: &Path) -> anyhow::Result<bool> {
    let metrics = vec!["sr".to_string(), "spl".to_string()];
    let mut lines = Vec::new();
    let mut flat = Vec::new();
    for (row, r) in exp.rows.iter().zip(rows) {
        if r.seeds.is_empty() {
            continue;
        }
        if row.random {
            flat.push(Baseline {
                label: r.name.clone(),
                values: vec![r.values(0)[0], r.values(1)[0]],
            });
            continue;
        }
        let runs: Vec<Run> = r
            .dirs
            .iter()
            .map(|d| plot::read_curve(r.name.clone(), d, &exp.eval.split, &metrics))
            .collect::<anyhow::Result<_>>()?;
        lines.push(plot::mean_curve(
            format!(
                "{} ({} seed{})",
                r.name,
                runs.len(),
                if runs.len() == 1 { "" } else { "s" }
            ),
            &runs,
        ));
    }
    if lines.is_empty() {
        return Ok(false);
    }
    let args = plot::PlotArgs {
        runs: Vec::new(),
        baselines: Vec::new(),
        split: exp.eval.split.clone(),
        metrics,
        title: format!("{}: mean over seeds", exp.name),
        out: path.to_path_buf(),
    };
    plot::write(&args, lines, flat)?;
    Ok(true)
}

pub fn command(args: &ReportArgs) -> anyhow::Result<()> {
    let (exp, out) = args.target.load()?;
    let evals = collect(&exp, &out)?;
    let md = markdown(&exp, &evals, args.per_seed);
    print!("{md}");
    std::fs::create_dir_all(&out)?;
    let md_path = args
        .markdown
        .clone()
        .unwrap_or_else(|| out.join("report.md"));
    std::fs::write(&md_path, &md).with_context(|| format!("cannot write {}", md_path.display()))?;
    let png = args
        .curves
        .clone()
        .unwrap_or_else(|| out.join("curves.png"));
    if curves(&exp, &evals[0], &png)? {
        eprintln!(
            "experiment: wrote {} and {}",
            md_path.display(),
            png.display()
        );
    } else {
        eprintln!(
            "experiment: wrote {} (no finished trained run to draw)",
            md_path.display()
        );
    }
    Ok(())
}
