//! `descrl-model`: the networks of DescRL (paper §3) in tch.
//!
//! - [`encoder`]: visual (AV-Nav 3-conv, SAVi ResNet-GN), audio CNN, previous action,
//!   SMT relative pose.
//! - [`memory`]: GRU and the scene-memory transformer.
//! - [`goal_descriptor`]: SAVi's goal category / location with belief averaging.
//! - [`decoder_stack`]: N_SD shared decoder layers with task embeddings, then the
//!   policy's and the ADPredictor's own layers.
//! - [`policy`]: everything together, with actor and critic; [`config`] its presets.
//! - [`ad_predictor`], [`loss`], [`decoding`]: predicting, scoring and generating
//!   action descriptions.
//! - [`ad_generator`]: the phase-1 captioning teacher; [`native_decoder`] its decoder
//!   in plain Rust for fast greedy labelling on the CPU.
//! - [`aux_heads`]: the other auxiliary tasks of Table 5.
//! - [`vocab`], [`checkpoint`]: the word vocabulary and safetensors checkpoints.
//!
//! It reads observation specs from `descrl-sim` and never the other way round. The
//! device is a config value ([`DeviceSpec`]).

pub mod ad_generator;
pub mod ad_predictor;
pub mod aux_heads;
pub mod checkpoint;
pub mod config;
pub mod decoder_stack;
pub mod decoding;
pub mod device;
pub mod encoder;
pub mod error;
pub mod fixtures;
pub mod flops;
pub mod goal_descriptor;
pub mod loss;
pub mod memory;
pub mod native_decoder;
pub mod nn;
pub mod obs;
pub mod policy;
pub mod vocab;

pub use config::PolicyConfig;
pub use device::DeviceSpec;
pub use error::{ModelError, Result};
pub use policy::{Policy, PolicyInput, PolicyOutput};
