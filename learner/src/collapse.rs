//! The collapse watch: a navigation policy that learns to call STOP at the first step
//! of every episode ends each episode at once, sees no more reward than −0.01, and
//! stays there (the failure of issue 14 and of the README's "what the collapse was").
//! The learner reads π(STOP) at episode starts off every update and warns when it
//! stays above a threshold for several updates in a row, so a user sees it happen
//! instead of finding an agent that stops at step 1 after the run.
//!
//! Not here: what prevents the collapse (the PPO settings of `configs/`).

/// Counts updates in a row with π(STOP | episode start) above the threshold.
#[derive(Debug, Clone)]
pub struct CollapseWatch {
    threshold: f64,
    updates: u64,
    run: u64,
}

impl CollapseWatch {
    /// `threshold` 0 turns the watch off.
    pub fn new(threshold: f64, updates: u64) -> CollapseWatch {
        CollapseWatch {
            threshold,
            updates: updates.max(1),
            run: 0,
        }
    }

    /// Takes one update's π(STOP) at episode starts (None: no episode started in its
    /// batch, which neither extends nor breaks a run). True when a warning is due:
    /// at the `updates`-th update in a row above the threshold, and every `updates`
    /// after that while it lasts.
    pub fn observe(&mut self, stop_prob_start: Option<f64>) -> bool {
        if self.threshold <= 0.0 {
            return false;
        }
        match stop_prob_start {
            Some(p) if p > self.threshold => self.run += 1,
            Some(_) => self.run = 0,
            None => return false,
        }
        self.run > 0 && self.run.is_multiple_of(self.updates)
    }

    /// Updates in a row above the threshold so far.
    pub fn run(&self) -> u64 {
        self.run
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warns_after_the_run_and_again_while_it_lasts() {
        let mut w = CollapseWatch::new(0.5, 3);
        let seen: Vec<bool> = [0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.2, 0.9]
            .into_iter()
            .map(|p| w.observe(Some(p)))
            .collect();
        assert_eq!(seen, [false, false, true, false, false, true, false, false]);
        assert_eq!(w.run(), 1);
        // A batch with no episode start neither breaks nor extends the run.
        assert!(!w.observe(None));
        assert_eq!(w.run(), 1);
    }

    #[test]
    fn threshold_zero_is_off() {
        let mut w = CollapseWatch::new(0.0, 1);
        assert!(!w.observe(Some(1.0)));
    }
}
