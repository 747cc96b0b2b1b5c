//! The one interface both transports implement, and its error type.
//!
//! **Blocking, not async.** The code on either end is a CPU loop: the actor steps
//! envs and runs batched inference, the learner runs PPO epochs. Both want "ship
//! this, wait at most this long" calls, not futures. iceoryx2 fits that as it is:
//! its ports are `!Send` and its waits (event listeners) block a thread. The gRPC
//! implementations run on a tokio runtime the caller owns (passed as a
//! [`tokio::runtime::Handle`]) and talk to the caller's thread through channels, so
//! a blocking call never runs on a runtime worker. The learner's receiving side is
//! not a trait: every transport feeds the same [`crate::ingest::Ingest`], which
//! checks each segment and queues it for the learner's [`crate::SegmentReceiver`].
//!
//! Call these methods from a plain thread, never from inside an async task (they
//! block).

use std::time::Duration;

use descrl_proto::v1::{Ack, Segment};

use crate::weights::{WeightError, Weights};

/// What went wrong moving data. Each message says what, where and what to do.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("gRPC: {0}")]
    Grpc(#[from] tonic::Status),
    #[error("cannot connect to {endpoint}: {reason}")]
    Connect { endpoint: String, reason: String },
    #[error("shared memory ({what}): {reason}")]
    Shm { what: String, reason: String },
    #[error(
        "{path} has {free_mib} MiB free, this transport needs at least {need_mib} MiB; \
         enlarge it (e.g. `mount -o remount,size=8G {path}`, or docker `--shm-size=8g`) \
         or lower the segment size / number of actors"
    )]
    ShmSpace {
        path: String,
        free_mib: u64,
        need_mib: u64,
    },
    #[error("message of {bytes} bytes exceeds the limit of {limit} bytes ({what}); raise it on purpose, nothing is cut")]
    TooLarge {
        what: &'static str,
        bytes: usize,
        limit: usize,
    },
    #[error("cannot decode {what}: {reason}")]
    Decode { what: &'static str, reason: String },
    #[error(transparent)]
    Weights(#[from] WeightError),
    #[error("the {0} is closed (the other side went away)")]
    Closed(&'static str),
    #[error("{0}")]
    Security(String),
}

/// An actor's end of segment transport.
pub trait SegmentSender {
    /// Ships one segment. Blocks while the transport's in-flight window is full
    /// (back-pressure from the learner's queue).
    fn send(&mut self, segment: Segment) -> Result<(), TransportError>;

    /// Waits up to `timeout` for the next ack of this actor's segments.
    fn recv_ack(&mut self, timeout: Duration) -> Result<Option<Ack>, TransportError>;

    /// Acks that have already arrived, without waiting.
    fn drain_acks(&mut self) -> Result<Vec<Ack>, TransportError> {
        let mut acks = Vec::new();
        while let Some(a) = self.recv_ack(Duration::ZERO)? {
            acks.push(a);
        }
        Ok(acks)
    }
}

/// The learner's end of weight broadcast.
pub trait WeightPublisher {
    /// Makes `weights` the newest version for every current and later subscriber.
    fn publish(&mut self, weights: &Weights) -> Result<(), TransportError>;
}

/// An actor's end of weight broadcast.
pub trait WeightSubscriber {
    /// Waits up to `timeout` for a version newer than the last one returned; returns
    /// the newest (older unread versions are skipped).
    fn latest(&mut self, timeout: Duration) -> Result<Option<Weights>, TransportError>;
}
