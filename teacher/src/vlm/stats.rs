//! Counters of the VLM backend: requests, labels, retries, and every failure by
//! reason. Lock-free (atomics), shared by all requests of one client; a caller reads a
//! [`VlmStatsSnapshot`] at any time.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

use super::error::FailureReason;

/// Live counters of one [`super::VlmClient`].
#[derive(Debug, Default)]
pub struct VlmStats {
    /// Windows asked to be labelled.
    requests: AtomicU64,
    /// HTTP attempts sent (first tries and retries).
    attempts: AtomicU64,
    /// Attempts after a failed one.
    retries: AtomicU64,
    /// Windows labelled.
    labels: AtomicU64,
    /// Labels that came with soft targets.
    soft_labels: AtomicU64,
    /// Windows that ended without a label (after all retries).
    dropped: AtomicU64,
    /// Times the circuit breaker opened.
    breaker_opened: AtomicU64,
    /// Summed latency of the labelled windows, in microseconds.
    label_latency_us: AtomicU64,
    /// Failures (of attempts, or of a request before any attempt) by reason.
    failures: [AtomicU64; FailureReason::ALL.len()],
}

/// A copy of the counters at one moment.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct VlmStatsSnapshot {
    pub requests: u64,
    pub attempts: u64,
    pub retries: u64,
    pub labels: u64,
    pub soft_labels: u64,
    pub dropped: u64,
    pub breaker_opened: u64,
    pub label_latency_us: u64,
    /// Failures by reason name (`FailureReason::as_str`); every reason is present.
    pub failures: BTreeMap<&'static str, u64>,
}

impl VlmStatsSnapshot {
    /// Failures counted under `reason`.
    pub fn failures_of(&self, reason: FailureReason) -> u64 {
        self.failures.get(reason.as_str()).copied().unwrap_or(0)
    }

    /// All failures, of every reason.
    pub fn total_failures(&self) -> u64 {
        self.failures.values().sum()
    }
}

impl VlmStats {
    pub fn snapshot(&self) -> VlmStatsSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        VlmStatsSnapshot {
            requests: get(&self.requests),
            attempts: get(&self.attempts),
            retries: get(&self.retries),
            labels: get(&self.labels),
            soft_labels: get(&self.soft_labels),
            dropped: get(&self.dropped),
            breaker_opened: get(&self.breaker_opened),
            label_latency_us: get(&self.label_latency_us),
            failures: FailureReason::ALL
                .iter()
                .map(|r| (r.as_str(), get(&self.failures[*r as usize])))
                .collect(),
        }
    }

    pub(crate) fn request(&self) {
        self.requests.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn attempt(&self, retry: bool) {
        self.attempts.fetch_add(1, Ordering::Relaxed);
        if retry {
            self.retries.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub(crate) fn failure(&self, reason: FailureReason) {
        self.failures[reason as usize].fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn label(&self, soft: bool, latency: std::time::Duration) {
        self.labels.fetch_add(1, Ordering::Relaxed);
        if soft {
            self.soft_labels.fetch_add(1, Ordering::Relaxed);
        }
        self.label_latency_us
            .fetch_add(latency.as_micros() as u64, Ordering::Relaxed);
    }

    pub(crate) fn dropped(&self) {
        self.dropped.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn breaker_opened(&self) {
        self.breaker_opened.fetch_add(1, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_are_counted_per_reason() {
        let stats = VlmStats::default();
        stats.failure(FailureReason::Timeout);
        stats.failure(FailureReason::Timeout);
        stats.failure(FailureReason::NonJson);
        let s = stats.snapshot();
        assert_eq!(s.failures_of(FailureReason::Timeout), 2);
        assert_eq!(s.failures_of(FailureReason::NonJson), 1);
        assert_eq!(s.failures_of(FailureReason::Http5xx), 0);
        assert_eq!(s.total_failures(), 3);
        assert_eq!(s.failures.len(), FailureReason::ALL.len());
    }
}
