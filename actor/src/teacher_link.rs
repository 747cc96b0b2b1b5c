//! The actor's side of the teacher's `Label` exchange, over either transport:
//! - gRPC (`http://host:port`): one background task keeps a bidirectional stream open,
//!   reconnecting with backoff when the teacher goes away, and hands answers back
//!   through a channel the stepping thread polls;
//! - iceoryx2 (`shm://PREFIX`, a teacher on this host serving `--shm-prefix PREFIX`):
//!   requests are published straight from the stepping thread, answers read from the
//!   actor's own answer service.
//!
//! The stepping thread never waits on either: `try_send` either hands a request over
//! or says why not.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use descrl_proto::v1::teacher_client::TeacherClient;
use descrl_proto::v1::{LabelRequest, LabelResponse};
use rand::Rng;
use tokio::sync::mpsc as tmpsc;
use tokio_stream::wrappers::ReceiverStream;

/// Why a request was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotSent {
    /// No stream to the teacher right now.
    Unavailable,
    /// The queue to the background task is full.
    Busy,
}

/// The link to the teacher, by transport.
pub enum TeacherLink {
    Grpc(GrpcLink),
    Shm(Box<ShmLink>),
}

impl TeacherLink {
    /// A link to `endpoint`: `shm://PREFIX` opens the teacher's iceoryx2 services
    /// (`actor_id` names this actor's answer service), anything else is a gRPC URL.
    pub fn start(
        runtime: &tokio::runtime::Handle,
        endpoint: String,
        queue: usize,
        actor_id: u64,
        security: &descrl_security::Security,
    ) -> anyhow::Result<TeacherLink> {
        Ok(match endpoint.strip_prefix("shm://") {
            Some(prefix) => {
                let cfg = descrl_transport::shm::ShmConfig::new(prefix);
                let client = descrl_transport::shm::ShmLabelClient::new(&cfg, actor_id)
                    .map_err(|e| anyhow::anyhow!("the teacher's shared memory `{prefix}`: {e}"))?;
                TeacherLink::Shm(Box::new(ShmLink { client, was: None }))
            }
            None => TeacherLink::Grpc(GrpcLink::start(runtime, endpoint, queue, security.clone())),
        })
    }

    /// Whether a teacher takes requests now.
    pub fn connected(&mut self) -> bool {
        match self {
            TeacherLink::Grpc(g) => g.connected(),
            TeacherLink::Shm(s) => s.connected(),
        }
    }

    /// Hands a request over without waiting.
    pub fn try_send(&mut self, req: LabelRequest) -> Result<(), NotSent> {
        match self {
            TeacherLink::Grpc(g) => g.try_send(req),
            TeacherLink::Shm(s) => s.try_send(req),
        }
    }

    /// Answers that have come in so far.
    pub fn drain(&mut self) -> Vec<LabelResponse> {
        match self {
            TeacherLink::Grpc(g) => g.answers.try_iter().collect(),
            TeacherLink::Shm(s) => s.drain(),
        }
    }
}

/// The iceoryx2 link: no background task, the ports are used from the stepping
/// thread.
pub struct ShmLink {
    client: descrl_transport::shm::ShmLabelClient,
    /// Whether a teacher was there at the last look (to count reconnects).
    was: Option<bool>,
}

impl ShmLink {
    fn connected(&mut self) -> bool {
        let now = self.client.teacher_present();
        if self.was != Some(now) {
            metrics::gauge!("descrl_actor_teacher_connected").set(f64::from(u8::from(now)));
            if now && self.was == Some(false) {
                metrics::counter!("descrl_actor_teacher_reconnects_total").increment(1);
            }
            self.was = Some(now);
        }
        now
    }

    fn try_send(&mut self, req: LabelRequest) -> Result<(), NotSent> {
        match self.client.send(&req) {
            Ok(true) => Ok(()),
            Ok(false) => Err(NotSent::Unavailable),
            Err(e) => {
                tracing::warn!(error = %e, "label request over shared memory not sent");
                Err(NotSent::Unavailable)
            }
        }
    }

    fn drain(&mut self) -> Vec<LabelResponse> {
        self.client.drain().unwrap_or_else(|e| {
            tracing::warn!(error = %e, "label answers over shared memory");
            Vec::new()
        })
    }
}

/// A handle on the gRPC stream; dropping it ends the background task.
pub struct GrpcLink {
    tx: tmpsc::Sender<LabelRequest>,
    answers: mpsc::Receiver<LabelResponse>,
    connected: Arc<AtomicBool>,
}

impl GrpcLink {
    /// Starts the background task on `runtime` for the teacher at `endpoint`.
    pub fn start(
        runtime: &tokio::runtime::Handle,
        endpoint: String,
        queue: usize,
        security: descrl_security::Security,
    ) -> GrpcLink {
        let (tx, rx) = tmpsc::channel(queue.max(1));
        let (answer_tx, answers) = mpsc::channel();
        let connected = Arc::new(AtomicBool::new(false));
        runtime.spawn(run(
            endpoint,
            security,
            rx,
            answer_tx,
            connected.clone(),
            queue.max(1),
        ));
        GrpcLink {
            tx,
            answers,
            connected,
        }
    }

    /// Whether a stream is open now.
    pub fn connected(&self) -> bool {
        self.connected.load(Ordering::Relaxed)
    }

    /// Queues a request without waiting.
    pub fn try_send(&self, req: LabelRequest) -> Result<(), NotSent> {
        if !self.connected() {
            return Err(NotSent::Unavailable);
        }
        self.tx.try_send(req).map_err(|e| match e {
            tmpsc::error::TrySendError::Full(_) => NotSent::Busy,
            tmpsc::error::TrySendError::Closed(_) => NotSent::Unavailable,
        })
    }
}

async fn run(
    endpoint: String,
    security: descrl_security::Security,
    mut rx: tmpsc::Receiver<LabelRequest>,
    answers: mpsc::Sender<LabelResponse>,
    connected: Arc<AtomicBool>,
    queue: usize,
) {
    let mut delay = 0.2f64;
    loop {
        match open(&endpoint, &security, queue).await {
            Ok((itx, mut responses)) => {
                delay = 0.2;
                connected.store(true, Ordering::Relaxed);
                tracing::info!(teacher = %endpoint, "label stream open");
                metrics::gauge!("descrl_actor_teacher_connected").set(1.0);
                loop {
                    tokio::select! {
                        req = rx.recv() => match req {
                            None => return,
                            Some(r) => if itx.send(r).await.is_err() { break },
                        },
                        msg = responses.message() => match msg {
                            Ok(Some(m)) => if answers.send(m).is_err() { return },
                            Ok(None) => break,
                            Err(status) => {
                                tracing::warn!(teacher = %endpoint, %status, "label stream broke");
                                break;
                            }
                        },
                    }
                }
                connected.store(false, Ordering::Relaxed);
                metrics::gauge!("descrl_actor_teacher_connected").set(0.0);
                metrics::counter!("descrl_actor_teacher_reconnects_total").increment(1);
            }
            Err(e) => {
                if e.downcast_ref::<tonic::Status>()
                    .is_some_and(|s| s.code() == tonic::Code::Unauthenticated)
                {
                    tracing::warn!(teacher = %endpoint, error = %e, "the teacher refused this actor's token");
                } else {
                    tracing::debug!(teacher = %endpoint, error = %e, "teacher unreachable");
                }
            }
        }
        // Requests queued while the stream was down are dropped: the segment masks
        // them at its deadline.
        while rx.try_recv().is_ok() {}
        let wait = delay * rand::rng().random_range(0.75..1.25);
        tokio::time::sleep(Duration::from_secs_f64(wait)).await;
        delay = (delay * 2.0).min(5.0);
    }
}

type Opened = (tmpsc::Sender<LabelRequest>, tonic::Streaming<LabelResponse>);

async fn open(
    endpoint: &str,
    security: &descrl_security::Security,
    queue: usize,
) -> anyhow::Result<Opened> {
    let channel = security
        .endpoint(endpoint)?
        .connect_timeout(Duration::from_secs(2))
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(5))
        .keep_alive_while_idle(true)
        .connect()
        .await?;
    let mut client = TeacherClient::with_interceptor(channel, security.client_auth())
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let (itx, irx) = tmpsc::channel(queue);
    let fut = client.label(ReceiverStream::new(irx));
    let responses = tokio::time::timeout(Duration::from_secs(5), fut)
        .await
        .map_err(|_| anyhow::anyhow!("no answer to Label within 5 s"))??
        .into_inner();
    Ok((itx, responses))
}
