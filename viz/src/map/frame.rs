//! Geometry of the map: where the house lies in the picture (metres and cells to
//! pixels, wall thickness, where a wall-mounted object's bar goes), and the
//! rectangles labels must keep clear of.

use descrl_sim::house::{Object, Side};
use descrl_sim::scene::Scene;

use super::{MapStyle, MAX_MAP_PX, MAX_PPM, MIN_PPM};

/// Where the house lies in the picture: pixel origin and scale.
#[derive(Debug, Clone, Copy)]
pub(super) struct Frame {
    pub(super) ox: i64,
    pub(super) oy: i64,
    /// Pixels per metre, after clamping.
    pub(super) ppm: f32,
    /// Pixels per cell.
    pub(super) cell: f32,
    pub(super) cells: (u16, u16),
    /// Wall thickness inside the house and on its boundary, pixels.
    pub(super) wall: i64,
    pub(super) outer_wall: i64,
}

impl Frame {
    pub(super) fn new(scene: &Scene, style: &MapStyle, ox: i64, oy: i64) -> Frame {
        let house = &scene.house;
        let [w, d] = house.size_m();
        let ppm = (style.pixels_per_metre.clamp(MIN_PPM, MAX_PPM) as f32)
            .min(MAX_MAP_PX / w.max(d).max(1e-3));
        let cell = house.spacing * ppm;
        let wall = ((cell * 0.1).round() as i64).max(2);
        Frame {
            ox,
            oy,
            ppm,
            cell,
            cells: (house.width, house.depth),
            wall,
            outer_wall: wall + wall / 2 + 1,
        }
    }

    /// Pixel column of the west edge of cell column `x` (so `ex(width)` is the east edge).
    pub(super) fn ex(&self, x: u16) -> i64 {
        self.ox + (x as f32 * self.cell).round() as i64
    }

    pub(super) fn ey(&self, y: u16) -> i64 {
        self.oy + (y as f32 * self.cell).round() as i64
    }

    pub(super) fn size(&self) -> (i64, i64) {
        (
            self.ex(self.cells.0) - self.ox,
            self.ey(self.cells.1) - self.oy,
        )
    }

    /// A point in metres, in pixels.
    pub(super) fn px(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.ox as f32 + p[0] * self.ppm,
            self.oy as f32 + p[1] * self.ppm,
        ]
    }

    /// An object's footprint in pixels `[x0, y0, x1, y1]`.
    pub(super) fn footprint(&self, o: &Object) -> [i64; 4] {
        let a = self.px([o.center[0] - o.size[0] / 2.0, o.center[1] - o.size[1] / 2.0]);
        let b = self.px([o.center[0] + o.size[0] / 2.0, o.center[1] + o.size[1] / 2.0]);
        [
            a[0].round() as i64,
            a[1].round() as i64,
            b[0].round() as i64,
            b[1].round() as i64,
        ]
    }

    /// Thickness of the wall on `side` of cell `(x, y)`.
    pub(super) fn wall_on(&self, x: u16, y: u16, side: Side) -> i64 {
        let outer = match side {
            Side::North => y == 0,
            Side::West => x == 0,
            Side::East => x + 1 == self.cells.0,
            Side::South => y + 1 == self.cells.1,
        };
        if outer {
            self.outer_wall
        } else {
            self.wall
        }
    }

    /// The bar drawn for a wall-mounted object: along the wall, just inside it.
    pub(super) fn wall_bar(&self, scene: &Scene, o: &Object, side: Side) -> [i64; 4] {
        let [x0, y0, x1, y1] = self.footprint(o);
        let Some((cx, cy)) = scene.house.cell_at(o.center) else {
            return [x0, y0, x1, y1];
        };
        let face = self.wall_on(cx, cy, side) / 2;
        let t = ((self.cell * 0.14).round() as i64).max(3);
        match side {
            Side::North => {
                let y = self.ey(cy) + face;
                [x0, y, x1, y + t]
            }
            Side::South => {
                let y = self.ey(cy + 1) - face;
                [x0, y - t, x1, y]
            }
            Side::West => {
                let x = self.ex(cx) + face;
                [x, y0, x + t, y1]
            }
            Side::East => {
                let x = self.ex(cx + 1) - face;
                [x - t, y0, x, y1]
            }
        }
    }
}

/// Rectangles labels should keep clear of, each with a weight: objects and labels
/// weigh [`Taken::SOLID`], view-point rings and markers [`Taken::THIN`] (a label over a
/// ring hides less than one over an object).
#[derive(Default)]
pub(super) struct Taken(Vec<([i64; 4], i64)>);

impl Taken {
    pub(super) const SOLID: i64 = 4;
    pub(super) const THIN: i64 = 1;

    pub(super) fn push(&mut self, r: [i64; 4], weight: i64) {
        self.0.push((r, weight));
    }

    /// Weighted pixels of `r` covered by taken rectangles, leaving out entry `skip` (an
    /// object's own footprint: entry `i` is object `i`).
    pub(super) fn overlap(&self, r: [i64; 4], skip: Option<usize>) -> i64 {
        self.0
            .iter()
            .enumerate()
            .filter(|(i, _)| Some(*i) != skip)
            .map(|(_, (o, weight))| {
                let w = (r[2].min(o[2]) - r[0].max(o[0])).max(0);
                let h = (r[3].min(o[3]) - r[1].max(o[1])).max(0);
                w * h * weight
            })
            .sum()
    }
}

/// `r` moved the least distance that puts it inside `bounds` (where it fits).
pub(super) fn shift_into(r: [i64; 4], bounds: [i64; 4]) -> [i64; 4] {
    let dx = (bounds[0] - r[0]).max(0) + (bounds[2] - r[2]).min(0);
    let dy = (bounds[1] - r[1]).max(0) + (bounds[3] - r[3]).min(0);
    [r[0] + dx, r[1] + dy, r[2] + dx, r[3] + dy]
}

pub(super) fn inside(r: [i64; 4], bounds: [i64; 4]) -> bool {
    r[0] >= bounds[0] && r[1] >= bounds[1] && r[2] <= bounds[2] && r[3] <= bounds[3]
}

pub(super) fn grow(r: [i64; 4], by: i64) -> [i64; 4] {
    [r[0] - by, r[1] - by, r[2] + by, r[3] + by]
}
