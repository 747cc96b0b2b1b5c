//! Helpers shared by the VLM backend's integration tests: windows to label, and the
//! body of a chat completion as servers send it.

#![allow(dead_code)]

pub mod mock;

use descrl_sim::category::{Category, RoomType};
use descrl_sim::graph::Action;
use descrl_teacher::vlm::{Frame, ObjectInView, SceneFacts, Side, Window};

/// Height and width of the test frames.
pub const H: usize = 8;
pub const W: usize = 8;

/// A frame with a colour gradient, scene facts and an action.
pub fn frame(seed: u8, room: RoomType, objects: &[(&str, f32, Side)], action: Action) -> Frame {
    let rgb = (0..H * W * 3)
        .map(|i| (i as u8).wrapping_mul(7).wrapping_add(seed))
        .collect();
    let objects = objects
        .iter()
        .map(|(name, distance_m, side)| ObjectInView {
            category: Category::from_name(name).expect("a SAVNav category"),
            distance_m: *distance_m,
            side: *side,
        })
        .collect();
    Frame::new(rgb, H, W)
        .with_scene(SceneFacts {
            room: Some(room),
            objects,
        })
        .with_action(action)
}

/// Four past frames: out of the bedroom, a left turn, into the kitchen to the sink.
pub fn past_frames() -> Vec<Frame> {
    vec![
        frame(
            1,
            RoomType::Bedroom,
            &[("bed", 1.0, Side::Right)],
            Action::MoveForward,
        ),
        frame(2, RoomType::Hallway, &[], Action::TurnLeft),
        frame(
            3,
            RoomType::Kitchen,
            &[("sink", 2.0, Side::Ahead), ("chair", 1.5, Side::Left)],
            Action::MoveForward,
        ),
        frame(
            4,
            RoomType::Kitchen,
            &[("sink", 1.0, Side::Ahead)],
            Action::Stop,
        ),
    ]
}

/// Three future frames.
pub fn future_frames() -> Vec<Frame> {
    vec![
        frame(
            5,
            RoomType::Kitchen,
            &[("sink", 1.0, Side::Ahead)],
            Action::TurnRight,
        ),
        frame(
            6,
            RoomType::DiningRoom,
            &[("table", 2.0, Side::Ahead)],
            Action::MoveForward,
        ),
        frame(
            7,
            RoomType::DiningRoom,
            &[("table", 1.0, Side::Ahead)],
            Action::Stop,
        ),
    ]
}

/// One window of each variant.
pub fn windows() -> Vec<Window> {
    vec![
        Window::past(past_frames()),
        Window::future(future_frames()),
        Window::past_future(past_frames(), future_frames()),
    ]
}

/// A generated token: its text, its log-probability, and its alternatives.
pub type Token<'a> = (&'a str, f64, &'a [(&'a str, f64)]);

/// A chat completion holding `text`, as llama.cpp's server writes one (no `refusal`
/// fields); with per-token log-probabilities when `tokens` is given, each token with
/// itself and `alternatives` as `top_logprobs`.
pub fn chat_completion(text: &str, tokens: Option<&[Token]>) -> String {
    let logprobs = tokens.map(|tokens| {
        let content: Vec<serde_json::Value> = tokens
            .iter()
            .map(|(token, logprob, alternatives)| {
                let mut top = vec![serde_json::json!({"token": token, "logprob": logprob,
                    "bytes": token.as_bytes()})];
                top.extend(alternatives.iter().map(
                    |(t, lp)| serde_json::json!({"token": t, "logprob": lp, "bytes": t.as_bytes()}),
                ));
                serde_json::json!({"id": 1, "token": token, "logprob": logprob,
                    "bytes": token.as_bytes(), "top_logprobs": top})
            })
            .collect();
        serde_json::json!({ "content": content })
    });
    serde_json::json!({
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": 1,
        "model": "test-model",
        "choices": [{
            "index": 0,
            "finish_reason": "stop",
            "message": {"role": "assistant", "content": text},
            "logprobs": logprobs,
        }],
        "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15},
    })
    .to_string()
}
