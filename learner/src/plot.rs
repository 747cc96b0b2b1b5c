//! `descrl-learner plot`: learning curves as a PNG. One panel per evaluation metric
//! (val SR and SPL by default) against env steps, one line per run read from its
//! `metrics.jsonl`, and flat dashed lines for baselines scored by `descrl-learner
//! eval` (e.g. the Random baseline).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use descrl_sim::image::{Rgb, RgbImage};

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
    /// Metrics, one panel each (keys of the evaluation: sr, spl, sna, dtg, sws).
    #[arg(long, value_delimiter = ',', default_value = "sr,spl")]
    pub metrics: Vec<String>,
    /// Title above the panels.
    #[arg(long, default_value = "")]
    pub title: String,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

const METRICS: [(&str, &str, bool); 5] = [
    ("sr", "success rate (SR)", true),
    ("spl", "SPL", true),
    ("sna", "SNA", true),
    ("dtg", "distance to goal (m)", false),
    ("sws", "SWS", true),
];

/// Matplotlib's tab10 less its grey (kept for baselines): nine runs before a colour
/// repeats.
const PALETTE: [Rgb; 9] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
    [255, 127, 14],
    [23, 190, 207],
    [140, 86, 75],
    [227, 119, 194],
    [188, 189, 34],
];
const BASELINE_GREYS: [Rgb; 3] = [[110, 110, 110], [160, 120, 60], [90, 140, 140]];

/// One run's curve: (env steps, value) per evaluation, for each metric.
pub(crate) struct Curve {
    label: String,
    points: Vec<Vec<[f64; 2]>>,
}

impl Curve {
    /// The mean of several runs' curves, evaluation by evaluation (as far as the
    /// shortest goes; the runs evaluate at the same update counts).
    pub(crate) fn mean(label: String, runs: &[Curve]) -> Curve {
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
        Curve { label, points }
    }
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
) -> anyhow::Result<Curve> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut points = vec![Vec::new(); metrics.len()];
    for (n, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), n + 1))?;
        let Some(ev) = v.get("eval").and_then(|e| e.get(split)) else {
            continue;
        };
        let steps = v["env_steps"].as_f64().unwrap_or(0.0);
        for (k, m) in metrics.iter().enumerate() {
            if let Some(y) = ev.get(m).and_then(|y| y.as_f64()) {
                points[k].push([steps, y]);
            }
        }
    }
    if points.iter().all(|p| p.is_empty()) {
        bail!(
            "{}: no `{split}` evaluation lines (is eval.every > 0, and {split} in eval.splits?)",
            path.display()
        );
    }
    Ok(Curve { label, points })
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
            bail!("--metrics: unknown `{m}`; allowed: sr, spl, sna, dtg, sws");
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
        baselines.push((label, read_baseline(&file, &args.split, &args.metrics)?));
    }
    let img = draw(args, &curves, &baselines);
    img.write_png(&args.out)?;
    eprintln!("descrl-learner: wrote {}", args.out.display());
    Ok(())
}

const PANEL_W: i64 = 520;
const PANEL_H: i64 = 340;
const MARGIN_L: i64 = 70;
const MARGIN_R: i64 = 30;
const TOP: i64 = 80;
const BOTTOM: i64 = 110;
/// Height of each further legend row.
const LEGEND_ROW: i64 = 28;
const INK: Rgb = [30, 30, 30];
const GRID: Rgb = [225, 225, 225];

/// Every panel, axis, curve and legend row, drawn by hand on the raster image: one
/// long function until the curves move to a plotting library (issue 21, part 6).
pub(crate) fn draw(
    args: &PlotArgs,
    curves: &[Curve],
    baselines: &[(String, Vec<f64>)],
) -> RgbImage {
    let n = args.metrics.len() as i64;
    let width = n * (MARGIN_L + PANEL_W + MARGIN_R);
    // The legend wraps onto as many rows as it needs.
    let labels: Vec<&str> = curves
        .iter()
        .map(|c| c.label.as_str())
        .chain(baselines.iter().map(|b| b.0.as_str()))
        .collect();
    let entry_w = |l: &str| 36 + RgbImage::text_width(l, 2) + 30;
    let mut rows = 1;
    let mut x = MARGIN_L;
    for l in &labels {
        if x > MARGIN_L && x + entry_w(l) > width {
            rows += 1;
            x = MARGIN_L;
        }
        x += entry_w(l);
    }
    let height = TOP + PANEL_H + BOTTOM + (rows - 1) * LEGEND_ROW;
    let mut img = RgbImage::new(width as u32, height as u32, [255, 255, 255]);
    if !args.title.is_empty() {
        let scale = if RgbImage::text_width(&args.title, 2) + MARGIN_L < width {
            2
        } else {
            1
        };
        img.text_bold(MARGIN_L, 20, &args.title, scale, INK);
    }
    let data_x = curves
        .iter()
        .flat_map(|c| c.points.iter().flatten())
        .map(|p| p[0])
        .fold(1.0f64, f64::max);
    let (x_step, x_ticks, x_max) = x_axis(data_x);
    for (k, metric) in args.metrics.iter().enumerate() {
        let &(_, name, unit) = METRICS
            .iter()
            .find(|(m, _, _)| m == metric)
            .expect("checked");
        let y_max = if unit {
            1.0
        } else {
            let top = curves
                .iter()
                .flat_map(|c| c.points[k].iter().map(|p| p[1]))
                .chain(baselines.iter().map(|b| b.1[k]))
                .fold(1.0f64, f64::max);
            (top * 1.1).ceil()
        };
        let x0 = k as i64 * (MARGIN_L + PANEL_W + MARGIN_R) + MARGIN_L;
        let px = |x: f64| x0 as f32 + (x / x_max) as f32 * PANEL_W as f32;
        let py = |y: f64| (TOP + PANEL_H) as f32 - (y / y_max) as f32 * PANEL_H as f32;
        // Grid, axes, ticks.
        for i in 0..=5 {
            let y = y_max * f64::from(i) / 5.0;
            let yy = py(y) as i64;
            img.fill_rect(x0, yy, x0 + PANEL_W, yy + 1, GRID);
            let label = if y_max <= 1.0 {
                format!("{y:.1}")
            } else {
                format!("{y:.0}")
            };
            img.text(
                x0 - 8 - RgbImage::text_width(&label, 1),
                yy - 4,
                &label,
                1,
                INK,
            );
        }
        for i in 0..=x_ticks {
            let x = x_step * f64::from(i);
            let xx = px(x) as i64;
            img.fill_rect(xx, TOP, xx + 1, TOP + PANEL_H, GRID);
            let label = steps_label(x);
            img.text(
                xx - RgbImage::text_width(&label, 1) / 2,
                TOP + PANEL_H + 8,
                &label,
                1,
                INK,
            );
        }
        img.fill_rect(x0, TOP + PANEL_H, x0 + PANEL_W + 1, TOP + PANEL_H + 2, INK);
        img.fill_rect(x0 - 1, TOP, x0 + 1, TOP + PANEL_H + 1, INK);
        let xl = "env steps";
        img.text(
            x0 + (PANEL_W - RgbImage::text_width(xl, 1)) / 2,
            TOP + PANEL_H + 24,
            xl,
            1,
            INK,
        );
        img.text_bold(x0, TOP - 22, &format!("{} {name}", args.split), 2, INK);
        // Baselines: dashed, flat.
        for (b, (_, values)) in baselines.iter().enumerate() {
            let c = BASELINE_GREYS[b % BASELINE_GREYS.len()];
            let yy = py(values[k]);
            let mut x = 0.0;
            while x < PANEL_W as f32 {
                let a = x0 as f32 + x;
                img.line_aa(a, yy, (a + 8.0).min((x0 + PANEL_W) as f32), yy, 2.0, c);
                x += 14.0;
            }
        }
        // Runs.
        for (r, curve) in curves.iter().enumerate() {
            let c = PALETTE[r % PALETTE.len()];
            let pts: Vec<[f32; 2]> = curve.points[k]
                .iter()
                .map(|p| [px(p[0]), py(p[1])])
                .collect();
            img.polyline_aa(&pts, 2.5, None, |_| c);
            for p in &pts {
                img.disc_aa(p[0], p[1], 3.0, c);
            }
        }
    }
    // Legend, under the panels.
    let mut lx = MARGIN_L;
    let mut ly = TOP + PANEL_H + 56;
    let wrap = |lx: &mut i64, ly: &mut i64, label: &str| {
        if *lx > MARGIN_L && *lx + entry_w(label) > width {
            *lx = MARGIN_L;
            *ly += LEGEND_ROW;
        }
    };
    for (r, curve) in curves.iter().enumerate() {
        wrap(&mut lx, &mut ly, &curve.label);
        let c = PALETTE[r % PALETTE.len()];
        img.line_aa(
            lx as f32,
            ly as f32 + 6.0,
            lx as f32 + 28.0,
            ly as f32 + 6.0,
            3.0,
            c,
        );
        lx += 36;
        lx += img.text(lx, ly, &curve.label, 2, INK) + 30;
    }
    for (b, (label, _)) in baselines.iter().enumerate() {
        wrap(&mut lx, &mut ly, label);
        let c = BASELINE_GREYS[b % BASELINE_GREYS.len()];
        for d in [0.0f32, 14.0] {
            let a = lx as f32 + d;
            img.line_aa(a, ly as f32 + 6.0, a + 8.0, ly as f32 + 6.0, 2.0, c);
        }
        lx += 36;
        lx += img.text(lx, ly, label, 2, INK) + 30;
    }
    img
}

/// The x axis for data up to `data_x`: (tick spacing, ticks, axis end). A run of N
/// steps ends a little past N (the last segment), so the axis ends at the data when
/// that is within 2 % past a tick, instead of a whole empty tick further.
fn x_axis(data_x: f64) -> (f64, i32, f64) {
    let step = nice_step(data_x / 5.0);
    let below = (data_x / step).floor().max(1.0);
    if data_x <= below * step * 1.02 {
        (step, below as i32, data_x.max(below * step))
    } else {
        let ticks = (data_x / step).ceil();
        (step, ticks as i32, ticks * step)
    }
}

/// The tick spacing of 1, 2, 2.5 or 5 × 10^k nearest above `raw`.
fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.max(1e-9).log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|&s| s >= raw)
        .unwrap_or(10.0 * p)
}

fn steps_label(x: f64) -> String {
    if x >= 1e6 {
        format!("{:.1}M", x / 1e6)
    } else if x >= 1e3 {
        let k = x / 1e3;
        if k.fract() == 0.0 {
            format!("{k:.0}k")
        } else {
            format!("{k:.1}k")
        }
    } else {
        format!("{x:.0}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_x_axis_ends_at_the_data_when_it_is_just_past_a_tick() {
        // 400k steps of 1,024-step updates end at 400,384.
        assert_eq!(x_axis(400_384.0), (100_000.0, 4, 400_384.0));
        assert_eq!(x_axis(250_000.0), (50_000.0, 5, 250_000.0));
        // Well past a tick: one more tick.
        assert_eq!(x_axis(130_000.0), (50_000.0, 3, 150_000.0));
        // Tiny runs still get a tick.
        let (step, ticks, end) = x_axis(300.0);
        assert!(ticks >= 1 && end >= 300.0 && step > 0.0);
    }

    fn args(metrics: &[&str]) -> PlotArgs {
        PlotArgs {
            runs: Vec::new(),
            baselines: Vec::new(),
            split: "val".into(),
            metrics: metrics.iter().map(|m| m.to_string()).collect(),
            title: String::new(),
            out: PathBuf::new(),
        }
    }

    fn curve(label: &str, end: f64) -> Curve {
        Curve {
            label: label.into(),
            points: vec![vec![[0.0, 0.1], [end, 0.5]]; 2],
        }
    }

    #[test]
    fn a_long_legend_wraps_into_rows_inside_the_picture() {
        let a = args(&["sr", "spl"]);
        let one = draw(&a, &[curve("savi-s1", 400_384.0)], &[]);
        let nine: Vec<Curve> = (1..=9)
            .map(|i| curve(&format!("pdescrl_pt-s{i}"), 400_384.0))
            .collect();
        let many = draw(&a, &nine, &[]);
        assert_eq!(one.width, many.width);
        assert!(
            many.height >= one.height + 2 * LEGEND_ROW as u32,
            "nine entries take at least three rows: {} vs {}",
            many.height,
            one.height
        );
        // Every legend row's right end stays inside the picture: the last column of
        // pixels is background everywhere.
        let x = many.width - 1;
        assert!((0..many.height).all(|y| many.get(x, y) == [255, 255, 255]));
    }
}
