//! The chat-completions request for one window: one user message holding the prompt
//! and, in image mode, each frame as a base64 PNG `image_url` part (a `data:` URL);
//! `temperature` 0 (the teacher's label is its most likely sentence), `max_tokens`
//! bounded, `logprobs`/`top_logprobs` when soft targets are wanted.
//!
//! The body validates against `CreateChatCompletionRequest` of the OpenAI OpenAPI
//! spec (tests/vlm_spec.rs checks it).

use base64::Engine;
use serde::Serialize;

use super::config::{InputMode, VlmConfig};
use super::error::VlmError;
use super::prompt::{prompt, FrameKind};
use super::window::{Frame, Window};

/// A `CreateChatCompletionRequest` as this backend sends it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChatRequest {
    pub model: String,
    pub messages: Vec<Message>,
    pub max_tokens: u32,
    pub temperature: f32,
    pub n: u32,
    pub stream: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub logprobs: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub top_logprobs: Option<u32>,
}

/// A chat message (only `user` messages are sent).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Message {
    pub role: &'static str,
    pub content: Content,
}

/// A message's content: plain text (scene-text mode, which any text server takes), or
/// parts (image mode).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Content {
    Text(String),
    Parts(Vec<Part>),
}

/// One content part.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Part {
    Text { text: String },
    ImageUrl { image_url: ImageUrl },
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageUrl {
    /// `data:image/png;base64,...`
    pub url: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
}

/// The request for `window` under `config`. The window is validated first (frame
/// shapes; scene facts in scene-text mode), so a bad window never reaches the server.
pub fn build_request(config: &VlmConfig, window: &Window) -> Result<ChatRequest, VlmError> {
    window.validate(config.frame_height, config.frame_width, config.input_mode)?;
    let content = match config.input_mode {
        InputMode::SceneText => Content::Text(prompt(window, FrameKind::SceneText)),
        InputMode::Images => {
            let mut parts = vec![Part::Text {
                text: prompt(window, FrameKind::Image),
            }];
            for (name, frame) in window.frames() {
                parts.push(Part::ImageUrl {
                    image_url: ImageUrl {
                        url: png_data_url(frame, &name)?,
                        detail: config.image_detail.clone(),
                    },
                });
            }
            Content::Parts(parts)
        }
    };
    Ok(ChatRequest {
        model: config.model.clone(),
        messages: vec![Message {
            role: "user",
            content,
        }],
        max_tokens: config.max_tokens,
        temperature: 0.0,
        n: 1,
        stream: false,
        logprobs: config.logprobs.then_some(true),
        top_logprobs: config.logprobs.then_some(config.top_logprobs),
    })
}

/// The frame as a `data:image/png;base64,` URL. `name` is the frame's place in the
/// window, for the error.
pub fn png_data_url(frame: &Frame, name: &str) -> Result<String, VlmError> {
    let png = encode_png(frame).map_err(|e| VlmError::Png {
        frame: format!("frame {name}"),
        message: e.to_string(),
    })?;
    let mut url = String::from("data:image/png;base64,");
    base64::engine::general_purpose::STANDARD.encode_string(&png, &mut url);
    Ok(url)
}

fn encode_png(frame: &Frame) -> Result<Vec<u8>, png::EncodingError> {
    let [h, w, _] = frame.shape;
    let (Ok(h32), Ok(w32)) = (u32::try_from(h), u32::try_from(w)) else {
        return Err(png::EncodingError::LimitsExceeded);
    };
    let mut out = Vec::with_capacity(h * w * 3 / 2 + 64);
    let mut encoder = png::Encoder::new(&mut out, w32, h32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&frame.rgb)?;
    writer.finish()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use descrl_sim::graph::Action;

    use super::*;

    fn gradient(h: usize, w: usize) -> Frame {
        let rgb = (0..h * w * 3).map(|i| (i % 251) as u8).collect();
        Frame::new(rgb, h, w).with_action(Action::MoveForward)
    }

    #[test]
    fn image_mode_sends_one_user_message_with_prompt_and_png_parts() {
        let config = VlmConfig {
            frame_height: 8,
            frame_width: 6,
            ..VlmConfig::new("http://h/v1", "m")
        };
        let window = Window::past(vec![gradient(8, 6); 3]);
        let req = build_request(&config, &window).unwrap();
        assert_eq!(req.messages.len(), 1);
        assert_eq!(req.temperature, 0.0);
        assert_eq!((req.logprobs, req.top_logprobs), (Some(true), Some(10)));
        let Content::Parts(parts) = &req.messages[0].content else {
            panic!("image mode sends parts");
        };
        assert_eq!(parts.len(), 4);
        assert!(matches!(&parts[0], Part::Text { text } if text.contains("last 3 camera views")));
        let Part::ImageUrl { image_url } = &parts[1] else {
            panic!("parts after the prompt are images");
        };
        // The PNG decodes back to the frame.
        let b64 = image_url
            .url
            .strip_prefix("data:image/png;base64,")
            .unwrap();
        let png = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (6, 8));
        assert_eq!(&buf[..info.buffer_size()], &window.past[0].rgb[..]);

        let json = serde_json::to_value(&req).unwrap();
        assert_eq!(json["messages"][0]["content"][1]["type"], "image_url");
        assert_eq!(json["messages"][0]["role"], "user");
        assert!(json["messages"][0]["content"][1]["image_url"]
            .get("detail")
            .is_none());
    }

    #[test]
    fn without_logprobs_neither_field_is_sent() {
        let config = VlmConfig {
            frame_height: 2,
            frame_width: 2,
            logprobs: false,
            ..VlmConfig::new("http://h/v1", "m")
        };
        let req = build_request(&config, &Window::past(vec![gradient(2, 2)])).unwrap();
        let json = serde_json::to_value(&req).unwrap();
        assert!(json.get("logprobs").is_none() && json.get("top_logprobs").is_none());
    }

    #[test]
    fn a_bad_window_is_refused_before_encoding() {
        let config = VlmConfig::new("http://h/v1", "m");
        let err = build_request(&config, &Window::past(vec![gradient(2, 2)])).unwrap_err();
        assert!(err.to_string().contains("128x128x3"), "{err}");
    }
}
