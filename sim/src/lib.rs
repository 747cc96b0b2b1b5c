//! `descrl-sim`: the embedded navigation simulator of DescRL.
//!
//! It stands in for Habitat/SoundSpaces on Matterport3D (which cannot be shipped):
//! procedural houses, a SoundSpaces-style navigation grid, the navigation tasks of the
//! paper (SAVNav, AudioNav, ObjNav, VLN) plus CartPole-v1 for checking the learner,
//! episode sets, the speaker dataset for phase 1, the shortest-path oracle, the
//! metrics (SR, SPL, SNA, DTG, SWS, NE). Its pictures (maps, views, spectrograms) are
//! drawn by `descrl-viz`.
//!
//! It does not depend on tch: it builds and tests in seconds.

pub mod audio;
pub mod cartpole;
pub mod category;
pub mod env;
pub mod episode;
pub mod error;
pub mod graph;
pub mod house;
pub mod metrics;
pub mod obs;
pub mod oracle;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sensors;
pub mod sound;
pub mod speaker;
pub mod split;
pub mod task;
pub mod vec_env;

pub use error::{Result, SimError};
