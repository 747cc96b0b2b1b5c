//! Labels on the map: each room's type and id inside the room, each object's category
//! on or beside it, placed where they cover no object and no other label.
//!
//! Placement is greedy and deterministic: rooms first, then goal objects, distractors,
//! and the rest from the largest object down. A label that fits nowhere is left out
//! (the legend still names the colour), except a goal's, which goes where it covers
//! least.

use super::frame::{grow, inside, shift_into, Frame, Taken};
use super::palette::{category_colour, ink_on, room_colour, room_label_colour, short_name};
use super::palette::{DISTRACTOR, GOAL, TEXT, WHITE};
use crate::canvas::{Canvas, SMALL};
use descrl_sim::house::Object;
use descrl_sim::scene::Scene;

/// A room's name when it fits large (bold).
const ROOM: f32 = 15.0;
/// Space between the lines of a label block.
const LINE_GAP: i64 = 1;

/// One line of a label block: text and size (sizes above [`SMALL`] are bold).
type Line = (String, f32);

fn line_width((text, size): &Line) -> i64 {
    if *size > SMALL {
        Canvas::text_bold_width(text, *size)
    } else {
        Canvas::text_width(text, *size)
    }
}

fn block_size(lines: &[Line]) -> (i64, i64) {
    let w = lines.iter().map(line_width).max().unwrap_or(0);
    let h = lines.iter().map(|(_, s)| s.ceil() as i64).sum::<i64>()
        + LINE_GAP * (lines.len() as i64 - 1).max(0);
    (w, h)
}

/// The room's name and id, centred on a horizontal cell edge inside the room (between
/// two rows of node dots), as near the room's centre as objects allow.
pub(super) fn rooms(
    img: &mut Canvas,
    scene: &Scene,
    f: &Frame,
    taken: &mut Taken,
    near_path: &Taken,
) {
    let house = &scene.house;
    let pad = (2, 2);
    for room in &house.rooms {
        let r = room.rect;
        let bounds = inner_bounds(f, r);
        let words = room.kind.words();
        let id = format!("#{}", room.id);
        let mut options: Vec<Vec<Line>> = vec![
            vec![(words.to_string(), ROOM), (id.clone(), SMALL)],
            vec![(words.to_string(), SMALL), (id.clone(), SMALL)],
        ];
        let mut wrapped: Vec<Line> = words.split(' ').map(|w| (w.to_string(), SMALL)).collect();
        wrapped.push((id.clone(), SMALL));
        options.push(wrapped);
        options.push(vec![(id, SMALL)]);
        // The largest label that fits clear of objects and the path; failing that, the
        // one covering least (objects first, then the path). The id alone is the last
        // resort, taken only when every name covers an object.
        let centre = [(f.ex(r.x0) + f.ex(r.x1)) / 2, (f.ey(r.y0) + f.ey(r.y1)) / 2];
        let id_only = options.len() - 1;
        let mut chosen: Option<(Score, [i64; 4], Vec<Line>)> = None;
        for (k, lines) in options.into_iter().enumerate() {
            if k == id_only && chosen.as_ref().is_some_and(|(b, _, _)| b.0 == 0) {
                break;
            }
            let (w, h) = block_size(&lines);
            let (bw, bh) = (w + 2 * pad.0, h + 2 * pad.1);
            let Some((score, rect)) = best_spot(f, r, bounds, centre, (bw, bh), taken, near_path)
            else {
                continue;
            };
            let better = chosen
                .as_ref()
                .is_none_or(|(b, _, _)| (score.0, score.1) < (b.0, b.1));
            if better {
                chosen = Some((score, rect, lines));
            }
            if score.0 == 0 && score.1 == 0 {
                break;
            }
        }
        let Some((_, rect, lines)) = chosen else {
            continue;
        };
        let fill = room_colour(room.kind);
        img.rounded_rect(
            [
                rect[0] as f32,
                rect[1] as f32,
                rect[2] as f32,
                rect[3] as f32,
            ],
            3.0,
            fill,
            0.85,
        );
        let ink = room_label_colour(room.kind);
        let mut y = rect[1] + pad.1;
        let cx = (rect[0] + rect[2]) / 2;
        for line in &lines {
            let (text, size) = line;
            let tw = line_width(line);
            if *size > SMALL {
                img.text_bold(cx - tw / 2, y, text, *size, ink);
            } else {
                img.text(cx - tw / 2, y, text, *size, ink);
            }
            y += size.ceil() as i64 + LINE_GAP;
        }
        taken.push(rect, Taken::SOLID);
    }
}

/// How good a room-label spot is, lower first: pixels over objects and labels, pixels
/// over the path, whether it sits on a row of node dots, squared distance from the
/// room's centre.
type Score = (i64, i64, i64, i64);

/// The best spot for a `size` block in room `r`: centred on a horizontal cell edge
/// (between two rows of node dots) or, failing that, on a row, at half-cell steps.
fn best_spot(
    f: &Frame,
    r: descrl_sim::house::CellRect,
    bounds: [i64; 4],
    centre: [i64; 2],
    size: (i64, i64),
    taken: &Taken,
    near_path: &Taken,
) -> Option<(Score, [i64; 4])> {
    let (w, h) = size;
    let mut ys: Vec<(i64, i64)> = (r.y0 + 1..r.y1).map(|y| (f.ey(y), 0)).collect();
    ys.extend((r.y0..r.y1).map(|y| ((f.ey(y) + f.ey(y + 1)) / 2, 1)));
    let step = ((f.cell / 2.0).round() as i64).max(1);
    let mut xs = vec![centre[0]];
    let mut x = bounds[0] + w / 2;
    while x + w - w / 2 <= bounds[2] {
        xs.push(x);
        x += step;
    }
    xs.push(bounds[2] - w + w / 2);
    let mut best: Option<(Score, [i64; 4])> = None;
    for &(y, on_dots) in &ys {
        for &x in &xs {
            let rect = [x - w / 2, y - h / 2, x - w / 2 + w, y - h / 2 + h];
            if !inside(rect, bounds) {
                continue;
            }
            let score = (
                taken.overlap(rect, None),
                near_path.overlap(rect, None),
                on_dots,
                (x - centre[0]).pow(2) + (y - centre[1]).pow(2),
            );
            if best.is_none_or(|(b, _)| score < b) {
                best = Some((score, rect));
            }
        }
    }
    best
}

/// How an object's label looks.
#[derive(Clone, Copy, PartialEq)]
enum Role {
    Goal,
    Distractor,
    Plain,
}

/// Category labels: inside the footprint when they fit, else on a plate beside it.
pub(super) fn objects(
    img: &mut Canvas,
    scene: &Scene,
    f: &Frame,
    taken: &mut Taken,
    near_path: &Taken,
    goals: &[&Object],
    distractors: &[&Object],
) {
    let house = &scene.house;
    let role = |o: &Object| {
        if goals.iter().any(|g| g.id == o.id) {
            Role::Goal
        } else if distractors.iter().any(|d| d.id == o.id) {
            Role::Distractor
        } else {
            Role::Plain
        }
    };
    let mut order: Vec<&Object> = house.objects.iter().collect();
    order.sort_by_key(|o| {
        let rank = match role(o) {
            Role::Goal => 0,
            Role::Distractor => 1,
            Role::Plain => 2,
        };
        (
            rank,
            std::cmp::Reverse((o.size[0] * o.size[1] * 1e4) as i64),
            o.id,
        )
    });
    let (mw, mh) = f.size();
    let map = [f.ox, f.oy, f.ox + mw, f.oy + mh];
    for o in order {
        let role = role(o);
        let r = match (o.is_blocking(), o.wall) {
            (false, Some(side)) => f.wall_bar(scene, o, side),
            _ => f.footprint(o),
        };
        let bounds = inner_bounds(f, house.rooms[o.room as usize].rect);
        let words = o.category.words();
        let short = short_name(o.category);
        // The goal is always named in full, as the title names it.
        let texts: Vec<&str> = if words == short || role == Role::Goal {
            vec![words.as_str()]
        } else {
            vec![words.as_str(), short]
        };
        let own = Some(o.id as usize);
        let mut placed: Option<([i64; 4], &str, bool)> = None;
        // A free spot under the path (for goals and distractors), and for goals the
        // least covering spot on the map, in the room if possible.
        let mut on_path: Option<([i64; 4], &str)> = None;
        let mut fallback: Option<((bool, i64), [i64; 4], &str)> = None;
        'texts: for text in &texts {
            let tw = Canvas::text_width(text, SMALL);
            let th = SMALL.ceil() as i64;
            let (pw, ph) = (tw + 4, th + 3);
            let (cx, cy) = ((r[0] + r[2]) / 2, (r[1] + r[3]) / 2);
            // Inside the footprint, when it fits with a little room to spare.
            if o.is_blocking() && pw <= r[2] - r[0] && ph <= r[3] - r[1] {
                let rect = [cx - pw / 2, cy - ph / 2, cx - pw / 2 + pw, cy - ph / 2 + ph];
                if taken.overlap(rect, own) == 0 {
                    // On its own object the label stays even where the path runs over it.
                    placed = Some((rect, text, true));
                    break 'texts;
                }
            }
            // Beside the object; a goal's or distractor's label may also stand a little
            // off, past the view-point rings, since its plate colour ties it to the mark.
            let gaps: &[i64] = match role {
                Role::Plain => &[2],
                _ => &[2, (f.cell * 0.75).round() as i64],
            };
            let candidates = gaps.iter().flat_map(|&g| {
                [
                    [cx - pw / 2, r[3] + g, cx - pw / 2 + pw, r[3] + g + ph],
                    [cx - pw / 2, r[1] - g - ph, cx - pw / 2 + pw, r[1] - g],
                    [r[2] + g, cy - ph / 2, r[2] + g + pw, cy - ph / 2 + ph],
                    [r[0] - g - pw, cy - ph / 2, r[0] - g, cy - ph / 2 + ph],
                ]
            });
            for rect in candidates {
                // Slid along the wall when it would stick out of the room; never over
                // its own object.
                let rect = shift_into(rect, bounds);
                let overlap = taken.overlap(rect, None);
                if overlap == 0 && inside(rect, bounds) {
                    if near_path.overlap(rect, None) == 0 {
                        placed = Some((rect, text, false));
                        break 'texts;
                    }
                    on_path = on_path.or(Some((rect, text)));
                }
                let score = (!inside(rect, bounds), overlap);
                if inside(rect, map) && fallback.is_none_or(|(b, _, _)| score < b) {
                    fallback = Some((score, rect, text));
                }
            }
        }
        if placed.is_none() && role != Role::Plain {
            placed = on_path.map(|(rect, text)| (rect, text, false));
        }
        if placed.is_none() && role == Role::Goal {
            placed = fallback.map(|(_, rect, text)| (rect, text, false));
        }
        let Some((rect, text, on_object)) = placed else {
            continue;
        };
        let [x0, y0, x1, y1] = rect.map(|v| v as f32);
        let ink = match (role, on_object) {
            (Role::Goal, _) => {
                img.rounded_rect([x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0], 3.0, GOAL, 1.0);
                WHITE
            }
            (Role::Distractor, _) => {
                img.rounded_rect(
                    [x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0],
                    3.0,
                    DISTRACTOR,
                    1.0,
                );
                TEXT
            }
            (Role::Plain, true) => ink_on(category_colour(o.category)),
            (Role::Plain, false) => {
                img.rounded_rect([x0, y0, x1, y1], 2.0, WHITE, 0.8);
                TEXT
            }
        };
        img.text(rect[0] + 2, rect[1] + 1, text, SMALL, ink);
        taken.push(grow(rect, 1), Taken::SOLID);
    }
}

/// The part of a room's cells that its walls leave free, pixels.
fn inner_bounds(f: &Frame, r: descrl_sim::house::CellRect) -> [i64; 4] {
    let inset = |outer: bool| {
        if outer {
            f.outer_wall / 2 + 1
        } else {
            f.wall / 2 + 1
        }
    };
    [
        f.ex(r.x0) + inset(r.x0 == 0),
        f.ey(r.y0) + inset(r.y0 == 0),
        f.ex(r.x1) - inset(r.x1 == f.cells.0),
        f.ey(r.y1) - inset(r.y1 == f.cells.1),
    ]
}
