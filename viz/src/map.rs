//! Top-down map pictures of a house with a trajectory drawn on it (docs/ARCHITECTURE.md §4.9).
//!
//! [`render_map`] draws a scene as a floor plan a person reads at a glance: rooms in
//! a pastel colour per room type with their name and id, walls as dark lines on the
//! cell edges (doors are the gaps), navigation nodes as dots, objects as their
//! footprints in a colour per category (wall-mounted ones as bars on their wall), and
//! on top the episode: goal objects and their view points, distractors, the path from
//! start to end as a colour gradient, the start and end poses with their headings.
//! A legend beside the map names every colour and marker; a title goes above, caption
//! lines (metrics, descriptions) below.
//!
//! It is for looking at (README, episode logs), not for agents: the egocentric
//! sensors live in `render`. It never fails: ids in the overlay that the scene does
//! not have are left out of the picture. Geometry is in `frame`, colours in
//! `palette`, label placement in `labels`, the legend in `legend`.

use serde::{Deserialize, Serialize};

use crate::canvas::{darken, Canvas, Rgb, LARGE, SMALL};
use descrl_sim::category::Category;
use descrl_sim::graph::AgentState;
use descrl_sim::house::{Object, Side};
use descrl_sim::scene::Scene;
use descrl_sim::{Result, SimError};

mod frame;
mod labels;
mod legend;
mod palette;

use frame::{grow, Frame, Taken};
pub use palette::{category_colour, room_colour, room_label_colour};
use palette::{
    path_colour, BACKGROUND, DISTRACTOR, GOAL, MUTED, NODE, PATH_STOPS, TEXT, WALL, WHITE,
};

/// What is drawn over the house: one episode's goal, path and notes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapOverlay {
    /// Drawn at the top, e.g. "scene 12 · SAVNav · find the sink".
    pub title: String,
    /// Start pose, drawn as a disc with an arrow for the heading.
    pub start: Option<AgentState>,
    /// Visited states in order, drawn as a polyline coloured from start to end.
    pub path: Vec<AgentState>,
    /// Nodes ringed as goal view points.
    pub goal_view_points: Vec<u32>,
    /// Object ids outlined as the goal.
    pub goal_objects: Vec<u32>,
    /// Object ids drawn with the distractor mark.
    pub distractor_objects: Vec<u32>,
    /// Lines under the map (metrics, descriptions).
    pub caption: Vec<String>,
}

/// How the map is drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapStyle {
    /// Scale, pixels per metre (default 40: a 1 m cell is 40 px). Allowed 8..=200;
    /// [`render_map`] clamps to that range and shrinks the scale further so the map
    /// stays within 4000 px a side.
    pub pixels_per_metre: u32,
    /// Draw the navigation nodes as dots (default true).
    pub show_nodes: bool,
    /// Label objects with their category where the label fits (default true).
    pub show_object_labels: bool,
}

impl Default for MapStyle {
    fn default() -> Self {
        MapStyle {
            pixels_per_metre: 40,
            show_nodes: true,
            show_object_labels: true,
        }
    }
}

impl MapStyle {
    /// Checks the fields; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<()> {
        if !(MIN_PPM..=MAX_PPM).contains(&self.pixels_per_metre) {
            return Err(SimError::config(
                "map.pixels_per_metre",
                self.pixels_per_metre,
                "must be in 8..=200 (40 draws a 1 m cell as 40 px)",
            ));
        }
        Ok(())
    }
}

const MIN_PPM: u32 = 8;
const MAX_PPM: u32 = 200;
/// Largest map side, pixels: a 200-cell house at 40 px/m would be 8000 px.
const MAX_MAP_PX: f32 = 4000.0;

const MARGIN: i64 = 20;
const LEGEND_GAP: i64 = 28;

/// Words of `text` broken into lines at most `max_w` pixels wide at `size` (a longer
/// word gets a line of its own).
fn wrap(text: &str, max_w: i64, size: f32, bold: bool) -> Vec<String> {
    let width = |s: &str| {
        if bold {
            Canvas::text_bold_width(s, size)
        } else {
            Canvas::text_width(s, size)
        }
    };
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && width(&format!("{line} {word}")) > max_w {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() || lines.is_empty() {
        lines.push(line);
    }
    lines
}

/// Where everything goes in the picture.
struct Layout {
    width: i64,
    height: i64,
    title: Vec<String>,
    subtitle: String,
    subtitle_y: i64,
    frame: Frame,
    legend: legend::Legend,
    legend_x: i64,
    caption: Vec<String>,
    caption_y: i64,
}

const TITLE_LINE: i64 = 22;
const CAPTION_LINE: i64 = 14;

impl Layout {
    /// Title lines on top, a line of house facts, the map with the legend on its
    /// right, caption lines under both. The map's size is the house's times the scale.
    fn new(scene: &Scene, overlay: &MapOverlay, style: &MapStyle) -> Layout {
        let house = &scene.house;
        let [wm, dm] = house.size_m();
        let subtitle = format!(
            "house {} · {:.0} × {:.0} m · {} rooms · {} objects · {} nodes",
            scene.seed,
            wm,
            dm,
            house.rooms.len(),
            house.objects.len(),
            scene.graph.len()
        );
        let probe = Frame::new(scene, style, 0, 0);
        let (map_w, map_h) = probe.size();
        let legend = legend::Legend::new(scene, overlay, style, probe, map_h.max(320));
        let width = (MARGIN + map_w + LEGEND_GAP + legend.width + MARGIN)
            .max(Canvas::text_width(&subtitle, SMALL) + 2 * MARGIN)
            .max(480);
        let text_w = width - 2 * MARGIN;
        let title = if overlay.title.trim().is_empty() {
            Vec::new()
        } else {
            wrap(&overlay.title, text_w, LARGE, true)
        };
        let subtitle_y = MARGIN + title.len() as i64 * TITLE_LINE;
        let map_y = subtitle_y + 20;
        let caption: Vec<String> = overlay
            .caption
            .iter()
            .flat_map(|l| wrap(l, text_w, SMALL, false))
            .collect();
        let caption_y = map_y + map_h.max(legend.height) + 18;
        Layout {
            width,
            height: caption_y + caption.len() as i64 * CAPTION_LINE + MARGIN - 4,
            title,
            subtitle,
            subtitle_y,
            frame: Frame::new(scene, style, MARGIN, map_y),
            legend,
            legend_x: MARGIN + map_w + LEGEND_GAP,
            caption,
            caption_y,
        }
    }
}

/// Renders the top-down map of `scene` with `overlay` drawn on it.
pub fn render_map(scene: &Scene, overlay: &MapOverlay, style: &MapStyle) -> Canvas {
    let l = Layout::new(scene, overlay, style);
    let mut img = Canvas::new(l.width as u32, l.height as u32, BACKGROUND);
    for (i, line) in l.title.iter().enumerate() {
        img.text_bold(MARGIN, MARGIN + i as i64 * TITLE_LINE, line, LARGE, TEXT);
    }
    img.text(MARGIN, l.subtitle_y, &l.subtitle, SMALL, MUTED);
    draw_house(&mut img, scene, overlay, style, &l.frame);
    l.legend.draw(&mut img, l.legend_x, l.frame.oy);
    for (i, line) in l.caption.iter().enumerate() {
        img.text(
            MARGIN,
            l.caption_y + i as i64 * CAPTION_LINE,
            line,
            SMALL,
            TEXT,
        );
    }
    img
}

/// The house and the overlay, in layers from the floor up.
fn draw_house(img: &mut Canvas, scene: &Scene, overlay: &MapOverlay, style: &MapStyle, f: &Frame) {
    let house = &scene.house;
    let objects = |ids: &[u32]| -> Vec<&Object> {
        let mut v: Vec<&Object> = ids
            .iter()
            .filter_map(|&id| house.objects.get(id as usize))
            .collect();
        v.dedup_by_key(|o| o.id);
        v
    };
    let goals = objects(&overlay.goal_objects);
    let distractors = objects(&overlay.distractor_objects);
    let is_goal = |o: &Object| goals.iter().any(|g| g.id == o.id);
    let is_distractor = |o: &Object| distractors.iter().any(|g| g.id == o.id);

    // Floor: room fills, and a hatch on the cells objects take out of the graph.
    for y in 0..house.depth {
        for x in 0..house.width {
            let kind = house.room_of_cell(x, y).kind;
            let (x0, y0, x1, y1) = (f.ex(x), f.ey(y), f.ex(x + 1), f.ey(y + 1));
            img.fill_rect(x0, y0, x1, y1, room_colour(kind));
            if house.is_blocked(x, y) {
                let hatch = darken(room_colour(kind), 0.8);
                for py in y0..y1 {
                    for px in x0..x1 {
                        if (px + py).rem_euclid(7) == 0 {
                            img.set(px, py, hatch);
                        }
                    }
                }
            }
        }
    }
    if style.show_nodes {
        let r = (f.cell * 0.055).max(1.2);
        for n in scene.graph.nodes() {
            let [x, y] = f.px(scene.graph.position(n));
            img.disc(x, y, r, NODE);
        }
    }
    // Floor objects: goal halo under the footprint, the footprint, a distractor mark.
    for o in house
        .objects
        .iter()
        .filter(|o| o.wall.is_none() || o.is_blocking())
    {
        draw_object(
            img,
            f.footprint(o),
            o.category,
            is_goal(o),
            is_distractor(o),
            f,
        );
    }
    draw_walls(img, scene, f);
    for o in house.objects.iter().filter(|o| !o.is_blocking()) {
        if let Some(side) = o.wall {
            draw_object(
                img,
                f.wall_bar(scene, o, side),
                o.category,
                is_goal(o),
                is_distractor(o),
                f,
            );
        }
    }
    for &n in &overlay.goal_view_points {
        if (n as usize) < scene.graph.len() {
            let [x, y] = f.px(scene.graph.position(n));
            img.ring(x, y, f.cell * 0.3, (f.cell * 0.06).max(1.5), GOAL);
        }
    }

    // Labels keep off objects, rings and markers, and where they can off the path.
    let mut taken = Taken::default();
    for o in &house.objects {
        let r = match (o.is_blocking(), o.wall) {
            (false, Some(side)) => f.wall_bar(scene, o, side),
            _ => f.footprint(o),
        };
        taken.push(grow(r, 2), Taken::SOLID);
    }
    let marker_r = (f.cell * 0.3).max(5.0);
    let ring = |n: u32, r: f32| {
        let [x, y] = f.px(scene.graph.position(n));
        [x - r, y - r, x + r, y + r].map(|v| v.round() as i64)
    };
    let valid = |n: u32| (n as usize) < scene.graph.len();
    for &n in overlay.goal_view_points.iter().filter(|&&n| valid(n)) {
        taken.push(ring(n, f.cell * 0.33 + 1.0), Taken::THIN);
    }
    for s in overlay
        .start
        .iter()
        .chain(overlay.path.last())
        .filter(|s| valid(s.node))
    {
        taken.push(ring(s.node, marker_r + 3.0), Taken::THIN);
    }
    let points = path_points(scene, overlay, f);
    let line_w = (f.cell * 0.11).max(2.5);
    let mut near_path = Taken::default();
    for w in points.windows(2) {
        let h = line_w / 2.0 + 3.0;
        let r = [
            w[0][0].min(w[1][0]) - h,
            w[0][1].min(w[1][1]) - h,
            w[0][0].max(w[1][0]) + h,
            w[0][1].max(w[1][1]) + h,
        ];
        near_path.push(r.map(|v| v.round() as i64), Taken::SOLID);
    }
    labels::rooms(img, scene, f, &mut taken, &near_path);
    if style.show_object_labels {
        labels::objects(img, scene, f, &mut taken, &near_path, &goals, &distractors);
    }
    if points.len() > 1 {
        img.polyline(&points, line_w, Some((line_w + 4.0, WHITE)), path_colour);
    }
    draw_markers(img, scene, overlay, f, marker_r);
}

/// Pixel positions of the start and the visited nodes, one per change of node.
fn path_points(scene: &Scene, overlay: &MapOverlay, f: &Frame) -> Vec<[f32; 2]> {
    let graph = &scene.graph;
    let mut points = Vec::new();
    let mut last = None;
    for s in overlay.start.iter().chain(&overlay.path) {
        if (s.node as usize) < graph.len() && last != Some(s.node) {
            points.push(f.px(graph.position(s.node)));
            last = Some(s.node);
        }
    }
    points
}

/// An object rectangle with its category colour and an outline; the goal gets a
/// strong halo, a distractor a dashed mark.
fn draw_object(
    img: &mut Canvas,
    r: [i64; 4],
    category: Category,
    goal: bool,
    distractor: bool,
    f: &Frame,
) {
    let [x0, y0, x1, y1] = r.map(|v| v as f32);
    if goal {
        let g = (f.cell * 0.13).max(3.0);
        img.rounded_rect(
            [x0 - g - 2.0, y0 - g - 2.0, x1 + g + 2.0, y1 + g + 2.0],
            g + 2.0,
            GOAL,
            1.0,
        );
        img.rounded_rect([x0 - 2.0, y0 - 2.0, x1 + 2.0, y1 + 2.0], 2.0, WHITE, 1.0);
    }
    let c = category_colour(category);
    img.rounded_rect([x0, y0, x1, y1], 2.0, darken(c, 0.55), 1.0);
    img.rounded_rect([x0 + 1.0, y0 + 1.0, x1 - 1.0, y1 - 1.0], 1.5, c, 1.0);
    if distractor {
        let g = (f.cell * 0.08).round().max(2.0) as i64;
        img.dashed_rect(
            [r[0] - g - 2, r[1] - g - 2, r[2] + g + 2, r[3] + g + 2],
            g,
            4,
            DISTRACTOR,
        );
    }
}

/// Walls on every cell edge that has one; door edges stay open.
fn draw_walls(img: &mut Canvas, scene: &Scene, f: &Frame) {
    let house = &scene.house;
    let (t, h) = (f.wall, f.wall / 2);
    for y in 0..house.depth {
        for x in 0..house.width {
            if x + 1 < house.width && house.has_wall(x, y, Side::East) {
                let e = f.ex(x + 1);
                img.fill_rect(e - h, f.ey(y) - h, e - h + t, f.ey(y + 1) - h + t, WALL);
            }
            if y + 1 < house.depth && house.has_wall(x, y, Side::South) {
                let e = f.ey(y + 1);
                img.fill_rect(f.ex(x) - h, e - h, f.ex(x + 1) - h + t, e - h + t, WALL);
            }
        }
    }
    let (w, d) = f.size();
    let o = f.outer_wall;
    img.stroke_rect(
        f.ox - o / 2,
        f.oy - o / 2,
        f.ox + w - o / 2 + o,
        f.oy + d - o / 2 + o,
        o,
        WALL,
    );
}

/// The end marker, then the start marker on top (so a path that ends where it began
/// still shows where it began).
fn draw_markers(img: &mut Canvas, scene: &Scene, overlay: &MapOverlay, f: &Frame, r: f32) {
    let graph = &scene.graph;
    let valid = |s: &AgentState| (s.node as usize) < graph.len();
    if let Some(end) = overlay.path.iter().rev().find(|s| valid(s)) {
        let [x, y] = f.px(graph.position(end.node));
        end_marker(img, x, y, r * 0.85, end.heading);
    }
    if let Some(start) = overlay.start.filter(valid) {
        let [x, y] = f.px(graph.position(start.node));
        start_marker(img, x, y, r, start.heading);
    }
}

/// Unit vector of a heading in picture coordinates (0 north = up).
fn heading_vector(heading: u8) -> [f32; 2] {
    let (dx, dy) = Side::ALL[heading as usize % 4].delta();
    [dx as f32, dy as f32]
}

/// A triangle pointing along `heading`, inside a marker of radius `r`.
fn arrow(img: &mut Canvas, x: f32, y: f32, r: f32, heading: u8, c: Rgb) {
    let [dx, dy] = heading_vector(heading);
    let (px, py) = (-dy, dx);
    let tip = [x + dx * r * 0.72, y + dy * r * 0.72];
    let back = [x - dx * r * 0.45, y - dy * r * 0.45];
    let a = [back[0] + px * r * 0.55, back[1] + py * r * 0.55];
    let b = [back[0] - px * r * 0.55, back[1] - py * r * 0.55];
    img.polygon(&[tip, a, b], c);
}

fn start_marker(img: &mut Canvas, x: f32, y: f32, r: f32, heading: u8) {
    img.disc(x, y, r + 2.0, WHITE);
    img.disc(x, y, r, PATH_STOPS[0]);
    arrow(img, x, y, r, heading, WHITE);
}

fn end_marker(img: &mut Canvas, x: f32, y: f32, r: f32, heading: u8) {
    img.rounded_rect(
        [x - r - 2.0, y - r - 2.0, x + r + 2.0, y + r + 2.0],
        4.0,
        WHITE,
        1.0,
    );
    img.rounded_rect([x - r, y - r, x + r, y + r], 3.0, PATH_STOPS[2], 1.0);
    arrow(img, x, y, r, heading, WHITE);
}

#[cfg(test)]
mod tests {
    use super::*;
    use descrl_sim::category::RoomType;
    use descrl_sim::house::HouseConfig;
    use descrl_sim::oracle::lookahead;

    fn scene(preset: &str, seed: u64) -> Scene {
        Scene::generate(&HouseConfig::preset(preset).unwrap(), seed).unwrap()
    }

    /// The oracle's path from the node farthest from the first object to its view points.
    fn episode(scene: &Scene) -> MapOverlay {
        let goal = &scene.house.objects[0];
        let vps = scene.view_points(goal, 1.0);
        let dist = scene.distances(&vps);
        let far = scene
            .graph
            .nodes()
            .max_by_key(|&n| dist.moves[n as usize])
            .unwrap();
        let start = AgentState {
            node: far,
            heading: 0,
        };
        let path = lookahead(&scene.graph, &dist, start, 500)
            .into_iter()
            .map(|(_, s)| s)
            .collect();
        MapOverlay {
            title: "scene · SAVNav · find it".into(),
            start: Some(start),
            path,
            goal_view_points: vps,
            goal_objects: vec![goal.id],
            distractor_objects: vec![],
            caption: vec!["SPL 1.00".into()],
        }
    }

    fn bare() -> MapStyle {
        MapStyle {
            show_nodes: false,
            show_object_labels: false,
            ..MapStyle::default()
        }
    }

    #[test]
    fn image_size_follows_the_house_and_the_scale() {
        let overlay = MapOverlay::default();
        let mut last = (0, 0);
        for preset in ["tiny", "medium", "large"] {
            let s = scene(preset, 3);
            let l = Layout::new(&s, &overlay, &MapStyle::default());
            let img = render_map(&s, &overlay, &MapStyle::default());
            assert_eq!(
                (img.width() as i64, img.height() as i64),
                (l.width, l.height)
            );
            let (w, h) = l.frame.size();
            assert_eq!(
                (w, h),
                (s.house.width as i64 * 40, s.house.depth as i64 * 40),
                "{preset}"
            );
            assert!(l.width >= w + 2 * MARGIN + l.legend.width && l.height >= h + 2 * MARGIN);
            assert!(
                img.width() > last.0 && img.height() > last.1,
                "{preset} is bigger"
            );
            last = (img.width(), img.height());
            // The outer wall runs along the map's edge.
            let f = l.frame;
            assert_eq!(img.get(f.ox as u32, (f.oy + h / 2) as u32), WALL);
            assert_eq!(img.get((f.ox + w / 2) as u32, (f.oy + h - 1) as u32), WALL);
            let double = MapStyle {
                pixels_per_metre: 80,
                ..MapStyle::default()
            };
            assert_eq!(
                Layout::new(&s, &overlay, &double).frame.size(),
                (2 * w, 2 * h)
            );
        }
        // Out-of-range scales are clamped, never a zero or giant image.
        let s = scene("medium", 3);
        let zero = MapStyle {
            pixels_per_metre: 0,
            ..MapStyle::default()
        };
        let (w, _) = Layout::new(&s, &overlay, &zero).frame.size();
        assert_eq!(w, s.house.width as i64 * MIN_PPM as i64);
    }

    #[test]
    fn rooms_have_their_colour_walls_the_wall_colour_and_doors_are_open() {
        let mut rooms_checked = 0;
        for seed in 0..6 {
            let s = scene("medium", seed);
            let l = Layout::new(&s, &MapOverlay::default(), &bare());
            let img = render_map(&s, &MapOverlay::default(), &bare());
            let f = l.frame;
            let house = &s.house;
            for room in &house.rooms {
                let r = room.rect;
                let centre = [(f.ex(r.x0) + f.ex(r.x1)) / 2, (f.ey(r.y0) + f.ey(r.y1)) / 2];
                let clear = house.objects.iter().all(|o| {
                    let fp = grow(f.footprint(o), (f.cell / 2.0) as i64);
                    !(fp[0]..fp[2]).contains(&centre[0]) || !(fp[1]..fp[3]).contains(&centre[1])
                });
                if !clear {
                    continue;
                }
                let p = img.get(centre[0] as u32, centre[1] as u32);
                assert!(
                    p == room_colour(room.kind) || p == room_label_colour(room.kind),
                    "seed {seed} room {} ({}) centre is {p:?}",
                    room.id,
                    room.kind
                );
                rooms_checked += 1;
            }
            let mut walls = 0;
            for y in 0..house.depth {
                for x in 0..house.width - 1 {
                    let mid = ((f.ey(y) + f.ey(y + 1)) / 2) as u32;
                    let p = img.get(f.ex(x + 1) as u32, mid);
                    if house.has_wall(x, y, Side::East) {
                        assert_eq!(p, WALL, "seed {seed}: wall east of ({x}, {y})");
                        walls += 1;
                    } else {
                        assert_ne!(p, WALL, "seed {seed}: no wall east of ({x}, {y})");
                    }
                }
            }
            assert!(walls > 0);
            for door in &house.doors {
                let (a, b) = door.cells;
                // The middle of the shared edge, in pixels.
                let x = (f.ex(a.0) + f.ex(a.0 + 1) + f.ex(b.0) + f.ex(b.0 + 1)) / 4;
                let y = (f.ey(a.1) + f.ey(a.1 + 1) + f.ey(b.1) + f.ey(b.1 + 1)) / 4;
                assert_ne!(
                    img.get(x as u32, y as u32),
                    WALL,
                    "seed {seed}: door {door:?} is a gap"
                );
            }
        }
        assert!(
            rooms_checked >= 6,
            "only {rooms_checked} rooms had a clear centre"
        );
    }

    #[test]
    fn the_path_is_drawn_on_its_cells_and_nowhere_else() {
        let s = scene("medium", 4);
        let with_path = MapOverlay {
            path: episode(&s).path,
            ..MapOverlay::default()
        };
        assert!(with_path.path.len() > 5);
        let plain = render_map(&s, &MapOverlay::default(), &MapStyle::default());
        let drawn = render_map(&s, &with_path, &MapStyle::default());
        let f = Layout::new(&s, &with_path, &MapStyle::default()).frame;
        for st in &with_path.path {
            let [x, y] = f.px(s.graph.position(st.node));
            assert_ne!(
                plain.get(x as u32, y as u32),
                drawn.get(x as u32, y as u32),
                "node {}",
                st.node
            );
        }
        // Rooms the path never enters look the same as without it.
        let entered: Vec<u16> = with_path
            .path
            .iter()
            .map(|st| {
                let (x, y) = s.graph.cell(st.node);
                s.house.room_at(x, y)
            })
            .collect();
        let mut same = 0;
        for room in s.house.rooms.iter().filter(|r| !entered.contains(&r.id)) {
            let r = room.rect;
            for py in f.ey(r.y0) + f.cell as i64 / 2..f.ey(r.y1) - f.cell as i64 / 2 {
                for px in f.ex(r.x0) + f.cell as i64 / 2..f.ex(r.x1) - f.cell as i64 / 2 {
                    assert_eq!(
                        plain.get(px as u32, py as u32),
                        drawn.get(px as u32, py as u32)
                    );
                    same += 1;
                }
            }
        }
        assert!(same > 0, "some room is off the path");
    }

    #[test]
    fn goal_is_outlined_view_points_ringed_start_marked() {
        let s = scene("medium", 2);
        let ep = episode(&s);
        let goal = &s.house.objects[ep.goal_objects[0] as usize];
        let marks = MapOverlay {
            goal_objects: ep.goal_objects.clone(),
            goal_view_points: ep.goal_view_points.clone(),
            ..MapOverlay::default()
        };
        let img = render_map(&s, &marks, &bare());
        let f = Layout::new(&s, &marks, &bare()).frame;
        let r = match (goal.is_blocking(), goal.wall) {
            (false, Some(side)) => f.wall_bar(&s, goal, side),
            _ => f.footprint(goal),
        };
        let g = (f.cell * 0.13).max(3.0) as i64;
        let (cx, cy) = ((r[0] + r[2]) / 2, (r[1] + r[3]) / 2);
        let around = [
            (r[0] - 2 - g / 2, cy),
            (r[2] + 1 + g / 2, cy),
            (cx, r[1] - 2 - g / 2),
            (cx, r[3] + 1 + g / 2),
        ];
        let outlined = around
            .iter()
            .filter(|&&(x, y)| img.get(x as u32, y as u32) == GOAL)
            .count();
        assert!(outlined >= 1, "goal outline around {r:?}");
        assert!(!ep.goal_view_points.is_empty());
        for &n in &ep.goal_view_points {
            let [x, y] = f.px(s.graph.position(n));
            let ring = (x + f.cell * 0.3) as u32;
            assert_eq!(img.get(ring, y as u32), GOAL, "ring around view point {n}");
        }
        let start = ep.start.unwrap();
        let started = render_map(
            &s,
            &MapOverlay {
                start: Some(start),
                ..MapOverlay::default()
            },
            &bare(),
        );
        let [x, y] = f.px(s.graph.position(start.node));
        // Behind the arrow (it points north), the disc shows its colour.
        assert_eq!(
            started.get(x as u32, (y + f.cell * 0.22) as u32),
            PATH_STOPS[0]
        );
    }

    #[test]
    fn rendering_is_deterministic() {
        let s = scene("large", 5);
        let ep = episode(&s);
        let a = render_map(&s, &ep, &MapStyle::default());
        let b = render_map(&scene("large", 5), &ep, &MapStyle::default());
        assert_eq!(a, b);
        let other = scene("large", 6);
        assert_ne!(
            a,
            render_map(&other, &episode(&other), &MapStyle::default())
        );
    }

    #[test]
    fn category_colours_are_distinct_from_each_other_and_the_rooms() {
        let d = |a: Rgb, b: Rgb| {
            let s: f32 = (0..3).map(|k| (a[k] as f32 - b[k] as f32).powi(2)).sum();
            s.sqrt()
        };
        let cats: Vec<Category> = Category::all().collect();
        for (i, &a) in cats.iter().enumerate() {
            for &b in &cats[i + 1..] {
                let dist = d(category_colour(a), category_colour(b));
                assert!(dist > 60.0, "{a} and {b} are {dist:.0} apart");
            }
            for kind in RoomType::ALL {
                let dist = d(category_colour(a), room_colour(kind));
                assert!(dist > 50.0, "{a} and the {kind} fill are {dist:.0} apart");
            }
        }
        for (i, &a) in RoomType::ALL.iter().enumerate() {
            for &b in &RoomType::ALL[i + 1..] {
                assert!(
                    d(room_colour(a), room_colour(b)) > 20.0,
                    "{a} and {b} fills"
                );
            }
        }
    }

    #[test]
    fn legend_lists_the_categories_present_and_the_markers_used() {
        let s = scene("medium", 8);
        let f = Frame::new(&s, &MapStyle::default(), 0, 0);
        let plain = legend::Legend::new(&s, &MapOverlay::default(), &MapStyle::default(), f, 400);
        let listed: Vec<Category> = plain
            .rows
            .iter()
            .filter_map(|r| match r {
                legend::Row::Item(legend::Swatch::Object(c), _) => Some(*c),
                _ => None,
            })
            .collect();
        for c in Category::all() {
            let present = s.house.objects_of(c).next().is_some();
            assert_eq!(listed.contains(&c), present, "{c}");
        }
        let has = |l: &legend::Legend, w: legend::Swatch| {
            l.rows
                .iter()
                .any(|r| matches!(r, legend::Row::Item(x, _) if *x == w))
        };
        assert!(!has(&plain, legend::Swatch::Start) && !has(&plain, legend::Swatch::Goal));
        let ep = episode(&s);
        let full = legend::Legend::new(&s, &ep, &MapStyle::default(), f, 400);
        for w in [
            legend::Swatch::Start,
            legend::Swatch::Path,
            legend::Swatch::End,
            legend::Swatch::Goal,
            legend::Swatch::ViewPoint,
        ] {
            assert!(has(&full, w), "{w:?}");
        }
        assert!(!has(&full, legend::Swatch::Distractor));
        assert!(full.height <= 400 || full.rows.len() * 16 > 400);
    }

    #[test]
    fn ids_the_scene_lacks_are_left_out() {
        let s = scene("tiny", 1);
        let bogus = MapOverlay {
            start: Some(AgentState {
                node: 1_000_000,
                heading: 7,
            }),
            path: vec![AgentState {
                node: u32::MAX,
                heading: 0,
            }],
            goal_view_points: vec![1_000_000],
            goal_objects: vec![1_000_000],
            distractor_objects: vec![u32::MAX],
            ..MapOverlay::default()
        };
        let plain = render_map(&s, &MapOverlay::default(), &MapStyle::default());
        assert_eq!(render_map(&s, &bogus, &MapStyle::default()), plain);
    }

    #[test]
    fn style_is_validated_and_read_strictly() {
        assert!(MapStyle::default().validate().is_ok());
        let err = MapStyle {
            pixels_per_metre: 0,
            ..MapStyle::default()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("map.pixels_per_metre") && err.contains("8..=200"),
            "{err}"
        );
        let style: MapStyle = serde_json::from_str(r#"{"show_nodes": false}"#).unwrap();
        assert_eq!(style.pixels_per_metre, 40);
        assert!(!style.show_nodes);
        assert!(serde_json::from_str::<MapStyle>(r#"{"scale": 3}"#).is_err());
    }

    #[test]
    fn wrap_breaks_between_words() {
        let w = Canvas::text_width("a bb", SMALL);
        assert_eq!(
            wrap("a bb ccc dddd", w, SMALL, false),
            vec!["a bb", "ccc", "dddd"]
        );
        let x = Canvas::text_width("x", SMALL);
        assert_eq!(
            wrap("unbreakableword x", x, SMALL, false),
            vec!["unbreakableword", "x"]
        );
        assert_eq!(wrap("", 10, SMALL, false), vec![""]);
    }
}
