//! Scene-memory transformer (SMT, Fang et al. 2019; SAVi's memory).
//!
//! Each memory entry is a step's observation features concatenated with its pose
//! relative to the current step, projected to the model width; a transformer encoder
//! runs over the valid entries. The current step is the last entry of the window. The
//! per-step features do not depend on the current pose, so SAVi's stage 2 can cache them
//! from the rollout with the encoders frozen.

use tch::{nn, nn::Module, Tensor};

use super::Context;
use crate::encoder::{relative_pose, PoseEncoder, PoseEncoderConfig};
use crate::nn::{AttentionConfig, EncoderLayer};

#[derive(Debug)]
pub struct SmtMemory {
    pose: Option<PoseEncoder>,
    proj: nn::Linear,
    layers: Vec<EncoderLayer>,
}

impl SmtMemory {
    pub fn new(
        p: nn::Path,
        feature_dim: i64,
        pose: &PoseEncoderConfig,
        attn: &AttentionConfig,
        layers: i64,
    ) -> Self {
        let pose_enc = pose.enabled.then(|| PoseEncoder::new(&p / "pose", pose));
        let in_dim = feature_dim + if pose.enabled { pose.dim } else { 0 };
        SmtMemory {
            pose: pose_enc,
            proj: nn::linear(&p / "proj", in_dim, attn.d_model, Default::default()),
            layers: (0..layers)
                .map(|i| EncoderLayer::new(&p / format!("encoder{i}"), attn))
                .collect(),
        }
    }

    /// FLOPs over a window of `m` entries (one sample): the pose encoding and the
    /// projection of every entry, and the encoder layers.
    pub fn flops(&self, m: i64) -> f64 {
        use crate::flops::linear;
        let per_entry = linear(&self.proj) + self.pose.as_ref().map_or(0.0, |p| p.flops());
        per_entry * m as f64 + self.layers.iter().map(|l| l.flops(m)).sum::<f64>()
    }

    /// `features [B, M, F]`, `poses [B, M, 4]`, `mask [B, M]` (the last entry valid).
    pub fn forward(
        &self,
        features: &Tensor,
        poses: &Tensor,
        mask: &Tensor,
        train: bool,
    ) -> Context {
        let m = features.size()[1];
        let x = match &self.pose {
            Some(enc) => {
                let current = poses.select(1, m - 1);
                Tensor::cat(
                    &[
                        features.shallow_clone(),
                        enc.forward(&relative_pose(poses, &current)),
                    ],
                    2,
                )
            }
            None => features.shallow_clone(),
        };
        let e = self.proj.forward(&x);
        let query = e.select(1, m - 1);
        let context = self
            .layers
            .iter()
            .fold(e, |h, l| l.forward(&h, Some(mask), train));
        Context {
            context,
            mask: mask.shallow_clone(),
            query,
        }
    }
}
