//! Memory over time: a GRU (AV-Nav, the habitat ObjNav baseline), an LSTM (R2R's
//! Seq2Seq) or the scene-memory transformer (SMT, SAVi).
//!
//! Both produce a *context* — a sequence `[B, S, D]` with a validity mask `[B, S]`
//! that the decoder stack cross-attends to — and a *query* `[B, D]` for the current
//! step. For the GRU and the LSTM, S = 1 and context = query = the hidden state.

pub mod recurrent;
pub mod smt;

use serde::{Deserialize, Serialize};

pub use recurrent::RecurrentMemory;
pub use smt::SmtMemory;

/// Which memory, and its sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryConfig {
    pub kind: MemoryKind,
    /// SMT: steps kept in memory (SAVi stage 1: 1, stage 2: 150).
    pub memory_size: i64,
    /// SMT: transformer encoder layers over the memory (paper: 2).
    pub encoder_layers: i64,
    /// GRU or LSTM: layers.
    pub gru_layers: i64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryKind {
    Gru,
    /// R2R's Seq2Seq decoder.
    Lstm,
    Smt,
}

impl MemoryKind {
    /// A GRU or an LSTM: a state carried from step to step (not a window of steps).
    pub fn is_recurrent(self) -> bool {
        matches!(self, MemoryKind::Gru | MemoryKind::Lstm)
    }
}

/// The memory's output for a batch.
#[derive(Debug)]
pub struct Context {
    /// `[B, S, D]`.
    pub context: tch::Tensor,
    /// `[B, S]` bool, `true` = valid.
    pub mask: tch::Tensor,
    /// `[B, D]`: the current step.
    pub query: tch::Tensor,
}
