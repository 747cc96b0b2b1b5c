//! SAVi's goal descriptor network: the goal's category and location from the
//! spectrogram, averaged over time into a belief.
//!
//! - Category: a classifier over the 21 categories (pre-trained, then frozen in SAVi:
//!   `freeze_category`).
//! - Location: a regressor of the goal's (x right, y forward) offset in the agent
//!   frame, trained online against the privileged `point_goal`; the loss is masked on
//!   silent steps, where the sound carries no information.
//! - Belief: per-step predictions are moved into the episode's start frame with the
//!   pose, averaged over the non-silent steps, and moved back into the current frame,
//!   so the belief is held while silent. v_LC = (L̂, Ĉ) feeds the policy and the
//!   ADPredictor's first token. Its span ([`BeliefSpan`]): the SMT's memory window
//!   (the mean over it), or, as SAVi's belief predictor, the whole episode: a running
//!   average (each audible step's prediction weighted `1 - belief_weight` against the
//!   belief so far) that the agent carries from step to step, so that a policy with a
//!   memory of one step (SAVi's stage 1) still knows where the goal was heard.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use crate::encoder::{AudioEncoder, AudioEncoderConfig};
use crate::Result;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalDescriptorConfig {
    pub enabled: bool,
    /// Its own audio CNN (unused with `share_audio`).
    pub audio: AudioEncoderConfig,
    /// Do not train the category classifier (SAVi: pre-trained, then frozen).
    pub freeze_category: bool,
    /// Read the policy's audio features (its audio encoder, `audio.enabled`) instead
    /// of an audio CNN of its own: the location and category losses then train the
    /// encoder the policy reads, and the network has one audio CNN, not two.
    #[serde(default)]
    pub share_audio: bool,
    /// What the belief spans: the memory window, or the episode (SAVi's).
    #[serde(default)]
    pub belief: BeliefSpan,
    /// With `belief = "episode"`: the weight of the belief so far against an audible
    /// step's prediction (SAVi's `weighting_factor`, 0.5). In [0, 1).
    #[serde(default = "default_belief_weight")]
    pub belief_weight: f64,
}

fn default_belief_weight() -> f64 {
    0.5
}

/// What the belief v_LC is formed over.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BeliefSpan {
    /// The mean over the SMT's memory window: with memory 1 the current step alone,
    /// nothing once the sound has stopped.
    #[default]
    Window,
    /// SAVi's: a running average over the episode's audible steps, carried by the
    /// agent as its per-env state ([`episode_belief`]).
    Episode,
}

/// Per-step predictions of the goal descriptor.
#[derive(Debug)]
pub struct GoalPrediction {
    /// `[N, 2]` goal offset in the agent frame, metres.
    pub location: Tensor,
    /// `[N, C]` category logits.
    pub category_logits: Tensor,
}

#[derive(Debug)]
pub struct GoalDescriptor {
    /// None with `share_audio`: the heads read the policy's audio features.
    audio: Option<AudioEncoder>,
    location: nn::Linear,
    category: nn::Linear,
    pub num_categories: i64,
}

impl GoalDescriptor {
    /// `shared_audio_dim`: the width of the policy's audio features, when it has an
    /// audio encoder (required by `share_audio`).
    pub fn new(
        p: nn::Path,
        c: &GoalDescriptorConfig,
        spectrogram_shape: &[usize],
        num_categories: i64,
        shared_audio_dim: Option<i64>,
    ) -> Result<Self> {
        let (audio, dim) = if c.share_audio {
            let dim = shared_audio_dim.ok_or_else(|| {
                crate::ModelError::config(
                    "goal_descriptor.share_audio",
                    true,
                    "needs the policy's audio encoder (audio.enabled = true)",
                )
            })?;
            (None, dim)
        } else {
            let audio = AudioEncoder::new(
                &p / "audio",
                &c.audio,
                spectrogram_shape,
                "goal_descriptor.audio",
            )?;
            (Some(audio), c.audio.out_dim)
        };
        Ok(GoalDescriptor {
            audio,
            location: nn::linear(&p / "location", dim, 2, Default::default()),
            category: nn::linear(&p / "category", dim, num_categories, Default::default()),
            num_categories,
        })
    }

    /// FLOPs of one step: its own audio CNN (none with `share_audio`) and its heads.
    pub fn flops(&self) -> f64 {
        use crate::flops::linear;
        self.audio.as_ref().map_or(0.0, |a| a.flops())
            + linear(&self.location)
            + linear(&self.category)
    }

    /// Per-step predictions from `spectrogram [N, 2, F, T]` through its own CNN, or,
    /// with `share_audio`, from the policy's audio features `shared [N, D]`.
    pub fn forward(&self, spectrogram: &Tensor, shared: Option<&Tensor>) -> Result<GoalPrediction> {
        let h = match (&self.audio, shared) {
            (Some(a), _) => a.forward(spectrogram),
            (None, Some(h)) => h.shallow_clone(),
            (None, None) => {
                return Err(crate::ModelError::input(
                    "goal descriptor input",
                    "the policy's audio features (share_audio)",
                    "none",
                ))
            }
        };
        Ok(GoalPrediction {
            location: self.location.forward(&h),
            category_logits: self.category.forward(&h),
        })
    }
}

/// Rotates agent-frame offsets `v [.., 2]` by heading `theta [..]` into the start frame.
fn to_world(v: &Tensor, theta: &Tensor) -> Tensor {
    let (c, s) = (theta.cos(), theta.sin());
    let (x, y) = (v.select(-1, 0), v.select(-1, 1));
    Tensor::stack(&[&x * &c - &y * &s, &x * &s + &y * &c], -1)
}

/// Inverse of [`to_world`].
fn to_agent(v: &Tensor, theta: &Tensor) -> Tensor {
    to_world(v, &-theta)
}

/// Belief at the last step of each window, from the per-step predictions over it.
///
/// `location [B, M, 2]`, `category_prob [B, M, C]`, `poses [B, M, 4]`, `silent [B, M]`
/// and `valid [B, M]` (bool). Returns `(L̂ [B, 2], Ĉ [B, C])`; a window with no
/// audible step yields zeros (no belief yet).
pub fn window_belief(
    location: &Tensor,
    category_prob: &Tensor,
    poses: &Tensor,
    silent: &Tensor,
    valid: &Tensor,
) -> (Tensor, Tensor) {
    let audible: Tensor = silent.to_kind(Kind::Float).neg() + 1.0;
    let w = (valid.to_kind(Kind::Float) * audible).unsqueeze(-1);
    let pos = poses.narrow(2, 0, 2);
    let theta = poses.select(2, 2);
    let goal_world = to_world(location, &theta) + &pos;
    let count = w.sum_dim_intlist(1, false, Kind::Float).clamp_min(1.0);
    let mean_world = (goal_world * &w).sum_dim_intlist(1, false, Kind::Float) / &count;
    let m = poses.size()[1];
    let cur = poses.select(1, m - 1);
    let heard = w
        .sum_dim_intlist(1, false, Kind::Float)
        .gt(0.0)
        .to_kind(Kind::Float);
    let loc = to_agent(&(mean_world - cur.narrow(1, 0, 2)), &cur.select(1, 2)) * &heard;
    let cat = (category_prob * &w).sum_dim_intlist(1, false, Kind::Float) / &count;
    (loc, cat)
}

/// Width of the state [`episode_belief`] carries per env: the goal's location in the
/// episode's start frame (2), the category belief (C) and whether anything has been
/// heard yet (1).
pub fn belief_state_dim(num_categories: i64) -> i64 {
    2 + num_categories + 1
}

/// SAVi's belief over the episode, step by step through a segment.
///
/// `location [T, B, 2]` and `category_prob [T, B, C]`: the per-step predictions (agent
/// frame); `poses [T, B, 4]`; `silent [T, B]` (bool); `not_done [T, B]` (0 where step
/// t starts an episode: the belief is cleared before it); `state [B, 2 + C + 1]` (see
/// [`belief_state_dim`]; zeros: nothing heard yet). An audible step updates the belief
/// to `(1 - w)·prediction + w·belief` (the prediction alone while nothing has been
/// heard; the location in the start frame, so the agent's motion does not move it); a
/// silent one keeps it. Returns v_LC = (L̂ in the current agent frame, Ĉ) `[T, B, 2 +
/// C]` at every step, after that step's update (zeros until something is heard), and
/// the state after the last step.
pub fn episode_belief(
    location: &Tensor,
    category_prob: &Tensor,
    poses: &Tensor,
    silent: &Tensor,
    not_done: &Tensor,
    state: &Tensor,
    weight: f64,
) -> (Tensor, Tensor) {
    let t = location.size()[0];
    let c = category_prob.size()[2];
    let mut s = state.to_kind(Kind::Float);
    let mut out = Vec::with_capacity(t as usize);
    for i in 0..t {
        s = &s * not_done.get(i).to_kind(Kind::Float).unsqueeze(-1);
        let (last_loc, last_cat, has) =
            (s.narrow(1, 0, 2), s.narrow(1, 2, c), s.narrow(1, 2 + c, 1));
        let heard = silent
            .get(i)
            .logical_not()
            .to_kind(Kind::Float)
            .unsqueeze(-1);
        let pose = poses.get(i);
        let (pos, theta) = (pose.narrow(1, 0, 2), pose.select(1, 2));
        let pred_world = to_world(&location.get(i), &theta) + &pos;
        // The previous belief's share: w where there is one, else 0.
        let keep = &has * weight;
        let fresh = keep.neg() + 1.0;
        let upd_loc = &pred_world * &fresh + &last_loc * &keep;
        let upd_cat = category_prob.get(i) * &fresh + &last_cat * &keep;
        let quiet = heard.neg() + 1.0;
        let new_loc = upd_loc * &heard + last_loc * &quiet;
        let new_cat = upd_cat * &heard + last_cat * &quiet;
        let new_has = has.maximum(&heard);
        let l = to_agent(&(&new_loc - &pos), &theta) * &new_has;
        out.push(Tensor::cat(&[&l, &new_cat], 1));
        s = Tensor::cat(&[new_loc, new_cat, new_has], 1);
    }
    (Tensor::stack(&out, 0), s)
}

/// The goal descriptor's losses on audible steps: location MSE against `point_goal
/// [N, 2]` and category CE against `goal_category [N]`; `audible [N]` bool.
pub fn goal_losses(
    pred: &GoalPrediction,
    point_goal: &Tensor,
    goal_category: &Tensor,
    audible: &Tensor,
) -> (Tensor, Tensor) {
    let w = audible.to_kind(Kind::Float);
    let n = w.sum(Kind::Float).clamp_min(1.0);
    let loc = ((&pred.location - point_goal)
        .square()
        .sum_dim_intlist(1, false, Kind::Float)
        * &w)
        .sum(Kind::Float)
        / &n;
    let target = goal_category.view([-1]).clamp_min(0);
    let ce = pred
        .category_logits
        .log_softmax(-1, Kind::Float)
        .gather(1, &target.unsqueeze(1), false)
        .squeeze_dim(1)
        .neg();
    // A goal with no category (-1, VLN) counts as silent.
    let w_cat = &w * goal_category.view([-1]).ge(0).to_kind(Kind::Float);
    let cat = (ce * &w_cat).sum(Kind::Float) / w_cat.sum(Kind::Float).clamp_min(1.0);
    (loc, cat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    #[test]
    fn belief_is_pose_compensated_and_held_while_silent() {
        // The goal is at world (0, 5). Step 0 at the origin, heading 0, sees it at (0, 5).
        // Step 1 moved to (0, 2) and is silent (its prediction is garbage): the belief
        // must still say the goal is 3 m ahead.
        let loc = t(&[0.0, 5.0, 9.0, 9.0], &[1, 2, 2]);
        let poses = t(&[0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 1.0], &[1, 2, 4]);
        let silent = t(&[0.0, 1.0], &[1, 2]);
        let valid = Tensor::ones([1, 2], (Kind::Bool, Device::Cpu));
        let cat = Tensor::ones([1, 2, 3], (Kind::Float, Device::Cpu)) / 3.0;
        let (l, c) = window_belief(&loc, &cat, &poses, &silent, &valid);
        let l = Vec::<f32>::try_from(l.flatten(0, -1)).unwrap();
        assert!((l[0]).abs() < 1e-5 && (l[1] - 3.0).abs() < 1e-5, "{l:?}");
        assert!((c.sum(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-5);
        // Rotated agent: heading π/2 at the origin; the goal that is at world (0, 5)
        // is then at agent offset to_agent((0,5), π/2) = (5, 0)·… — check the round trip.
        let theta = t(&[std::f32::consts::FRAC_PI_2], &[1]);
        let v = t(&[0.0, 5.0], &[1, 2]);
        let back = to_world(&to_agent(&v, &theta), &theta);
        assert!(back.allclose(&v, 1e-5, 1e-5, false));
    }

    /// Steps `[T, 1]` of one env: predictions, poses and silence from rows.
    fn steps(loc: &[f32], poses: &[f32], silent: &[f32]) -> (Tensor, Tensor, Tensor) {
        let t_len = silent.len() as i64;
        (
            t(loc, &[t_len, 1, 2]),
            t(poses, &[t_len, 1, 4]),
            t(silent, &[t_len, 1]).gt(0.5),
        )
    }

    #[test]
    fn episode_belief_averages_heard_steps_holds_through_silence_and_clears_at_a_new_episode() {
        // The goal at world (0, 5). Step 0 at the origin hears it at (0, 5); step 1 at
        // (0, 1) hears it at (0, 2) (an error of 2 m: the average in the start frame
        // is (0, 4), 3 m ahead of it); step 2 moved to (0, 2) and turned π/2, silent
        // with a garbage prediction: the belief stays at world (0, 4), 2 m away, now
        // (2, 0) in the turned agent's frame; step 3 starts a new episode in silence.
        let (loc, poses, silent) = steps(
            &[0.0, 5.0, 0.0, 2.0, 9.0, 9.0, 9.0, 9.0],
            &[
                0.0,
                0.0,
                0.0,
                1.0, //
                0.0,
                1.0,
                0.0,
                1.0, //
                0.0,
                2.0,
                std::f32::consts::FRAC_PI_2,
                1.0, //
                0.0,
                0.0,
                0.0,
                1.0,
            ],
            &[0.0, 0.0, 1.0, 1.0],
        );
        let cat = t(
            &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
            &[4, 1, 3],
        );
        let not_done = t(&[1.0, 1.0, 1.0, 0.0], &[4, 1]);
        let state = Tensor::zeros([1, belief_state_dim(3)], (Kind::Float, Device::Cpu));
        let (v, s) = episode_belief(&loc, &cat, &poses, &silent, &not_done, &state, 0.5);
        assert_eq!(v.size(), [4, 1, 5]);
        let row = |i: i64| Vec::<f32>::try_from(v.get(i).flatten(0, -1)).unwrap();
        let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(near(&row(0), &[0.0, 5.0, 1.0, 0.0, 0.0]), "{:?}", row(0));
        assert!(near(&row(1), &[0.0, 3.0, 0.5, 0.5, 0.0]), "{:?}", row(1));
        // Heading π/2: to_agent rotates world (0, 2) by -π/2 to (2, 0).
        assert!(near(&row(2), &[2.0, 0.0, 0.5, 0.5, 0.0]), "{:?}", row(2));
        assert!(near(&row(3), &[0.0; 5]), "{:?}", row(3));
        assert!(near(
            &Vec::<f32>::try_from(s.flatten(0, -1)).unwrap(),
            &[0.0; 6]
        ));
        // Carried across segments: steps 0-1, then step 2 from the state they left,
        // give what one pass over 0-2 gave.
        let steps = |from: i64, len: i64, state: &Tensor| {
            let part = |x: &Tensor| x.narrow(0, from, len);
            episode_belief(
                &part(&loc),
                &part(&cat),
                &part(&poses),
                &part(&silent),
                &part(&not_done),
                state,
                0.5,
            )
        };
        let (_, s01) = steps(0, 2, &state);
        let (v2, _) = steps(2, 1, &s01);
        assert!(v2.get(0).allclose(&v.get(2), 1e-6, 1e-6, false));
    }

    #[test]
    fn location_loss_is_masked_on_silent_steps() {
        let pred = GoalPrediction {
            location: t(&[0.0, 0.0, 100.0, 100.0], &[2, 2]),
            category_logits: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
        };
        let goal = t(&[1.0, 0.0, 0.0, 0.0], &[2, 2]);
        let cat = Tensor::from_slice(&[1i64, 2]);
        let audible = Tensor::from_slice(&[true, false]);
        let (l, c) = goal_losses(&pred, &goal, &cat, &audible);
        assert!((l.double_value(&[]) - 1.0).abs() < 1e-6);
        assert!((c.double_value(&[]) - 3f64.ln()).abs() < 1e-5);
    }
}
