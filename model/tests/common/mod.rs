//! Shared set-up for the integration tests: a policy on real simulator observations.

#![allow(dead_code)]

use descrl_model::fixtures::sim_batch;
use descrl_model::memory::MemoryKind;
use descrl_model::obs::ObsTensors;
use descrl_model::{Policy, PolicyConfig, PolicyInput, PolicyOutput};
use descrl_sim::obs::ObsSpec;
use descrl_sim::task::TaskKind;
use tch::{nn, Device, Kind, Tensor};

pub struct Batch {
    pub spec: ObsSpec,
    /// `[B, M, ...]` windows (SMT) or `[T=M, B, ...]` sequences (GRU).
    pub obs: ObsTensors,
    pub mask: Tensor,
    pub not_done: Tensor,
}

/// `b` SAVNav sim observations, as windows of `m` identical steps.
pub fn batch(b: usize, m: i64, resolution: usize) -> Batch {
    batch_of(TaskKind::SavNav, b, m, resolution)
}

/// [`batch`] of another task's observations.
pub fn batch_of(task: TaskKind, b: usize, m: i64, resolution: usize) -> Batch {
    let (spec, obs) = sim_batch(task, b, 3, resolution, 7).expect("sim batch");
    let b = b as i64;
    let mask = Tensor::ones([b, m], (Kind::Bool, Device::Cpu));
    // The first step of each window is padding for odd samples: masks must work.
    let pad = Tensor::arange(b, (Kind::Int64, Device::Cpu))
        .remainder(2)
        .eq(1);
    if m > 1 {
        mask.select(1, 0).copy_(&pad.logical_not());
    }
    Batch {
        spec,
        obs: obs.tile_window(m),
        mask,
        not_done: Tensor::ones([m, b], (Kind::Float, Device::Cpu)),
    }
}

pub fn run(policy: &Policy, batch: &Batch, train: bool) -> PolicyOutput {
    match policy.config.memory.kind {
        MemoryKind::Smt => policy.forward(
            &PolicyInput::Window {
                obs: &batch.obs,
                mask: &batch.mask,
            },
            train,
        ),
        MemoryKind::Gru | MemoryKind::Lstm => {
            // Sequences are time-major: swap the window's [B, M] to [M, B].
            let mut seq = ObsTensors::default();
            for (k, t) in &batch.obs.fields {
                seq.insert(k, t.transpose(0, 1).contiguous());
            }
            let b = batch.mask.size()[0];
            let h0 = policy
                .initial_state(b, Device::Cpu)
                .expect("recurrent state");
            policy.forward(
                &PolicyInput::Sequence {
                    obs: &seq,
                    h0: &h0,
                    not_done: &batch.not_done,
                },
                train,
            )
        }
    }
    .expect("forward")
}

pub fn build(config: &PolicyConfig, spec: &ObsSpec) -> (nn::VarStore, Policy) {
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = Policy::new(&vs.root(), config, spec).expect("policy builds");
    policy.apply_freezing(&vs);
    (vs, policy)
}

/// Target words `[N, L]`: a fixed pattern ending in EOS.
pub fn words(n: i64, l: i64, vocab: i64) -> Tensor {
    let w = (Tensor::arange(n * l, (Kind::Int64, Device::Cpu))
        .view([n, l])
        .remainder(vocab - 4))
        + 4;
    let _ = w.select(1, l - 1).fill_(descrl_model::vocab::EOS);
    w
}
