//! Targets `segment` and `segment_edits`: what the learner does with a segment from
//! a peer (decode, validate against the run's spec, build the PPO batch).

use std::sync::OnceLock;

use arbitrary::Arbitrary;
use bytes::Bytes;
use descrl_proto::v1::{Segment, Tensor as PbTensor};
use descrl_rl::ppo::{Batch, GaeParams};
use descrl_transport::validate::{payload_bytes, validate_segment};
use descrl_transport::SegmentSpec;
use prost::Message;

use crate::seeds;

/// What a learner of one shipped config checks segments against, and its GAE values.
pub struct Receiver {
    pub name: &'static str,
    pub spec: SegmentSpec,
    pub gae: GaeParams,
}

/// The receivers of [`seeds::CONFIGS`], built once (each builds its network to learn
/// the recurrent state's shape).
pub fn receivers() -> &'static [Receiver] {
    static RECEIVERS: OnceLock<Vec<Receiver>> = OnceLock::new();
    RECEIVERS.get_or_init(|| {
        // One thread: libtorch's pool would spin between the small ops of each input.
        tch::set_num_threads(1);
        seeds::CONFIGS
            .iter()
            .map(|c| {
                let (config, agent) = seeds::load(c).expect("a shipped config builds");
                Receiver {
                    name: c.name,
                    spec: descrl_rl::segment_spec(&config, &agent),
                    gae: GaeParams::from_config(&config.ppo),
                }
            })
            .collect()
    })
}

/// The first byte picks the receiver; the rest is a `Segment` on the wire.
pub fn segment(data: &[u8]) {
    let Some((&pick, wire)) = data.split_first() else {
        return;
    };
    let receivers = receivers();
    let receiver = &receivers[pick as usize % receivers.len()];
    if let Ok(seg) = Segment::decode(Bytes::copy_from_slice(wire)) {
        check_segment(&seg, receiver);
    }
}

/// A segment the learner accepts must become a batch; one it refuses must say why.
pub(crate) fn check_segment(seg: &Segment, receiver: &Receiver) {
    let _ = payload_bytes(seg);
    match validate_segment(seg, &receiver.spec) {
        Ok(()) => {
            let batch = Batch::from_segments(
                std::slice::from_ref(seg),
                receiver.gae,
                tch::Device::Cpu,
                receiver.spec.labels.is_some(),
            );
            if let Err(e) = batch {
                panic!(
                    "{}: a segment that passed validation could not be batched: {e}",
                    receiver.name
                );
            }
        }
        Err(e) => assert!(!e.to_string().is_empty() && !e.kind().is_empty()),
    }
}

/// One change to a real segment.
#[derive(Debug, Arbitrary)]
pub enum Edit {
    Steps(u32),
    NumEnvs(u32),
    /// Tensor `which` (of every tensor the segment holds, in a fixed order) ...
    Shape {
        which: u8,
        dim: u8,
        value: u64,
    },
    PushDim {
        which: u8,
        value: u64,
    },
    PopDim {
        which: u8,
    },
    Dtype {
        which: u8,
        dtype: i32,
    },
    Truncate {
        which: u8,
        len: u16,
    },
    Extend {
        which: u8,
        by: u16,
        fill: u8,
    },
    Drop {
        which: u8,
    },
    /// ... its bytes at `at` (modulo their length) overwritten with `bytes`.
    Poke {
        which: u8,
        at: u32,
        bytes: [u8; 8],
    },
    /// A NaN, an infinity or a huge value as f32 at `at`.
    PokeF32 {
        which: u8,
        at: u32,
        value: f32,
    },
    /// Observation field `which` renamed.
    Rename {
        which: u8,
        name: String,
    },
    /// Observation field `which` appears twice.
    Duplicate {
        which: u8,
    },
    DropLabels,
    /// The per-episode records the actor adds (done episodes' metrics).
    EpisodeAt {
        which: u8,
        env: u32,
        step: u32,
    },
    PolicyVersion(u64),
}

/// A real segment of one shipped config, then edits.
#[derive(Debug, Arbitrary)]
pub struct SegmentEdits {
    pub receiver: u8,
    pub edits: Vec<Edit>,
}

fn tensors_mut(seg: &mut Segment) -> Vec<&mut Option<PbTensor>> {
    let mut out: Vec<&mut Option<PbTensor>> = Vec::new();
    for named in seg
        .observations
        .iter_mut()
        .chain(seg.embeddings.iter_mut())
        .chain(seg.initial_state.iter_mut())
    {
        out.push(&mut named.tensor);
    }
    out.extend([
        &mut seg.actions,
        &mut seg.log_probs,
        &mut seg.values,
        &mut seg.rewards,
        &mut seg.terminated,
        &mut seg.truncated,
        &mut seg.bootstrap_value,
        &mut seg.truncation_values,
    ]);
    if let Some(l) = seg.labels.as_mut() {
        out.extend([
            &mut l.token_ids,
            &mut l.mask,
            &mut l.soft_ids,
            &mut l.soft_probs,
        ]);
    }
    out
}

fn with_tensor(seg: &mut Segment, which: u8, f: impl FnOnce(&mut Option<PbTensor>)) {
    let mut all = tensors_mut(seg);
    let n = all.len();
    f(all.swap_remove(which as usize % n));
}

fn bytes_of(t: &mut PbTensor, f: impl FnOnce(&mut Vec<u8>)) {
    let mut v = t.bytes.to_vec();
    f(&mut v);
    t.bytes = Bytes::from(v);
}

fn apply(seg: &mut Segment, edit: Edit) {
    match edit {
        Edit::Steps(s) => seg.steps = s,
        Edit::NumEnvs(n) => seg.num_envs = n,
        Edit::Shape { which, dim, value } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut().filter(|t| !t.shape.is_empty()) {
                let n = t.shape.len();
                t.shape[dim as usize % n] = value;
            }
        }),
        Edit::PushDim { which, value } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut() {
                t.shape.push(value);
            }
        }),
        Edit::PopDim { which } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut() {
                t.shape.pop();
            }
        }),
        Edit::Dtype { which, dtype } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut() {
                t.dtype = dtype;
            }
        }),
        Edit::Truncate { which, len } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut() {
                bytes_of(t, |b| b.truncate(len as usize));
            }
        }),
        Edit::Extend { which, by, fill } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut() {
                bytes_of(t, |b| b.extend(std::iter::repeat_n(fill, by as usize)));
            }
        }),
        Edit::Drop { which } => with_tensor(seg, which, |t| *t = None),
        Edit::Poke { which, at, bytes } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut().filter(|t| !t.bytes.is_empty()) {
                bytes_of(t, |b| {
                    let start = at as usize % b.len();
                    for (dst, src) in b[start..].iter_mut().zip(bytes) {
                        *dst = src;
                    }
                });
            }
        }),
        Edit::PokeF32 { which, at, value } => with_tensor(seg, which, |t| {
            if let Some(t) = t.as_mut().filter(|t| t.bytes.len() >= 4) {
                bytes_of(t, |b| {
                    let start = (at as usize % (b.len() / 4)) * 4;
                    b[start..start + 4].copy_from_slice(&value.to_le_bytes());
                });
            }
        }),
        Edit::Rename { which, name } => {
            if !seg.observations.is_empty() {
                let n = seg.observations.len();
                seg.observations[which as usize % n].name = name;
            }
        }
        Edit::Duplicate { which } => {
            if !seg.observations.is_empty() {
                let n = seg.observations.len();
                let copy = seg.observations[which as usize % n].clone();
                seg.observations.push(copy);
            }
        }
        Edit::DropLabels => seg.labels = None,
        Edit::EpisodeAt { which, env, step } => {
            if !seg.episodes.is_empty() {
                let n = seg.episodes.len();
                let e = &mut seg.episodes[which as usize % n];
                (e.env_index, e.step) = (env, step);
            }
        }
        Edit::PolicyVersion(v) => seg.policy_version = v,
    }
}

pub fn segment_edits(input: SegmentEdits) {
    let receivers = receivers();
    let i = input.receiver as usize % receivers.len();
    let mut seg = seeds::segments()[i].clone();
    for edit in input.edits {
        apply(&mut seg, edit);
    }
    check_segment(&seg, &receivers[i]);
    // And the same segment as it travels: encoded, decoded.
    let back = Segment::decode(Bytes::from(seg.encode_to_vec())).expect("own encoding decodes");
    check_segment(&back, &receivers[i]);
}
