//! What can go wrong when the VLM backend labels a window, and the reason each failure
//! is counted under.

use std::time::Duration;

use thiserror::Error;

/// Why one attempt or one request failed; the key of the failure counters in
/// [`super::VlmStats`] and, later, the `reason` label of the teacher's metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FailureReason {
    /// The server answered 4xx (except 429): the request itself was refused.
    Http4xx,
    /// The server answered 429 Too Many Requests.
    Http429,
    /// The server answered 5xx.
    Http5xx,
    /// Any other non-2xx status (1xx, 3xx).
    HttpOther,
    /// No complete answer within the configured timeout.
    Timeout,
    /// No connection (refused, reset, DNS), or the connection broke mid-answer.
    Connect,
    /// The body of a 2xx answer was not JSON.
    NonJson,
    /// JSON, but not a chat completion with a text answer.
    BadResponse,
    /// The answer's text had no word of the project vocabulary.
    NoKnownWords,
    /// Refused without a request: the circuit breaker is open.
    BreakerOpen,
    /// The window was rejected before any request (wrong frame shape, missing facts).
    InvalidWindow,
}

impl FailureReason {
    /// Every reason, in counter order.
    pub const ALL: [FailureReason; 11] = [
        FailureReason::Http4xx,
        FailureReason::Http429,
        FailureReason::Http5xx,
        FailureReason::HttpOther,
        FailureReason::Timeout,
        FailureReason::Connect,
        FailureReason::NonJson,
        FailureReason::BadResponse,
        FailureReason::NoKnownWords,
        FailureReason::BreakerOpen,
        FailureReason::InvalidWindow,
    ];

    /// The snake_case name (a metrics label value).
    pub fn as_str(self) -> &'static str {
        match self {
            FailureReason::Http4xx => "http_4xx",
            FailureReason::Http429 => "http_429",
            FailureReason::Http5xx => "http_5xx",
            FailureReason::HttpOther => "http_other",
            FailureReason::Timeout => "timeout",
            FailureReason::Connect => "connect",
            FailureReason::NonJson => "non_json",
            FailureReason::BadResponse => "bad_response",
            FailureReason::NoKnownWords => "no_known_words",
            FailureReason::BreakerOpen => "breaker_open",
            FailureReason::InvalidWindow => "invalid_window",
        }
    }

    /// Whether trying the same request again may succeed. A refused request (4xx), an
    /// answer without a usable text, or a text without known words will not change at
    /// temperature 0; a server that is down, slow or overloaded may recover.
    pub fn is_retryable(self) -> bool {
        matches!(
            self,
            FailureReason::Http429
                | FailureReason::Http5xx
                | FailureReason::Timeout
                | FailureReason::Connect
                | FailureReason::NonJson
        )
    }

    /// Whether the failure says the endpoint is unhealthy (counts toward opening the
    /// circuit breaker). A bad window or an unusable text says nothing about it.
    pub fn is_endpoint_failure(self) -> bool {
        self.is_retryable()
    }
}

impl std::fmt::Display for FailureReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An error of the VLM backend. Each says what was wrong and what was expected.
#[derive(Debug, Error)]
pub enum VlmError {
    /// A config field out of range.
    #[error("invalid VLM config: `{field}` = {value}: {allowed}")]
    Config {
        field: &'static str,
        value: String,
        allowed: String,
    },
    /// The API key's environment variable is named in the config but not set.
    #[error(
        "the VLM API key is read from the environment variable `{var}` \
         (config `api_key_env`), which is not set or not valid UTF-8"
    )]
    MissingApiKey { var: String },
    /// The window cannot be labelled as given.
    #[error("invalid window: {what}; expected {expected}")]
    InvalidWindow { what: String, expected: String },
    /// A frame could not be encoded as PNG.
    #[error("could not encode {frame} as PNG: {message}")]
    Png { frame: String, message: String },
    /// The server answered with a non-2xx status.
    #[error("VLM endpoint {url} answered HTTP {status}: {body}")]
    Http {
        url: String,
        status: u16,
        body: String,
    },
    /// No complete answer in time.
    #[error("VLM endpoint {url} gave no complete answer within {timeout:?}")]
    Timeout { url: String, timeout: Duration },
    /// No connection, or it broke.
    #[error("could not reach the VLM endpoint {url}: {message}")]
    Connect { url: String, message: String },
    /// A 2xx answer whose body is not JSON.
    #[error("VLM endpoint {url} answered with a body that is not JSON: {snippet:?}")]
    NonJson { url: String, snippet: String },
    /// JSON that is not a usable chat completion.
    #[error("VLM endpoint {url} answered JSON that is not a chat completion with text: {message}")]
    BadResponse { url: String, message: String },
    /// The answer's text had no word of the vocabulary.
    #[error("the VLM's answer has no word of the project vocabulary: {text:?}")]
    NoKnownWords { text: String },
    /// The circuit breaker is open; no request was sent.
    #[error(
        "the circuit breaker of the VLM endpoint {url} is open after repeated failures; \
         next try in {retry_in:?}"
    )]
    BreakerOpen { url: String, retry_in: Duration },
}

impl VlmError {
    /// The reason this error is counted under; `None` for errors that are not a
    /// labelling failure (bad config, missing API key: caught once at start-up).
    pub fn reason(&self) -> Option<FailureReason> {
        Some(match self {
            VlmError::Config { .. } | VlmError::MissingApiKey { .. } => return None,
            VlmError::InvalidWindow { .. } | VlmError::Png { .. } => FailureReason::InvalidWindow,
            VlmError::Http { status, .. } => match status {
                429 => FailureReason::Http429,
                400..=499 => FailureReason::Http4xx,
                500..=599 => FailureReason::Http5xx,
                _ => FailureReason::HttpOther,
            },
            VlmError::Timeout { .. } => FailureReason::Timeout,
            VlmError::Connect { .. } => FailureReason::Connect,
            VlmError::NonJson { .. } => FailureReason::NonJson,
            VlmError::BadResponse { .. } => FailureReason::BadResponse,
            VlmError::NoKnownWords { .. } => FailureReason::NoKnownWords,
            VlmError::BreakerOpen { .. } => FailureReason::BreakerOpen,
        })
    }

    pub(crate) fn config(
        field: &'static str,
        value: impl std::fmt::Display,
        allowed: &str,
    ) -> Self {
        VlmError::Config {
            field,
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }

    pub(crate) fn invalid_window(what: impl Into<String>, expected: impl Into<String>) -> Self {
        VlmError::InvalidWindow {
            what: what.into(),
            expected: expected.into(),
        }
    }
}

/// The first `max` characters of a body, for error messages.
pub(crate) fn snippet(body: &str, max: usize) -> String {
    match body.char_indices().nth(max) {
        Some((cut, _)) => format!("{}…", &body[..cut]),
        None => body.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn http_statuses_map_to_their_class() {
        let http = |status| VlmError::Http {
            url: "u".into(),
            status,
            body: String::new(),
        };
        assert_eq!(http(500).reason(), Some(FailureReason::Http5xx));
        assert_eq!(http(503).reason(), Some(FailureReason::Http5xx));
        assert_eq!(http(429).reason(), Some(FailureReason::Http429));
        assert_eq!(http(400).reason(), Some(FailureReason::Http4xx));
        assert_eq!(http(302).reason(), Some(FailureReason::HttpOther));
        assert!(FailureReason::Http5xx.is_retryable());
        assert!(!FailureReason::Http4xx.is_retryable());
        assert!(!FailureReason::NoKnownWords.is_retryable());
    }

    #[test]
    fn reason_names_are_unique() {
        let mut names: Vec<_> = FailureReason::ALL.iter().map(|r| r.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), FailureReason::ALL.len());
    }

    #[test]
    fn snippet_cuts_on_char_boundaries() {
        assert_eq!(snippet("héllo", 2), "hé…");
        assert_eq!(snippet("hi", 5), "hi");
    }
}
