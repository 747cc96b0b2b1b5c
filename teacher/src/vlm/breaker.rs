//! A circuit breaker for one endpoint: after `threshold` consecutive endpoint failures
//! it opens and refuses requests without sending them for `open_for`; then it lets one
//! probe through (half-open): the probe's success closes it, its failure opens it
//! again. So a dead teacher costs the actors a counter increment per window, not a
//! timeout per window, and a recovered one is found again within `open_for`.

use std::time::{Duration, Instant};

/// The breaker's state, as a caller sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BreakerState {
    /// Requests pass.
    Closed,
    /// Requests are refused until the open time has passed.
    Open,
    /// One probe request is allowed (or in flight); others are refused.
    HalfOpen,
}

#[derive(Debug)]
enum Inner {
    Closed { failures: u32 },
    Open { until: Instant },
    HalfOpen { probe_in_flight: bool },
}

#[derive(Debug)]
pub struct CircuitBreaker {
    inner: Inner,
    threshold: u32,
    open_for: Duration,
}

/// What the breaker allowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// A normal request (closed breaker).
    Normal,
    /// The one probe of a half-open breaker.
    Probe,
}

impl CircuitBreaker {
    pub fn new(threshold: u32, open_for: Duration) -> CircuitBreaker {
        CircuitBreaker {
            inner: Inner::Closed { failures: 0 },
            threshold: threshold.max(1),
            open_for,
        }
    }

    pub fn state(&self) -> BreakerState {
        match self.inner {
            Inner::Closed { .. } => BreakerState::Closed,
            Inner::Open { .. } => BreakerState::Open,
            Inner::HalfOpen { .. } => BreakerState::HalfOpen,
        }
    }

    /// May a request go now? `Err` holds how long until one may.
    pub fn try_pass(&mut self, now: Instant) -> Result<Pass, Duration> {
        match self.inner {
            Inner::Closed { .. } => Ok(Pass::Normal),
            Inner::Open { until } if now >= until => {
                self.inner = Inner::HalfOpen {
                    probe_in_flight: true,
                };
                Ok(Pass::Probe)
            }
            Inner::Open { until } => Err(until - now),
            Inner::HalfOpen {
                probe_in_flight: false,
            } => {
                self.inner = Inner::HalfOpen {
                    probe_in_flight: true,
                };
                Ok(Pass::Probe)
            }
            // Another request is probing; ask again in a while.
            Inner::HalfOpen {
                probe_in_flight: true,
            } => Err(self.open_for.min(Duration::from_secs(1))),
        }
    }

    /// The endpoint answered (whatever the answer's use): it is healthy.
    pub fn on_success(&mut self) {
        self.inner = Inner::Closed { failures: 0 };
    }

    /// The endpoint failed. Returns true when this opened the breaker.
    pub fn on_failure(&mut self, now: Instant) -> bool {
        match self.inner {
            Inner::Closed { failures } if failures + 1 < self.threshold => {
                self.inner = Inner::Closed {
                    failures: failures + 1,
                };
                false
            }
            Inner::Closed { .. } | Inner::HalfOpen { .. } => {
                self.inner = Inner::Open {
                    until: now + self.open_for,
                };
                true
            }
            // A request let through before the breaker opened failed late.
            Inner::Open { .. } => false,
        }
    }

    /// A passed request ended without an outcome (cancelled): a probe's place is
    /// given to the next request.
    pub fn on_abandoned(&mut self, pass: Pass) {
        if pass == Pass::Probe {
            if let Inner::HalfOpen { .. } = self.inner {
                self.inner = Inner::HalfOpen {
                    probe_in_flight: false,
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opens_after_the_threshold_then_probes_then_closes() {
        let open_for = Duration::from_secs(10);
        let mut b = CircuitBreaker::new(3, open_for);
        let t0 = Instant::now();
        assert_eq!(b.try_pass(t0), Ok(Pass::Normal));
        assert!(!b.on_failure(t0));
        assert!(!b.on_failure(t0));
        assert!(b.on_failure(t0), "the third failure opens it");
        assert_eq!(b.state(), BreakerState::Open);
        assert_eq!(
            b.try_pass(t0 + Duration::from_secs(4)),
            Err(Duration::from_secs(6))
        );

        let t1 = t0 + open_for;
        assert_eq!(b.try_pass(t1), Ok(Pass::Probe));
        assert_eq!(b.state(), BreakerState::HalfOpen);
        assert!(b.try_pass(t1).is_err(), "one probe at a time");
        b.on_success();
        assert_eq!(b.state(), BreakerState::Closed);
        assert_eq!(b.try_pass(t1), Ok(Pass::Normal));
    }

    #[test]
    fn a_failed_probe_opens_it_again_and_an_abandoned_one_frees_its_place() {
        let mut b = CircuitBreaker::new(1, Duration::from_secs(1));
        let t0 = Instant::now();
        assert!(b.on_failure(t0));
        let t1 = t0 + Duration::from_secs(1);
        assert_eq!(b.try_pass(t1), Ok(Pass::Probe));
        b.on_abandoned(Pass::Probe);
        assert_eq!(b.try_pass(t1), Ok(Pass::Probe));
        assert!(b.on_failure(t1));
        assert_eq!(b.state(), BreakerState::Open);
        assert!(b.try_pass(t1).is_err());
    }

    #[test]
    fn a_success_resets_the_count_of_consecutive_failures() {
        let mut b = CircuitBreaker::new(2, Duration::from_secs(1));
        let t = Instant::now();
        assert!(!b.on_failure(t));
        b.on_success();
        assert!(!b.on_failure(t));
        assert_eq!(b.state(), BreakerState::Closed);
    }
}
