//! Observation encoders: visual (RGB-D), audio (binaural spectrogram), previous action,
//! SMT's relative pose encoding, and the VLN instruction.
//!
//! Each encoder maps one kind of observation to a feature vector; how features are
//! combined over time is the memory's job (`crate::memory`).

pub mod action;
pub mod audio;
pub mod instruction;
pub mod pose;
pub mod resize;
pub mod visual;

pub use action::{ActionEmbedding, ActionEmbeddingConfig};
pub use audio::{soundspaces_channels, AudioEncoder, AudioEncoderConfig};
pub use instruction::{
    InstructionConfig, InstructionEncoder, InstructionEncoderKind, InstructionFusion,
    SoftDotAttention, Words,
};
pub use pose::{relative_pose, PoseEncoder, PoseEncoderConfig, RELATIVE_POSE_DIM};
pub use resize::square_resize;
pub use visual::{VisualEncoder, VisualEncoderConfig, VisualEncoderKind};

/// Output size of a valid (unpadded) convolution, or `None` if the input is too small.
pub(crate) fn conv_out(n: i64, kernel: i64, stride: i64) -> Option<i64> {
    if n < kernel {
        None
    } else {
        Some((n - kernel) / stride + 1)
    }
}
