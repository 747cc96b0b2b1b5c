//! Bootstrap intervals over seeds: the mean of a handful of runs and its 95 %
//! percentile interval, and the difference of two rows (paired by seed or not).
//!
//! With n values there are nⁿ equally likely resamples; where that is at most
//! [`EXACT_LIMIT`] (n ≤ 7) every one is enumerated, so the interval is exact and needs
//! no random numbers. Beyond that, [`DRAWS`] resamples come from a seeded generator.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Resample sets enumerated rather than drawn (7⁷ = 823,543).
pub const EXACT_LIMIT: usize = 1_000_000;
/// Resamples drawn when enumeration is too large.
pub const DRAWS: usize = 20_000;
/// The generator's seed: the same data always gives the same interval.
const SEED: u64 = 0x5eed;

/// A mean and its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

pub fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// The q-quantile (0..=1) of sorted values, linear between order statistics (numpy's
/// default).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    match sorted.get(i + 1) {
        Some(next) => sorted[i] + frac * (next - sorted[i]),
        None => sorted[i],
    }
}

fn interval(mean: f64, mut resampled: Vec<f64>) -> Interval {
    resampled.sort_by(f64::total_cmp);
    Interval {
        mean,
        lo: quantile(&resampled, 0.025),
        hi: quantile(&resampled, 0.975),
    }
}

/// Means of every resample of `xs` (nⁿ of them), or of [`DRAWS`] random ones.
fn resample_means(xs: &[f64], rng: &mut StdRng) -> Vec<f64> {
    let n = xs.len();
    let exact = (n as f64).powi(n as i32) <= EXACT_LIMIT as f64;
    if !exact {
        return (0..DRAWS)
            .map(|_| (0..n).map(|_| xs[rng.random_range(0..n)]).sum::<f64>() / n as f64)
            .collect();
    }
    let total = n.pow(n as u32);
    let mut means = Vec::with_capacity(total);
    let mut idx = vec![0usize; n];
    for _ in 0..total {
        means.push(idx.iter().map(|&i| xs[i]).sum::<f64>() / n as f64);
        // The next index tuple, as an odometer in base n.
        for d in idx.iter_mut() {
            *d += 1;
            if *d < n {
                break;
            }
            *d = 0;
        }
    }
    means
}

/// The mean of `xs` and its 95 % bootstrap interval (a single value: no width).
pub fn bootstrap_mean(xs: &[f64]) -> Interval {
    assert!(!xs.is_empty(), "bootstrap of no values");
    let mut rng = StdRng::seed_from_u64(SEED);
    interval(mean(xs), resample_means(xs, &mut rng))
}

/// The difference `mean(a) − mean(b)` with its 95 % interval. Paired: `a[i]` and
/// `b[i]` come from the same seed, and the differences are resampled together;
/// otherwise each side is resampled on its own (a side of one value is a constant).
pub fn bootstrap_diff(a: &[f64], b: &[f64], paired: bool) -> Interval {
    assert!(!a.is_empty() && !b.is_empty(), "bootstrap of no values");
    if paired {
        assert_eq!(a.len(), b.len(), "paired values come in pairs");
        let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        return bootstrap_mean(&d);
    }
    let mut rng = StdRng::seed_from_u64(SEED);
    let ra = resample_means(a, &mut rng);
    let rb = resample_means(b, &mut rng);
    let diffs = (0..DRAWS)
        .map(|_| ra[rng.random_range(0..ra.len())] - rb[rng.random_range(0..rb.len())])
        .collect();
    interval(mean(a) - mean(b), diffs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exact_interval_matches_a_hand_count() {
        // [0, 0, 3]: of the 27 resamples, 8 have mean 0, 12 mean 1, 6 mean 2, 1 mean 3.
        // Sorted, the 2.5 % point sits at 0.65 of 26 steps (a 0), the 97.5 % point at
        // 25.35: between the 26th value (2) and the 27th (3), so 2.35.
        let i = bootstrap_mean(&[0.0, 0.0, 3.0]);
        assert_eq!(i.mean, 1.0);
        assert_eq!(i.lo, 0.0);
        assert!((i.hi - 2.35).abs() < 1e-12, "{i:?}");
        // Two values: means 0, 0.5, 0.5, 1 → 2.5 % at 0.075 of 3 steps (0.0375), 97.5 % at 2.925.
        let i = bootstrap_mean(&[0.0, 1.0]);
        assert!(
            (i.lo - 0.0375).abs() < 1e-12 && (i.hi - 0.9625).abs() < 1e-12,
            "{i:?}"
        );
    }

    #[test]
    fn five_seeds_match_an_independent_enumeration() {
        // numpy over all 3,125 resamples of these five values (itertools.product):
        // np.percentile(means, [2.5, 97.5]) = [0.5984, 0.6296].
        let xs = [0.626, 0.594, 0.612, 0.642, 0.596];
        let i = bootstrap_mean(&xs);
        assert!((i.mean - 0.614).abs() < 1e-12);
        assert!(
            (i.lo - 0.5984).abs() < 1e-9 && (i.hi - 0.6296).abs() < 1e-9,
            "{i:?}"
        );
    }

    #[test]
    fn a_single_value_has_no_width_and_many_values_are_drawn() {
        assert_eq!(
            bootstrap_mean(&[0.4]),
            Interval {
                mean: 0.4,
                lo: 0.4,
                hi: 0.4
            }
        );
        let xs: Vec<f64> = (0..20).map(|i| f64::from(i) / 19.0).collect();
        let i = bootstrap_mean(&xs);
        assert_eq!(i, bootstrap_mean(&xs), "seeded: the same every time");
        assert!(i.lo < 0.5 && 0.5 < i.hi && i.hi - i.lo < 0.35, "{i:?}");
    }

    #[test]
    fn paired_differences_cancel_what_the_seeds_share() {
        // b is a plus a constant: paired, the difference is exactly that constant;
        // unpaired, the seeds' spread widens it.
        let a = [0.50, 0.60, 0.70, 0.55, 0.65];
        let b: Vec<f64> = a.iter().map(|x| x + 0.05).collect();
        let p = bootstrap_diff(&b, &a, true);
        assert!(
            (p.mean - 0.05).abs() < 1e-12 && (p.hi - p.lo).abs() < 1e-12,
            "{p:?}"
        );
        let u = bootstrap_diff(&b, &a, false);
        assert!(
            (u.mean - 0.05).abs() < 1e-12 && u.lo < 0.0 && u.hi > 0.1,
            "{u:?}"
        );
        // Against a constant (Random's one value): the row's own interval, shifted.
        let c = bootstrap_diff(&a, &[0.344], false);
        let own = bootstrap_mean(&a);
        assert!((c.mean - (own.mean - 0.344)).abs() < 1e-12);
        assert!((c.lo - (own.lo - 0.344)).abs() < 0.01 && (c.hi - (own.hi - 0.344)).abs() < 0.01);
    }
}
