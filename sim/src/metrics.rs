//! Navigation metrics, exactly as docs/ARCHITECTURE.md §2 defines them, per episode and aggregated.
//!
//! - SR: success rate, the mean of `S`.
//! - SPL = S·d0/max(d0, L), `d0` the start's geodesic distance to the goal, `L` the
//!   summed length of the path walked.
//! - SNA = S·n*/max(n*, n), `n*` the actions of the shortest action sequence (turns
//!   and STOP included), `n` every action taken, STOP included.
//! - DTG: geodesic distance to the nearest goal view point at the end.
//! - SWS = S·[the episode ended after the sound stopped].
//! - NE: geodesic distance from the end position to the goal (VLN).

use serde::{Deserialize, Serialize};

/// SPL of one episode.
pub fn spl(success: bool, d0: f32, path_length: f32) -> f32 {
    if !success {
        return 0.0;
    }
    let denom = d0.max(path_length);
    if denom <= 0.0 {
        1.0
    } else {
        d0 / denom
    }
}

/// SNA of one episode.
pub fn sna(success: bool, optimal_actions: u32, actions: u32) -> f32 {
    if !success {
        return 0.0;
    }
    let denom = optimal_actions.max(actions);
    if denom == 0 {
        1.0
    } else {
        optimal_actions as f32 / denom as f32
    }
}

/// SWS of one episode: success, and STOP was decided on a silent observation. The
/// observation after `t` actions is silent when `t >= duration`; STOP is the `n`-th
/// action, chosen on the observation after `n - 1` actions.
pub fn sws(success: bool, actions: u32, sound_duration: Option<u32>) -> f32 {
    match sound_duration {
        Some(d) if success && actions > d => 1.0,
        _ => 0.0,
    }
}

/// The metrics of one episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub success: f32,
    pub spl: f32,
    pub sna: f32,
    pub dtg: f32,
    pub sws: f32,
    pub ne: f32,
    /// Oracle success (R2R's OSR): 1 when some point of the path came within the
    /// success distance of the goal, whether or not the agent stopped there.
    #[serde(default)]
    pub oracle_success: f32,
    /// Actions taken, STOP included (`n`).
    pub steps: u32,
    /// Metres walked (`L`).
    pub path_length: f32,
    /// Start-to-goal geodesic distance (`d0`).
    pub geodesic: f32,
    /// Shortest action count (`n*`).
    pub optimal_actions: u32,
    pub collisions: u32,
    /// Sum of rewards.
    pub episode_return: f32,
}

/// Means over episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct AggregateMetrics {
    pub episodes: usize,
    pub sr: f32,
    pub spl: f32,
    pub sna: f32,
    pub dtg: f32,
    pub sws: f32,
    pub ne: f32,
    /// Oracle success rate (R2R's OSR).
    #[serde(default)]
    pub osr: f32,
    pub steps: f32,
    pub episode_return: f32,
}

impl AggregateMetrics {
    /// Means of a set of episodes (all zero for none).
    pub fn of<'a>(episodes: impl IntoIterator<Item = &'a EpisodeMetrics>) -> AggregateMetrics {
        let mut a = AggregateMetrics::default();
        for m in episodes {
            a.episodes += 1;
            a.sr += m.success;
            a.spl += m.spl;
            a.sna += m.sna;
            a.dtg += m.dtg;
            a.sws += m.sws;
            a.ne += m.ne;
            a.osr += m.oracle_success;
            a.steps += m.steps as f32;
            a.episode_return += m.episode_return;
        }
        if a.episodes > 0 {
            let n = a.episodes as f32;
            for v in [
                &mut a.sr,
                &mut a.spl,
                &mut a.sna,
                &mut a.dtg,
                &mut a.sws,
                &mut a.ne,
                &mut a.osr,
                &mut a.steps,
                &mut a.episode_return,
            ] {
                *v /= n;
            }
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spl_with_a_detour() {
        // Geodesic 6 m, walked 8 m (a 2 m detour): SPL = 6/8.
        assert_eq!(spl(true, 6.0, 8.0), 0.75);
        // Walking the shortest path exactly gives 1; failure gives 0 whatever the path.
        assert_eq!(spl(true, 6.0, 6.0), 1.0);
        assert_eq!(spl(false, 6.0, 6.0), 0.0);
    }

    #[test]
    fn sna_counts_stop() {
        // Shortest sequence: 5 moves + 2 turns + STOP = 8; the agent took 9 moves,
        // 4 turns and STOP = 14 actions: SNA = 8/14.
        assert!((sna(true, 8, 14) - 8.0 / 14.0).abs() < 1e-7);
        // Taking exactly the shortest sequence, STOP included: 1.
        assert_eq!(sna(true, 8, 8), 1.0);
        assert_eq!(sna(false, 8, 8), 0.0);
    }

    #[test]
    fn sws_when_the_sound_stopped_before_success() {
        // Sound for 5 steps; STOP was the 9th action, chosen after 8 actions: silent.
        assert_eq!(sws(true, 9, Some(5)), 1.0);
        // STOP chosen on the 5th observation (after 4 actions): still audible.
        assert_eq!(sws(true, 5, Some(5)), 0.0);
        // The first silent observation is the one after 5 actions.
        assert_eq!(sws(true, 6, Some(5)), 1.0);
        assert_eq!(sws(false, 20, Some(5)), 0.0);
        assert_eq!(sws(true, 20, None), 0.0, "a sound that never stops");
    }

    #[test]
    fn aggregate_means() {
        let m = |s: f32, spl: f32| EpisodeMetrics {
            success: s,
            spl,
            sna: spl,
            dtg: 1.0 - s,
            sws: 0.0,
            ne: 0.0,
            oracle_success: s,
            steps: 10,
            path_length: 5.0,
            geodesic: 4.0,
            optimal_actions: 6,
            collisions: 0,
            episode_return: s * 10.0,
        };
        let a = AggregateMetrics::of(&[m(1.0, 0.5), m(0.0, 0.0)]);
        assert_eq!(a.episodes, 2);
        assert_eq!(a.sr, 0.5);
        assert_eq!(a.spl, 0.25);
        assert_eq!(a.dtg, 0.5);
        assert_eq!(AggregateMetrics::of(&[]).sr, 0.0);
    }
}
