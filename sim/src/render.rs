//! The CPU renderer of the embedded simulator: egocentric RGB, depth and semantic views.
//!
//! A pinhole camera at eye height looks along one of the agent's headings (or any yaw).
//! Each image column casts one ray through the cell grid (DDA, stopping at the first
//! wall edge) and collects the object boxes it passes; each pixel row then takes the
//! nearest surface its 3D ray meets: a wall, the floor, the ceiling, or a face of an
//! object box (sides, top, bottom), with the box's own height range, so a low table
//! lets the wall behind it show above its top and a tall cabinet hides it.
//!
//! Outputs go into caller-provided slices, each optional ([`ViewMut`]): `rgb` (u8,
//! H×W×3, colours by room surface and object category, textured and shaded by
//! distance), `depth` (f32, H×W, z-depth along the optical axis divided by
//! `max_depth` and clipped to [0, 1], like Habitat) and `semantic` (u8, H×W, the
//! category's semantic id 1..=21, 0 for walls, floor and ceiling).
//!
//! [`ViewCache`] keeps rendered views keyed by (node, heading): the agent only stands
//! on graph nodes facing one of four headings, so after warm-up a step is a copy.
//! Not here: pictures of views for people and top-down maps (`descrl-viz`), sensors
//! other than vision (see `audio`), GPU rendering.

use serde::{Deserialize, Serialize};

use crate::{Result, SimError};

mod bench;
mod cache;
mod renderer;
mod shade;
#[cfg(test)]
mod view_tests;

pub use bench::bench_frames_per_sec;
pub use cache::ViewCache;
pub use renderer::Renderer;

/// Largest supported resolution (pixels a side); the per-column scratch lives on the stack.
pub const MAX_RESOLUTION: u32 = 1024;

/// The camera of the egocentric views. Defaults: 128 px, 90° horizontal field of view,
/// eye at 1.25 m, walls 2.5 m high, depth normalised over 0–10 m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Pixels a side; the image is square (default 128).
    pub resolution: u32,
    /// Horizontal field of view, degrees (default 90). The vertical one follows from the
    /// square aspect (equal to the horizontal one).
    pub hfov_deg: f32,
    /// Height of the camera above the floor, metres (default 1.25).
    pub eye_height: f32,
    /// Height of walls and ceiling, metres (default 2.5).
    pub wall_height: f32,
    /// Depth that maps to 1.0 in the depth image, metres (default 10, as Habitat).
    pub max_depth: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            resolution: 128,
            hfov_deg: 90.0,
            eye_height: 1.25,
            wall_height: 2.5,
            max_depth: 10.0,
        }
    }
}

impl CameraConfig {
    /// Checks every field; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<()> {
        if !(8..=MAX_RESOLUTION).contains(&self.resolution) {
            return Err(SimError::config(
                "camera.resolution",
                self.resolution,
                "must be in 8..=1024 pixels",
            ));
        }
        if !(self.hfov_deg > 10.0 && self.hfov_deg < 170.0) {
            return Err(SimError::config(
                "camera.hfov_deg",
                self.hfov_deg,
                "must be in (10, 170) degrees",
            ));
        }
        if !(self.wall_height.is_finite() && self.wall_height > 0.0) {
            return Err(SimError::config(
                "camera.wall_height",
                self.wall_height,
                "must be a finite number of metres > 0",
            ));
        }
        if !(self.eye_height > 0.0 && self.eye_height < self.wall_height) {
            return Err(SimError::config(
                "camera.eye_height",
                self.eye_height,
                "must be > 0 and below camera.wall_height",
            ));
        }
        if !(self.max_depth.is_finite() && self.max_depth > 0.0) {
            return Err(SimError::config(
                "camera.max_depth",
                self.max_depth,
                "must be a finite number of metres > 0",
            ));
        }
        Ok(())
    }

    /// Pixels per image (resolution²).
    pub fn pixels(&self) -> usize {
        self.resolution as usize * self.resolution as usize
    }
}

/// Where a render writes: any of the three outputs may be left out, and a left-out
/// output costs nothing. Lengths: `rgb` H×W×3, `depth` and `semantic` H×W, row-major,
/// row 0 at the top, column 0 at the left.
#[derive(Debug, Default)]
pub struct ViewMut<'a> {
    pub rgb: Option<&'a mut [u8]>,
    pub depth: Option<&'a mut [f32]>,
    pub semantic: Option<&'a mut [u8]>,
}

impl ViewMut<'_> {
    /// Which outputs are asked for: (rgb, depth, semantic).
    pub fn wanted(&self) -> (bool, bool, bool) {
        (
            self.rgb.is_some(),
            self.depth.is_some(),
            self.semantic.is_some(),
        )
    }

    /// Checks the slice lengths against the camera; the error names the field and the
    /// expected length.
    pub fn check(&self, camera: &CameraConfig) -> Result<()> {
        let n = camera.pixels();
        let r = camera.resolution;
        let check = |field: &str, got: Option<usize>, expected: usize, shape: String| match got {
            Some(got) if got != expected => Err(SimError::config(
                field,
                format!("a slice of length {got}"),
                &format!("expected length {expected} ({shape})"),
            )),
            _ => Ok(()),
        };
        check(
            "view.rgb",
            self.rgb.as_ref().map(|s| s.len()),
            n * 3,
            format!("{r}×{r}×3 u8"),
        )?;
        check(
            "view.depth",
            self.depth.as_ref().map(|s| s.len()),
            n,
            format!("{r}×{r} f32"),
        )?;
        check(
            "view.semantic",
            self.semantic.as_ref().map(|s| s.len()),
            n,
            format!("{r}×{r} u8"),
        )
    }
}

/// An owned view with all three outputs, for callers that keep frames (tests, pictures,
/// the oracle's future windows).
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub resolution: u32,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub semantic: Vec<u8>,
}

impl View {
    /// A zeroed view for `camera`.
    pub fn new(camera: &CameraConfig) -> View {
        let n = camera.pixels();
        View {
            resolution: camera.resolution,
            rgb: vec![0; n * 3],
            depth: vec![0.0; n],
            semantic: vec![0; n],
        }
    }

    /// All three outputs as a [`ViewMut`].
    pub fn as_mut(&mut self) -> ViewMut<'_> {
        ViewMut {
            rgb: Some(&mut self.rgb),
            depth: Some(&mut self.depth),
            semantic: Some(&mut self.semantic),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_config_defaults_validate_and_bad_fields_are_named() {
        let c = CameraConfig::default();
        c.validate().unwrap();
        let bad = [
            (
                CameraConfig {
                    resolution: 4,
                    ..c.clone()
                },
                "camera.resolution",
            ),
            (
                CameraConfig {
                    hfov_deg: 170.0,
                    ..c.clone()
                },
                "camera.hfov_deg",
            ),
            (
                CameraConfig {
                    eye_height: 2.5,
                    ..c.clone()
                },
                "camera.eye_height",
            ),
            (
                CameraConfig {
                    wall_height: f32::NAN,
                    ..c.clone()
                },
                "camera.wall_height",
            ),
            (
                CameraConfig {
                    max_depth: 0.0,
                    ..c.clone()
                },
                "camera.max_depth",
            ),
        ];
        for (config, field) in bad {
            let err = config.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
        let parsed: CameraConfig = serde_json::from_str(r#"{"resolution": 64}"#).unwrap();
        assert_eq!(parsed.resolution, 64);
        assert_eq!(parsed.hfov_deg, 90.0);
        assert!(serde_json::from_str::<CameraConfig>(r#"{"fov": 90}"#).is_err());
    }

    #[test]
    fn wrong_slice_lengths_name_the_field_and_the_expected_length() {
        let camera = CameraConfig {
            resolution: 16,
            ..Default::default()
        };
        let mut rgb = vec![0u8; 16 * 16 * 3];
        let mut depth = vec![0f32; 16 * 16 - 1];
        let view = ViewMut {
            rgb: Some(&mut rgb),
            depth: Some(&mut depth),
            semantic: None,
        };
        let err = view.check(&camera).unwrap_err().to_string();
        assert!(err.contains("view.depth"), "{err}");
        assert!(err.contains("expected length 256"), "{err}");
        assert!(err.contains("255"), "{err}");
        let ok = ViewMut {
            rgb: Some(&mut rgb),
            ..Default::default()
        };
        ok.check(&camera).unwrap();
    }
}
