//! Segments over iceoryx2: the actor's [`ShmSegmentSender`] and the learner's
//! [`ShmIngest`] thread, with acks flowing back on a per-actor service.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::{Buf, Bytes};
use descrl_proto::v1::{Ack, AckCode, Segment};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use prost::Message;

use super::{check_shm_space, event_service, grown, open_node, publish, shm_err, ShmConfig};
use crate::ingest::{Ingest, Via};
use crate::interface::{SegmentSender, TransportError};

type SegmentService = PortFactory<ipc::Service, [u8], u64>;
type AckService = PortFactory<ipc::Service, [u8], ()>;

fn segment_service(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
) -> Result<SegmentService, TransportError> {
    node.service_builder(&cfg.name("segments")?)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .max_publishers(cfg.max_actors)
        .max_subscribers(1)
        .subscriber_max_buffer_size(cfg.window)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .enable_safe_overflow(false)
        .max_nodes(cfg.max_actors + 2)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/segments`", cfg.prefix), e))
}

fn ack_service(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
    actor: u64,
) -> Result<AckService, TransportError> {
    node.service_builder(&cfg.name(&format!("acks/{actor}"))?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(2 * cfg.window)
        .history_size(0)
        .enable_safe_overflow(false)
        .max_nodes(3)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/acks/{actor}`", cfg.prefix), e))
}

/// Slices a publisher of `service` maps at most: one per buffered, borrowed and
/// loaned sample.
fn slices_per_publisher(cfg: &ShmConfig) -> u64 {
    (cfg.window + 1 + 1) as u64
}

/// An actor's segment sender over shared memory.
pub struct ShmSegmentSender {
    actor_id: u64,
    cfg: ShmConfig,
    service: SegmentService,
    publisher: Publisher<ipc::Service, [u8], u64>,
    notifier: Notifier<ipc::Service>,
    acks: Subscriber<ipc::Service, [u8], ()>,
    ack_listener: Listener<ipc::Service>,
    pending: VecDeque<Ack>,
    in_flight: usize,
    checked_slice: usize,
    _ack_service: AckService,
    _node: Node<ipc::Service>,
}

impl ShmSegmentSender {
    /// Opens the run's segment service for actor `actor_id` (from `Register`).
    pub fn new(cfg: ShmConfig, actor_id: u64) -> Result<Self, TransportError> {
        let need = slices_per_publisher(&cfg) * grown(cfg.initial_slice_bytes) as u64;
        check_shm_space(&cfg.shm_dir, need)?;
        let node = open_node(&format!("descrl-actor-{actor_id}"))?;
        let service = segment_service(&node, &cfg)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(cfg.initial_slice_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| shm_err("segment publisher", e))?;
        let notifier = event_service(&node, &cfg, "segments.wake")?
            .notifier_builder()
            .create()
            .map_err(|e| shm_err("segment notifier", e))?;
        let ack_service = ack_service(&node, &cfg, actor_id)?;
        let acks = ack_service
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("ack subscriber", e))?;
        let ack_listener = event_service(&node, &cfg, &format!("acks/{actor_id}.wake"))?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("ack listener", e))?;
        Ok(ShmSegmentSender {
            actor_id,
            checked_slice: grown(cfg.initial_slice_bytes),
            cfg,
            service,
            publisher,
            notifier,
            acks,
            ack_listener,
            pending: VecDeque::new(),
            in_flight: 0,
            _ack_service: ack_service,
            _node: node,
        })
    }

    /// Waits until the learner's subscriber exists: a sample sent before that would
    /// reach nobody.
    fn wait_for_learner(&self) -> Result<(), TransportError> {
        let start = Instant::now();
        while self.service.dynamic_config().number_of_subscribers() == 0 {
            if self.cfg.stopping() {
                return Err(TransportError::Closed("sender (stop requested)"));
            }
            if start.elapsed() > self.cfg.timeout {
                return Err(TransportError::Shm {
                    what: format!("service `{}/segments`", self.cfg.prefix),
                    reason: format!(
                        "no learner subscribed within {:?}; is the learner running with the same prefix?",
                        self.cfg.timeout
                    ),
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// Moves arrived acks into `pending`.
    fn drain(&mut self) -> Result<(), TransportError> {
        while let Some(sample) = self.acks.receive().map_err(|e| shm_err("receive ack", e))? {
            let ack = Ack::decode(sample.payload()).map_err(|e| TransportError::Decode {
                what: "Ack",
                reason: e.to_string(),
            })?;
            self.in_flight = self.in_flight.saturating_sub(1);
            self.pending.push_back(ack);
        }
        Ok(())
    }
}

impl SegmentSender for ShmSegmentSender {
    fn send(&mut self, segment: Segment) -> Result<(), TransportError> {
        self.wait_for_learner()?;
        let start = Instant::now();
        // Flow control: at most `window` un-acked segments, the subscriber's buffer.
        while self.in_flight >= self.cfg.window {
            self.drain()?;
            if self.in_flight < self.cfg.window {
                break;
            }
            if self.service.dynamic_config().number_of_subscribers() == 0 {
                // The learner's subscriber is gone: it stopped or died.
                return Err(TransportError::Closed("learner's segment subscriber"));
            }
            if self.cfg.stopping() {
                return Err(TransportError::Closed("sender (stop requested)"));
            }
            if start.elapsed() > self.cfg.timeout {
                return Err(TransportError::Shm {
                    what: "segment acks".into(),
                    reason: format!(
                        "the learner acked none of {} segments within {:?}",
                        self.in_flight, self.cfg.timeout
                    ),
                });
            }
            self.ack_listener
                .timed_wait(|_| {}, Duration::from_millis(50))
                .map_err(|e| shm_err("wait for acks", e))?;
        }
        let len = segment.encoded_len();
        if grown(len) > self.checked_slice {
            // The publisher is about to map a bigger data segment: check first.
            let need = slices_per_publisher(&self.cfg) * grown(len) as u64;
            check_shm_space(&self.cfg.shm_dir, need)?;
            self.checked_slice = grown(len);
        }
        publish(&self.publisher, &segment, self.actor_id, "segment")?;
        self.in_flight += 1;
        self.notifier
            .notify()
            .map_err(|e| shm_err("notify learner", e))?;
        Ok(())
    }

    fn recv_ack(&mut self, timeout: Duration) -> Result<Option<Ack>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.drain()?;
            if let Some(ack) = self.pending.pop_front() {
                return Ok(Some(ack));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            // A wake-up may be one already consumed by `drain`: loop to the deadline.
            self.ack_listener
                .timed_wait(|_| {}, left)
                .map_err(|e| shm_err("wait for acks", e))?;
        }
    }
}

/// The learner's shared-memory ingest: a thread that reads `P/segments`, puts each
/// segment through the shared [`Ingest`], and acks it to its actor.
pub struct ShmIngest {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), TransportError>>>,
}

impl ShmIngest {
    /// Starts the thread; returns once the subscriber exists (errors of start-up
    /// come back here).
    pub fn spawn(cfg: ShmConfig, ingest: Ingest) -> Result<Self, TransportError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = flume::bounded(1);
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("shm-ingest".into())
            .spawn(move || run_ingest(cfg, ingest, flag, ready_tx))
            .map_err(|e| shm_err("spawn ingest thread", e))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(ShmIngest {
                stop,
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => Err(TransportError::Closed("shared-memory ingest thread")),
            },
        }
    }

    /// Stops the thread and returns its outcome.
    pub fn stop(mut self) -> Result<(), TransportError> {
        self.stop.store(true, Ordering::Release);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(TransportError::Closed(
                "shared-memory ingest thread (panicked)",
            )),
            None => Ok(()),
        }
    }
}

impl Drop for ShmIngest {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct AckPort {
    publisher: Publisher<ipc::Service, [u8], ()>,
    notifier: Notifier<ipc::Service>,
    _service: AckService,
}

fn run_ingest(
    cfg: ShmConfig,
    ingest: Ingest,
    stop: Arc<AtomicBool>,
    ready: flume::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let setup = || -> Result<_, TransportError> {
        let node = open_node("descrl-learner-ingest")?;
        let service = segment_service(&node, &cfg)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("segment subscriber", e))?;
        let listener = event_service(&node, &cfg, "segments.wake")?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("segment listener", e))?;
        Ok((node, service, subscriber, listener))
    };
    let (node, _service, subscriber, listener) = match setup() {
        Ok(parts) => {
            let _ = ready.send(Ok(()));
            parts
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let mut acks: HashMap<u64, AckPort> = HashMap::new();
    while !stop.load(Ordering::Acquire) {
        listener
            .timed_wait(|_| {}, Duration::from_millis(50))
            .map_err(|e| shm_err("wait for segments", e))?;
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| shm_err("receive segment", e))?
        {
            let actor = *sample.user_header();
            // One copy out, then the sample goes back to the actor's pool.
            let bytes = Bytes::copy_from_slice(sample.payload());
            drop(sample);
            let ack = match Segment::decode(bytes.clone()) {
                Ok(seg) if seg.actor_id != actor => ingest.undecodable(format!(
                    "segment {}: actor_id: expected {actor} (the sender), got {}",
                    seg.segment_id, seg.actor_id
                )),
                Ok(seg) => ingest.offer_blocking(seg, Via::Shm),
                Err(e) => ingest.undecodable(format!(
                    "segment from actor {actor}: cannot decode {} bytes: {e}",
                    bytes.remaining()
                )),
            };
            let ack = Ack {
                actor_id: actor,
                ..ack
            };
            if ack.code() == AckCode::Unavailable {
                return Ok(());
            }
            if let Err(e) = send_ack(&node, &cfg, &mut acks, actor, &ack) {
                tracing::warn!(actor, error = %e, "could not ack a shared-memory segment");
            }
        }
    }
    Ok(())
}

fn send_ack(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
    acks: &mut HashMap<u64, AckPort>,
    actor: u64,
    ack: &Ack,
) -> Result<(), TransportError> {
    let port = match acks.entry(actor) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(v) => v.insert(open_ack_port(node, cfg, actor)?),
    };
    publish(&port.publisher, ack, (), "ack")?;
    port.notifier
        .notify()
        .map_err(|e| shm_err("notify actor", e))?;
    Ok(())
}

fn open_ack_port(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
    actor: u64,
) -> Result<AckPort, TransportError> {
    let service = ack_service(node, cfg, actor)?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| shm_err("ack publisher", e))?;
    let notifier = event_service(node, cfg, &format!("acks/{actor}.wake"))?
        .notifier_builder()
        .create()
        .map_err(|e| shm_err("ack notifier", e))?;
    Ok(AckPort {
        publisher,
        notifier,
        _service: service,
    })
}
