//! The words the teacher is asked: one prompt per variant (paper §3.4: past,
//! future, past-and-future descriptions) and, in `scene-text` mode, the text account of
//! each frame that stands in for its image.
//!
//! The prompts ask for one R2R-style sentence and give one in the speaker dataset's
//! wording, so that the answer's words fall in the project vocabulary (which is that
//! dataset's, docs/ARCHITECTURE.md §4.6). The paper's own prompts are in its supplementary material,
//! which is not at hand; these follow its description.

use std::fmt::Write;

use descrl_sim::graph::Action;

use super::window::{Frame, SceneFacts, Variant, Window};

/// An instruction in the speaker dataset's style, shown to the teacher as the form to
/// follow.
const EXAMPLE: &str =
    "Walk out of the bedroom, turn left and stop next to the sink in the kitchen.";

/// What the teacher sees each frame as, in the prompt's words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// An image part follows the prompt for each frame.
    Image,
    /// The prompt holds a text account of each frame.
    SceneText,
}

/// The prompt for `window`. In scene-text mode it ends with the account of every frame
/// ([`scene_account`]); in image mode it lists the actions, and the images follow as
/// parts of the same message.
pub fn prompt(window: &Window, kind: FrameKind) -> String {
    let (p, f) = (window.past.len(), window.future.len());
    let noun = match kind {
        FrameKind::Image => "camera views",
        FrameKind::SceneText => "frames",
    };
    let mut out = String::from("A robot is navigating a house. ");
    match window.variant {
        Variant::Past => {
            let _ = write!(
                out,
                "Below are its last {p} {noun}, oldest first. In one short sentence, \
                 written as a navigation instruction, say what the robot did: the rooms \
                 it went through, the turns it took and the objects it passed."
            );
        }
        Variant::Future => {
            let _ = write!(
                out,
                "Below are the {f} {noun} along the shortest path it should take from \
                 where it is now, nearest first. In one short sentence, written as a \
                 navigation instruction, say what the robot should do: the rooms to go \
                 through, the turns to take and where to stop."
            );
        }
        Variant::PastFuture => {
            let _ = write!(
                out,
                "Below are first its last {p} {noun}, oldest first, then the {f} {noun} \
                 along the shortest path it should take from here. In one short sentence, \
                 written as a navigation instruction, say what the robot did and what it \
                 should do next."
            );
        }
    }
    let _ = write!(
        out,
        " For example: \"{EXAMPLE}\" Answer with the sentence only."
    );
    match kind {
        FrameKind::SceneText => {
            out.push_str("\n\n");
            out.push_str(&scene_account(window));
        }
        FrameKind::Image => {
            let actions: Vec<&str> = window
                .frames()
                .map(|(_, frame)| frame.action.map_or("none", action_words))
                .collect();
            let _ = write!(
                out,
                "\n\nThe action taken at each view, in order: {}.",
                actions.join(", ")
            );
        }
    }
    out
}

/// The text account of every frame, one line each:
/// `Frame 3 (past): in the kitchen; in view: a sink 1.5 m ahead, a chair 2.0 m to the
/// left; action: turn left.` Frames without facts say so (image mode never calls this
/// for them; scene-text windows are validated to have facts).
pub fn scene_account(window: &Window) -> String {
    let mut out = String::new();
    let parts = [("past", &window.past), ("future", &window.future)];
    let mut n = 0;
    for (part, frames) in parts {
        for frame in frames.iter() {
            n += 1;
            let _ = write!(out, "Frame {n} ({part}): ");
            frame_account(&mut out, frame);
            out.push('\n');
        }
    }
    out.pop();
    out
}

fn frame_account(out: &mut String, frame: &Frame) {
    match &frame.scene {
        Some(scene) => facts_account(out, scene),
        None => out.push_str("no scene facts"),
    }
    let action = frame.action.map_or("none yet", action_words);
    let _ = write!(out, "; action: {action}.");
}

fn facts_account(out: &mut String, scene: &SceneFacts) {
    match scene.room {
        Some(room) => {
            let _ = write!(out, "in the {}", room.words());
        }
        None => out.push_str("in an unknown room"),
    }
    if scene.objects.is_empty() {
        out.push_str("; nothing in view");
        return;
    }
    out.push_str("; in view: ");
    for (i, o) in scene.objects.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let _ = write!(
            out,
            "a {} {:.1} m {}",
            o.category.words(),
            o.distance_m,
            o.side.as_str()
        );
    }
}

/// An action in the instruction's words.
pub fn action_words(action: Action) -> &'static str {
    match action {
        Action::Stop => "stop",
        Action::MoveForward => "move forward",
        Action::TurnLeft => "turn left",
        Action::TurnRight => "turn right",
    }
}

#[cfg(test)]
mod tests {
    use descrl_sim::category::{Category, RoomType};

    use super::super::window::{ObjectInView, Side};
    use super::*;

    fn frame(room: RoomType, objects: Vec<ObjectInView>, action: Action) -> Frame {
        Frame::new(vec![0; 3], 1, 1)
            .with_scene(SceneFacts {
                room: Some(room),
                objects,
            })
            .with_action(action)
    }

    #[test]
    fn the_scene_account_names_rooms_objects_sides_and_actions() {
        let sink = ObjectInView {
            category: Category::from_name("sink").unwrap(),
            distance_m: 1.46,
            side: Side::Ahead,
        };
        let tv = ObjectInView {
            category: Category::from_name("tv_monitor").unwrap(),
            distance_m: 2.0,
            side: Side::Left,
        };
        let w = Window::past_future(
            vec![frame(RoomType::LivingRoom, vec![tv], Action::MoveForward)],
            vec![frame(RoomType::Kitchen, vec![sink, tv], Action::Stop)],
        );
        let account = scene_account(&w);
        assert_eq!(
            account,
            "Frame 1 (past): in the living room; in view: a tv monitor 2.0 m to the left; \
             action: move forward.\n\
             Frame 2 (future): in the kitchen; in view: a sink 1.5 m ahead, a tv monitor \
             2.0 m to the left; action: stop."
        );
        let p = prompt(&w, FrameKind::SceneText);
        assert!(
            p.contains("first its last 1 frames") && p.ends_with(&account),
            "{p}"
        );
    }

    #[test]
    fn each_variant_has_its_own_prompt() {
        let f = || Frame::new(vec![0; 3], 1, 1);
        let past = prompt(&Window::past(vec![f(), f()]), FrameKind::Image);
        let future = prompt(&Window::future(vec![f()]), FrameKind::Image);
        assert!(past.contains("say what the robot did:") && past.contains("last 2 camera views"));
        assert!(future.contains("should do") && !future.contains("did"));
        assert!(past.ends_with("in order: none, none."), "{past}");
    }
}
