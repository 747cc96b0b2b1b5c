//! The input of one label: a window of frames for one of the paper's three variants
//! (§3.4): the past k+1 frames V_{t-k..t} (P-DescRL), the future k+1 frames V_{t..t+k}
//! along the shortest path to the goal (F-DescRL), or both (PF-DescRL).
//!
//! A [`Frame`] is plain data (an RGB image, optional scene facts, the action taken), so
//! the actor, the dataset builder, or a test can make one without the simulator's
//! types of state. Not here: cutting windows out of rollouts (the actor does that).

use descrl_sim::category::{Category, RoomType};
use descrl_sim::graph::Action;

use super::config::InputMode;
use super::error::VlmError;

/// Which part of the trajectory the description is about (paper §3.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Variant {
    /// What the agent did: the frames up to now (P-DescRL).
    Past,
    /// What the agent should do: the frames along the shortest path from now
    /// (F-DescRL; train time only).
    Future,
    /// Both (PF-DescRL).
    PastFuture,
}

impl Variant {
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Past => "past",
            Variant::Future => "future",
            Variant::PastFuture => "past-future",
        }
    }
}

/// Where an object is in the agent's view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Left,
    Ahead,
    Right,
}

impl Side {
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Left => "to the left",
            Side::Ahead => "ahead",
            Side::Right => "to the right",
        }
    }
}

/// One object in view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectInView {
    pub category: Category,
    /// Distance from the agent, in metres.
    pub distance_m: f32,
    pub side: Side,
}

/// What is true of one frame, for the `scene-text` input mode: the privileged facts a
/// simulator knows (the speaker dataset's kind of facts, docs/ARCHITECTURE.md §4.6).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneFacts {
    /// The room the agent is in, if known.
    pub room: Option<RoomType>,
    /// Objects in view, nearest first is best (the account lists them in this order).
    pub objects: Vec<ObjectInView>,
}

/// One observation of a window.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// RGB pixels, row-major, height × width × 3 (`shape`).
    pub rgb: Vec<u8>,
    /// `[height, width, channels]` of `rgb`.
    pub shape: [usize; 3],
    /// Scene facts; required in `scene-text` mode, ignored in image mode.
    pub scene: Option<SceneFacts>,
    /// The action taken in this frame's state; `None` for the last frame of a window
    /// whose next action is not known yet.
    pub action: Option<Action>,
}

impl Frame {
    /// A frame from an RGB image of `height` × `width`.
    pub fn new(rgb: Vec<u8>, height: usize, width: usize) -> Frame {
        Frame {
            rgb,
            shape: [height, width, 3],
            scene: None,
            action: None,
        }
    }

    pub fn with_scene(mut self, scene: SceneFacts) -> Frame {
        self.scene = Some(scene);
        self
    }

    pub fn with_action(mut self, action: Action) -> Frame {
        self.action = Some(action);
        self
    }
}

/// The frames to describe. For [`Variant::PastFuture`] both lists are given (the
/// current frame V_t may end `past` and start `future`, as the paper's two windows
/// overlap there); for the others only the matching one.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub variant: Variant,
    /// V_{t-k..t}, oldest first.
    pub past: Vec<Frame>,
    /// V_{t..t+k}, nearest first.
    pub future: Vec<Frame>,
}

/// Most frames one window may hold (both parts together); the paper's k+1 is 20.
pub const MAX_WINDOW_FRAMES: usize = 64;

impl Window {
    pub fn past(frames: Vec<Frame>) -> Window {
        Window {
            variant: Variant::Past,
            past: frames,
            future: Vec::new(),
        }
    }

    pub fn future(frames: Vec<Frame>) -> Window {
        Window {
            variant: Variant::Future,
            past: Vec::new(),
            future: frames,
        }
    }

    pub fn past_future(past: Vec<Frame>, future: Vec<Frame>) -> Window {
        Window {
            variant: Variant::PastFuture,
            past,
            future,
        }
    }

    /// All frames in the order the teacher sees them, each with its name
    /// (`past[i]`, `future[i]`) for messages.
    pub fn frames(&self) -> impl Iterator<Item = (String, &Frame)> {
        let past = self
            .past
            .iter()
            .enumerate()
            .map(|(i, f)| (format!("past[{i}]"), f));
        let future = self
            .future
            .iter()
            .enumerate()
            .map(|(i, f)| (format!("future[{i}]"), f));
        past.chain(future)
    }

    /// Checks that the window can be labelled: the parts its variant needs are there,
    /// and not the others; every frame is `height` × `width` × 3 with as many bytes;
    /// in scene-text mode every frame has its scene facts.
    pub fn validate(&self, height: usize, width: usize, mode: InputMode) -> Result<(), VlmError> {
        let (need_past, need_future) = match self.variant {
            Variant::Past => (true, false),
            Variant::Future => (false, true),
            Variant::PastFuture => (true, true),
        };
        for (name, frames, needed) in [
            ("past", &self.past, need_past),
            ("future", &self.future, need_future),
        ] {
            if needed && frames.is_empty() {
                return Err(VlmError::invalid_window(
                    format!("a {} window with no {name} frames", self.variant.as_str()),
                    format!("at least one {name} frame"),
                ));
            }
            if !needed && !frames.is_empty() {
                return Err(VlmError::invalid_window(
                    format!(
                        "a {} window with {} {name} frames",
                        self.variant.as_str(),
                        frames.len()
                    ),
                    format!("no {name} frames for this variant"),
                ));
            }
        }
        let total = self.past.len() + self.future.len();
        if total > MAX_WINDOW_FRAMES {
            return Err(VlmError::invalid_window(
                format!("{total} frames"),
                format!("at most {MAX_WINDOW_FRAMES} frames per window"),
            ));
        }
        let expected = [height, width, 3];
        for (name, frame) in self.frames() {
            if frame.shape != expected {
                return Err(VlmError::invalid_window(
                    format!(
                        "frame {name} has shape {}x{}x{}",
                        frame.shape[0], frame.shape[1], frame.shape[2]
                    ),
                    format!("RGB frames of {height}x{width}x3 (height x width x channels, u8)"),
                ));
            }
            let bytes = height * width * 3;
            if frame.rgb.len() != bytes {
                return Err(VlmError::invalid_window(
                    format!("frame {name} holds {} bytes", frame.rgb.len()),
                    format!("{bytes} bytes ({height}x{width}x3 u8)"),
                ));
            }
            if mode == InputMode::SceneText && frame.scene.is_none() {
                return Err(VlmError::invalid_window(
                    format!("frame {name} has no scene facts"),
                    "scene facts on every frame in scene-text mode".to_string(),
                ));
            }
            if let Some(scene) = &frame.scene {
                if let Some(o) = scene
                    .objects
                    .iter()
                    .find(|o| !(o.distance_m.is_finite() && o.distance_m >= 0.0))
                {
                    return Err(VlmError::invalid_window(
                        format!(
                            "frame {name} has a {} at distance {}",
                            o.category.name(),
                            o.distance_m
                        ),
                        "finite distances >= 0 m".to_string(),
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(h: usize, w: usize) -> Frame {
        Frame::new(vec![0; h * w * 3], h, w)
    }

    #[test]
    fn a_well_formed_window_passes() {
        let w = Window::past_future(vec![frame(4, 4); 3], vec![frame(4, 4); 2]);
        w.validate(4, 4, InputMode::Images).unwrap();
        let names: Vec<String> = w.frames().map(|(n, _)| n).collect();
        assert_eq!(
            names,
            ["past[0]", "past[1]", "past[2]", "future[0]", "future[1]"]
        );
    }

    #[test]
    fn a_wrong_frame_shape_names_the_frame_and_the_expected_shape() {
        let w = Window::past(vec![frame(4, 4), frame(4, 5)]);
        let err = w.validate(4, 4, InputMode::Images).unwrap_err().to_string();
        assert!(err.contains("past[1]") && err.contains("4x5x3"), "{err}");
        assert!(err.contains("expected RGB frames of 4x4x3"), "{err}");

        let mut rgbd = frame(4, 4);
        rgbd.shape = [4, 4, 4];
        let err = Window::future(vec![rgbd])
            .validate(4, 4, InputMode::Images)
            .unwrap_err()
            .to_string();
        assert!(err.contains("future[0] has shape 4x4x4"), "{err}");

        let mut short = frame(4, 4);
        short.rgb.pop();
        let err = Window::past(vec![short])
            .validate(4, 4, InputMode::Images)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("47 bytes") && err.contains("48 bytes"),
            "{err}"
        );
    }

    #[test]
    fn parts_must_match_the_variant() {
        let err = Window::past(vec![])
            .validate(4, 4, InputMode::Images)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no past frames"), "{err}");
        let mut w = Window::past(vec![frame(4, 4)]);
        w.future.push(frame(4, 4));
        assert!(w.validate(4, 4, InputMode::Images).is_err());
        let err = Window::past_future(vec![frame(4, 4)], vec![])
            .validate(4, 4, InputMode::Images)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no future frames"), "{err}");
    }

    #[test]
    fn scene_text_mode_needs_facts_on_every_frame() {
        let w = Window::past(vec![
            frame(2, 2).with_scene(SceneFacts::default()),
            frame(2, 2),
        ]);
        let err = w
            .validate(2, 2, InputMode::SceneText)
            .unwrap_err()
            .to_string();
        assert!(err.contains("past[1] has no scene facts"), "{err}");
        w.validate(2, 2, InputMode::Images).unwrap();
    }
}
