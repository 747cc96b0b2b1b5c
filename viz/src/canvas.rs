//! The canvas every picture is drawn on: an `image` RGB buffer, imageproc's shapes and
//! DejaVu Sans (TrueType, shipped in `viz/fonts/`) through ab_glyph.
//!
//! Coordinates are in the picture's pixels, as `f32` where a shape can sit between
//! them. imageproc fills shapes whole-pixel, so the canvas draws at a multiple of the
//! picture's size ([`Canvas::scale`], up to 4× a side) and averages each block down when
//! the picture is read ([`Canvas::to_image`], [`Canvas::get`]): edges, thin lines and
//! glyphs come out anti-aliased over one pixel.

use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use image::{Rgb as Pixel, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_filled_rect_mut, draw_polygon_mut};
use imageproc::point::Point;
use imageproc::rect::Rect;

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Text size (line height, pixels) of labels, captions and ticks.
pub const SMALL: f32 = 11.0;
/// Text size of titles and headings.
pub const LARGE: f32 = 18.0;

/// The drawing buffer holds at most this many pixels; larger pictures draw at a smaller
/// multiple of their size.
const MAX_DRAW_PIXELS: u64 = 16 << 20;
/// The largest multiple a picture is drawn at.
const MAX_SCALE: u32 = 4;

static REGULAR: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");
static BOLD: &[u8] = include_bytes!("../fonts/DejaVuSans-Bold.ttf");

/// DejaVu Sans, regular or bold.
pub fn font(bold: bool) -> &'static FontRef<'static> {
    static FONTS: OnceLock<[FontRef<'static>; 2]> = OnceLock::new();
    let fonts = FONTS.get_or_init(|| {
        [REGULAR, BOLD].map(|b| FontRef::try_from_slice(b).expect("the shipped font parses"))
    });
    &fonts[bold as usize]
}

/// The font's raw TrueType bytes (for libraries that take their own copy, as plotters).
pub fn font_bytes(bold: bool) -> &'static [u8] {
    if bold {
        BOLD
    } else {
        REGULAR
    }
}

/// A picture being drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    width: u32,
    height: u32,
    scale: u32,
    buf: RgbImage,
}

impl Canvas {
    /// A `width` × `height` picture filled with `background`.
    pub fn new(width: u32, height: u32, background: Rgb) -> Canvas {
        let area = (width as u64 * height as u64).max(1);
        let scale = (1..=MAX_SCALE)
            .rev()
            .find(|s| area * (*s as u64).pow(2) <= MAX_DRAW_PIXELS)
            .unwrap_or(1);
        let buf = RgbImage::from_pixel(width * scale, height * scale, Pixel(background));
        Canvas {
            width,
            height,
            scale,
            buf,
        }
    }

    /// The picture's width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// The picture's height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// How many drawing pixels a picture pixel is, along each side.
    pub fn scale(&self) -> u32 {
        self.scale
    }

    fn s(&self) -> f32 {
        self.scale as f32
    }

    /// The picture's pixel at `(x, y)`: the mean of its block.
    pub fn get(&self, x: u32, y: u32) -> Rgb {
        block_mean(&self.buf, x, y, self.scale)
    }

    /// The finished picture.
    pub fn to_image(&self) -> RgbImage {
        downsample(&self.buf, self.scale)
    }

    /// Writes the picture as a PNG file.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        save_png(&self.to_image(), path)
    }

    /// Sets the picture pixel `(x, y)`; outside the picture: ignored.
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        self.fill_rect(x, y, x + 1, y + 1, c);
    }

    /// Fills the rectangle `[x0, x1) × [y0, y1)`.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        if let Some(r) = self.rect(x0, y0, x1, y1) {
            draw_filled_rect_mut(&mut self.buf, r, Pixel(c));
        }
    }

    /// Blends `c` with opacity `alpha` over the rectangle `[x0, x1) × [y0, y1)`.
    pub fn fill_rect_alpha(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb, alpha: f32) {
        let Some(r) = self.rect(x0, y0, x1, y1) else {
            return;
        };
        for y in r.top()..r.top() + r.height() as i32 {
            for x in r.left()..r.left() + r.width() as i32 {
                self.blend_px(x as u32, y as u32, c, alpha);
            }
        }
    }

    /// The drawing-buffer rectangle of the picture's `[x0, x1) × [y0, y1)`, clipped;
    /// `None` when empty.
    fn rect(&self, x0: i64, y0: i64, x1: i64, y1: i64) -> Option<Rect> {
        let s = self.scale as i64;
        let (bw, bh) = (self.buf.width() as i64, self.buf.height() as i64);
        let (x0, y0) = ((x0 * s).max(0), (y0 * s).max(0));
        let (x1, y1) = ((x1 * s).min(bw), (y1 * s).min(bh));
        (x1 > x0 && y1 > y0)
            .then(|| Rect::at(x0 as i32, y0 as i32).of_size((x1 - x0) as u32, (y1 - y0) as u32))
    }

    fn blend_px(&mut self, x: u32, y: u32, c: Rgb, alpha: f32) {
        let p = &mut self.buf.get_pixel_mut(x, y).0;
        for (d, &s) in p.iter_mut().zip(&c) {
            *d = (*d as f32 * (1.0 - alpha) + s as f32 * alpha)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }

    /// The outline of a rectangle, `t` pixels thick, inside `[x0, x1) × [y0, y1)`.
    pub fn stroke_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, t: i64, c: Rgb) {
        self.fill_rect(x0, y0, x1, y0 + t, c);
        self.fill_rect(x0, y1 - t, x1, y1, c);
        self.fill_rect(x0, y0, x0 + t, y1, c);
        self.fill_rect(x1 - t, y0, x1, y1, c);
    }

    /// The outline of the rectangle `[x0, y0, x1, y1]` (ends exclusive), `t` pixels
    /// thick, drawn as dashes of `dash` pixels with gaps as long.
    pub fn dashed_rect(&mut self, rect: [i64; 4], t: i64, dash: i64, c: Rgb) {
        let [x0, y0, x1, y1] = rect;
        let dash = dash.max(1);
        for x in (x0..x1).step_by(2 * dash as usize) {
            let end = (x + dash).min(x1);
            self.fill_rect(x, y0, end, y0 + t, c);
            self.fill_rect(x, y1 - t, end, y1, c);
        }
        for y in (y0..y1).step_by(2 * dash as usize) {
            let end = (y + dash).min(y1);
            self.fill_rect(x0, y, x0 + t, end, c);
            self.fill_rect(x1 - t, y, x1, end, c);
        }
    }

    /// A filled disc of radius `r` around `(cx, cy)`.
    pub fn disc(&mut self, cx: f32, cy: f32, r: f32, c: Rgb) {
        let s = self.s();
        let centre = ((cx * s).round() as i32, (cy * s).round() as i32);
        let radius = (r * s - 0.5).round().max(0.0) as i32;
        draw_filled_circle_mut(&mut self.buf, centre, radius, Pixel(c));
    }

    /// A ring of radius `r` (to the middle of the stroke), `w` pixels wide.
    pub fn ring(&mut self, cx: f32, cy: f32, r: f32, w: f32, c: Rgb) {
        let n = ((std::f32::consts::TAU * r / 2.0).ceil() as usize).clamp(16, 256);
        let points: Vec<[f32; 2]> = (0..=n)
            .map(|i| {
                let a = std::f32::consts::TAU * i as f32 / n as f32;
                [cx + r * a.cos(), cy + r * a.sin()]
            })
            .collect();
        self.polyline(&points, w, None, |_| c);
    }

    /// A line `w` pixels wide with round ends from `(x0, y0)` to `(x1, y1)`.
    pub fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, w: f32, c: Rgb) {
        let h = w / 2.0;
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len = (dx * dx + dy * dy).sqrt();
        if len > 1e-3 {
            let (nx, ny) = (-dy / len * h, dx / len * h);
            self.polygon(
                &[
                    [x0 + nx, y0 + ny],
                    [x1 + nx, y1 + ny],
                    [x1 - nx, y1 - ny],
                    [x0 - nx, y0 - ny],
                ],
                c,
            );
        }
        self.disc(x0, y0, h, c);
        self.disc(x1, y1, h, c);
    }

    /// A filled polygon (vertices in either winding order; a closing vertex equal to the
    /// first is allowed).
    pub fn polygon(&mut self, points: &[[f32; 2]], c: Rgb) {
        let s = self.s();
        let mut poly: Vec<Point<i32>> = Vec::with_capacity(points.len());
        for p in points {
            let q = Point::new((p[0] * s).round() as i32, (p[1] * s).round() as i32);
            if poly.last() != Some(&q) {
                poly.push(q);
            }
        }
        while poly.len() > 1 && poly.first() == poly.last() {
            poly.pop();
        }
        if poly.len() >= 3 {
            draw_polygon_mut(&mut self.buf, &poly, Pixel(c));
        }
    }

    /// A filled rectangle `[x0, y0, x1, y1]` with corners rounded by `radius`, blended
    /// with opacity `alpha`.
    pub fn rounded_rect(&mut self, rect: [f32; 4], radius: f32, c: Rgb, alpha: f32) {
        let [x0, y0, x1, y1] = rect;
        let r = radius.min((x1 - x0) / 2.0).min((y1 - y0) / 2.0).max(0.0);
        // The shape as a mask of its box first (a whole picture pixel of margin, so the
        // drawing grid stays aligned), so an alpha below 1 blends each pixel once.
        let (ox, oy) = (x0.floor() as i64 - 1, y0.floor() as i64 - 1);
        let (w, h) = (x1.ceil() as i64 + 1 - ox, y1.ceil() as i64 + 1 - oy);
        if w <= 0 || h <= 0 {
            return;
        }
        let mut mask = Canvas {
            width: w as u32,
            height: h as u32,
            scale: self.scale,
            buf: RgbImage::new(w as u32 * self.scale, h as u32 * self.scale),
        };
        let [x0, y0, x1, y1] = [
            x0 - ox as f32,
            y0 - oy as f32,
            x1 - ox as f32,
            y1 - oy as f32,
        ];
        let on = [255, 255, 255];
        mask.polygon(
            &[[x0 + r, y0], [x1 - r, y0], [x1 - r, y1], [x0 + r, y1]],
            on,
        );
        mask.polygon(
            &[[x0, y0 + r], [x1, y0 + r], [x1, y1 - r], [x0, y1 - r]],
            on,
        );
        for (cx, cy) in [
            (x0 + r, y0 + r),
            (x1 - r, y0 + r),
            (x0 + r, y1 - r),
            (x1 - r, y1 - r),
        ] {
            mask.disc(cx, cy, r, on);
        }
        let s = self.scale as i64;
        let (bw, bh) = (self.buf.width() as i64, self.buf.height() as i64);
        for (mx, my, p) in mask.buf.enumerate_pixels() {
            let (x, y) = (ox * s + mx as i64, oy * s + my as i64);
            if p.0[0] != 0 && (0..bw).contains(&x) && (0..bh).contains(&y) {
                self.blend_px(x as u32, y as u32, c, alpha);
            }
        }
    }

    /// A polyline `width` pixels wide whose colour follows the arc length:
    /// `colour_at(t)` with `t` from 0 at the first point to 1 at the last. Where the line
    /// crosses itself the later part lies on top; joins are round. With `halo =
    /// Some((w, c))` a `w`-pixel-wide casing of colour `c` is drawn under it first, so
    /// the line stands out on any background.
    pub fn polyline(
        &mut self,
        points: &[[f32; 2]],
        width: f32,
        halo: Option<(f32, Rgb)>,
        colour_at: impl Fn(f32) -> Rgb,
    ) {
        let Some(&first) = points.first() else {
            return;
        };
        if let Some((w, c)) = halo {
            for p in points.windows(2) {
                self.line(p[0][0], p[0][1], p[1][0], p[1][1], w, c);
            }
            self.disc(first[0], first[1], w / 2.0, c);
        }
        let lengths: Vec<f32> = points
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .collect();
        let total: f32 = lengths.iter().sum();
        if total <= 0.0 {
            self.disc(first[0], first[1], width / 2.0, colour_at(0.0));
            return;
        }
        // Pieces of at most 2 pixels, each in the colour of its middle: a smooth gradient.
        let mut walked = 0.0;
        for (w, len) in points.windows(2).zip(&lengths) {
            let pieces = (len / 2.0).ceil().max(1.0) as usize;
            for i in 0..pieces {
                let (u0, u1) = (i as f32 / pieces as f32, (i + 1) as f32 / pieces as f32);
                let at = |u: f32| {
                    [
                        w[0][0] + (w[1][0] - w[0][0]) * u,
                        w[0][1] + (w[1][1] - w[0][1]) * u,
                    ]
                };
                let (a, b) = (at(u0), at(u1));
                let t = (walked + len * (u0 + u1) / 2.0) / total;
                self.line(a[0], a[1], b[0], b[1], width, colour_at(t));
            }
            walked += len;
        }
    }

    /// Text in DejaVu Sans with a line `size` pixels high (ascent + descent, as ab_glyph
    /// scales) and its top
    /// at `y`; returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, size: f32, c: Rgb) -> i64 {
        self.draw_text(x, y, s, size, c, false)
    }

    /// Text in DejaVu Sans Bold; returns the width drawn.
    pub fn text_bold(&mut self, x: i64, y: i64, s: &str, size: f32, c: Rgb) -> i64 {
        self.draw_text(x, y, s, size, c, true)
    }

    fn draw_text(&mut self, x: i64, y: i64, s: &str, size: f32, c: Rgb, bold: bool) -> i64 {
        let k = self.s();
        let f = font(bold);
        imageproc::drawing::draw_text_mut(
            &mut self.buf,
            Pixel(c),
            (x as f32 * k).round() as i32,
            (y as f32 * k).round() as i32,
            PxScale::from(size * k),
            f,
            s,
        );
        text_width_of(s, size, bold)
    }

    /// Width in pixels of `s` drawn with [`Canvas::text`] at `size`.
    pub fn text_width(s: &str, size: f32) -> i64 {
        text_width_of(s, size, false)
    }

    /// Width in pixels of `s` drawn with [`Canvas::text_bold`] at `size`.
    pub fn text_bold_width(s: &str, size: f32) -> i64 {
        text_width_of(s, size, true)
    }
}

fn text_width_of(s: &str, size: f32, bold: bool) -> i64 {
    let f = font(bold);
    let scaled = f.as_scaled(PxScale::from(size));
    let mut w = 0.0f32;
    let mut last = None;
    for ch in s.chars() {
        let id = scaled.glyph_id(ch);
        if let Some(prev) = last {
            w += scaled.kern(prev, id);
        }
        w += scaled.h_advance(id);
        last = Some(id);
    }
    w.ceil() as i64
}

/// The mean colour of the `k` × `k` block of `big` that is pixel `(x, y)` at 1/k size.
fn block_mean(big: &RgbImage, x: u32, y: u32, k: u32) -> Rgb {
    let mut sum = [0u32; 3];
    for dy in 0..k {
        for dx in 0..k {
            let p = big.get_pixel(x * k + dx, y * k + dy).0;
            for c in 0..3 {
                sum[c] += p[c] as u32;
            }
        }
    }
    let n = k * k;
    sum.map(|v| ((v + n / 2) / n) as u8)
}

/// `big` at 1/k of its size, each pixel the mean of its block.
pub(crate) fn downsample(big: &RgbImage, k: u32) -> RgbImage {
    RgbImage::from_fn(big.width() / k, big.height() / k, |x, y| {
        Pixel(block_mean(big, x, y, k))
    })
}

/// Writes `img` as a PNG file.
pub fn save_png(img: &RgbImage, path: &Path) -> std::io::Result<()> {
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| match e {
            image::ImageError::IoError(e) => e,
            other => std::io::Error::other(other),
        })
}

/// Viridis at six stops, linearly interpolated: dark purple at 0, through blue and
/// green, to yellow at 1 (values outside [0, 1] are clamped).
pub fn viridis(v: f32) -> Rgb {
    const STOPS: [[f32; 3]; 6] = [
        [68.0, 1.0, 84.0],
        [65.0, 68.0, 135.0],
        [42.0, 120.0, 142.0],
        [34.0, 168.0, 132.0],
        [122.0, 209.0, 81.0],
        [253.0, 231.0, 37.0],
    ];
    let x = v.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|c| (STOPS[i][c] * (1.0 - f) + STOPS[i + 1][c] * f).round() as u8)
}

/// Linear blend from `a` (t = 0) to `b` (t = 1).
pub fn lerp_rgb(a: Rgb, b: Rgb, t: f32) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    std::array::from_fn(|k| (a[k] as f32 + (b[k] as f32 - a[k] as f32) * t).round() as u8)
}

/// `c` scaled towards black by `factor` (0 = black, 1 = unchanged).
pub fn darken(c: Rgb, factor: f32) -> Rgb {
    c.map(|v| (v as f32 * factor.clamp(0.0, 1.0)).round() as u8)
}

/// Relative luminance in [0, 1] (Rec. 709 weights on the stored values), for picking
/// black or white text over a colour.
pub fn luminance(c: Rgb) -> f32 {
    (0.2126 * c[0] as f32 + 0.7152 * c[1] as f32 + 0.0722 * c[2] as f32) / 255.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawing_and_png_round_trip() {
        let mut img = Canvas::new(40, 20, [255, 255, 255]);
        img.fill_rect(0, 0, 10, 10, [255, 0, 0]);
        assert_eq!(img.get(5, 5), [255, 0, 0]);
        assert_eq!(img.get(15, 5), [255, 255, 255]);
        let w = img.text(12, 2, "Hi", 14.0, [0, 0, 0]);
        assert!((10..=20).contains(&w), "\"Hi\" at 14 px is {w} px wide");
        assert_eq!(w, Canvas::text_width("Hi", 14.0));
        let dark = (12..12 + w as u32)
            .flat_map(|x| (2..16).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get(x, y)[0] < 100)
            .count();
        assert!(dark > 10, "the glyphs are drawn: {dark} dark pixels");
        img.set(-1, 100, [0, 0, 0]); // outside: ignored, no panic
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.png");
        img.write_png(&path).unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), (40, 20));
        assert_eq!(back.get_pixel(0, 0).0, [255, 0, 0]);
        assert_eq!(back, img.to_image());
    }

    #[test]
    fn typographic_and_greek_characters_have_glyphs_and_bold_is_wider() {
        let f = font(false);
        for ch in ['λ', 'ε', '×', '·', 'é', '→', '—', '“', '≥'] {
            assert_ne!(f.glyph_id(ch).0, 0, "{ch:?} has a glyph");
        }
        assert!(
            Canvas::text_bold_width("Success rate", 16.0)
                > Canvas::text_width("Success rate", 16.0)
        );
        assert!(
            Canvas::text_width("mm", 16.0) > Canvas::text_width("ii", 16.0),
            "proportional"
        );
    }

    #[test]
    fn shapes_fill_inside_blend_at_edges_and_leave_outside() {
        let (bg, red) = ([255, 255, 255], [255, 0, 0]);
        let mut img = Canvas::new(40, 40, bg);
        img.disc(20.0, 20.0, 8.0, red);
        assert_eq!(img.get(20, 20), red);
        assert_eq!(img.get(20, 5), bg);
        assert_eq!(img.get(31, 20), bg);
        let edge = img.get(28, 20);
        assert!(
            edge[1] > 0 && edge[1] < 255,
            "the edge pixel is blended: {edge:?}"
        );
        let mut diag = Canvas::new(40, 40, bg);
        diag.line(5.0, 5.0, 35.0, 35.0, 3.0, red);
        assert_eq!(diag.get(20, 20), red);
        assert_eq!(diag.get(30, 10), bg);
        let partial = (0..40)
            .flat_map(|y| (0..40).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let p = diag.get(x, y);
                p != bg && p != red
            })
            .count();
        assert!(partial > 20, "edges are blended, {partial} partial pixels");
    }

    #[test]
    fn a_rounded_rect_blends_once_and_keeps_its_corners_clear() {
        let mut img = Canvas::new(40, 40, [0, 0, 0]);
        img.rounded_rect([4.0, 4.0, 36.0, 36.0], 8.0, [200, 200, 200], 0.5);
        assert_eq!(img.get(20, 20), [100, 100, 100]);
        assert_eq!(img.get(4, 4), [0, 0, 0], "the corner is cut");
        assert_eq!(img.get(38, 20), [0, 0, 0]);
    }

    #[test]
    fn a_gradient_polyline_runs_from_its_first_colour_to_its_last_with_the_halo_under() {
        let mut img = Canvas::new(100, 20, [255, 255, 255]);
        let (a, b) = ([0, 0, 255], [255, 0, 0]);
        img.polyline(
            &[[5.0, 10.0], [95.0, 10.0]],
            4.0,
            Some((8.0, [0, 0, 0])),
            |t| lerp_rgb(a, b, t),
        );
        let start = img.get(8, 10);
        let end = img.get(92, 10);
        assert!(
            start[2] > 200 && start[0] < 60,
            "blue at the start: {start:?}"
        );
        assert!(end[0] > 200 && end[2] < 60, "red at the end: {end:?}");
        assert_eq!(img.get(50, 7), [0, 0, 0], "the halo shows beside the line");
        assert_eq!(img.get(50, 2), [255, 255, 255]);
    }

    #[test]
    fn big_pictures_draw_at_a_smaller_multiple() {
        assert_eq!(Canvas::new(200, 100, [0; 3]).scale(), 4);
        let big = Canvas::new(4000, 4000, [0; 3]);
        assert_eq!(big.scale(), 1);
        assert_eq!(big.to_image().dimensions(), (4000, 4000));
    }
}
