//! Learning curves with plotters: one panel per metric against env steps, one line per
//! run (its evaluations as dots), flat dashed lines for baselines (e.g. Random), and
//! one legend for all panels under them, wrapped into as many rows as it needs.
//!
//! plotters draws whole-pixel lines, so the figure is drawn at twice its size and
//! averaged down ([`SUPERSAMPLE`]): lines and dots come out anti-aliased.

use std::sync::OnceLock;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, RGBColor};

use crate::canvas::{downsample, font_bytes, Rgb};

/// Drawn at this multiple of the figure's size, then averaged down.
pub const SUPERSAMPLE: u32 = 2;

const PANEL_W: u32 = 560;
const PANEL_H: u32 = 400;
const TITLE_H: u32 = 44;
/// Height of each legend row.
pub const LEGEND_ROW: u32 = 28;
const LEGEND_PAD: u32 = 14;
/// Where the title and each legend row begin (the first panel's y axis).
const LEGEND_X: u32 = 60;
const FAMILY: &str = "DejaVu Sans";

/// Matplotlib's tab10 less its grey (kept for baselines): nine runs before a colour
/// repeats.
pub const PALETTE: [Rgb; 9] = [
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
const INK: RGBColor = RGBColor(30, 30, 30);

/// One panel: its heading and the top of its y axis (the bottom is 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// e.g. "val success rate (SR)".
    pub title: String,
    /// The y axis runs from 0 to this.
    pub y_max: f64,
}

/// One run: its label and, per panel, (env steps, value) per evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    pub label: String,
    pub points: Vec<Vec<[f64; 2]>>,
}

/// A flat line: its label and its value in each panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Baseline {
    pub label: String,
    pub values: Vec<f64>,
}

/// A figure of learning curves.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Figure {
    /// Above the panels; none when empty.
    pub title: String,
    pub panels: Vec<Panel>,
    pub runs: Vec<Run>,
    pub baselines: Vec<Baseline>,
}

/// A figure plotters could not draw (a font or a backend error), in words.
#[derive(Debug, thiserror::Error)]
#[error("drawing the learning curves: {0}")]
pub struct DrawError(String);

fn err(e: impl std::fmt::Display) -> DrawError {
    DrawError(e.to_string())
}

/// Makes DejaVu Sans known to plotters (once per process).
fn fonts() -> Result<(), DrawError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            for (style, bold) in [(FontStyle::Normal, false), (FontStyle::Bold, true)] {
                plotters::style::register_font(FAMILY, style, font_bytes(bold))
                    .map_err(|_| "the shipped font does not parse".to_string())?;
            }
            Ok(())
        })
        .clone()
        .map_err(DrawError)
}

fn font(size: u32, bold: bool) -> FontDesc<'static> {
    let style = if bold {
        FontStyle::Bold
    } else {
        FontStyle::Normal
    };
    FontDesc::new(FontFamily::Name(FAMILY), (size * SUPERSAMPLE) as f64, style)
}

fn colour(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Legend entries: (label, colour, dashed).
fn legend_entries(fig: &Figure) -> Vec<(&str, Rgb, bool)> {
    let runs = fig
        .runs
        .iter()
        .enumerate()
        .map(|(i, r)| (r.label.as_str(), PALETTE[i % PALETTE.len()], false));
    let baselines = fig.baselines.iter().enumerate().map(|(i, b)| {
        let c = BASELINE_GREYS[i % BASELINE_GREYS.len()];
        (b.label.as_str(), c, true)
    });
    runs.chain(baselines).collect()
}

/// Width of one legend entry at the figure's size: the swatch, the label, a gap.
fn entry_width(label: &str) -> u32 {
    let text = crate::canvas::Canvas::text_width(label, 15.0).max(0) as u32;
    36 + text + 28
}

/// Where each legend entry goes: (row, x), rows wrapped to `width`.
fn legend_layout(fig: &Figure, width: u32) -> Vec<(u32, u32)> {
    let (mut row, mut x) = (0, LEGEND_X);
    legend_entries(fig)
        .iter()
        .map(|(label, _, _)| {
            let w = entry_width(label);
            if x > LEGEND_X && x + w > width {
                row += 1;
                x = LEGEND_X;
            }
            let at = (row, x);
            x += w;
            at
        })
        .collect()
}

/// Draws the figure.
pub fn draw(fig: &Figure) -> Result<RgbImage, DrawError> {
    fonts()?;
    let n = fig.panels.len().max(1) as u32;
    let width = n * PANEL_W;
    let layout = legend_layout(fig, width);
    let rows = layout.last().map_or(0, |l| l.0 + 1);
    let title_h = if fig.title.is_empty() { 8 } else { TITLE_H };
    let legend_h = rows * LEGEND_ROW + LEGEND_PAD;
    let height = title_h + PANEL_H + legend_h;
    let k = SUPERSAMPLE;
    let mut buf = vec![255u8; (width * k * height * k * 3) as usize];
    {
        let root =
            BitMapBackend::with_buffer(&mut buf, (width * k, height * k)).into_drawing_area();
        let (title, rest) = root.split_vertically(title_h * k);
        let (panels_area, legend) = rest.split_vertically(PANEL_H * k);
        if !fig.title.is_empty() {
            let style = font(20, true).color(&INK);
            let at = ((LEGEND_X as i32) * k as i32, 14 * k as i32);
            title.draw_text(&fig.title, &style, at).map_err(err)?;
        }
        let x_max = x_axis_end(fig);
        for (k_panel, (area, panel)) in panels_area
            .split_evenly((1, n as usize))
            .iter()
            .zip(&fig.panels)
            .enumerate()
        {
            draw_panel(area, fig, k_panel, panel, x_max)?;
        }
        draw_legend(&legend, fig, &layout)?;
        root.present().map_err(err)?;
    }
    let big = RgbImage::from_raw(width * k, height * k, buf)
        .ok_or_else(|| DrawError("the plot buffer has the wrong size".into()))?;
    Ok(downsample(&big, k))
}

/// The panel's axes, grid, baselines and runs.
fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    fig: &Figure,
    k_panel: usize,
    panel: &Panel,
    x_max: f64,
) -> Result<(), DrawError> {
    let k = SUPERSAMPLE;
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, font(16, true).color(&INK))
        .margin_left(8 * k)
        .margin_right(24 * k)
        .margin_top(4 * k)
        .x_label_area_size(44 * k)
        .y_label_area_size(52 * k)
        .build_cartesian_2d(0f64..x_max, 0f64..panel.y_max)
        .map_err(err)?;
    let (x_step, x_ticks, _) = x_axis(x_max);
    // One decimal where whole numbers would repeat (a return of at most ~1, SR, SPL).
    let unit = panel.y_max <= 10.0;
    chart
        .configure_mesh()
        .x_labels(x_ticks as usize + 1)
        .y_labels(6)
        .x_label_formatter(&|x| steps_label((x / x_step).round() * x_step))
        .y_label_formatter(&|y| {
            if unit {
                format!("{y:.1}")
            } else {
                format!("{y:.0}")
            }
        })
        .x_desc("env steps")
        .label_style(font(13, false).color(&INK))
        .axis_desc_style(font(13, false).color(&INK))
        .bold_line_style(RGBColor(225, 225, 225).stroke_width(k))
        .light_line_style(TRANSPARENT)
        .axis_style(INK.stroke_width(k))
        .draw()
        .map_err(err)?;
    for (b, baseline) in fig.baselines.iter().enumerate() {
        let c = colour(BASELINE_GREYS[b % BASELINE_GREYS.len()]);
        let y = baseline.values.get(k_panel).copied().unwrap_or(f64::NAN);
        if !y.is_finite() {
            continue;
        }
        chart
            .draw_series(DashedLineSeries::new(
                [(0.0, y), (x_max, y)],
                8 * k,
                6 * k,
                c.stroke_width(2 * k),
            ))
            .map_err(err)?;
    }
    for (r, run) in fig.runs.iter().enumerate() {
        let c = colour(PALETTE[r % PALETTE.len()]);
        let points: Vec<(f64, f64)> = run
            .points
            .get(k_panel)
            .map(|p| p.iter().map(|p| (p[0], p[1])).collect())
            .unwrap_or_default();
        chart
            .draw_series(LineSeries::new(points.clone(), c.stroke_width(5 * k / 2)))
            .map_err(err)?;
        chart
            .draw_series(
                points
                    .iter()
                    .map(|&p| Circle::new(p, 3 * k as i32, c.filled())),
            )
            .map_err(err)?;
    }
    Ok(())
}

/// One legend under all panels: a line swatch (dashed for baselines) and the label.
fn draw_legend(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    fig: &Figure,
    layout: &[(u32, u32)],
) -> Result<(), DrawError> {
    let k = SUPERSAMPLE as i32;
    for ((label, c, dashed), &(row, x)) in legend_entries(fig).iter().zip(layout) {
        let (x, y) = (x as i32 * k, (row * LEGEND_ROW + LEGEND_ROW / 2) as i32 * k);
        let style = colour(*c).stroke_width(3 * k as u32);
        let pieces: &[(i32, i32)] = if *dashed {
            &[(0, 10), (16, 26)]
        } else {
            &[(0, 26)]
        };
        for &(a, b) in pieces {
            area.draw(&PathElement::new(
                vec![(x + a * k, y), (x + b * k, y)],
                style,
            ))
            .map_err(err)?;
        }
        let text = font(15, false).color(&INK);
        area.draw_text(label, &text, (x + 36 * k, y - 4 * k))
            .map_err(err)?;
    }
    Ok(())
}

/// The end of the x axis for the figure's data.
fn x_axis_end(fig: &Figure) -> f64 {
    let data_x = fig
        .runs
        .iter()
        .flat_map(|r| r.points.iter().flatten())
        .map(|p| p[0])
        .fold(1.0f64, f64::max);
    x_axis(data_x).2
}

/// The x axis for data up to `data_x`: (tick spacing, ticks, axis end). A run of N
/// steps ends a little past N (the last segment), so the axis ends at the data when
/// that is within 2 % past a tick, instead of a whole empty tick further.
pub fn x_axis(data_x: f64) -> (f64, i32, f64) {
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

/// Env steps as a tick label: 150k, 1.5M.
pub fn steps_label(x: f64) -> String {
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
        assert_eq!(steps_label(150_000.0), "150k");
        assert_eq!(steps_label(1_500_000.0), "1.5M");
    }

    fn figure(runs: usize) -> Figure {
        let panel = |t: &str| Panel {
            title: t.into(),
            y_max: 1.0,
        };
        Figure {
            title: "SAVNav-tiny".into(),
            panels: vec![panel("val SR"), panel("val SPL")],
            runs: (1..=runs)
                .map(|i| Run {
                    label: format!("pdescrl_pt-s{i}"),
                    points: vec![vec![[0.0, 0.1], [400_384.0, 0.5]]; 2],
                })
                .collect(),
            baselines: vec![Baseline {
                label: "Random".into(),
                values: vec![0.29, 0.12],
            }],
        }
    }

    #[test]
    fn a_long_legend_wraps_into_rows_inside_the_picture() {
        let one = draw(&figure(1)).unwrap();
        let many = draw(&figure(9)).unwrap();
        assert_eq!(one.width(), many.width());
        let rows = legend_layout(&figure(9), many.width()).last().unwrap().0 + 1;
        assert!(rows >= 2, "ten entries do not fit in one row");
        assert_eq!(many.height(), one.height() + (rows - 1) * LEGEND_ROW);
        // Every legend row's right end stays inside the picture: the last column of
        // pixels is background everywhere.
        let x = many.width() - 1;
        assert!((0..many.height()).all(|y| many.get_pixel(x, y).0 == [255, 255, 255]));
    }

    #[test]
    fn runs_are_drawn_in_their_colour_and_the_baseline_in_grey() {
        let img = draw(&figure(1)).unwrap();
        let count = |c: Rgb| {
            img.pixels()
                .filter(|p| {
                    p.0.iter()
                        .zip(&c)
                        .all(|(a, b)| (*a as i32 - *b as i32).abs() < 24)
                })
                .count()
        };
        assert!(
            count(PALETTE[0]) > 500,
            "the run's line: {}",
            count(PALETTE[0])
        );
        assert!(
            count(BASELINE_GREYS[0]) > 200,
            "the baseline: {}",
            count(BASELINE_GREYS[0])
        );
        assert_eq!(count(PALETTE[1]), 0, "no second run");
    }
}
