//! The DescRL teacher (DESIGN §1, §3): labels observation windows with action
//! descriptions for the ADPredictor's auxiliary loss (paper §3.3, `L_RL + λ·L_CE`).
//!
//! - [`vlm`]: the VLM backend — any OpenAI-compatible chat-completions endpoint as the
//!   ADGenerator (paper §3.4), with hard targets from its text and soft targets from its
//!   token log-probabilities.
//!
//! Not here (yet): the ADGenerator backend and the `Teacher` gRPC service.

pub mod vlm;
