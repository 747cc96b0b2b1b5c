//! The VLM backend's config: which endpoint, what to ask, and how hard to try.
//! Every default is documented here, on its field; [`VlmConfig::validate`] checks the
//! whole config once, at start-up.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::error::VlmError;

/// Most tokens an answer may be asked for: a one-sentence description needs far fewer,
/// and a bound keeps a runaway base model from holding a request for long.
pub const MAX_TOKENS_LIMIT: u32 = 512;
/// Most alternatives per token position the OpenAI API allows (`top_logprobs`).
pub const TOP_LOGPROBS_LIMIT: u32 = 20;

/// What the teacher sees of a window (paper §3.4 uses images).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputMode {
    /// Frames as base64 PNG `image_url` parts (data: URLs): needs a vision model.
    Images,
    /// A short text account of each frame (room, objects in view, action): any
    /// text-only LLM can serve.
    SceneText,
}

/// What to do with a word of the answer outside the project vocabulary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UnknownWords {
    /// Keep its place as `UNK` (the ADPredictor learns that something was said).
    Unk,
    /// Leave it out.
    Drop,
}

/// Config of one OpenAI-compatible chat-completions endpoint as a teacher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlmConfig {
    /// Base URL of the API (`http://127.0.0.1:8080/v1`); `/chat/completions` is
    /// appended unless the URL already ends with it. Required.
    pub url: String,
    /// The `model` field of each request. Required (servers that serve one model,
    /// like llama.cpp's, accept any name).
    pub model: String,
    /// Name of the environment variable holding the API key, sent as
    /// `Authorization: Bearer <key>`; none (default) sends no key. Named but unset is an
    /// error at start-up.
    pub api_key_env: Option<String>,
    /// Images or scene text (default images, as in the paper).
    pub input_mode: InputMode,
    /// `max_tokens` of each request (default 64, at most [`MAX_TOKENS_LIMIT`]).
    pub max_tokens: u32,
    /// Ask for `logprobs` (default true), for soft targets. Servers that do not give
    /// them still give text, which becomes hard targets.
    pub logprobs: bool,
    /// `top_logprobs` asked when `logprobs` is on (default 10, at most 20).
    pub top_logprobs: u32,
    /// Vocabulary words kept per position of a soft target (default 5, at most
    /// `top_logprobs`).
    pub soft_top_k: usize,
    /// Longest label in ids, BOS and EOS included (default 48); longer answers are cut,
    /// EOS kept last.
    pub max_label_len: usize,
    /// Words outside the vocabulary: `unk` (default) or `drop`.
    pub unknown_words: UnknownWords,
    /// Height and width every frame must have (default 128 × 128).
    pub frame_height: usize,
    pub frame_width: usize,
    /// `detail` of image parts (`auto`, `low`, `high`); none (default) leaves it out.
    pub image_detail: Option<String>,
    /// Limit on one HTTP attempt, connection to last byte, in seconds (default 30).
    pub timeout_s: f64,
    /// Most requests in flight at once (default 8).
    pub max_concurrency: usize,
    /// Retries after a failed attempt that may succeed on retry (default 3).
    pub max_retries: u32,
    /// First backoff, doubled each retry, in milliseconds (default 200).
    pub backoff_base_ms: u64,
    /// Longest backoff, in milliseconds (default 5000). The wait is drawn uniformly in
    /// [backoff/2, backoff] ("equal jitter"), so clients that failed together do not
    /// retry together; a `Retry-After` header raises it, up to this bound.
    pub backoff_max_ms: u64,
    /// Consecutive endpoint failures (5xx, 429, timeout, connect, non-JSON) that open
    /// the circuit breaker (default 5).
    pub breaker_failure_threshold: u32,
    /// How long the breaker stays open before one probe request may pass, in seconds
    /// (default 10).
    pub breaker_open_s: f64,
}

impl Default for VlmConfig {
    fn default() -> Self {
        VlmConfig {
            url: String::new(),
            model: String::new(),
            api_key_env: None,
            input_mode: InputMode::Images,
            max_tokens: 64,
            logprobs: true,
            top_logprobs: 10,
            soft_top_k: 5,
            max_label_len: 48,
            unknown_words: UnknownWords::Unk,
            frame_height: 128,
            frame_width: 128,
            image_detail: None,
            timeout_s: 30.0,
            max_concurrency: 8,
            max_retries: 3,
            backoff_base_ms: 200,
            backoff_max_ms: 5000,
            breaker_failure_threshold: 5,
            breaker_open_s: 10.0,
        }
    }
}

impl VlmConfig {
    /// A config with defaults for everything but the endpoint.
    pub fn new(url: impl Into<String>, model: impl Into<String>) -> Self {
        VlmConfig {
            url: url.into(),
            model: model.into(),
            ..VlmConfig::default()
        }
    }

    /// Checks every field; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<(), VlmError> {
        let url = self.url.trim();
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(VlmError::config(
                "url",
                format!("{:?}", self.url),
                "must be an http:// or https:// URL, like http://127.0.0.1:8080/v1",
            ));
        }
        if self.model.trim().is_empty() {
            return Err(VlmError::config(
                "model",
                "\"\"",
                "must name the model to ask (any name for a one-model server)",
            ));
        }
        if let Some(var) = &self.api_key_env {
            if var.is_empty() || var.contains('=') || var.contains('\0') {
                return Err(VlmError::config(
                    "api_key_env",
                    format!("{var:?}"),
                    "must be the name of an environment variable, like OPENAI_API_KEY",
                ));
            }
        }
        if !(1..=MAX_TOKENS_LIMIT).contains(&self.max_tokens) {
            return Err(VlmError::config(
                "max_tokens",
                self.max_tokens,
                &format!("must be in 1..={MAX_TOKENS_LIMIT}"),
            ));
        }
        if self.logprobs && !(1..=TOP_LOGPROBS_LIMIT).contains(&self.top_logprobs) {
            return Err(VlmError::config(
                "top_logprobs",
                self.top_logprobs,
                &format!("must be in 1..={TOP_LOGPROBS_LIMIT} when logprobs is on"),
            ));
        }
        if self.logprobs && !(1..=self.top_logprobs as usize).contains(&self.soft_top_k) {
            return Err(VlmError::config(
                "soft_top_k",
                self.soft_top_k,
                "must be in 1..=top_logprobs",
            ));
        }
        if self.max_label_len < 3 {
            return Err(VlmError::config(
                "max_label_len",
                self.max_label_len,
                "must be >= 3 (BOS, one word, EOS)",
            ));
        }
        if self.frame_height == 0 || self.frame_width == 0 {
            return Err(VlmError::config(
                "frame_height/frame_width",
                format!("{}x{}", self.frame_height, self.frame_width),
                "must both be >= 1",
            ));
        }
        if let Some(detail) = &self.image_detail {
            if !["auto", "low", "high"].contains(&detail.as_str()) {
                return Err(VlmError::config(
                    "image_detail",
                    format!("{detail:?}"),
                    "must be auto, low or high (or left out)",
                ));
            }
        }
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0 && self.timeout_s <= 3600.0) {
            return Err(VlmError::config(
                "timeout_s",
                self.timeout_s,
                "must be in (0, 3600] seconds",
            ));
        }
        if self.max_concurrency == 0 {
            return Err(VlmError::config("max_concurrency", 0, "must be >= 1"));
        }
        if self.max_retries > 20 {
            return Err(VlmError::config(
                "max_retries",
                self.max_retries,
                "must be <= 20",
            ));
        }
        if self.backoff_base_ms == 0 || self.backoff_max_ms < self.backoff_base_ms {
            return Err(VlmError::config(
                "backoff_base_ms/backoff_max_ms",
                format!("{}/{}", self.backoff_base_ms, self.backoff_max_ms),
                "must be 1 <= backoff_base_ms <= backoff_max_ms",
            ));
        }
        if self.breaker_failure_threshold == 0 {
            return Err(VlmError::config(
                "breaker_failure_threshold",
                0,
                "must be >= 1",
            ));
        }
        if !(self.breaker_open_s.is_finite() && self.breaker_open_s >= 0.0) {
            return Err(VlmError::config(
                "breaker_open_s",
                self.breaker_open_s,
                "must be a finite number of seconds >= 0",
            ));
        }
        Ok(())
    }

    /// The full chat-completions URL.
    pub fn endpoint(&self) -> String {
        let url = self.url.trim().trim_end_matches('/');
        if url.ends_with("/chat/completions") {
            url.to_string()
        } else {
            format!("{url}/chat/completions")
        }
    }

    pub fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_s)
    }

    pub fn breaker_open(&self) -> Duration {
        Duration::from_secs_f64(self.breaker_open_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_with_an_endpoint_are_valid() {
        let c = VlmConfig::new("http://127.0.0.1:8080/v1", "gemma");
        c.validate().unwrap();
        assert_eq!(c.endpoint(), "http://127.0.0.1:8080/v1/chat/completions");
        let c = VlmConfig::new("https://api.example/v1/chat/completions/", "m");
        assert_eq!(c.endpoint(), "https://api.example/v1/chat/completions");
    }

    #[test]
    fn out_of_range_fields_are_named() {
        let ok = VlmConfig::new("http://h/v1", "m");
        let cases: Vec<(VlmConfig, &str)> = vec![
            (
                VlmConfig {
                    url: "h:80".into(),
                    ..ok.clone()
                },
                "url",
            ),
            (
                VlmConfig {
                    model: " ".into(),
                    ..ok.clone()
                },
                "model",
            ),
            (
                VlmConfig {
                    max_tokens: 0,
                    ..ok.clone()
                },
                "max_tokens",
            ),
            (
                VlmConfig {
                    max_tokens: 513,
                    ..ok.clone()
                },
                "max_tokens",
            ),
            (
                VlmConfig {
                    top_logprobs: 21,
                    ..ok.clone()
                },
                "top_logprobs",
            ),
            (
                VlmConfig {
                    soft_top_k: 11,
                    ..ok.clone()
                },
                "soft_top_k",
            ),
            (
                VlmConfig {
                    timeout_s: 0.0,
                    ..ok.clone()
                },
                "timeout_s",
            ),
            (
                VlmConfig {
                    max_concurrency: 0,
                    ..ok.clone()
                },
                "max_concurrency",
            ),
            (
                VlmConfig {
                    image_detail: Some("max".into()),
                    ..ok.clone()
                },
                "image_detail",
            ),
            (
                VlmConfig {
                    api_key_env: Some(String::new()),
                    ..ok.clone()
                },
                "api_key_env",
            ),
        ];
        for (config, field) in cases {
            let err = config.validate().unwrap_err().to_string();
            assert!(err.contains(&format!("`{field}`")), "{err} names {field}");
        }
    }

    #[test]
    fn unknown_fields_are_refused() {
        let err = serde_json::from_str::<VlmConfig>(r#"{"url":"http://h","temprature":0}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("temprature"), "{err}");
        let c: VlmConfig =
            serde_json::from_str(r#"{"url":"http://h","model":"m","input_mode":"scene-text"}"#)
                .unwrap();
        assert_eq!(c.input_mode, InputMode::SceneText);
    }
}
