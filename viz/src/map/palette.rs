//! The map's colours: a pastel fill per room type, 21 far-apart colours for the
//! object categories, and the colours of the walls, text and episode markers.

use crate::canvas::{darken, lerp_rgb, luminance, Rgb};
use descrl_sim::category::{Category, RoomType, NUM_CATEGORIES};

pub(super) const BACKGROUND: Rgb = [250, 250, 247];
pub(super) const TEXT: Rgb = [33, 35, 41];
pub(super) const MUTED: Rgb = [102, 107, 118];
pub(super) const WALL: Rgb = [46, 49, 57];
pub(super) const NODE: Rgb = [120, 126, 138];
pub(super) const WHITE: Rgb = [255, 255, 255];
/// The goal: object outline and view-point rings.
pub(super) const GOAL: Rgb = [0, 158, 72];
/// Distractor mark (dashed outline).
pub(super) const DISTRACTOR: Rgb = [235, 120, 0];
/// The path gradient: start, middle, end.
pub(super) const PATH_STOPS: [Rgb; 3] = [[28, 78, 216], [147, 51, 234], [225, 29, 72]];

/// The pastel fill of a room type.
pub fn room_colour(kind: RoomType) -> Rgb {
    match kind {
        RoomType::Bedroom => [222, 214, 245],
        RoomType::Kitchen => [252, 238, 190],
        RoomType::Bathroom => [200, 233, 245],
        RoomType::LivingRoom => [212, 238, 205],
        RoomType::DiningRoom => [250, 218, 200],
        RoomType::Office => [245, 212, 228],
        RoomType::Hallway => [228, 226, 220],
    }
}

/// The colour of a room type's label: its fill, much darker.
pub fn room_label_colour(kind: RoomType) -> Rgb {
    darken(room_colour(kind), 0.38)
}

/// The colour of an object category; the 21 colours are far apart from each other and
/// from the room fills.
pub fn category_colour(category: Category) -> Rgb {
    pub(super) const COLOURS: [Rgb; NUM_CATEGORIES] = [
        [245, 130, 49],  // chair: orange
        [120, 72, 30],   // table: brown
        [240, 50, 230],  // picture: magenta
        [128, 128, 0],   // cabinet: olive
        [250, 160, 200], // cushion: pink
        [220, 25, 60],   // sofa: red
        [67, 99, 216],   // bed: blue
        [128, 0, 0],     // chest_of_drawers: maroon
        [60, 180, 75],   // plant: green
        [66, 212, 244],  // sink: cyan
        [70, 153, 144],  // toilet: teal
        [200, 160, 0],   // stool: dark yellow
        [255, 225, 25],  // towel: yellow
        [145, 30, 180],  // tv_monitor: purple
        [0, 0, 128],     // shower: navy
        [150, 200, 255], // bathtub: light blue
        [140, 140, 140], // counter: grey
        [40, 40, 40],    // fireplace: black
        [190, 239, 69],  // gym_equipment: lime
        [255, 120, 110], // seating: salmon
        [175, 130, 255], // clothes: lavender
    ];
    COLOURS[category.index()]
}

/// A label short enough for a one-cell object.
pub(super) fn short_name(category: Category) -> &'static str {
    match category.name() {
        "picture" => "pic",
        "cabinet" => "cab",
        "cushion" => "cush",
        "chest_of_drawers" => "chest",
        "toilet" => "wc",
        "tv_monitor" => "tv",
        "shower" => "shwr",
        "bathtub" => "tub",
        "counter" => "cntr",
        "fireplace" => "fire",
        "gym_equipment" => "gym",
        "seating" => "seat",
        "clothes" => "cloth",
        other => other,
    }
}

/// The colour of the path at fraction `t` of its length.
pub(super) fn path_colour(t: f32) -> Rgb {
    if t < 0.5 {
        lerp_rgb(PATH_STOPS[0], PATH_STOPS[1], t * 2.0)
    } else {
        lerp_rgb(PATH_STOPS[1], PATH_STOPS[2], t * 2.0 - 1.0)
    }
}

/// Text colour that reads over `background`.
pub(super) fn ink_on(background: Rgb) -> Rgb {
    if luminance(background) > 0.55 {
        TEXT
    } else {
        WHITE
    }
}
