//! The `Learner` gRPC service: `Register` and `Health` answered from the
//! [`Registry`], `PushSegments` fed into the shared [`Ingest`], `WatchWeights`
//! served from a [`WeightBroadcast`] in chunks.
//!
//! What the learner does with the segments is not here; this is the door.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use descrl_proto::v1::learner_server::{Learner, LearnerServer};
use descrl_proto::v1::{
    Ack, HealthRequest, HealthResponse, RegisterRequest, RegisterResponse, Segment, ServingStatus,
    WatchRequest, WeightChunk,
};
use descrl_proto::PROTOCOL_VERSION;
use descrl_security::{session_of, Security};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use super::GrpcLimits;
use crate::ingest::{Ingest, Via};
use crate::interface::{TransportError, WeightPublisher};
use crate::registry::{Registry, SessionRefusal, StreamGuard};
use crate::weights::{to_chunks, Weights};

/// The newest weights, shared by every `WatchWeights` stream. The learner's
/// [`WeightPublisher`] for gRPC actors.
#[derive(Clone)]
pub struct WeightBroadcast {
    tx: Arc<watch::Sender<Option<Arc<Weights>>>>,
}

impl Default for WeightBroadcast {
    fn default() -> Self {
        WeightBroadcast {
            tx: Arc::new(watch::channel(None).0),
        }
    }
}

impl WeightBroadcast {
    pub fn new() -> Self {
        Self::default()
    }

    fn subscribe(&self) -> watch::Receiver<Option<Arc<Weights>>> {
        self.tx.subscribe()
    }
}

impl WeightPublisher for WeightBroadcast {
    fn publish(&mut self, weights: &Weights) -> Result<(), TransportError> {
        // `send_replace` stores the value even with no watcher yet: late subscribers
        // start from it.
        self.tx.send_replace(Some(Arc::new(weights.clone())));
        Ok(())
    }
}

/// The service state. Build one, then [`serve`] it.
#[derive(Clone)]
pub struct LearnerService {
    registry: Arc<Registry>,
    ingest: Ingest,
    weights: WeightBroadcast,
    limits: GrpcLimits,
    started: Instant,
    updates: Arc<AtomicU64>,
}

impl LearnerService {
    pub fn new(
        registry: Arc<Registry>,
        ingest: Ingest,
        weights: WeightBroadcast,
        limits: GrpcLimits,
    ) -> Self {
        LearnerService {
            registry,
            ingest,
            weights,
            limits,
            started: Instant::now(),
            updates: Arc::new(AtomicU64::new(0)),
        }
    }

    /// Counter of PPO updates reported by `Health`; the learner increments it.
    pub fn updates(&self) -> Arc<AtomicU64> {
        self.updates.clone()
    }
}

/// Default largest request body of the learner's small methods (`Register`, `Health`,
/// `WatchWeights`): a peer cannot make the learner read a big message where a small
/// one belongs. `PushSegments` keeps [`GrpcLimits::max_message_bytes`].
pub const SMALL_REQUEST_BYTES: usize = 64 << 10;

/// Default longest a `Register` or `Health` call may take (a peer that sends its request
/// slowly holds a stream no longer than this).
pub const UNARY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Limits the request body of every method but `PushSegments` to `small` bytes
/// before tonic decodes it (tonic's own limit is one per service), and gives the
/// unary methods `timeout` (`DEADLINE_EXCEEDED`; a server-wide timeout would cut the
/// long streams).
#[derive(Clone)]
struct PerMethodLimit<S> {
    inner: S,
    small: usize,
    timeout: std::time::Duration,
}

type HttpRequest = tonic::codegen::http::Request<tonic::body::Body>;
type HttpResponse = tonic::codegen::http::Response<tonic::body::Body>;

impl<S> tonic::codegen::Service<HttpRequest> for PerMethodLimit<S>
where
    S: tonic::codegen::Service<HttpRequest, Response = HttpResponse>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = tonic::codegen::BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: HttpRequest) -> Self::Future {
        let small = self.small;
        let path = req.uri().path().to_string();
        let req = if path.ends_with("/PushSegments") {
            req
        } else {
            req.map(|b| tonic::body::Body::new(http_body_util::Limited::new(b, small)))
        };
        let fut = self.inner.call(req);
        let timeout = self.timeout;
        if path.ends_with("/Register") || path.ends_with("/Health") {
            Box::pin(async move {
                match tokio::time::timeout(timeout, fut).await {
                    Ok(r) => r,
                    Err(_) => {
                        metrics::counter!("descrl_auth_refused_total", "service" => "learner", "reason" => "timeout")
                            .increment(1);
                        Ok(Status::deadline_exceeded(format!(
                            "{path}: no whole request within {:.1} s",
                            timeout.as_secs_f64()
                        ))
                        .into_http())
                    }
                }
            })
        } else {
            Box::pin(fut)
        }
    }
}

impl<S: tonic::server::NamedService> tonic::server::NamedService for PerMethodLimit<S> {
    const NAME: &'static str = S::NAME;
}

/// Serves the service on `listener` until `shutdown` resolves, with TLS and the
/// token check as `security` says (see `descrl_security`). Message size limits and
/// HTTP/2 windows come from [`GrpcLimits`]: raised on purpose for big segments.
pub async fn serve(
    service: LearnerService,
    listener: tokio::net::TcpListener,
    security: &Security,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), TransportError> {
    let limits = service.limits;
    let svc = LearnerServer::new(service)
        .max_decoding_message_size(limits.max_message_bytes)
        .max_encoding_message_size(limits.max_message_bytes);
    let svc = tonic::service::interceptor::InterceptedService::new(
        PerMethodLimit {
            inner: svc,
            small: limits.small_request_bytes,
            timeout: limits.unary_timeout,
        },
        security.server_auth("learner"),
    );
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    security
        .server_builder()
        .map_err(|e| TransportError::Security(e.to_string()))?
        .initial_stream_window_size(limits.window_bytes)
        .initial_connection_window_size(limits.window_bytes)
        .max_frame_size(limits.max_frame_bytes)
        .max_concurrent_streams(limits.max_concurrent_streams)
        .http2_keepalive_interval(Some(limits.keepalive))
        .http2_keepalive_timeout(Some(limits.keepalive))
        .tcp_keepalive(Some(std::time::Duration::from_secs(60)))
        .add_service(svc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| TransportError::Security(format!("the gRPC server stopped: {e}")))
}

/// Binds `addr` (port 0 for any), serves in a task on the current runtime, and
/// returns the bound address and a handle that stops the server when dropped or
/// sent to. Plaintext on a non-loopback address is refused unless `security`
/// allows it.
pub async fn spawn(
    service: LearnerService,
    addr: SocketAddr,
    security: Security,
) -> std::io::Result<(SocketAddr, tokio::sync::oneshot::Sender<()>)> {
    security
        .check_bind("learner", addr)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
    // The TLS config is checked here, before anything is served.
    security
        .server_builder()
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        let shutdown = async {
            let _ = stop_rx.await;
        };
        if let Err(e) = serve(service, listener, &security, shutdown).await {
            tracing::error!(error = %e, "learner gRPC server stopped");
        }
    });
    Ok((bound, stop_tx))
}

fn refused_session(reason: &'static str) {
    metrics::counter!("descrl_auth_refused_total", "service" => "learner", "reason" => reason)
        .increment(1);
}

impl LearnerService {
    /// The registered actor a stream's session (its metadata) speaks for, from the
    /// host it registered from, and the count of its open streams; refused as
    /// UNAUTHENTICATED (or RESOURCE_EXHAUSTED past the stream cap), counted.
    fn session<T>(&self, request: &Request<T>, method: &str) -> Result<(u64, StreamGuard), Status> {
        let peer = request.remote_addr().map(|a| a.ip());
        self.registry
            .check_session(session_of(request), peer)
            .and_then(|id| Ok((id, self.registry.open_stream(id)?)))
            .map_err(|r: SessionRefusal| {
                refused_session(r.as_str());
                tracing::warn!(method, reason = r.as_str(), peer = ?peer, "stream refused");
                let msg = format!("{method}: {r}");
                match r {
                    SessionRefusal::TooManyStreams => Status::resource_exhausted(msg),
                    _ => Status::unauthenticated(msg),
                }
            })
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterResponse>, Status> {
        let peer = request.remote_addr().map(|a| a.ip());
        let resp = self
            .registry
            .register_from(request.get_ref(), peer)
            .inspect_err(|e| {
                metrics::counter!("descrl_register_refused_total", "reason" => e.kind())
                    .increment(1);
                tracing::warn!(peer = ?peer, error = %e, "Register refused");
            })?;
        Ok(Response::new(resp))
    }

    type PushSegmentsStream = ReceiverStream<Result<Ack, Status>>;

    async fn push_segments(
        &self,
        request: Request<Streaming<Segment>>,
    ) -> Result<Response<Self::PushSegmentsStream>, Status> {
        let (actor, guard) = self.session(&request, "PushSegments")?;
        let mut segments = request.into_inner();
        let (tx, rx) = mpsc::channel(64);
        let ingest = self.ingest.clone();
        let registry = self.registry.clone();
        tokio::spawn(async move {
            let _open = guard;
            loop {
                match segments.next().await {
                    None => break,
                    Some(Ok(seg)) => {
                        // A stream speaks for the actor whose session opened it.
                        let ack = if seg.actor_id != actor && registry.actor(seg.actor_id).is_some()
                        {
                            let why = format!(
                                "segment {}: actor_id: {} is another actor's; this stream is actor {actor}'s",
                                seg.segment_id, seg.actor_id
                            );
                            ingest.refuse(&seg, "another_actor", why)
                        } else {
                            ingest.offer(seg, Via::Grpc).await
                        };
                        if tx.send(Ok(ack)).await.is_err() {
                            break;
                        }
                    }
                    Some(Err(status)) => {
                        // A message that cannot be decoded (or is over the size
                        // limit) ends the stream with its status.
                        tracing::warn!(%status, "PushSegments stream failed");
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type WatchWeightsStream = ReceiverStream<Result<WeightChunk, Status>>;

    async fn watch_weights(
        &self,
        request: Request<WatchRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        let (actor, guard) = self.session(&request, "WatchWeights")?;
        if request.get_ref().actor_id != actor {
            refused_session("another_actor");
            return Err(Status::permission_denied(format!(
                "WatchWeights: actor_id {} is another actor's; this session is actor {actor}'s",
                request.get_ref().actor_id
            )));
        }
        let mut have = request.get_ref().have_version;
        let mut watch = self.weights.subscribe();
        let chunk_bytes = self.limits.weight_chunk_bytes;
        // A few chunks in flight: a slow actor holds back only its own stream.
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let _open = guard;
            loop {
                let newest = watch.borrow_and_update().clone();
                if let Some(w) = newest.filter(|w| w.version > have) {
                    for chunk in to_chunks(&w, chunk_bytes) {
                        if tx.send(Ok(chunk)).await.is_err() {
                            return;
                        }
                    }
                    have = w.version;
                }
                // A watcher that went away ends the task (and frees its stream)
                // now, not at the next version.
                tokio::select! {
                    changed = watch.changed() => if changed.is_err() { return },
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn health(
        &self,
        _request: Request<HealthRequest>,
    ) -> Result<Response<HealthResponse>, Status> {
        Ok(Response::new(HealthResponse {
            status: ServingStatus::Serving as i32,
            protocol_version: PROTOCOL_VERSION,
            policy_version: self.registry.policy_version(),
            updates: self.updates.load(Ordering::Relaxed),
            uptime_s: self.started.elapsed().as_secs(),
        }))
    }
}
