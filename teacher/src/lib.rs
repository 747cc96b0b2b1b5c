//! The DescRL teacher (docs/ARCHITECTURE.md §1, §3): labels observation windows with action
//! descriptions for the ADPredictor's auxiliary loss (paper §3.3, `L_RL + λ·L_CE`).
//!
//! - [`generator`]: the ADGenerator's phase-1 training on the simulator's speaker
//!   dataset (paper §3.1), with held-out CE, token accuracy and BLEU-4;
//! - [`vlm`]: the VLM backend — any OpenAI-compatible chat-completions endpoint as the
//!   ADGenerator (paper §3.4), with hard targets from its text and soft targets from its
//!   token log-probabilities.
//!
//! - [`service`]: `descrl-teacher serve`, the `Teacher` gRPC service — checked
//!   windows, batched across clients onto the backend (the ADGenerator or the VLM),
//!   cached by content; also over iceoryx2 for actors on its host.
//! - [`pretrain_data`]: `descrl-teacher build-dataset`, the step-1 (PT) dataset of
//!   oracle episodes labelled by the ADGenerator.

pub mod generator;
pub mod pretrain_data;
pub mod service;
pub mod vlm;
