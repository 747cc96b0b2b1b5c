//! The actor's side of the teacher's `Label` stream: one background task that keeps a
//! bidirectional gRPC stream open, reconnecting with backoff when the teacher goes
//! away, and hands answers back through a channel the stepping thread polls. The
//! stepping thread never waits on it: `try_send` either queues a request or says why
//! not.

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

/// A handle on the stream; dropping it ends the background task.
pub struct TeacherLink {
    tx: tmpsc::Sender<LabelRequest>,
    answers: mpsc::Receiver<LabelResponse>,
    connected: Arc<AtomicBool>,
}

impl TeacherLink {
    /// Starts the background task on `runtime` for the teacher at `endpoint`.
    pub fn start(runtime: &tokio::runtime::Handle, endpoint: String, queue: usize) -> TeacherLink {
        let (tx, rx) = tmpsc::channel(queue.max(1));
        let (answer_tx, answers) = mpsc::channel();
        let connected = Arc::new(AtomicBool::new(false));
        runtime.spawn(run(
            endpoint,
            rx,
            answer_tx,
            connected.clone(),
            queue.max(1),
        ));
        TeacherLink {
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

    /// Answers that have come in so far.
    pub fn drain(&self) -> impl Iterator<Item = LabelResponse> + '_ {
        self.answers.try_iter()
    }
}

async fn run(
    endpoint: String,
    mut rx: tmpsc::Receiver<LabelRequest>,
    answers: mpsc::Sender<LabelResponse>,
    connected: Arc<AtomicBool>,
    queue: usize,
) {
    let mut delay = 0.2f64;
    loop {
        match open(&endpoint, queue).await {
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
                tracing::debug!(teacher = %endpoint, error = %e, "teacher unreachable");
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

async fn open(endpoint: &str, queue: usize) -> anyhow::Result<Opened> {
    let channel = tonic::transport::Endpoint::from_shared(endpoint.to_string())?
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await?;
    let mut client = TeacherClient::new(channel)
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
