//! The bodies of the fuzz targets in `fuzz/` (cargo fuzz, libFuzzer), one function per
//! target, and the seed inputs they start from ([`seeds`]). Each body takes what a peer
//! could send and runs the code that reads it, exactly as the services do; it panics
//! only when that code breaks a promise: a panic inside it, a refusal without a reason,
//! or an input that is accepted and then cannot be used.
//!
//! | target | input | what reads it |
//! |---|---|---|
//! | `segment` | spec selector byte + protobuf bytes | `Segment` decode, `validate_segment` against a shipped config's spec, then the learner's `Batch` |
//! | `segment_edits` | structured edits of a real segment | the same, from inputs that mostly pass decoding |
//! | `tensor` | protobuf bytes | `Tensor` decode and every typed read of it |
//! | `weight_chunks` | structured chunk streams | the weight-chunk `Assembler` |
//! | `label_request` | protobuf bytes | `LabelRequest` decode, the teacher's window check, the ADGenerator's packing |
//! | `vlm_response` | bytes of an HTTP body | the VLM client's body parser and its text/logprob → label mapping |
//! | `config` | TOML text, then override lines | `RunConfig::from_toml_with` and `validate` |
//! | `label_response` | protobuf bytes | `LabelResponse` decode and the actor's `read_label` |
//! | `simulator` | selector byte + protobuf bytes | the `Simulator` server's Step/Reset/LookAhead on requests; the actor's `RemoteEnv` readers on Step/LookAhead/Spec answers |
//! | `shm_sample` | selector byte + 8-byte user header + payload | a shared-memory sample as the learner's segment ingest (decode, the header's actor against the segment's, the checked queue) or the teacher's label server reads it |
//!
//! `tests/regressions.rs` runs every target on its seeds and on every kept input in
//! `fuzz/regressions/<target>/` (crashes found and fixed), in `scripts/test`.

use arbitrary::{Arbitrary, Unstructured};

mod chunks;
mod config;
mod label;
pub mod seeds;
mod segment;
mod shm;
mod simulator;
mod tensor;
mod vlm;
mod window;

pub use chunks::{weight_chunks, ChunkEdit, ChunkStream};
pub use config::config;
pub use label::label_response;
pub use segment::{receivers, segment, segment_edits, Edit, Receiver, SegmentEdits};
pub use shm::shm_sample;
pub use simulator::{sim_table, simulator, SIM_ENVS};
pub use tensor::tensor;
pub use vlm::vlm_response;
pub use window::{adgen_window_spec, label_request};

/// Every target, by the name its `fuzz/fuzz_targets/<name>.rs` and corpus folder have.
pub const TARGETS: &[&str] = &[
    "segment",
    "segment_edits",
    "tensor",
    "weight_chunks",
    "label_request",
    "vlm_response",
    "config",
    "simulator",
    "label_response",
    "shm_sample",
];

/// Runs target `name` on one input, as libFuzzer would hand it over (structured
/// targets read their input through `arbitrary`, as `fuzz_target!` does).
pub fn run(name: &str, data: &[u8]) {
    match name {
        "segment" => segment(data),
        "segment_edits" => {
            if let Ok(input) = SegmentEdits::arbitrary_take_rest(Unstructured::new(data)) {
                segment_edits(input)
            }
        }
        "tensor" => tensor(data),
        "weight_chunks" => {
            if let Ok(input) = ChunkStream::arbitrary_take_rest(Unstructured::new(data)) {
                weight_chunks(input)
            }
        }
        "label_request" => label_request(data),
        "vlm_response" => vlm_response(data),
        "config" => config(data),
        "simulator" => simulator(data),
        "label_response" => label_response(data),
        "shm_sample" => shm_sample(data),
        other => panic!("no fuzz target {other}; the targets are {TARGETS:?}"),
    }
}
