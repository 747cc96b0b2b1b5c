//! SMT's relative pose encoding (Fang et al. 2019, as in SoundSpaces' SMT).
//!
//! A memory entry stored at pose `p_i = (x, y, θ, t)` is read at the current pose
//! `p_c` as `(Δx', Δy', cos Δθ, sin Δθ, exp(-Δt))`: the displacement rotated into the
//! current agent frame, the heading change, and a decay in elapsed steps. A linear layer
//! maps these 5 numbers to the pose feature.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Tensor};

/// Numbers per relative pose.
pub const RELATIVE_POSE_DIM: i64 = 5;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseEncoderConfig {
    pub enabled: bool,
    /// Pose feature width (SMT: 16).
    pub dim: i64,
}

/// `poses [B, M, 4]` relative to `current [B, 4]` → `[B, M, 5]`.
/// Pose layout: x right (m), y forward (m), heading (rad), t (steps).
pub fn relative_pose(poses: &Tensor, current: &Tensor) -> Tensor {
    let c = current.unsqueeze(1);
    let dx = poses.select(2, 0) - c.select(2, 0);
    let dy = poses.select(2, 1) - c.select(2, 1);
    let th = c.select(2, 2);
    let (cos, sin) = (th.cos(), th.sin());
    // Rotate the world displacement by -θ_c into the current frame.
    let x = &dx * &cos + &dy * &sin;
    let y = -&dx * &sin + &dy * &cos;
    let dth = poses.select(2, 2) - &th;
    let dt = (c.select(2, 3) - poses.select(2, 3)).clamp_min(0.0);
    Tensor::stack(&[x, y, dth.cos(), dth.sin(), (-dt).exp()], 2)
}

/// Linear map of the relative pose to `dim` features.
#[derive(Debug)]
pub struct PoseEncoder {
    lin: nn::Linear,
}

impl PoseEncoder {
    pub fn new(p: nn::Path, c: &PoseEncoderConfig) -> Self {
        PoseEncoder {
            lin: nn::linear(p / "lin", RELATIVE_POSE_DIM, c.dim, Default::default()),
        }
    }

    /// FLOPs of one entry's encoding.
    pub fn flops(&self) -> f64 {
        crate::flops::linear(&self.lin)
    }

    /// `relative [B, M, 5] -> [B, M, dim]`.
    pub fn forward(&self, relative: &Tensor) -> Tensor {
        self.lin.forward(relative)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn relative_pose_is_in_the_current_frame() {
        // Current: at (1, 0), facing heading π/2. Memory: the origin, 3 steps ago.
        let cur = Tensor::from_slice(&[1.0f32, 0.0, std::f32::consts::FRAC_PI_2, 3.0]).view([1, 4]);
        let mem = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0]).view([1, 1, 4]);
        let r = Vec::<f32>::try_from(relative_pose(&mem, &cur).flatten(0, -1)).unwrap();
        // Displacement (-1, 0) rotated by -π/2 is (0, 1).
        let want = [0.0, 1.0, 0.0, -1.0, (-3f32).exp()];
        for (a, b) in r.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{r:?}");
        }
        let same = relative_pose(&cur.unsqueeze(1), &cur);
        let s = Vec::<f32>::try_from(
            same.flatten(0, -1)
                .to_kind(Kind::Float)
                .to_device(Device::Cpu),
        )
        .unwrap();
        assert_eq!(s, vec![0.0, 0.0, 1.0, 0.0, 1.0]);
    }
}
