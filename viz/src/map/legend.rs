//! The legend beside the map: the room types and object categories present with their
//! colours, the episode's markers, and the map's conventions (nodes, walls and doors,
//! blocked cells, scale). Rows flow into as many columns as the map's height needs.

use super::frame::Frame;
use super::palette::{category_colour, path_colour, room_colour};
use super::palette::{DISTRACTOR, GOAL, NODE, TEXT, WALL, WHITE};
use super::{end_marker, start_marker, MapOverlay, MapStyle};
use crate::canvas::{darken, Canvas, SMALL};
use descrl_sim::category::{Category, RoomType};
use descrl_sim::scene::Scene;

/// The small picture at the start of a legend row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Swatch {
    Room(RoomType),
    Object(Category),
    Start,
    Path,
    End,
    Goal,
    ViewPoint,
    Distractor,
    Node,
    Wall,
    Blocked,
    /// A bar one metre long (the value is its length in pixels).
    Scale(i64),
}

#[derive(Debug, Clone, PartialEq)]
pub(super) enum Row {
    Heading(&'static str),
    Item(Swatch, String),
}

const SWATCH_W: i64 = 24;
const TEXT_X: i64 = SWATCH_W + 8;
const ITEM_H: i64 = 16;
const HEADING_H: i64 = 22;
const COLUMN_GAP: i64 = 18;

pub(super) struct Legend {
    pub rows: Vec<Row>,
    /// Rows of each column.
    columns: Vec<std::ops::Range<usize>>,
    column_w: i64,
    pub width: i64,
    pub height: i64,
}

impl Legend {
    /// The rows for this scene and overlay, flowed into columns at most `max_h` tall.
    pub fn new(
        scene: &Scene,
        overlay: &MapOverlay,
        style: &MapStyle,
        f: Frame,
        max_h: i64,
    ) -> Legend {
        let house = &scene.house;
        let mut rows = vec![Row::Heading("Rooms")];
        for kind in RoomType::ALL {
            if house.rooms.iter().any(|r| r.kind == kind) {
                rows.push(Row::Item(Swatch::Room(kind), kind.words().to_string()));
            }
        }
        if !house.objects.is_empty() {
            rows.push(Row::Heading("Objects"));
            for c in Category::all() {
                let n = house.objects_of(c).count();
                if n > 0 {
                    rows.push(Row::Item(Swatch::Object(c), format!("{} ×{n}", c.words())));
                }
            }
        }
        let valid = |n: u32| (n as usize) < scene.graph.len();
        let mut episode = Vec::new();
        if overlay.start.is_some_and(|s| valid(s.node)) {
            episode.push(Row::Item(Swatch::Start, "start, facing".into()));
        }
        let path_nodes = overlay
            .start
            .iter()
            .chain(&overlay.path)
            .filter(|s| valid(s.node))
            .count();
        if path_nodes > 1 {
            episode.push(Row::Item(Swatch::Path, "path, start → end".into()));
        }
        if overlay.path.iter().any(|s| valid(s.node)) {
            episode.push(Row::Item(Swatch::End, "end, facing".into()));
        }
        if overlay
            .goal_objects
            .iter()
            .any(|&id| (id as usize) < house.objects.len())
        {
            episode.push(Row::Item(Swatch::Goal, "goal object".into()));
        }
        if overlay.goal_view_points.iter().any(|&n| valid(n)) {
            episode.push(Row::Item(Swatch::ViewPoint, "goal view point".into()));
        }
        if overlay
            .distractor_objects
            .iter()
            .any(|&id| (id as usize) < house.objects.len())
        {
            episode.push(Row::Item(Swatch::Distractor, "distractor".into()));
        }
        if !episode.is_empty() {
            rows.push(Row::Heading("Episode"));
            rows.extend(episode);
        }
        rows.push(Row::Heading("Map"));
        if style.show_nodes {
            rows.push(Row::Item(Swatch::Node, "navigation node".into()));
        }
        rows.push(Row::Item(Swatch::Wall, "wall, gap = door".into()));
        rows.push(Row::Item(Swatch::Blocked, "blocked cell".into()));
        let metre = f.ppm.round() as i64;
        rows.push(Row::Item(Swatch::Scale(metre), "1 m".into()));

        let column_w = rows
            .iter()
            .map(|r| match r {
                Row::Heading(t) => Canvas::text_bold_width(t, SMALL),
                Row::Item(Swatch::Scale(m), t) => {
                    (*m).max(SWATCH_W) + 8 + Canvas::text_width(t, SMALL)
                }
                Row::Item(_, t) => TEXT_X + Canvas::text_width(t, SMALL),
            })
            .max()
            .unwrap_or(0);
        // Flow into columns: a section moves to the next column when it does not fit
        // in this one but would in a fresh one; a longer one is cut between items.
        let height_of = |r: &Row| match r {
            Row::Heading(_) => HEADING_H,
            Row::Item(..) => ITEM_H,
        };
        let mut columns = Vec::new();
        let (mut begin, mut h, mut tallest) = (0, 0, 0);
        for (i, row) in rows.iter().enumerate() {
            let need = match row {
                Row::Heading(_) => rows[i..]
                    .iter()
                    .enumerate()
                    .take_while(|(k, r)| *k == 0 || matches!(r, Row::Item(..)))
                    .map(|(_, r)| height_of(r))
                    .sum::<i64>()
                    .min(max_h),
                Row::Item(..) => ITEM_H,
            };
            if h > 0 && h + need > max_h {
                columns.push(begin..i);
                tallest = tallest.max(h);
                (begin, h) = (i, 0);
            }
            h += height_of(row);
        }
        columns.push(begin..rows.len());
        tallest = tallest.max(h);
        let n = columns.len() as i64;
        Legend {
            rows,
            columns,
            column_w,
            width: n * column_w + (n - 1) * COLUMN_GAP,
            height: tallest,
        }
    }

    /// Draws the legend with its top-left corner at `(x, y)`.
    pub fn draw(&self, img: &mut Canvas, x: i64, y: i64) {
        for (c, range) in self.columns.iter().enumerate() {
            let cx = x + c as i64 * (self.column_w + COLUMN_GAP);
            let mut cy = y;
            for row in &self.rows[range.clone()] {
                match row {
                    Row::Heading(t) => {
                        let top = if cy == y { cy } else { cy + 6 };
                        img.text_bold(cx, top - 1, t, SMALL, TEXT);
                        img.fill_rect(
                            cx,
                            top + 11,
                            cx + self.column_w,
                            top + 12,
                            darken(WHITE, 0.8),
                        );
                        cy += HEADING_H;
                    }
                    Row::Item(swatch, t) => {
                        let tx = match swatch {
                            Swatch::Scale(m) => cx + (*m).max(SWATCH_W) + 8,
                            _ => cx + TEXT_X,
                        };
                        draw_swatch(img, *swatch, cx, cy);
                        img.text(tx, cy + 3, t, SMALL, TEXT);
                        cy += ITEM_H;
                    }
                }
            }
        }
    }
}

/// The swatch of a row whose top-left is `(x, y)`, inside `SWATCH_W` × `ITEM_H`.
fn draw_swatch(img: &mut Canvas, swatch: Swatch, x: i64, y: i64) {
    let (x0, y0, x1, y1) = (
        x as f32,
        y as f32 + 2.0,
        (x + SWATCH_W) as f32,
        y as f32 + 14.0,
    );
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    match swatch {
        Swatch::Room(kind) => {
            let c = room_colour(kind);
            img.fill_rect(x, y + 2, x + SWATCH_W, y + 14, darken(c, 0.75));
            img.fill_rect(x + 1, y + 3, x + SWATCH_W - 1, y + 13, c);
        }
        Swatch::Object(c) => {
            let colour = category_colour(c);
            img.rounded_rect([x0 + 4.0, y0, x1 - 4.0, y1], 2.0, darken(colour, 0.55), 1.0);
            img.rounded_rect([x0 + 5.0, y0 + 1.0, x1 - 5.0, y1 - 1.0], 1.5, colour, 1.0);
        }
        Swatch::Start => start_marker(img, cx, cy, 6.0, 1),
        Swatch::End => end_marker(img, cx, cy, 5.0, 1),
        Swatch::Path => {
            let pts = [[x0 + 1.0, cy], [x1 - 1.0, cy]];
            img.polyline(&pts, 3.0, Some((6.0, WHITE)), path_colour);
        }
        Swatch::Goal => {
            img.rounded_rect([x0 + 3.0, y0 - 1.0, x1 - 3.0, y1 + 1.0], 3.0, GOAL, 1.0);
            img.rounded_rect([x0 + 6.0, y0 + 2.0, x1 - 6.0, y1 - 2.0], 1.0, WHITE, 1.0);
            img.rounded_rect(
                [x0 + 7.0, y0 + 3.0, x1 - 7.0, y1 - 3.0],
                1.0,
                [150, 150, 150],
                1.0,
            );
        }
        Swatch::ViewPoint => {
            img.disc(cx, cy, 1.5, NODE);
            img.ring(cx, cy, 5.5, 1.6, GOAL);
        }
        Swatch::Distractor => {
            img.dashed_rect([x + 4, y + 1, x + SWATCH_W - 4, y + 15], 2, 3, DISTRACTOR);
            img.fill_rect(x + 8, y + 5, x + SWATCH_W - 8, y + 11, [150, 150, 150]);
        }
        Swatch::Node => img.disc(cx, cy, 2.0, NODE),
        Swatch::Wall => {
            img.fill_rect(x, y + 6, x + 8, y + 10, WALL);
            img.fill_rect(x + SWATCH_W - 8, y + 6, x + SWATCH_W, y + 10, WALL);
        }
        Swatch::Blocked => {
            let c = room_colour(RoomType::Hallway);
            img.fill_rect(x + 2, y + 2, x + SWATCH_W - 2, y + 14, c);
            for py in y + 2..y + 14 {
                for px in x + 2..x + SWATCH_W - 2 {
                    if (px + py).rem_euclid(7) == 0 {
                        img.set(px, py, darken(c, 0.8));
                    }
                }
            }
        }
        Swatch::Scale(m) => {
            img.fill_rect(x, y + 7, x + m, y + 9, TEXT);
            img.fill_rect(x, y + 4, x + 1, y + 12, TEXT);
            img.fill_rect(x + m - 1, y + 4, x + m, y + 12, TEXT);
        }
    }
}
