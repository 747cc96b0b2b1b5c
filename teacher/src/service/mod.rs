//! `descrl-teacher serve`: the `Teacher` gRPC service (docs/ARCHITECTURE.md §1), and the same
//! `Label` exchange over iceoryx2 for actors on its host ([`shm`]). Windows from any
//! number of actors are checked ([`window`]), batched onto one backend ([`batcher`]:
//! max batch, max delay, bounded queue, a cache keyed by window content) and answered
//! with the backend's description and, when asked, its top-k soft targets.
//!
//! Backends: [`adgen::AdgenBackend`], the phase-1 ADGenerator, and
//! [`vlm_backend::VlmBackend`], any OpenAI-compatible chat-completions endpoint.

pub mod adgen;
pub mod batcher;
pub mod bench;
pub mod fifo;
pub mod grpc;
pub mod shm;
pub mod vlm_backend;
pub mod window;
