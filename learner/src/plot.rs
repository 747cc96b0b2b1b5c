//! `descrl-learner plot`: learning curves as a PNG. One panel per evaluation metric
//! (val SR and SPL by default) against env steps, one line per run read from its
//! `metrics.jsonl`, and flat dashed lines for baselines scored by `descrl-learner
//! eval` (e.g. the Random baseline). `return` is the training episodes' mean return
//! (the last 20 episodes, every update once 20 have ended), for tasks without
//! episode sets (CartPole, an external simulator); its baselines are JSON lines with
//! `"split": "train"` and a `return`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use descrl_viz::curves::{Baseline, Figure, Panel, Run};

/// `descrl-learner plot`.
#[derive(clap::Args)]
pub struct PlotArgs {
    /// A run to draw: LABEL=RUN_DIR (repeatable).
    #[arg(long = "run", value_name = "LABEL=RUN_DIR", required = true)]
    pub runs: Vec<String>,
    /// A flat baseline: LABEL=FILE, FILE holding the JSON lines `descrl-learner eval`
    /// prints (repeatable).
    #[arg(long = "baseline", value_name = "LABEL=FILE")]
    pub baselines: Vec<String>,
    /// The evaluation split to draw.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Metrics, one panel each (keys of the evaluation: sr, spl, sna, dtg, sws; or
    /// return, the training episodes' mean return, with `--split train`).
    #[arg(long, value_delimiter = ',', default_value = "sr,spl")]
    pub metrics: Vec<String>,
    /// Title above the panels.
    #[arg(long, default_value = "")]
    pub title: String,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// (key, panel name, on a 0–1 scale).
const METRICS: [(&str, &str, bool); 6] = [
    ("sr", "success rate (SR)", true),
    ("spl", "SPL", true),
    ("sna", "SNA", true),
    ("dtg", "distance to goal (m)", false),
    ("sws", "SWS", true),
    ("return", "mean return (last 20 episodes)", false),
];

/// The training metric (a top-level key of every update's line) behind `return`.
const TRAIN_RETURN: &str = "mean_return_20";

/// The mean of several runs' curves, evaluation by evaluation (as far as the shortest
/// goes; the runs evaluate at the same update counts).
pub(crate) fn mean_curve(label: String, runs: &[Run]) -> Run {
    let metrics = runs.first().map_or(0, |r| r.points.len());
    let points = (0..metrics)
        .map(|k| {
            let n = runs.iter().map(|r| r.points[k].len()).min().unwrap_or(0);
            (0..n)
                .map(|i| {
                    let y = runs.iter().map(|r| r.points[k][i][1]).sum::<f64>();
                    [runs[0].points[k][i][0], y / runs.len() as f64]
                })
                .collect()
        })
        .collect();
    Run { label, points }
}

fn split_label(arg: &str, what: &str) -> anyhow::Result<(String, PathBuf)> {
    // The last '=' splits: labels may hold one ("M=1"), paths rarely do.
    match arg.rsplit_once('=') {
        Some((l, p)) if !l.is_empty() && !p.is_empty() => Ok((l.to_string(), PathBuf::from(p))),
        _ => bail!("--{what} {arg:?}: expected LABEL=PATH"),
    }
}

pub(crate) fn read_curve(
    label: String,
    dir: &Path,
    split: &str,
    metrics: &[String],
) -> anyhow::Result<Run> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut points = vec![Vec::new(); metrics.len()];
    for (n, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), n + 1))?;
        let steps = v["env_steps"].as_f64().unwrap_or(0.0);
        let ev = v.get("eval").and_then(|e| e.get(split));
        for (k, m) in metrics.iter().enumerate() {
            let y = if m == "return" {
                // A mean over fewer than its 20 episodes is one lucky episode.
                let episodes = v["episodes"].as_u64().unwrap_or(0);
                v.get(TRAIN_RETURN).filter(|_| episodes >= 20)
            } else {
                ev.and_then(|ev| ev.get(m))
            };
            if let Some(y) = y.and_then(|y| y.as_f64()) {
                points[k].push([steps, y]);
            }
        }
    }
    if points.iter().all(|p| p.is_empty()) {
        bail!(
            "{}: no `{split}` evaluation lines nor training returns (is eval.every > 0, and {split} in eval.splits?)",
            path.display()
        );
    }
    Ok(Run { label, points })
}

fn read_baseline(file: &Path, split: &str, metrics: &[String]) -> anyhow::Result<Vec<f64>> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    for line in text.lines().filter(|l| l.trim_start().starts_with('{')) {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}: not JSON: {line}", file.display()))?;
        if v["split"].as_str() == Some(split) {
            return metrics
                .iter()
                .map(|m| {
                    v[m.as_str()]
                        .as_f64()
                        .with_context(|| format!("{}: no `{m}`", file.display()))
                })
                .collect();
        }
    }
    bail!("{}: no line for split `{split}`", file.display())
}

/// Reads the runs and baselines and writes the PNG.
pub fn command(args: &PlotArgs) -> anyhow::Result<()> {
    for m in &args.metrics {
        if !METRICS.iter().any(|(k, _, _)| k == m) {
            bail!("--metrics: unknown `{m}`; allowed: sr, spl, sna, dtg, sws, return");
        }
    }
    let mut curves = Vec::new();
    for r in &args.runs {
        let (label, dir) = split_label(r, "run")?;
        curves.push(read_curve(label, &dir, &args.split, &args.metrics)?);
    }
    let mut baselines = Vec::new();
    for b in &args.baselines {
        let (label, file) = split_label(b, "baseline")?;
        let values = read_baseline(&file, &args.split, &args.metrics)?;
        baselines.push(Baseline { label, values });
    }
    write(args, curves, baselines)?;
    eprintln!("descrl-learner: wrote {}", args.out.display());
    Ok(())
}

/// Draws `runs` and `baselines`, a panel per metric of `args`, with
/// `descrl_viz::curves` (plotters), and writes the PNG to `args.out`.
pub(crate) fn write(
    args: &PlotArgs,
    runs: Vec<Run>,
    baselines: Vec<Baseline>,
) -> anyhow::Result<()> {
    let panels = args
        .metrics
        .iter()
        .enumerate()
        .map(|(k, metric)| {
            let &(_, name, unit) = METRICS
                .iter()
                .find(|(m, _, _)| m == metric)
                .expect("checked");
            let top = runs
                .iter()
                .flat_map(|c| c.points[k].iter().map(|p| p[1]))
                .chain(baselines.iter().map(|b| b.values[k]))
                .fold(f64::MIN, f64::max);
            let y_max = if unit {
                1.0
            } else if metric == "return" {
                // Returns may be of any scale (CartPole 500, MiniWorld ≤ 1): fit them.
                if top > 0.0 {
                    top * 1.1
                } else {
                    1.0
                }
            } else {
                (top.max(1.0) * 1.1).ceil()
            };
            let what = if metric == "return" {
                "training"
            } else {
                args.split.as_str()
            };
            Panel {
                title: format!("{what} {name}"),
                y_max,
            }
        })
        .collect();
    let figure = Figure {
        title: args.title.clone(),
        panels,
        runs,
        baselines,
    };
    let img = descrl_viz::curves::draw(&figure)?;
    descrl_viz::canvas::save_png(&img, &args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_read_training_returns_once_20_episodes_ended_and_evaluations_by_split() {
        let dir = std::env::temp_dir().join(format!("descrl-plot-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let lines = [
            r#"{"env_steps": 100, "episodes": 3, "mean_return_20": 0.9}"#,
            r#"{"env_steps": 200, "episodes": 20, "mean_return_20": 0.2}"#,
            r#"{"env_steps": 300, "episodes": 41, "mean_return_20": 0.5, "eval": {"val": {"sr": 0.4}}}"#,
        ];
        std::fs::write(dir.join("metrics.jsonl"), lines.join("\n")).unwrap();
        let metrics = ["return".to_string(), "sr".to_string()];
        let run = read_curve("r".into(), &dir, "val", &metrics).unwrap();
        assert_eq!(run.points[0], [[200.0, 0.2], [300.0, 0.5]]);
        assert_eq!(run.points[1], [[300.0, 0.4]]);
        // A split no line has, and no returns asked for: nothing to draw, said so.
        let e = read_curve("r".into(), &dir, "test", &["sr".to_string()]).unwrap_err();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(e.to_string().contains("no `test` evaluation lines"), "{e}");
    }
}
