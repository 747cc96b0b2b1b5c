//! `descrl-viz`: the pictures people look at.
//!
//! Top-down maps of a house with an episode on it ([`map`]), the agent's views
//! ([`views`]: RGB, depth, semantic), its hearing ([`spectrogram`]) and learning curves
//! ([`curves`], drawn with plotters). Everything is drawn on a [`canvas::Canvas`]:
//! an `image` buffer, imageproc's shapes and DejaVu Sans (TrueType, shipped in
//! `viz/fonts/`). The simulator does not depend on this crate; the tools that write
//! pictures (`descrl-sim`, `descrl-learner describe`, `plot`, `experiment report`) do.

pub mod canvas;
pub mod curves;
pub mod map;
pub mod spectrogram;
pub mod views;

pub use canvas::{save_png, Canvas, Rgb};
pub use image::RgbImage;
pub use map::{render_map, MapOverlay, MapStyle};
pub use spectrogram::spectrogram_image;
pub use views::{depth_image, rgb_image, semantic_image};
