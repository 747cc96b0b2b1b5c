//! Segment credit: how many segments an actor may ship before the learner's next
//! weights (`actor.max_segments_per_version`).

use std::time::Instant;

/// Segment credit (see `actor.max_segments_per_version`): each new version adds
/// `per_version`, banked up to twice that; one segment costs one; 0 means no limit.
/// When the next version is late (an actor died, or the learner restarted and now
/// needs more segments than the live actors' credit gives), one more segment is
/// allowed: "late" is twice the usual time between versions, learned only from
/// versions that came without such help.
pub struct Credit {
    per_version: u32,
    left: u32,
    last_version_at: Instant,
    last_help_at: Instant,
    interval_ema: Option<f64>,
    helped: bool,
}

impl Credit {
    pub fn new(per_version: u32, now: Instant) -> Credit {
        Credit {
            per_version,
            left: 2 * per_version,
            last_version_at: now,
            last_help_at: now,
            interval_ema: None,
            helped: false,
        }
    }

    pub fn can_send(&self) -> bool {
        self.per_version == 0 || self.left > 0
    }

    /// A version `newer` versions after the last one came.
    pub fn on_version(&mut self, newer: u64, now: Instant) {
        let cap = u64::from(2 * self.per_version);
        self.left = (u64::from(self.left) + newer * u64::from(self.per_version)).min(cap) as u32;
        let dt = now.duration_since(self.last_version_at).as_secs_f64();
        self.last_version_at = now;
        if !self.helped {
            self.interval_ema = Some(self.interval_ema.map_or(dt, |e| 0.8 * e + 0.2 * dt));
        }
        self.helped = false;
    }

    pub fn sent(&mut self) {
        self.left = self.left.saturating_sub(1);
    }

    /// With no credit: grants one segment if the next version is late; says whether.
    pub fn help_if_late(&mut self, now: Instant) -> bool {
        let patience = self.interval_ema.map_or(2.0, |e| (2.0 * e).max(0.5));
        let since = now.duration_since(self.last_help_at.max(self.last_version_at));
        if since.as_secs_f64() <= patience {
            return false;
        }
        self.left = 1;
        self.helped = true;
        self.last_help_at = now;
        true
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn credit_banks_two_versions_and_helps_once_per_late_interval() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut c = Credit::new(1, t0);
        c.sent();
        c.sent();
        assert!(!c.can_send(), "two segments banked, then none");
        // Versions every 100 ms teach the usual interval.
        c.on_version(1, at(100));
        c.on_version(5, at(200));
        assert_eq!(c.left, 2, "the bank holds two versions' worth at most");
        c.sent();
        c.sent();
        // 0.5 s (the least patience) has not passed since the last version: wait.
        assert!(!c.help_if_late(at(600)));
        assert!(c.help_if_late(at(701)));
        assert!(c.can_send());
        c.sent();
        assert!(
            !c.help_if_late(at(1100)),
            "patience counts from the last help"
        );
        assert!(c.help_if_late(at(1202)));
        // A version that came after help does not teach the interval.
        c.on_version(1, at(3000));
        assert!((c.interval_ema.expect("learned") - 0.1).abs() < 1e-3);
        assert!(Credit::new(0, t0).can_send(), "0 means no limit");
    }
}
