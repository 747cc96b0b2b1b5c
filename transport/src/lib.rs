//! What two DescRL services share: tensors on the wire, segment validation, and the
//! transports that move segments and weights between actors and the learner
//! (DESIGN §1, §5).
//!
//! - [`tensor`]: `descrl-sim` buffers and plain slices to and from wire [`Tensor`]s.
//! - [`spec`], [`validate`]: what a segment must look like, and the check every
//!   received segment goes through (typed errors that name the field).
//! - [`ingest`], [`registry`]: the learner's door: one checked, bounded queue fed by
//!   every transport; actor ids, protocol version, policy-version checks.
//! - [`interface`]: the traits both transports implement ([`SegmentSender`],
//!   [`WeightPublisher`], [`WeightSubscriber`]); blocking by design, see there.
//! - [`grpc`]: tonic client and server, for actors on other hosts.
//! - [`shm`]: iceoryx2 publish-subscribe with event wake-ups, for actors on the
//!   learner's host.
//! - [`weights`]: chunking and checked reassembly of weight blobs.
//! - [`fixture`]: well-formed example segments (tests, benchmark).
//!
//! Not here: what the learner does with segments (PPO), how an actor fills them.
//!
//! [`Tensor`]: descrl_proto::v1::Tensor

pub mod fixture;
pub mod grpc;
pub mod ingest;
pub mod interface;
pub mod registry;
pub mod shm;
pub mod spec;
pub mod tensor;
pub mod validate;
pub mod weights;

pub use ingest::{Ingest, Received, Rejection, SegmentGate, SegmentReceiver, Via};
pub use interface::{SegmentSender, TransportError, WeightPublisher, WeightSubscriber};
pub use registry::{Registry, RunInfo};
pub use spec::{LabelSpec, SegmentSpec};
pub use validate::{validate_segment, ValidationError};
pub use weights::Weights;

/// Logs of a DescRL service: `tracing` to stderr, filtered by `RUST_LOG` (default
/// `info`).
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}
