//! The decoder stack shared by the policy and the ADPredictor (paper §3.2, Fig. 2).
//!
//! `N_SD` shared transformer decoder layers are used by both tasks; the task
//! embeddings `E^T_RL` and `E^T_AD` are added to their inputs (like positional
//! encodings) so the shared layers know which task they serve — switchable (TE on/off,
//! Table 6). Then each task has its own unshared layers. Both cross-attend to the
//! memory's context. Paper (ObjNav/SAVNav): N_SD = 2, one unshared layer each.

use serde::{Deserialize, Serialize};
use tch::{nn, Kind, Tensor};

use crate::nn::{AttentionConfig, DecoderCache, DecoderLayer};
use crate::{ModelError, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderStackConfig {
    /// N_SD: decoder layers shared by the policy and the ADPredictor.
    pub shared_layers: i64,
    /// Unshared layers of the policy (0 with no shared layers = the memory's query
    /// goes straight to the actor and critic, as in AV-Nav).
    pub policy_layers: i64,
    /// Unshared layers of the ADPredictor.
    pub ad_layers: i64,
    /// Add the task embeddings E^T_RL / E^T_AD (TE).
    pub task_embedding: bool,
}

impl DecoderStackConfig {
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("decoder.shared_layers", self.shared_layers),
            ("decoder.policy_layers", self.policy_layers),
            ("decoder.ad_layers", self.ad_layers),
        ] {
            if !(0..=12).contains(&v) {
                return Err(ModelError::config(name, v, "must be in 0..=12"));
            }
        }
        Ok(())
    }
}

/// Which task a pass through the stack serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    /// The policy (E^T_RL).
    Rl,
    /// The ADPredictor (E^T_AD).
    Ad,
}

#[derive(Debug)]
pub struct DecoderStack {
    shared: Vec<DecoderLayer>,
    policy: Vec<DecoderLayer>,
    ad: Vec<DecoderLayer>,
    te_rl: Option<Tensor>,
    te_ad: Option<Tensor>,
}

impl DecoderStack {
    pub fn new(p: nn::Path, c: &DecoderStackConfig, attn: &AttentionConfig) -> Self {
        let layers = |name: &str, n: i64| {
            (0..n)
                .map(|i| DecoderLayer::new(&p / format!("{name}{i}"), attn))
                .collect()
        };
        let te = |name: &str| {
            (c.task_embedding && c.shared_layers > 0).then(|| {
                p.var(
                    name,
                    &[attn.d_model],
                    nn::Init::Randn {
                        mean: 0.0,
                        stdev: 0.02,
                    },
                )
            })
        };
        DecoderStack {
            shared: layers("shared", c.shared_layers),
            policy: layers("policy", c.policy_layers),
            ad: layers("ad", c.ad_layers),
            te_rl: te("task_embedding_rl"),
            te_ad: te("task_embedding_ad"),
        }
    }

    /// The task's embedding and its layers: the shared ones, then its own.
    fn pass(&self, task: Task) -> (Option<&Tensor>, impl Iterator<Item = &DecoderLayer>) {
        let (te, own) = match task {
            Task::Rl => (&self.te_rl, &self.policy),
            Task::Ad => (&self.te_ad, &self.ad),
        };
        (te.as_ref(), self.shared.iter().chain(own.iter()))
    }

    /// FLOPs of `task`'s pass of `len` positions over a memory of `memory` entries
    /// (one sample).
    pub fn flops(&self, task: Task, len: i64, memory: i64) -> f64 {
        self.pass(task).1.map(|l| l.flops(len, memory)).sum()
    }

    /// `x [B, L, D]` through the shared layers (with the task's embedding) and then the
    /// task's own layers. The ADPredictor's pass is causal over L.
    pub fn forward(
        &self,
        task: Task,
        x: &Tensor,
        context: &Tensor,
        mask: &Tensor,
        train: bool,
    ) -> Tensor {
        let (te, layers) = self.pass(task);
        let mut h = with_task_embedding(x, te);
        for l in layers {
            h = l.forward(&h, context, Some(mask), task == Task::Ad, train);
        }
        h
    }

    /// Caches for decoding `task`'s pass word by word against `context [B, S, D]`
    /// (`mask [B, S]`): each layer's cross-attention keys and values, computed once.
    pub fn start_cache(&self, task: Task, context: &Tensor, mask: &Tensor) -> StackCache {
        let (_, layers) = self.pass(task);
        StackCache {
            task,
            layers: layers.map(|l| l.start_cache(context, Some(mask))).collect(),
        }
    }

    /// The next position `x [B, 1, D]` of the cached pass: equals the last position of
    /// [`Self::forward`] over the whole prefix (causal, inference).
    pub fn step(&self, x: &Tensor, cache: &mut StackCache) -> Tensor {
        let (te, layers) = self.pass(cache.task);
        let mut h = with_task_embedding(x, te);
        for (l, c) in layers.zip(cache.layers.iter_mut()) {
            h = l.step(&h, c);
        }
        h
    }
}

fn with_task_embedding(x: &Tensor, te: Option<&Tensor>) -> Tensor {
    match te {
        Some(e) => x + e.to_kind(Kind::Float),
        None => x.shallow_clone(),
    }
}

/// What [`DecoderStack::step`] keeps between words: one [`DecoderCache`] per layer.
#[derive(Debug)]
pub struct StackCache {
    task: Task,
    layers: Vec<DecoderCache>,
}

impl StackCache {
    /// Keeps the batch rows `rows`, in that order (finished sentences leave).
    pub fn keep(&mut self, rows: &Tensor) {
        for c in &mut self.layers {
            c.keep(rows);
        }
    }
}
