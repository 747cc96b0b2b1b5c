//! A picture of a spectrogram observation, for people to look at.
//!
//! Both ears side by side, frequency up (0–8 kHz), time to the right (0–1 s), values
//! through a viridis-like colour map scaled from 0 to the largest value, with the ears
//! labelled, axis ticks and a colour bar. Not used by the agent.

use crate::canvas::{viridis as colour, Canvas, Rgb, SMALL};
use descrl_sim::audio::{HOP, N_FFT, POOL, SAMPLE_RATE, SPEC_FREQ, SPEC_LEN, SPEC_TIME};
use descrl_sim::{Result, SimError};

/// Pixels per pooled time column and per pooled frequency row.
const CELL_W: i64 = 8;
const CELL_H: i64 = 4;
const LEFT: i64 = 44;
const TOP: i64 = 20;
const GAP: i64 = 36;
const BOTTOM: i64 = 32;
const BAR_W: i64 = 12;
const RIGHT: i64 = 64;

const INK: Rgb = [20, 20, 20];

/// The picture of a 2 × 65 × 26 spectrogram (channels-first, as
/// `SceneAudio::spectrogram` writes it).
pub fn spectrogram_image(spec: &[f32]) -> Result<Canvas> {
    if spec.len() != SPEC_LEN {
        return Err(SimError::config(
            "spectrogram length",
            spec.len(),
            "must be 2·65·26 = 3380 floats",
        ));
    }
    let panel_w = SPEC_TIME as i64 * CELL_W;
    let panel_h = SPEC_FREQ as i64 * CELL_H;
    let width = LEFT + 2 * panel_w + GAP + RIGHT;
    let height = TOP + panel_h + BOTTOM;
    let mut img = Canvas::new(width as u32, height as u32, [255, 255, 255]);
    let max = spec.iter().fold(0.0f32, |m, &v| m.max(v));
    let scale = if max > 0.0 { 1.0 / max } else { 0.0 };
    // Hz per pooled row, seconds per pooled column.
    let hz_per_row = (SAMPLE_RATE / N_FFT * POOL) as f32;
    let s_per_col = (HOP * POOL) as f32 / SAMPLE_RATE as f32;
    for (ear, name) in ["left", "right"].iter().enumerate() {
        let x0 = LEFT + ear as i64 * (panel_w + GAP);
        let plane = &spec[ear * SPEC_FREQ * SPEC_TIME..(ear + 1) * SPEC_FREQ * SPEC_TIME];
        for f in 0..SPEC_FREQ {
            for t in 0..SPEC_TIME {
                let y = TOP + (SPEC_FREQ - 1 - f) as i64 * CELL_H;
                let x = x0 + t as i64 * CELL_W;
                img.fill_rect(
                    x,
                    y,
                    x + CELL_W,
                    y + CELL_H,
                    colour(plane[f * SPEC_TIME + t] * scale),
                );
            }
        }
        img.stroke_rect(x0 - 1, TOP - 1, x0 + panel_w + 1, TOP + panel_h + 1, 1, INK);
        let w = Canvas::text_width(name, SMALL);
        img.text(x0 + (panel_w - w) / 2, 6, name, SMALL, INK);
        // Frequency ticks every 2 kHz.
        for khz in (0..=8).step_by(2) {
            let y =
                TOP + panel_h - (khz as f32 * 1000.0 / hz_per_row * CELL_H as f32).round() as i64;
            img.fill_rect(x0 - 4, y, x0 - 1, y + 1, INK);
            if ear == 0 {
                let label = khz.to_string();
                img.text(
                    x0 - 6 - Canvas::text_width(&label, SMALL),
                    y - 4,
                    &label,
                    SMALL,
                    INK,
                );
            }
        }
        // Time ticks every 0.25 s.
        for q in 0..=4 {
            let secs = q as f32 * 0.25;
            let x = x0 + (secs / s_per_col * CELL_W as f32).round() as i64;
            img.fill_rect(x, TOP + panel_h + 1, x + 1, TOP + panel_h + 5, INK);
            if q % 2 == 0 {
                let label = format!("{secs}");
                let lw = Canvas::text_width(&label, SMALL);
                img.text(x - lw / 2, TOP + panel_h + 8, &label, SMALL, INK);
            }
        }
        img.text(x0 + panel_w - 8, TOP + panel_h + 20, "s", SMALL, INK);
    }
    img.text(2, TOP + panel_h / 2 - 4, "kHz", SMALL, INK);
    // Colour bar from 0 to the maximum.
    let bx = LEFT + 2 * panel_w + GAP + 10;
    for y in 0..panel_h {
        let v = 1.0 - y as f32 / (panel_h - 1) as f32;
        img.fill_rect(bx, TOP + y, bx + BAR_W, TOP + y + 1, colour(v));
    }
    img.stroke_rect(bx - 1, TOP - 1, bx + BAR_W + 1, TOP + panel_h + 1, 1, INK);
    img.text(bx + BAR_W + 4, TOP - 3, &format!("{max:.2}"), SMALL, INK);
    img.text(bx + BAR_W + 4, TOP + panel_h - 5, "0", SMALL, INK);
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loud_cell_is_drawn_bright_where_it_belongs() {
        let mut spec = vec![0.0f32; SPEC_LEN];
        // Right ear, frequency row 60 (high), time column 3.
        spec[SPEC_FREQ * SPEC_TIME + 60 * SPEC_TIME + 3] = 2.0;
        let img = spectrogram_image(&spec).unwrap();
        let panel_w = SPEC_TIME as i64 * CELL_W;
        let x = LEFT + panel_w + GAP + 3 * CELL_W + CELL_W / 2;
        let y = TOP + (SPEC_FREQ as i64 - 1 - 60) * CELL_H + CELL_H / 2;
        assert_eq!(img.get(x as u32, y as u32), colour(1.0));
        // The same cell of the left ear is the colour of zero.
        let xl = LEFT + 3 * CELL_W + CELL_W / 2;
        assert_eq!(img.get(xl as u32, y as u32), colour(0.0));
        assert!(img.width() > 2 * panel_w as u32 && img.height() > SPEC_FREQ as u32 * 4);
        assert!(spectrogram_image(&spec[1..]).is_err());
    }
}
