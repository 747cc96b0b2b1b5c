//! Object categories and room types.
//!
//! The 21 object categories are SoundSpaces' semantic audio-visual navigation set
//! (docs/ARCHITECTURE.md §2), in its order; a category's semantic id is its index + 1 (0 is
//! background). Room types are the seven of the embedded houses. Both parse from
//! their snake_case names with a clear error for an unknown one.

use serde::{Deserialize, Serialize};

use crate::{Result, SimError};

/// Number of object categories (SoundSpaces' SAVNav set).
pub const NUM_CATEGORIES: usize = 21;

/// Category names in SoundSpaces' order.
pub const CATEGORY_NAMES: [&str; NUM_CATEGORIES] = [
    "chair",
    "table",
    "picture",
    "cabinet",
    "cushion",
    "sofa",
    "bed",
    "chest_of_drawers",
    "plant",
    "sink",
    "toilet",
    "stool",
    "towel",
    "tv_monitor",
    "shower",
    "bathtub",
    "counter",
    "fireplace",
    "gym_equipment",
    "seating",
    "clothes",
];

/// One of the 21 object categories; the index into [`CATEGORY_NAMES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Category(u8);

impl Category {
    /// All categories in order.
    pub fn all() -> impl Iterator<Item = Category> {
        (0..NUM_CATEGORIES as u8).map(Category)
    }

    /// The category with index `index` (0..21).
    pub fn from_index(index: usize) -> Result<Category> {
        if index < NUM_CATEGORIES {
            Ok(Category(index as u8))
        } else {
            Err(SimError::config(
                "category",
                index,
                "category indices are 0..21",
            ))
        }
    }

    /// Parses a snake_case category name (`"tv_monitor"`).
    pub fn from_name(name: &str) -> Result<Category> {
        CATEGORY_NAMES
            .iter()
            .position(|n| *n == name)
            .map(|i| Category(i as u8))
            .ok_or_else(|| SimError::UnknownName {
                kind: "category",
                name: name.to_string(),
                allowed: CATEGORY_NAMES.join(", "),
            })
    }

    /// Index 0..21.
    pub fn index(self) -> usize {
        self.0 as usize
    }

    /// Semantic id as the semantic sensor writes it (1..=21; 0 is background).
    pub fn semantic_id(self) -> u8 {
        self.0 + 1
    }

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        CATEGORY_NAMES[self.0 as usize]
    }

    /// The name as words ("tv monitor"), for instructions and labels.
    pub fn words(self) -> String {
        self.name().replace('_', " ")
    }
}

impl std::fmt::Display for Category {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Serialize for Category {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Category {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        Category::from_name(&name).map_err(serde::de::Error::custom)
    }
}

/// The room types of the embedded houses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomType {
    Bedroom,
    Kitchen,
    Bathroom,
    LivingRoom,
    DiningRoom,
    Office,
    Hallway,
}

impl RoomType {
    /// All room types.
    pub const ALL: [RoomType; 7] = [
        RoomType::Bedroom,
        RoomType::Kitchen,
        RoomType::Bathroom,
        RoomType::LivingRoom,
        RoomType::DiningRoom,
        RoomType::Office,
        RoomType::Hallway,
    ];

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            RoomType::Bedroom => "bedroom",
            RoomType::Kitchen => "kitchen",
            RoomType::Bathroom => "bathroom",
            RoomType::LivingRoom => "living_room",
            RoomType::DiningRoom => "dining_room",
            RoomType::Office => "office",
            RoomType::Hallway => "hallway",
        }
    }

    /// The name as words ("living room").
    pub fn words(self) -> &'static str {
        match self {
            RoomType::LivingRoom => "living room",
            RoomType::DiningRoom => "dining room",
            other => other.name(),
        }
    }

    /// Parses a snake_case room-type name.
    pub fn from_name(name: &str) -> Result<RoomType> {
        RoomType::ALL
            .iter()
            .copied()
            .find(|r| r.name() == name)
            .ok_or_else(|| SimError::UnknownName {
                kind: "room type",
                name: name.to_string(),
                allowed: RoomType::ALL.map(|r| r.name()).join(", "),
            })
    }
}

impl std::fmt::Display for RoomType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_errors() {
        for c in Category::all() {
            assert_eq!(Category::from_name(c.name()).unwrap(), c);
            assert_eq!(c.semantic_id() as usize, c.index() + 1);
        }
        let err = Category::from_name("lamp").unwrap_err().to_string();
        assert!(err.contains("unknown category `lamp`"), "{err}");
        assert!(err.contains("tv_monitor"), "{err}");
        assert!(Category::from_index(21).is_err());
        for r in RoomType::ALL {
            assert_eq!(RoomType::from_name(r.name()).unwrap(), r);
        }
        assert!(RoomType::from_name("garage").is_err());
    }

    #[test]
    fn category_serializes_as_its_name() {
        let c = Category::from_name("chest_of_drawers").unwrap();
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(s, "\"chest_of_drawers\"");
        let back: Category = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        assert!(serde_json::from_str::<Category>("\"lamp\"").is_err());
    }
}
