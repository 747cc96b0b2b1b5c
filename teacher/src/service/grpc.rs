//! The `Teacher` gRPC service over the batcher: `Label` (a stream of windows in, a
//! stream of labels out, matched by `request_id`, answered as they finish) and
//! `Describe` (one window, with a decoding rule). A window that fails its checks is
//! answered `ok = false` with the reason (`Label`) or `INVALID_ARGUMENT` (`Describe`);
//! the stream and the service go on.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};

use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::teacher_server::Teacher;
use descrl_proto::v1::{Decoding, DescribeRequest, DescribeResponse, LabelRequest, LabelResponse};
use tokio::sync::{mpsc, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use super::batcher::Batcher;
use super::window;

/// Requests of one `Label` stream in the batcher at once, at most.
const IN_FLIGHT_PER_STREAM: usize = 256;
/// `Label` streams one host may hold open at once by default (`--max-streams-per-host`):
/// with [`IN_FLIGHT_PER_STREAM`], what one host can have in the batcher is bounded.
pub const MAX_STREAMS_PER_HOST: usize = 16;
/// Soft targets per token, at most.
const MAX_SOFT_TOP_K: u32 = 64;

pub struct TeacherService {
    batcher: Batcher,
    streams: Arc<Mutex<HashMap<IpAddr, usize>>>,
    max_streams_per_host: usize,
}

impl TeacherService {
    pub fn new(batcher: Batcher) -> TeacherService {
        TeacherService {
            batcher,
            streams: Arc::default(),
            max_streams_per_host: MAX_STREAMS_PER_HOST,
        }
    }

    /// The same, with another cap on a host's `Label` streams.
    pub fn with_max_streams_per_host(mut self, n: usize) -> TeacherService {
        self.max_streams_per_host = n;
        self
    }

    /// Counts a `Label` stream of `peer` until the guard drops; refused past
    /// [`MAX_STREAMS_PER_HOST`].
    fn open_stream(&self, peer: Option<IpAddr>) -> Result<Option<HostStream>, Status> {
        let Some(ip) = peer else {
            return Ok(None);
        };
        let mut m = self.streams.lock().unwrap_or_else(|p| p.into_inner());
        let n = m.entry(ip).or_insert(0);
        let max = self.max_streams_per_host;
        if *n >= max {
            refuse("too_many_streams");
            return Err(Status::resource_exhausted(format!(
                "{ip} holds {max} Label streams open already (the most one host may: --max-streams-per-host)"
            )));
        }
        *n += 1;
        Ok(Some(HostStream {
            streams: self.streams.clone(),
            ip,
        }))
    }
}

/// One open `Label` stream of a host.
struct HostStream {
    streams: Arc<Mutex<HashMap<IpAddr, usize>>>,
    ip: IpAddr,
}

impl Drop for HostStream {
    fn drop(&mut self) {
        let mut m = self.streams.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = m.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.ip);
            }
        }
    }
}

/// A Unix-epoch deadline in milliseconds as an `Instant` (0: none; past: now).
fn instant_of(unix_ms: u64) -> Option<std::time::Instant> {
    if unix_ms == 0 {
        return None;
    }
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    Some(
        std::time::Instant::now()
            + std::time::Duration::from_millis(unix_ms.saturating_sub(now_ms)),
    )
}

pub(crate) fn refuse(reason: &str) {
    metrics::counter!("descrl_teacher_label_errors_total", "reason" => reason.to_string())
        .increment(1);
}

/// The answer to one label request: its window checked, then labelled by the batcher
/// (greedy, with `soft_top_k` soft targets) unless its deadline passes first. A bad
/// request is answered `ok = false` with the reason. Shared by the gRPC stream and
/// the iceoryx2 service.
pub async fn answer(batcher: &Batcher, req: LabelRequest) -> LabelResponse {
    let id = req.request_id;
    let result = match (req.window.as_ref(), req.soft_top_k) {
        (None, _) => {
            refuse("invalid_request");
            Err("window: missing".to_string())
        }
        (_, k) if k > MAX_SOFT_TOP_K => {
            refuse("invalid_request");
            Err(format!("soft_top_k: {k}; allowed 0..={MAX_SOFT_TOP_K}"))
        }
        (Some(w), k) => match window::decode(w, batcher.spec()) {
            Ok(w) => {
                let deadline = instant_of(req.deadline_unix_ms);
                batcher
                    .label_by(w, DecodeStrategy::Greedy, k as usize, None, deadline)
                    .await
            }
            Err(e) => {
                refuse("invalid_window");
                Err(e)
            }
        },
    };
    match result {
        Ok(d) => LabelResponse {
            request_id: id,
            ok: true,
            error: String::new(),
            description: Some(d),
        },
        Err(e) => LabelResponse {
            request_id: id,
            ok: false,
            error: e,
            description: None,
        },
    }
}

#[tonic::async_trait]
impl Teacher for TeacherService {
    type LabelStream = ReceiverStream<Result<LabelResponse, Status>>;

    async fn label(
        &self,
        request: Request<Streaming<LabelRequest>>,
    ) -> Result<Response<Self::LabelStream>, Status> {
        let host = self.open_stream(request.remote_addr().map(|a| a.ip()))?;
        let mut requests = request.into_inner();
        let (tx, rx) = mpsc::channel(IN_FLIGHT_PER_STREAM);
        let batcher = self.batcher.clone();
        let slots = Arc::new(Semaphore::new(IN_FLIGHT_PER_STREAM));
        tokio::spawn(async move {
            let _host = host;
            while let Some(next) = requests.next().await {
                let req = match next {
                    Ok(r) => r,
                    Err(status) => {
                        tracing::warn!(%status, "Label stream failed");
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let Ok(permit) = slots.clone().acquire_owned().await else {
                    break;
                };
                let (tx, batcher) = (tx.clone(), batcher.clone());
                tokio::spawn(async move {
                    let resp = answer(&batcher, req).await;
                    let _ = tx.send(Ok(resp)).await;
                    drop(permit);
                });
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn describe(
        &self,
        request: Request<DescribeRequest>,
    ) -> Result<Response<DescribeResponse>, Status> {
        let req = request.into_inner();
        let w = req
            .window
            .as_ref()
            .ok_or_else(|| Status::invalid_argument("window: missing"))?;
        let w = window::decode(w, self.batcher.spec()).map_err(|e| {
            refuse("invalid_window");
            Status::invalid_argument(e)
        })?;
        if req.soft_top_k > MAX_SOFT_TOP_K {
            return Err(Status::invalid_argument(format!(
                "soft_top_k: {}; allowed 0..={MAX_SOFT_TOP_K}",
                req.soft_top_k
            )));
        }
        let strategy = strategy(&req).map_err(Status::invalid_argument)?;
        let d = self
            .batcher
            .label(w, strategy, req.soft_top_k as usize, Some(req.seed))
            .await
            .map_err(Status::internal)?;
        Ok(Response::new(DescribeResponse {
            description: Some(d),
        }))
    }
}

/// The decoding rule of a `Describe` request.
fn strategy(req: &DescribeRequest) -> Result<DecodeStrategy, String> {
    let temperature = if req.temperature > 0.0 {
        f64::from(req.temperature)
    } else {
        1.0
    };
    let s = match Decoding::try_from(req.decoding).unwrap_or(Decoding::Unspecified) {
        Decoding::Unspecified | Decoding::Greedy => DecodeStrategy::Greedy,
        Decoding::TopK => DecodeStrategy::Sample {
            top_k: Some(i64::from(req.top_k.max(1))),
            top_p: None,
            temperature,
        },
        Decoding::TopP => DecodeStrategy::Sample {
            top_k: (req.top_k > 0).then_some(i64::from(req.top_k)),
            top_p: Some(f64::from(req.top_p)),
            temperature,
        },
    };
    s.validate().map_err(|e| e.to_string())?;
    Ok(s)
}
