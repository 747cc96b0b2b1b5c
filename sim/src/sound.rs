//! Which sound clips an episode may use.
//!
//! Every category has [`CLIPS_PER_CATEGORY`] synthetic source clips (the `audio`
//! module makes them). The first [`HEARD_CLIPS`] are the *heard* clips, used for
//! training; the rest are *unheard*, kept for val/test, as SoundSpaces evaluates SAVi
//! on sounds never heard in training. Which set an episode set draws from is a
//! property of the episode set ([`SoundSplit`]).

use serde::{Deserialize, Serialize};

use crate::{Result, SimError};

/// Clips per category.
pub const CLIPS_PER_CATEGORY: u32 = 6;
/// Clips `0..HEARD_CLIPS` are heard (train); `HEARD_CLIPS..CLIPS_PER_CATEGORY` unheard.
pub const HEARD_CLIPS: u32 = 4;

/// The clip set of an episode set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SoundSplit {
    Heard,
    Unheard,
}

impl SoundSplit {
    /// The clip indices of this set.
    pub fn clips(self) -> std::ops::Range<u32> {
        match self {
            SoundSplit::Heard => 0..HEARD_CLIPS,
            SoundSplit::Unheard => HEARD_CLIPS..CLIPS_PER_CATEGORY,
        }
    }

    /// Whether a clip index belongs to this set.
    pub fn contains(self, clip: u32) -> bool {
        self.clips().contains(&clip)
    }

    /// Parses `heard` / `unheard`.
    pub fn name(self) -> &'static str {
        match self {
            SoundSplit::Heard => "heard",
            SoundSplit::Unheard => "unheard",
        }
    }

    pub fn from_name(name: &str) -> Result<SoundSplit> {
        match name {
            "heard" => Ok(SoundSplit::Heard),
            "unheard" => Ok(SoundSplit::Unheard),
            other => Err(SimError::UnknownName {
                kind: "sound split",
                name: other.to_string(),
                allowed: "heard, unheard".to_string(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heard_and_unheard_are_disjoint_and_cover_all_clips() {
        let heard: Vec<u32> = SoundSplit::Heard.clips().collect();
        let unheard: Vec<u32> = SoundSplit::Unheard.clips().collect();
        assert!(!heard.is_empty() && !unheard.is_empty());
        assert!(heard.iter().all(|c| !unheard.contains(c)));
        assert_eq!(heard.len() + unheard.len(), CLIPS_PER_CATEGORY as usize);
        assert!(SoundSplit::from_name("loud").is_err());
    }
}
