//! Label requests and answers over iceoryx2, for actors on the teacher's host: the
//! actor's [`ShmLabelClient`] and the teacher's [`ShmLabelServer`]. The same
//! `LabelRequest` / `LabelResponse` messages as the gRPC `Label` stream, matched by
//! `request_id`.
//!
//! | service | publishers → subscribers | payload |
//! |---|---|---|
//! | `P/label-requests` (+ `.wake`) | every actor → the teacher | `LabelRequest`, user header = actor id |
//! | `P/label-answers/<actor id>` (+ `.wake`) | the teacher → that actor | `LabelResponse` |
//!
//! Nothing here blocks the actor: a request goes out only while a teacher subscribes
//! (otherwise [`ShmLabelClient::send`] says so) and the teacher's buffer drops what it
//! cannot hold (the segment's deadline masks the label, as with a slow gRPC teacher).

use std::collections::HashMap;
use std::time::Duration;

use descrl_proto::v1::{LabelRequest, LabelResponse};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use prost::Message;

use super::{event_service, open_node, publish, shm_err, wait_events, ShmConfig};
use crate::interface::TransportError;

type RequestService = PortFactory<ipc::Service, [u8], u64>;
type AnswerService = PortFactory<ipc::Service, [u8], ()>;
type AnswerPublisher = Publisher<ipc::Service, [u8], ()>;
/// Requests as they came: each with its actor id, or why it could not be read.
pub type Received = Vec<Result<(u64, LabelRequest), Unreadable>>;

/// Requests the teacher's subscriber holds, unread, at most.
const REQUEST_BUFFER: usize = 1024;
/// Answers an actor's subscriber holds, unread, at most.
const ANSWER_BUFFER: usize = 1024;
/// Starting slice size of either side (a window of 10 frames of 32² px is ~80 kB).
const INITIAL_SLICE: usize = 1 << 17;

fn request_service(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
) -> Result<RequestService, TransportError> {
    node.service_builder(&cfg.name("label-requests")?)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .max_publishers(cfg.max_actors)
        .max_subscribers(1)
        .subscriber_max_buffer_size(REQUEST_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .enable_safe_overflow(false)
        .max_nodes(cfg.max_actors + 2)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/label-requests`", cfg.prefix), e))
}

fn answer_service(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
    actor: u64,
) -> Result<AnswerService, TransportError> {
    node.service_builder(&cfg.name(&format!("label-answers/{actor}"))?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(ANSWER_BUFFER)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(3)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/label-answers/{actor}`", cfg.prefix), e))
}

/// A publisher of either side: slices from `INITIAL_SLICE`, growing by powers of two;
/// a sample the subscriber's buffer cannot take is dropped, never waited for.
fn dropping_publisher<H: Default + std::fmt::Debug + ZeroCopySend>(
    service: &PortFactory<ipc::Service, [u8], H>,
    what: String,
) -> Result<Publisher<ipc::Service, [u8], H>, TransportError> {
    service
        .publisher_builder()
        .initial_max_slice_len(INITIAL_SLICE)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| shm_err(what, e))
}

/// An actor's end: requests out, answers in.
pub struct ShmLabelClient {
    actor_id: u64,
    service: RequestService,
    publisher: Publisher<ipc::Service, [u8], u64>,
    notifier: Notifier<ipc::Service>,
    answers: Subscriber<ipc::Service, [u8], ()>,
    _answer_service: AnswerService,
    _node: Node<ipc::Service>,
}

impl ShmLabelClient {
    /// Opens the teacher's services under `cfg.prefix` for actor `actor_id` (any
    /// number unique among the teacher's clients).
    pub fn new(cfg: &ShmConfig, actor_id: u64) -> Result<Self, TransportError> {
        let node = open_node(&format!("descrl-label-client-{actor_id}"))?;
        let service = request_service(&node, cfg)?;
        let publisher = dropping_publisher(&service, "label request publisher".into())?;
        let notifier = event_service(&node, cfg, "label-requests.wake")?
            .notifier_builder()
            .create()
            .map_err(|e| shm_err("label request notifier", e))?;
        let answer_service = answer_service(&node, cfg, actor_id)?;
        let answers = answer_service
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("label answer subscriber", e))?;
        Ok(ShmLabelClient {
            actor_id,
            service,
            publisher,
            notifier,
            answers,
            _answer_service: answer_service,
            _node: node,
        })
    }

    /// Whether a teacher reads the requests now.
    pub fn teacher_present(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Sends a request; `Ok(false)` when no teacher reads them (nothing was sent).
    pub fn send(&mut self, req: &LabelRequest) -> Result<bool, TransportError> {
        if !self.teacher_present() {
            return Ok(false);
        }
        publish(&self.publisher, req, self.actor_id, "label request")?;
        self.notifier
            .notify()
            .map_err(|e| shm_err("notify teacher", e))?;
        Ok(true)
    }

    /// Answers that have arrived.
    pub fn drain(&mut self) -> Result<Vec<LabelResponse>, TransportError> {
        let mut out = Vec::new();
        while let Some(sample) = self
            .answers
            .receive()
            .map_err(|e| shm_err("receive label answer", e))?
        {
            out.push(LabelResponse::decode(sample.payload()).map_err(|e| {
                TransportError::Decode {
                    what: "LabelResponse",
                    reason: e.to_string(),
                }
            })?);
        }
        Ok(out)
    }
}

/// The teacher's end: requests of every actor in, each answer to its actor.
pub struct ShmLabelServer {
    cfg: ShmConfig,
    requests: Subscriber<ipc::Service, [u8], u64>,
    listener: Listener<ipc::Service>,
    /// One answer publisher per actor seen, opened on its first request.
    answers: HashMap<u64, (AnswerPublisher, AnswerService)>,
    node: Node<ipc::Service>,
    _service: RequestService,
}

/// A request that could not be read (counted by the caller; the actor's deadline
/// masks it).
#[derive(Debug)]
pub struct Unreadable {
    pub actor_id: u64,
    pub reason: String,
}

/// One shared-memory label request: `actor_id` from the sample's user header,
/// `payload` its bytes.
pub fn read_request(actor_id: u64, payload: &[u8]) -> Result<(u64, LabelRequest), Unreadable> {
    match LabelRequest::decode(payload) {
        Ok(r) => Ok((actor_id, r)),
        Err(e) => Err(Unreadable {
            actor_id,
            reason: format!("not a LabelRequest: {e}"),
        }),
    }
}

impl ShmLabelServer {
    pub fn new(cfg: ShmConfig) -> Result<Self, TransportError> {
        let node = open_node("descrl-teacher")?;
        let service = request_service(&node, &cfg)?;
        let requests = service
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("label request subscriber", e))?;
        let listener = event_service(&node, &cfg, "label-requests.wake")?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("label request listener", e))?;
        Ok(ShmLabelServer {
            cfg,
            requests,
            listener,
            answers: HashMap::new(),
            node,
            _service: service,
        })
    }

    /// Requests that have arrived, waiting at most `timeout` for the first; each with
    /// its actor id, or why it could not be read.
    pub fn recv(&mut self, timeout: Duration) -> Result<Received, TransportError> {
        let mut out = self.take()?;
        if out.is_empty() && !timeout.is_zero() {
            wait_events(&self.listener, timeout, "wait for label requests")?;
            out = self.take()?;
        }
        Ok(out)
    }

    fn take(&mut self) -> Result<Received, TransportError> {
        let mut out = Vec::new();
        while let Some(sample) = self
            .requests
            .receive()
            .map_err(|e| shm_err("receive label request", e))?
        {
            out.push(read_request(*sample.user_header(), sample.payload()));
        }
        Ok(out)
    }

    /// Sends `answer` to actor `actor_id`.
    pub fn answer(&mut self, actor_id: u64, answer: &LabelResponse) -> Result<(), TransportError> {
        if !self.answers.contains_key(&actor_id) {
            let service = answer_service(&self.node, &self.cfg, actor_id)?;
            let publisher = dropping_publisher(
                &service,
                format!("label answer publisher for actor {actor_id}"),
            )?;
            self.answers.insert(actor_id, (publisher, service));
        }
        let (publisher, _) = &self.answers[&actor_id];
        publish(publisher, answer, (), "label answer")?;
        Ok(())
    }
}
