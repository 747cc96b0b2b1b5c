//! What two DescRL services share: tensors on the wire, segment validation, and the
//! transports that move segments and weights between actors and the learner
//! (docs/ARCHITECTURE.md §1, §5).
//!
//! - [`tensor`], [`spec`] (from `descrl-proto`, re-exported): `descrl-sim` buffers and
//!   plain slices to and from wire [`Tensor`]s, and what a segment must look like.
//! - [`validate`]: the check every received segment goes through against its spec
//!   (typed errors that name the field).
//! - [`ingest`], [`registry`]: the learner's door: one checked, bounded queue fed by
//!   every transport; actor ids, protocol version, policy-version checks.
//! - [`interface`]: the traits both transports implement ([`SegmentSender`],
//!   [`WeightPublisher`], [`WeightSubscriber`]); blocking by design, see there.
//! - [`grpc`]: tonic client and server, for actors on other hosts.
//! - [`shm`]: iceoryx2 publish-subscribe with event wake-ups, for actors on the
//!   learner's host.
//! - [`weights`]: chunking and checked reassembly of weight blobs.
//! - [`journal`]: an append-only JSON-lines record of what happened to each segment
//!   and label request, which outlives a killed process (the chaos soak's ledger).
//! - [`fixture`]: well-formed example segments (tests, benchmark).
//!
//! Not here: what the learner does with segments (PPO), how an actor fills them.
//!
//! [`Tensor`]: descrl_proto::v1::Tensor

pub mod fixture;
pub mod grpc;
pub mod ingest;
pub mod interface;
pub mod journal;
pub mod label;
pub mod registry;
pub mod shm;
pub use descrl_proto::spec;
pub use descrl_proto::tensor;
pub mod validate;
pub mod weights;

pub use ingest::{Ingest, Received, Rejection, SegmentGate, SegmentReceiver, Via};
pub use interface::{SegmentSender, TransportError, WeightPublisher, WeightSubscriber};
pub use registry::{Registry, RegistryLimits, RunInfo};
pub use spec::{LabelSpec, SegmentSpec};
pub use validate::{validate_segment, ValidationError};
pub use weights::Weights;

/// Logs of a DescRL service: `tracing` to stderr, filtered by `RUST_LOG` (default
/// `info`), in colour only when stderr is a terminal and `NO_COLOR` is unset (a log
/// file gets plain text).
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_ansi(log_colour(
            std::io::IsTerminal::is_terminal(&std::io::stderr()),
            std::env::var_os("NO_COLOR").as_deref(),
        ))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Whether logs are coloured: on a terminal, unless `NO_COLOR` is set to anything
/// but the empty string (<https://no-color.org>).
fn log_colour(terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    terminal && no_color.is_none_or(|v| v.is_empty())
}

#[cfg(test)]
mod log_tests {
    use super::log_colour;
    use std::ffi::OsStr;

    #[test]
    fn colour_only_on_a_terminal_without_no_color() {
        assert!(log_colour(true, None));
        assert!(log_colour(true, Some(OsStr::new(""))));
        assert!(!log_colour(true, Some(OsStr::new("1"))));
        assert!(!log_colour(false, None), "a log file gets no escapes");
    }
}
