//! The actor's gRPC ends: a connected `LearnerClient`, the streaming
//! [`GrpcSegmentSender`] and the chunk-assembling [`GrpcWeightSubscriber`].
//!
//! Each runs its stream in a task on the caller's tokio runtime and meets the
//! caller's (blocking) thread through channels; see [`crate::interface`].

use std::time::Duration;

use descrl_proto::v1::learner_client::LearnerClient;
use descrl_proto::v1::{Ack, Segment, WatchRequest};
use descrl_security::AuthChannel;
use prost::Message;
use tokio::runtime::Handle;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;

use super::{Credentials, GrpcLimits};
use crate::interface::{SegmentSender, TransportError, WeightSubscriber};
use crate::weights::{Assembler, Weights};

/// Connects to a learner at `endpoint` (`http://10.0.0.2:50051`, or `https://` for
/// TLS) with the limits raised as `limits` says; every call carries what `creds`
/// holds (the run's token, the actor's session).
pub async fn connect(
    endpoint: &str,
    limits: GrpcLimits,
    creds: &Credentials,
) -> Result<LearnerClient<AuthChannel>, TransportError> {
    let err = |reason: String| TransportError::Connect {
        endpoint: endpoint.to_string(),
        reason,
    };
    let auth = creds.client_auth().map_err(|e| err(e.to_string()))?;
    let channel = creds
        .security
        .endpoint(endpoint)
        .map_err(|e| err(e.to_string()))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        // A link that went dead is noticed in ~10 s (the stream fails, the actor
        // reconnects and registers again), not after TCP's minutes of retries.
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(5))
        .keep_alive_while_idle(true)
        .initial_stream_window_size(limits.window_bytes)
        .initial_connection_window_size(limits.window_bytes)
        .connect()
        .await
        .map_err(|e| err(format!("{e} ({e:?})")))?;
    Ok(LearnerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(limits.max_message_bytes)
        .max_encoding_message_size(limits.max_message_bytes))
}

/// Pushes segments over one long `PushSegments` stream.
pub struct GrpcSegmentSender {
    segments: mpsc::Sender<Segment>,
    acks: flume::Receiver<Result<Ack, tonic::Status>>,
    max_message_bytes: usize,
}

impl GrpcSegmentSender {
    /// Opens the stream. `window` segments may be in flight before `send` blocks.
    /// Call from a plain thread: this blocks on `runtime` to connect.
    pub fn connect(
        runtime: &Handle,
        endpoint: &str,
        limits: GrpcLimits,
        creds: &Credentials,
        window: usize,
    ) -> Result<Self, TransportError> {
        let mut client = runtime.block_on(connect(endpoint, limits, creds))?;
        let (seg_tx, seg_rx) = mpsc::channel::<Segment>(window.max(1));
        let (ack_tx, ack_rx) = flume::unbounded();
        runtime.spawn(async move {
            let mut acks = match client.push_segments(ReceiverStream::new(seg_rx)).await {
                Ok(r) => r.into_inner(),
                Err(status) => {
                    let _ = ack_tx.send(Err(status));
                    return;
                }
            };
            while let Some(item) = acks.next().await {
                let failed = item.is_err();
                if ack_tx.send(item).is_err() || failed {
                    return;
                }
            }
        });
        Ok(GrpcSegmentSender {
            segments: seg_tx,
            acks: ack_rx,
            max_message_bytes: limits.max_message_bytes,
        })
    }
}

impl SegmentSender for GrpcSegmentSender {
    fn send(&mut self, segment: Segment) -> Result<(), TransportError> {
        // Refuse here with a clear message rather than let the server cut the stream.
        let len = segment.encoded_len();
        if len > self.max_message_bytes {
            return Err(TransportError::TooLarge {
                what: "gRPC segment (GrpcLimits::max_message_bytes)",
                bytes: len,
                limit: self.max_message_bytes,
            });
        }
        self.segments
            .blocking_send(segment)
            .map_err(|_| match self.acks.try_recv() {
                Ok(Err(status)) => TransportError::Grpc(status),
                _ => TransportError::Closed("PushSegments stream"),
            })
    }

    fn recv_ack(&mut self, timeout: Duration) -> Result<Option<Ack>, TransportError> {
        let item = if timeout.is_zero() {
            match self.acks.try_recv() {
                Ok(item) => item,
                Err(flume::TryRecvError::Empty) => return Ok(None),
                Err(flume::TryRecvError::Disconnected) => {
                    return Err(TransportError::Closed("PushSegments stream"))
                }
            }
        } else {
            match self.acks.recv_timeout(timeout) {
                Ok(item) => item,
                Err(flume::RecvTimeoutError::Timeout) => return Ok(None),
                Err(flume::RecvTimeoutError::Disconnected) => {
                    return Err(TransportError::Closed("PushSegments stream"))
                }
            }
        };
        item.map(Some).map_err(TransportError::Grpc)
    }
}

/// Follows `WatchWeights`, keeping only the newest complete version.
pub struct GrpcWeightSubscriber {
    versions: flume::Receiver<Result<Weights, TransportError>>,
}

impl GrpcWeightSubscriber {
    /// Opens the stream for versions above `have_version`. Call from a plain thread.
    pub fn connect(
        runtime: &Handle,
        endpoint: &str,
        limits: GrpcLimits,
        creds: &Credentials,
        actor_id: u64,
        have_version: u64,
    ) -> Result<Self, TransportError> {
        // A weight chunk is not a segment: its stream takes chunk-sized messages only.
        let mut client = runtime
            .block_on(connect(endpoint, limits, creds))?
            .max_decoding_message_size(limits.weight_chunk_bytes + (64 << 10));
        let (tx, rx) = flume::unbounded();
        runtime.spawn(async move {
            let req = WatchRequest {
                actor_id,
                have_version,
            };
            let mut chunks = match client.watch_weights(req).await {
                Ok(r) => r.into_inner(),
                Err(status) => {
                    let _ = tx.send(Err(status.into()));
                    return;
                }
            };
            let mut assembler = Assembler::new();
            while let Some(item) = chunks.next().await {
                let out = match item {
                    Ok(chunk) => assembler.push(chunk).map_err(TransportError::from),
                    Err(status) => Err(status.into()),
                };
                match out {
                    Ok(None) => {}
                    Ok(Some(w)) => {
                        if tx.send(Ok(w)).is_err() {
                            return;
                        }
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                }
            }
        });
        Ok(GrpcWeightSubscriber { versions: rx })
    }
}

impl WeightSubscriber for GrpcWeightSubscriber {
    fn latest(&mut self, timeout: Duration) -> Result<Option<Weights>, TransportError> {
        let first = match self.versions.recv_timeout(timeout) {
            Ok(item) => item?,
            Err(flume::RecvTimeoutError::Timeout) => return Ok(None),
            Err(flume::RecvTimeoutError::Disconnected) => {
                return Err(TransportError::Closed("WatchWeights stream"))
            }
        };
        // Skip to the newest version already here.
        let mut newest = first;
        while let Ok(item) = self.versions.try_recv() {
            newest = item?;
        }
        Ok(Some(newest))
    }
}
