//! GRU memory: the recurrent state of AV-Nav, reset where an episode ended.

use tch::{nn, nn::RNN, Kind, Tensor};

use super::Context;

#[derive(Debug)]
pub struct GruMemory {
    gru: nn::GRU,
    layers: i64,
    hidden: i64,
    input_dim: i64,
}

impl GruMemory {
    pub fn new(p: nn::Path, input_dim: i64, hidden: i64, layers: i64) -> Self {
        let cfg = nn::RNNConfig {
            num_layers: layers,
            batch_first: true,
            ..Default::default()
        };
        GruMemory {
            gru: nn::gru(p / "gru", input_dim, hidden, cfg),
            layers,
            hidden,
            input_dim,
        }
    }

    /// FLOPs of one step (one sample): three gates, each a product with the input
    /// and one with the state, per layer.
    pub fn flops(&self) -> f64 {
        let h = self.hidden as f64;
        (0..self.layers)
            .map(|i| {
                let input = if i == 0 { self.input_dim as f64 } else { h };
                2.0 * 3.0 * (input * h + h * h)
            })
            .sum()
    }

    /// A zero state `[layers, B, hidden]`.
    pub fn zero_state(&self, batch: i64, device: tch::Device) -> Tensor {
        Tensor::zeros([self.layers, batch, self.hidden], (Kind::Float, device))
    }

    /// Runs `x [T, B, D]` from `h0 [L, B, H]`; `not_done [T, B]` (1 = continue, 0 = a
    /// new episode starts at this step: the state is zeroed before it). Returns the
    /// per-step outputs `[T, B, H]` and the last state.
    pub fn forward(&self, x: &Tensor, h0: &Tensor, not_done: &Tensor) -> (Tensor, Tensor) {
        let t = x.size()[0];
        let mut h = h0.shallow_clone();
        let mut outs = Vec::with_capacity(t as usize);
        for i in 0..t {
            let m = not_done.get(i).to_kind(Kind::Float).view([1, -1, 1]);
            let (out, state) = self
                .gru
                .seq_init(&x.get(i).unsqueeze(1), &nn::GRUState(&h * m));
            h = state.0;
            outs.push(out.squeeze_dim(1));
        }
        (Tensor::stack(&outs, 0), h)
    }

    /// The outputs as a one-entry context per sample (`[N, 1, H]`).
    pub fn context(out: &Tensor) -> Context {
        let q = out.reshape([-1, out.size().last().copied().unwrap_or(1)]);
        let n = q.size()[0];
        Context {
            context: q.unsqueeze(1),
            mask: Tensor::ones([n, 1], (Kind::Bool, q.device())),
            query: q,
        }
    }
}
