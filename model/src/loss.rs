//! The ADPredictor's cross-entropy L_CE (paper §3.2, `L_RL + λ·L_CE`), with hard
//! targets (token ids from the ADGenerator) or soft targets (top-k token probabilities
//! from a VLM, renormalised — knowledge distillation, paper §3.3).
//!
//! Masks: PAD positions never count, and a sample whose label is missing (`sample_mask`
//! false) adds nothing. The loss is the mean over counted tokens.

use tch::{Kind, Tensor};

use crate::vocab::PAD;

/// `logits [B, L, V]`, `targets [B, L]` i64 (PAD after EOS), `sample_mask [B]` bool.
pub fn ce_hard(logits: &Tensor, targets: &Tensor, sample_mask: &Tensor) -> Tensor {
    let (sum, count) = ce_hard_sum(logits, targets, sample_mask);
    sum / count.clamp_min(1.0)
}

/// [`ce_hard`]'s sum over the counted tokens and their number (scalar tensors), so
/// that groups of samples decoded apart can be averaged as one batch.
pub fn ce_hard_sum(logits: &Tensor, targets: &Tensor, sample_mask: &Tensor) -> (Tensor, Tensor) {
    let logp = logits.log_softmax(-1, Kind::Float);
    let nll = logp
        .gather(2, &targets.unsqueeze(2), false)
        .squeeze_dim(2)
        .neg();
    masked_sum(&nll, &targets.ne(PAD), sample_mask)
}

/// `logits [B, L, V]`, `ids [B, L, K]` i64 and `probs [B, L, K]`: the teacher's top-k
/// tokens per position. Probabilities are renormalised over the K kept; a position whose
/// probabilities sum to 0 (padding) does not count.
pub fn ce_soft(logits: &Tensor, ids: &Tensor, probs: &Tensor, sample_mask: &Tensor) -> Tensor {
    let (sum, count) = ce_soft_sum(logits, ids, probs, sample_mask);
    sum / count.clamp_min(1.0)
}

/// [`ce_soft`]'s sum over the counted positions and their number (scalar tensors).
pub fn ce_soft_sum(
    logits: &Tensor,
    ids: &Tensor,
    probs: &Tensor,
    sample_mask: &Tensor,
) -> (Tensor, Tensor) {
    let logp = logits.log_softmax(-1, Kind::Float);
    let total = probs.sum_dim_intlist(2, true, Kind::Float);
    let p = probs / total.clamp_min(1e-12);
    let nll = (logp.gather(2, ids, false) * p)
        .sum_dim_intlist(2, false, Kind::Float)
        .neg();
    masked_sum(&nll, &total.squeeze_dim(2).gt(0.0), sample_mask)
}

fn masked_sum(per_token: &Tensor, token_mask: &Tensor, sample_mask: &Tensor) -> (Tensor, Tensor) {
    let w = token_mask.to_kind(Kind::Float) * sample_mask.to_kind(Kind::Float).unsqueeze(1);
    ((per_token * &w).sum(Kind::Float), w.sum(Kind::Float))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn hard_ce_skips_pad_and_missing_labels() {
        // Uniform logits over 4 words: each counted token costs ln 4.
        let logits = Tensor::zeros([2, 3, 4], (Kind::Float, Device::Cpu));
        let targets = Tensor::from_slice(&[3i64, 2, PAD, 3, 3, 3]).view([2, 3]);
        let all = Tensor::from_slice(&[true, true]);
        assert!((ce_hard(&logits, &targets, &all).double_value(&[]) - 4f64.ln()).abs() < 1e-6);
        // Confident and right on sample 0; sample 1 masked out: loss ~ 0.
        let l = Tensor::zeros([2, 3, 4], (Kind::Float, Device::Cpu));
        let _ = l.get(0).get(0).get(3).fill_(50.0);
        let _ = l.get(0).get(1).get(2).fill_(50.0);
        let only0 = Tensor::from_slice(&[true, false]);
        assert!(ce_hard(&l, &targets, &only0).double_value(&[]) < 1e-6);
    }

    #[test]
    fn soft_ce_renormalises_top_k() {
        let logits = Tensor::zeros([1, 1, 4], (Kind::Float, Device::Cpu));
        let ids = Tensor::from_slice(&[1i64, 2]).view([1, 1, 2]);
        let probs = Tensor::from_slice(&[0.2f32, 0.2]).view([1, 1, 2]);
        let all = Tensor::from_slice(&[true]);
        // Renormalised to 0.5/0.5 over uniform logits: ln 4.
        assert!((ce_soft(&logits, &ids, &probs, &all).double_value(&[]) - 4f64.ln()).abs() < 1e-6);
    }
}
