//! The async client of one OpenAI-compatible chat-completions endpoint as a teacher:
//! window in, [`Label`] out. It bounds requests in flight (a semaphore), times out each
//! attempt, retries what may succeed on retry with exponential backoff and jitter,
//! stops sending while the endpoint is down (circuit breaker), and counts every
//! failure by reason ([`VlmStats`]). It never panics on what a server sends.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bytes::Bytes;
use rand::Rng;
use reqwest::header::{HeaderMap, AUTHORIZATION, CONTENT_TYPE, RETRY_AFTER};
use tokio::sync::Semaphore;

use super::breaker::{BreakerState, CircuitBreaker, Pass};
use super::config::VlmConfig;
use super::error::{snippet, FailureReason, VlmError};
use super::labels::{label, Label, LabelError};
use super::request::{build_request, ChatRequest};
use super::response::{parse_body, Answer, BodyError};
use super::stats::{VlmStats, VlmStatsSnapshot};
use super::window::Window;

/// Characters of a bad body kept in an error message.
const SNIPPET_CHARS: usize = 200;

/// A client of one endpoint; cheap to clone (clones share limits, breaker and stats).
#[derive(Clone)]
pub struct VlmClient {
    inner: Arc<Inner>,
}

struct Inner {
    config: VlmConfig,
    endpoint: String,
    api_key: Option<String>,
    http: reqwest::Client,
    in_flight: Semaphore,
    breaker: Mutex<CircuitBreaker>,
    stats: VlmStats,
}

impl std::fmt::Debug for VlmClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmClient")
            .field("endpoint", &self.inner.endpoint)
            .field("model", &self.inner.config.model)
            .field("api_key", &self.inner.api_key.as_ref().map(|_| "<set>"))
            .finish()
    }
}

impl VlmClient {
    /// A client for `config`, validated here; the API key is read now from the
    /// environment variable the config names.
    pub fn new(config: VlmConfig) -> Result<VlmClient, VlmError> {
        config.validate()?;
        let api_key = match &config.api_key_env {
            None => None,
            Some(var) => match std::env::var(var) {
                Ok(key) if !key.trim().is_empty() => Some(key.trim().to_string()),
                _ => return Err(VlmError::MissingApiKey { var: var.clone() }),
            },
        };
        let http = reqwest::Client::builder()
            .timeout(config.timeout())
            .connect_timeout(config.timeout())
            .pool_max_idle_per_host(config.max_concurrency)
            .build()
            .map_err(|e| VlmError::config("url", &config.url, &format!("no HTTP client: {e}")))?;
        Ok(VlmClient {
            inner: Arc::new(Inner {
                endpoint: config.endpoint(),
                api_key,
                http,
                in_flight: Semaphore::new(config.max_concurrency),
                breaker: Mutex::new(CircuitBreaker::new(
                    config.breaker_failure_threshold,
                    config.breaker_open(),
                )),
                stats: VlmStats::default(),
                config,
            }),
        })
    }

    pub fn config(&self) -> &VlmConfig {
        &self.inner.config
    }

    /// The full URL requests go to.
    pub fn endpoint(&self) -> &str {
        &self.inner.endpoint
    }

    pub fn stats(&self) -> VlmStatsSnapshot {
        self.inner.stats.snapshot()
    }

    pub fn breaker_state(&self) -> BreakerState {
        self.breaker().state()
    }

    /// The request body this client would send for `window` (validated).
    pub fn request_for(&self, window: &Window) -> Result<ChatRequest, VlmError> {
        build_request(&self.inner.config, window)
    }

    /// Labels one window: hard targets always, soft targets when the server gives
    /// log-probabilities. Every failure is counted in [`VlmClient::stats`]; the error
    /// says why the window got no label.
    pub async fn label(&self, window: &Window) -> Result<Label, VlmError> {
        let stats = &self.inner.stats;
        stats.request();
        let started = Instant::now();
        let body = match self.body_for(window) {
            Ok(body) => body,
            Err(e) => {
                stats.failure(FailureReason::InvalidWindow);
                stats.dropped();
                return Err(e);
            }
        };
        let result = self.label_body(body).await;
        match &result {
            Ok(l) => stats.label(l.soft.is_some(), started.elapsed()),
            Err(_) => stats.dropped(),
        }
        result
    }

    fn body_for(&self, window: &Window) -> Result<Bytes, VlmError> {
        let request = build_request(&self.inner.config, window)?;
        let json = serde_json::to_vec(&request).map_err(|e| {
            VlmError::invalid_window(format!("a request that is not JSON ({e})"), "JSON")
        })?;
        Ok(Bytes::from(json))
    }

    /// Sends one body with retries; counts failures (not requests or drops).
    async fn label_body(&self, body: Bytes) -> Result<Label, VlmError> {
        let config = &self.inner.config;
        let stats = &self.inner.stats;
        // The semaphore is never closed, so acquiring fails only if it were.
        let _permit = self.inner.in_flight.acquire().await.map_err(|_| {
            VlmError::config(
                "max_concurrency",
                config.max_concurrency,
                "client shut down",
            )
        })?;
        let mut attempt = 0u32;
        loop {
            let pass = match self.breaker().try_pass(Instant::now()) {
                Ok(pass) => pass,
                Err(retry_in) => {
                    stats.failure(FailureReason::BreakerOpen);
                    return Err(VlmError::BreakerOpen {
                        url: self.inner.endpoint.clone(),
                        retry_in,
                    });
                }
            };
            stats.attempt(attempt > 0);
            let mut guard = PassGuard {
                client: self,
                pass,
                settled: false,
            };
            let outcome = self.send(body.clone()).await;
            guard.settled = true;
            let (error, retry_after) = match outcome {
                Ok(answer) => {
                    self.breaker().on_success();
                    return self.label_answer(answer);
                }
                Err(failure) => failure,
            };
            // Only errors of a request carry a reason; `send` makes no other kind.
            let reason = error.reason().unwrap_or(FailureReason::BadResponse);
            stats.failure(reason);
            if reason.is_endpoint_failure() {
                if self.breaker().on_failure(Instant::now()) {
                    stats.breaker_opened();
                    tracing::warn!(
                        endpoint = %self.inner.endpoint,
                        %reason,
                        "VLM circuit breaker opened for {:?}",
                        config.breaker_open()
                    );
                }
            } else {
                self.breaker().on_success();
            }
            if !reason.is_retryable() || attempt >= config.max_retries {
                return Err(error);
            }
            let wait = self.backoff(attempt, retry_after);
            tracing::debug!(endpoint = %self.inner.endpoint, %reason, attempt, ?wait, "VLM retry");
            tokio::time::sleep(wait).await;
            attempt += 1;
        }
    }

    fn label_answer(&self, answer: Answer) -> Result<Label, VlmError> {
        let config = &self.inner.config;
        label(
            &answer.text,
            answer.tokens.as_deref(),
            answer.finish_reason,
            config.unknown_words,
            config.max_label_len,
            config.soft_top_k,
        )
        .map_err(|LabelError::NoKnownWords| {
            self.inner.stats.failure(FailureReason::NoKnownWords);
            VlmError::NoKnownWords {
                text: snippet(&answer.text, SNIPPET_CHARS),
            }
        })
    }

    /// One HTTP attempt. The error comes with the server's `Retry-After`, if any.
    async fn send(&self, body: Bytes) -> Result<Answer, (VlmError, Option<Duration>)> {
        let url = &self.inner.endpoint;
        let mut request = self
            .inner
            .http
            .post(url)
            .header(CONTENT_TYPE, "application/json")
            .body(body);
        if let Some(key) = &self.inner.api_key {
            request = request.header(AUTHORIZATION, format!("Bearer {key}"));
        }
        let response = request
            .send()
            .await
            .map_err(|e| (self.transport_error(e), None))?;
        let status = response.status();
        let retry_after = retry_after(response.headers());
        let bytes = response
            .bytes()
            .await
            .map_err(|e| (self.transport_error(e), retry_after))?;
        let text = String::from_utf8_lossy(&bytes);
        if !status.is_success() {
            let error = VlmError::Http {
                url: url.clone(),
                status: status.as_u16(),
                body: snippet(&text, SNIPPET_CHARS),
            };
            return Err((error, retry_after));
        }
        parse_body(&bytes).map_err(|e| {
            let error = match e {
                BodyError::NonJson => VlmError::NonJson {
                    url: url.clone(),
                    snippet: snippet(&text, SNIPPET_CHARS),
                },
                BodyError::Bad(message) => VlmError::BadResponse {
                    url: url.clone(),
                    message,
                },
            };
            (error, None)
        })
    }

    fn transport_error(&self, e: reqwest::Error) -> VlmError {
        let url = self.inner.endpoint.clone();
        if e.is_timeout() {
            VlmError::Timeout {
                url,
                timeout: self.inner.config.timeout(),
            }
        } else {
            // Connect errors, and connections that broke before a whole answer.
            let mut message = e.to_string();
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                message.push_str(": ");
                message.push_str(&s.to_string());
                source = s.source();
            }
            VlmError::Connect { url, message }
        }
    }

    /// The wait before retry `attempt + 1`: base·2^attempt capped at the maximum, drawn
    /// in [b/2, b] (equal jitter), raised to the server's `Retry-After` up to the cap.
    fn backoff(&self, attempt: u32, retry_after: Option<Duration>) -> Duration {
        let config = &self.inner.config;
        let max = Duration::from_millis(config.backoff_max_ms);
        let exp = Duration::from_millis(config.backoff_base_ms)
            .saturating_mul(1u32 << attempt.min(20))
            .min(max);
        let jittered = exp.mul_f64(rand::rng().random_range(0.5..=1.0));
        match retry_after {
            Some(server) => jittered.max(server).min(max),
            None => jittered,
        }
    }

    fn breaker(&self) -> MutexGuard<'_, CircuitBreaker> {
        // A poisoned lock only means a panic elsewhere while holding it; the state
        // itself is always consistent (each method sets it in one assignment).
        self.inner
            .breaker
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// Gives a probe's place back if the request future is dropped mid-attempt.
struct PassGuard<'a> {
    client: &'a VlmClient,
    pass: Pass,
    settled: bool,
}

impl Drop for PassGuard<'_> {
    fn drop(&mut self) {
        if !self.settled {
            self.client.breaker().on_abandoned(self.pass);
        }
    }
}

/// `Retry-After` in seconds (the HTTP-date form is not used by these servers).
fn retry_after(headers: &HeaderMap) -> Option<Duration> {
    let secs: f64 = headers
        .get(RETRY_AFTER)?
        .to_str()
        .ok()?
        .trim()
        .parse()
        .ok()?;
    (secs.is_finite() && secs >= 0.0).then(|| Duration::from_secs_f64(secs.min(3600.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_within_jitter_and_respects_the_cap_and_retry_after() {
        let client = VlmClient::new(VlmConfig {
            backoff_base_ms: 100,
            backoff_max_ms: 1000,
            ..VlmConfig::new("http://127.0.0.1:9/v1", "m")
        })
        .unwrap();
        for attempt in 0..6 {
            let exp = (100u64 << attempt).min(1000);
            for _ in 0..20 {
                let w = client.backoff(attempt, None).as_millis() as u64;
                assert!(w >= exp / 2 && w <= exp, "attempt {attempt}: {w} ms");
            }
        }
        let w = client.backoff(0, Some(Duration::from_millis(700)));
        assert_eq!(w, Duration::from_millis(700));
        let w = client.backoff(0, Some(Duration::from_secs(60)));
        assert_eq!(w, Duration::from_millis(1000), "capped");
    }

    #[test]
    fn a_named_but_unset_api_key_variable_is_an_error() {
        let err = VlmClient::new(VlmConfig {
            api_key_env: Some("DESCRL_TEST_SURELY_UNSET_KEY".into()),
            ..VlmConfig::new("http://127.0.0.1:9/v1", "m")
        })
        .unwrap_err();
        assert!(
            err.to_string().contains("DESCRL_TEST_SURELY_UNSET_KEY"),
            "{err}"
        );
    }

    #[test]
    fn retry_after_is_read_in_seconds() {
        let mut h = HeaderMap::new();
        assert_eq!(retry_after(&h), None);
        h.insert(RETRY_AFTER, "2".parse().unwrap());
        assert_eq!(retry_after(&h), Some(Duration::from_secs(2)));
        h.insert(
            RETRY_AFTER,
            "Wed, 21 Oct 2015 07:28:00 GMT".parse().unwrap(),
        );
        assert_eq!(retry_after(&h), None);
    }
}
