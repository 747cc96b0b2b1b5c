//! Recurrent memory: the GRU of AV-Nav (and the habitat ObjNav baseline) or the LSTM
//! of R2R's Seq2Seq agent, its state reset where an episode ended.
//!
//! The state is one tensor `[S, B, H]`: the GRU's `[layers, B, H]`, or for the LSTM
//! its hidden states and then its cell states, `[2·layers, B, H]`, so the actors
//! carry and reset either the same way.

use tch::{nn, nn::RNN, Kind, Tensor};

use super::{Context, MemoryKind};

#[derive(Debug)]
enum Cell {
    Gru(nn::GRU),
    Lstm(nn::LSTM),
}

#[derive(Debug)]
pub struct RecurrentMemory {
    cell: Cell,
    layers: i64,
    hidden: i64,
    input_dim: i64,
}

impl RecurrentMemory {
    /// A GRU or an LSTM (`kind`; the SMT is not recurrent) of `layers` over inputs of
    /// `input_dim`.
    pub fn new(p: nn::Path, kind: MemoryKind, input_dim: i64, hidden: i64, layers: i64) -> Self {
        let cfg = nn::RNNConfig {
            num_layers: layers,
            batch_first: true,
            ..Default::default()
        };
        let cell = match kind {
            MemoryKind::Lstm => Cell::Lstm(nn::lstm(p / "lstm", input_dim, hidden, cfg)),
            _ => Cell::Gru(nn::gru(p / "gru", input_dim, hidden, cfg)),
        };
        RecurrentMemory {
            cell,
            layers,
            hidden,
            input_dim,
        }
    }

    /// FLOPs of one step (one sample): three gates (GRU) or four (LSTM), each a
    /// product with the input and one with the state, per layer.
    pub fn flops(&self) -> f64 {
        let h = self.hidden as f64;
        let gates = match self.cell {
            Cell::Gru(_) => 3.0,
            Cell::Lstm(_) => 4.0,
        };
        (0..self.layers)
            .map(|i| {
                let input = if i == 0 { self.input_dim as f64 } else { h };
                2.0 * gates * (input * h + h * h)
            })
            .sum()
    }

    /// Rows of the state per env: `layers` (GRU) or `2·layers` (LSTM: h, then c).
    pub fn state_rows(&self) -> i64 {
        match self.cell {
            Cell::Gru(_) => self.layers,
            Cell::Lstm(_) => 2 * self.layers,
        }
    }

    /// A zero state `[state_rows, B, hidden]`.
    pub fn zero_state(&self, batch: i64, device: tch::Device) -> Tensor {
        Tensor::zeros(
            [self.state_rows(), batch, self.hidden],
            (Kind::Float, device),
        )
    }

    /// Runs `x [T, B, D]` from `s0 [S, B, H]`; `not_done [T, B]` (1 = continue, 0 = a
    /// new episode starts at this step: the state is zeroed before it). Returns the
    /// per-step outputs `[T, B, H]` and the last state.
    pub fn forward(&self, x: &Tensor, s0: &Tensor, not_done: &Tensor) -> (Tensor, Tensor) {
        let t = x.size()[0];
        let mut s = s0.shallow_clone();
        let mut outs = Vec::with_capacity(t as usize);
        for i in 0..t {
            let m = not_done.get(i).to_kind(Kind::Float).view([1, -1, 1]);
            let input = x.get(i).unsqueeze(1);
            let kept = &s * m;
            let out = match &self.cell {
                Cell::Gru(gru) => {
                    let (out, state) = gru.seq_init(&input, &nn::GRUState(kept));
                    s = state.0;
                    out
                }
                Cell::Lstm(lstm) => {
                    let h = kept.narrow(0, 0, self.layers);
                    let c = kept.narrow(0, self.layers, self.layers);
                    let (out, state) = lstm.seq_init(&input, &nn::LSTMState((h, c)));
                    let (h, c) = state.0;
                    s = Tensor::cat(&[h, c], 0);
                    out
                }
            };
            outs.push(out.squeeze_dim(1));
        }
        (Tensor::stack(&outs, 0), s)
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
