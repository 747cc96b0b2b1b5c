//! The VLM backend of the teacher: any OpenAI-compatible chat-completions endpoint
//! (vLLM, SGLang, Ollama, llama.cpp's `llama-server`, the OpenAI API) as the
//! ADGenerator (paper §3.4, "VLM as ADGenerator").
//!
//! ```text
//!  Window (past / future / past-future frames)
//!     │ request: prompt + frames as PNG image_url parts, or a scene-text account
//!     ▼
//!  VlmClient ── POST /chat/completions ──▶ server   (limits, timeout, retries, breaker)
//!     │ response: text (+ logprobs / top_logprobs)
//!     ▼
//!  Label: hard targets (vocabulary ids) + soft targets (top-k per word)
//! ```
//!
//! - `config`: the endpoint and how to ask it ([`VlmConfig`]);
//! - `window`: the plain input type ([`Frame`], [`Window`], [`SceneFacts`]);
//! - `prompt`: the prompt of each variant and the scene-text account of frames;
//! - `request` / `response`: the chat-completions bodies;
//! - `labels`: answer → hard and soft targets over the project vocabulary;
//! - `client`: the HTTP client with its limits; `breaker`, `stats`, `error`.
//!
//! Not here: batching or caching across clients, the gRPC service, metrics export
//! (the service reads [`VlmClient::stats`]).

mod breaker;
mod client;
mod config;
mod error;
mod labels;
mod prompt;
mod request;
mod response;
mod stats;
mod window;

pub use breaker::BreakerState;
pub use client::VlmClient;
pub use config::{InputMode, UnknownWords, VlmConfig, MAX_TOKENS_LIMIT, TOP_LOGPROBS_LIMIT};
pub use error::{FailureReason, VlmError};
pub use labels::{label, Label, LabelError, SoftTarget};
pub use prompt::{prompt, scene_account, FrameKind};
pub use request::{build_request, ChatRequest, Content, ImageUrl, Message, Part};
pub use response::{parse_body, Answer, BodyError, ChatResponse, TokenLogprob, TopLogprob};
pub use stats::{VlmStats, VlmStatsSnapshot};
pub use window::{Frame, ObjectInView, SceneFacts, Side, Variant, Window, MAX_WINDOW_FRAMES};
