//! gRPC (tonic) transport, for actors on other hosts.
//!
//! tonic's default message limit is 4 MiB for decoding; a segment of 64 envs × 150
//! steps of 128 px RGB-D is far bigger. [`GrpcLimits`] raises the limits on both ends
//! on purpose, and a message over them is refused with an error that says so, never
//! cut. Weights travel chunked (`weight_chunk_bytes`), so their size is not bounded
//! by the message limit.

mod client;
mod server;

pub use client::{connect, GrpcSegmentSender, GrpcWeightSubscriber};
pub use server::{
    serve, spawn, LearnerService, WeightBroadcast, SMALL_REQUEST_BYTES, UNARY_TIMEOUT,
};

use descrl_security::{ClientAuth, Security, SecurityError};

/// What a client of the learner shows: TLS and the run's token ([`Security`]), and,
/// once registered, the actor's session (actor id and the key `Register` gave),
/// which `PushSegments` and `WatchWeights` need.
#[derive(Debug, Clone, Default)]
pub struct Credentials {
    pub security: Security,
    pub session: Option<(u64, String)>,
}

impl Credentials {
    pub fn new(security: Security) -> Self {
        Credentials {
            security,
            session: None,
        }
    }

    /// The same, speaking for the registration `reg` answered.
    pub fn for_actor(&self, reg: &descrl_proto::v1::RegisterResponse) -> Self {
        Credentials {
            security: self.security.clone(),
            session: Some((reg.actor_id, reg.session_key.clone())),
        }
    }

    /// The interceptor that puts these on every call.
    pub fn client_auth(&self) -> Result<ClientAuth, SecurityError> {
        let auth = self.security.client_auth();
        match &self.session {
            Some((id, key)) => auth.with_session(*id, key),
            None => Ok(auth),
        }
    }
}

/// Sizes that matter for big messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrpcLimits {
    /// Largest encoded message either side sends or accepts.
    pub max_message_bytes: usize,
    /// Bytes per `WeightChunk`.
    pub weight_chunk_bytes: usize,
    /// HTTP/2 stream and connection flow-control windows.
    pub window_bytes: u32,
    /// HTTP/2 frame size (16 KiB .. 16 MiB - 1).
    pub max_frame_bytes: u32,
    /// Concurrent HTTP/2 streams one connection may open (the server's side).
    pub max_concurrent_streams: u32,
    /// HTTP/2 keep-alive ping interval and the wait for its answer: a peer that
    /// stops answering is dropped and its streams end.
    pub keepalive: std::time::Duration,
    /// Largest request body of the small methods (`Register`, `Health`,
    /// `WatchWeights`; the server's side).
    pub small_request_bytes: usize,
    /// Longest a `Register` or `Health` call may take to arrive (the server's side).
    pub unary_timeout: std::time::Duration,
}

impl Default for GrpcLimits {
    fn default() -> Self {
        GrpcLimits {
            max_message_bytes: 256 << 20,
            weight_chunk_bytes: 1 << 20,
            window_bytes: 16 << 20,
            max_frame_bytes: (1 << 24) - 1,
            max_concurrent_streams: 16,
            keepalive: std::time::Duration::from_secs(20),
            small_request_bytes: SMALL_REQUEST_BYTES,
            unary_timeout: UNARY_TIMEOUT,
        }
    }
}
