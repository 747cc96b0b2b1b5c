//! Pictures of views for people: RGB as is, depth as a colour ramp with a scale bar,
//! semantic as a colour per category with a legend of the categories in view.
//!
//! Views are small (64–128 px), so pictures scale them up by a whole factor (nearest
//! neighbour, no blur) to at least [`MIN_PICTURE`] pixels a side. Not for training
//! inputs: the sensors' own buffers are those.

use crate::canvas::{viridis, Canvas, Rgb, SMALL};
use descrl_sim::category::{Category, NUM_CATEGORIES};
use descrl_sim::{Result, SimError};

/// Pictures are at least this many pixels a side.
pub const MIN_PICTURE: u32 = 256;

/// Kelly's colours of maximum contrast, one per category (semantic id − 1); black is
/// the background (walls, floor, ceiling).
const SEMANTIC_COLOURS: [Rgb; NUM_CATEGORIES] = [
    [0xF3, 0xC3, 0x00],
    [0x87, 0x56, 0x92],
    [0xF3, 0x84, 0x00],
    [0xA1, 0xCA, 0xF1],
    [0xBE, 0x00, 0x32],
    [0xC2, 0xB2, 0x80],
    [0x84, 0x84, 0x82],
    [0x00, 0x88, 0x56],
    [0xE6, 0x8F, 0xAC],
    [0x00, 0x67, 0xA5],
    [0xF9, 0x93, 0x79],
    [0x60, 0x4E, 0x97],
    [0xF6, 0xA6, 0x00],
    [0xB3, 0x44, 0x6C],
    [0xDC, 0xD3, 0x00],
    [0x88, 0x2D, 0x17],
    [0x8D, 0xB6, 0x00],
    [0x65, 0x45, 0x22],
    [0xE2, 0x58, 0x22],
    [0x2B, 0x3D, 0x26],
    [0xF2, 0xF3, 0xF4],
];

const BACKGROUND: Rgb = [0, 0, 0];
const PAPER: Rgb = [255, 255, 255];
const INK: Rgb = [20, 20, 20];

/// The picture colour of a semantic id (0 = background).
pub fn semantic_colour(id: u8) -> Rgb {
    match id {
        1..=21 => SEMANTIC_COLOURS[id as usize - 1],
        _ => BACKGROUND,
    }
}

/// Depth's colour: viridis, dark purple at 0 (near) to yellow at 1 (far or no hit).
pub fn depth_colour(v: f32) -> Rgb {
    viridis(if v.is_finite() { v } else { 1.0 })
}

/// The categories in a semantic view with their pixel counts, most pixels first.
pub fn visible_categories(semantic: &[u8]) -> Vec<(Category, usize)> {
    let mut counts = [0usize; 256];
    for &id in semantic {
        counts[id as usize] += 1;
    }
    let mut seen: Vec<(Category, usize)> = (1..=NUM_CATEGORIES)
        .filter(|&id| counts[id] > 0)
        .filter_map(|id| Category::from_index(id - 1).ok().map(|c| (c, counts[id])))
        .collect();
    seen.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    seen
}

fn check_len(field: &str, got: usize, resolution: u32, channels: usize) -> Result<()> {
    let expected = resolution as usize * resolution as usize * channels;
    if got != expected || resolution == 0 {
        return Err(SimError::config(
            field,
            format!("a slice of length {got}"),
            &format!("expected length {expected} for a {resolution}×{resolution} view with {channels} channel(s)"),
        ));
    }
    Ok(())
}

/// Scale factor that brings `resolution` to at least [`MIN_PICTURE`].
fn scale_of(resolution: u32) -> u32 {
    MIN_PICTURE.div_ceil(resolution).max(1)
}

/// Draws a view scaled up by `scale` at `(x0, y0)` of `img`, one colour per pixel.
fn blit(
    img: &mut Canvas,
    x0: u32,
    y0: u32,
    resolution: u32,
    scale: u32,
    colour: impl Fn(usize) -> Rgb,
) {
    for r in 0..resolution {
        for c in 0..resolution {
            let px = colour((r * resolution + c) as usize);
            let (x, y) = ((x0 + c * scale) as i64, (y0 + r * scale) as i64);
            img.fill_rect(x, y, x + scale as i64, y + scale as i64, px);
        }
    }
}

/// The RGB view (H×W×3), scaled up.
pub fn rgb_image(resolution: u32, rgb: &[u8]) -> Result<Canvas> {
    check_len("rgb", rgb.len(), resolution, 3)?;
    let scale = scale_of(resolution);
    let side = resolution * scale;
    let mut img = Canvas::new(side, side, BACKGROUND);
    blit(&mut img, 0, 0, resolution, scale, |i| {
        [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]]
    });
    Ok(img)
}

/// The depth view (H×W, normalised to [0, 1] over `max_depth` metres) as a colour ramp,
/// with a scale bar in metres underneath.
pub fn depth_image(resolution: u32, depth: &[f32], max_depth: f32) -> Result<Canvas> {
    check_len("depth", depth.len(), resolution, 1)?;
    let scale = scale_of(resolution);
    let side = resolution * scale;
    let bar = 44;
    let mut img = Canvas::new(side, side + bar, PAPER);
    blit(&mut img, 0, 0, resolution, scale, |i| {
        depth_colour(depth[i])
    });
    let (x0, x1) = (12i64, side as i64 - 12);
    let y0 = side as i64 + 6;
    for x in x0..x1 {
        let c = depth_colour((x - x0) as f32 / (x1 - x0 - 1) as f32);
        img.fill_rect(x, y0, x + 1, y0 + 12, c);
    }
    for k in 0..=4 {
        let x = x0 + (x1 - x0 - 1) * k / 4;
        img.fill_rect(x, y0 + 12, x + 1, y0 + 17, INK);
        let label = format!("{}", (max_depth * k as f32 / 4.0 * 10.0).round() / 10.0);
        let label = if k == 4 { format!("{label} m") } else { label };
        let w = Canvas::text_width(&label, SMALL);
        let lx = (x - w / 2).clamp(0, side as i64 - w);
        img.text(lx, y0 + 19, &label, SMALL, INK);
    }
    Ok(img)
}

/// The semantic view (H×W category ids) with a colour per category and, on the right, a
/// legend of the categories in view (most pixels first).
pub fn semantic_image(resolution: u32, semantic: &[u8]) -> Result<Canvas> {
    check_len("semantic", semantic.len(), resolution, 1)?;
    let scale = scale_of(resolution);
    let side = resolution * scale;
    let seen = visible_categories(semantic);
    let entry = |(category, count): &(Category, usize)| {
        let share = (*count * 100).div_ceil(semantic.len().max(1));
        format!("{} {share}%", category.name())
    };
    let widest = seen
        .iter()
        .map(|s| Canvas::text_width(&entry(s), SMALL))
        .chain([Canvas::text_width("(no objects)", SMALL)])
        .max()
        .unwrap_or(0);
    let legend_w = (10 + 14 + widest + 10) as u32;
    let line = 14u32;
    let height = side.max(12 + line * (seen.len() as u32 + 1));
    let mut img = Canvas::new(side + legend_w, height, PAPER);
    blit(&mut img, 0, 0, resolution, scale, |i| {
        semantic_colour(semantic[i])
    });
    let x = side as i64 + 10;
    img.text(x, 5, "in view:", SMALL, INK);
    if seen.is_empty() {
        img.text(x, 5 + line as i64, "(no objects)", SMALL, INK);
    }
    for (k, item) in seen.iter().enumerate() {
        let category = item.0;
        let y = 6 + line as i64 * (k as i64 + 1);
        img.fill_rect(
            x,
            y,
            x + 10,
            y + 10,
            semantic_colour(category.semantic_id()),
        );
        img.stroke_rect(x, y, x + 10, y + 10, 1, INK);
        img.text(x + 14, y, &entry(item), SMALL, INK);
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_lists_the_categories_in_view_and_colours_differ() {
        let mut sem = vec![0u8; 16 * 16];
        sem[..40].fill(7); // bed
        sem[40..50].fill(1); // chair
        let seen = visible_categories(&sem);
        let names: Vec<&str> = seen.iter().map(|(c, _)| c.name()).collect();
        assert_eq!(names, ["bed", "chair"]);
        assert_eq!(seen[0].1, 40);
        let img = semantic_image(16, &sem).unwrap();
        assert_eq!(img.get(0, 0), semantic_colour(7));
        assert_eq!(img.get(255, 255), BACKGROUND);
        assert!(img.width() > 256, "legend beside the view");
        for a in 1..=21u8 {
            assert_ne!(semantic_colour(a), BACKGROUND);
            for b in a + 1..=21 {
                assert_ne!(semantic_colour(a), semantic_colour(b), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn depth_ramp_is_ordered_and_lengths_are_checked() {
        assert_eq!(depth_colour(0.0), [68, 1, 84]);
        assert_eq!(depth_colour(1.0), [253, 231, 37]);
        let lum = |c: Rgb| c[0] as u32 * 3 + c[1] as u32 * 6 + c[2] as u32;
        assert!(
            (0..10)
                .all(|i| lum(depth_colour(i as f32 / 10.0))
                    < lum(depth_colour((i + 1) as f32 / 10.0)))
        );
        let img = depth_image(8, &[0.5; 64], 10.0).unwrap();
        assert_eq!((img.width(), img.height()), (256, 300));
        let err = depth_image(8, &[0.5; 63], 10.0).unwrap_err().to_string();
        assert!(err.contains("depth") && err.contains("64"), "{err}");
        assert!(rgb_image(8, &[0; 64]).is_err());
        assert_eq!(rgb_image(8, &[9; 192]).unwrap().get(100, 100), [9, 9, 9]);
    }
}
