//! Floating-point operations of a forward pass, counted from the layers' shapes: 2 per
//! multiply-add of every convolution, linear layer and attention product (Q·Kᵀ and the
//! weighted sum of V). Not counted: normalisations, activations, softmax, embedding
//! lookups and the other elementwise work (memory-bound, a few % of these networks'
//! multiply-adds). A training step's backward pass is taken as 2× its forward (the
//! gradients of each layer's input and of its weights: Kaplan et al. 2020), so
//! forward + backward = 3× what these functions return.

use tch::nn;

/// One application of `l` (one row of its input).
pub(crate) fn linear(l: &nn::Linear) -> f64 {
    2.0 * l.ws.numel() as f64
}

/// `c` over an output of `out_h × out_w` positions (one sample).
pub(crate) fn conv(c: &nn::Conv2D, out_h: i64, out_w: i64) -> f64 {
    2.0 * c.ws.numel() as f64 * (out_h * out_w) as f64
}

/// Output side of a convolution with `kernel`, `stride` and `padding` on a side of `n`.
pub(crate) fn conv_side(n: i64, kernel: i64, stride: i64, padding: i64) -> i64 {
    ((n + 2 * padding - kernel) / stride + 1).max(0)
}

/// What the policy's forward pass costs, in FLOPs, per part.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PolicyFlops {
    /// Per step, once: its observation encoders (visual, audio, the goal descriptor's).
    pub encoders: f64,
    /// Per step: the memory (SMT over its window of entries, or the GRU), the shared and
    /// policy decoder layers and the actor and critic heads.
    pub memory_and_heads: f64,
    /// Per labelled step: the ADPredictor teacher-forced over its `max_len` positions.
    pub ad_predictor: f64,
}

impl PolicyFlops {
    /// One step's forward pass without the ADPredictor (what acting costs).
    pub fn policy(&self) -> f64 {
        self.encoders + self.memory_and_heads
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device};

    #[test]
    fn counts_follow_the_shapes() {
        let vs = nn::VarStore::new(Device::Cpu);
        let l = nn::linear(vs.root() / "l", 10, 3, Default::default());
        assert_eq!(linear(&l), 60.0);
        let c = nn::conv2d(vs.root() / "c", 2, 4, 3, Default::default());
        // 4 × 2 × 3 × 3 multiply-adds at each of 5 × 6 positions.
        assert_eq!(conv(&c, 5, 6), 2.0 * 72.0 * 30.0);
        assert_eq!(conv_side(32, 3, 2, 1), 16);
        assert_eq!(conv_side(65, 5, 2, 0), 31);
        assert_eq!(conv_side(16, 1, 2, 0), 8);
    }

    /// The tiny network's encoders against the count written out by hand.
    #[test]
    fn the_tiny_encoders_by_hand() {
        use crate::encoder::{AudioEncoder, VisualEncoder};
        let vs = nn::VarStore::new(Device::Cpu);
        let c = crate::PolicyConfig::tiny();
        let audio =
            AudioEncoder::new(vs.root() / "a", &c.audio, &[2, 65, 26], "audio").expect("audio");
        // 5×5/2 to 31×11, 3×3/2 to 15×5, 3×3/1 to 13×3, then the linear layer.
        let by_hand = 2.0
            * (32.0 * 2.0 * 25.0 * 341.0
                + 64.0 * 32.0 * 9.0 * 75.0
                + 64.0 * 64.0 * 9.0 * 39.0
                + 64.0 * 39.0 * c.audio.out_dim as f64);
        assert_eq!(audio.flops(), by_hand);
        let visual = VisualEncoder::new(vs.root() / "v", &c.visual, 1);
        assert_eq!((c.visual.input_size, c.visual.base_channels), (32, 8));
        // Stem 3×3/2 to 16²; block 8→8 at 16²; 8→16 to 8² with a 1×1 shortcut;
        // 16→32 to 4² with a 1×1 shortcut; then the linear layer.
        let by_hand = 2.0
            * (8.0 * 9.0 * 256.0
                + 2.0 * 8.0 * 8.0 * 9.0 * 256.0
                + (16.0 * 8.0 * 9.0 + 16.0 * 16.0 * 9.0 + 16.0 * 8.0) * 64.0
                + (32.0 * 16.0 * 9.0 + 32.0 * 32.0 * 9.0 + 32.0 * 16.0) * 16.0
                + 32.0 * c.visual.out_dim as f64);
        assert_eq!(visual.flops(), by_hand);
    }
}
