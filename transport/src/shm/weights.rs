//! Weights over iceoryx2: the learner publishes each version as one `WeightChunk`
//! holding the whole blob; the service keeps the newest in its history, so an actor
//! that subscribes later still gets it.

use std::time::Duration;

use descrl_proto::v1::WeightChunk;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use prost::Message;

use super::{
    check_shm_space, event_service, grown, open_node, publish, shm_err, wait_events, ShmConfig,
};
use crate::interface::{TransportError, WeightPublisher, WeightSubscriber};
use crate::weights::{checksum, Assembler, Weights};

type WeightService = PortFactory<ipc::Service, [u8], ()>;

fn weight_service(
    node: &Node<ipc::Service>,
    cfg: &ShmConfig,
) -> Result<WeightService, TransportError> {
    node.service_builder(&cfg.name("weights")?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(cfg.max_actors)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        // A new version replaces an unread older one.
        .enable_safe_overflow(true)
        .max_nodes(cfg.max_actors + 2)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/weights`", cfg.prefix), e))
}

/// Slices the weight publisher maps: buffered + borrowed per subscriber, history,
/// one loan.
fn weight_slices(cfg: &ShmConfig) -> u64 {
    (cfg.max_actors * 2 + 2) as u64
}

type PublishRequest = (Weights, flume::Sender<Result<(), TransportError>>);

/// The learner's weight publisher over shared memory.
///
/// The iceoryx2 publisher lives on its own thread: history reaches a subscriber
/// that comes up later only when the publisher next updates its connections, so
/// the thread does that every few milliseconds while idle.
pub struct ShmWeightPublisher {
    requests: Option<flume::Sender<PublishRequest>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

struct WeightPort {
    cfg: ShmConfig,
    publisher: Publisher<ipc::Service, [u8], ()>,
    notifier: Notifier<ipc::Service>,
    checked_slice: usize,
    subscribers: usize,
    service: WeightService,
    _node: Node<ipc::Service>,
}

impl ShmWeightPublisher {
    pub fn new(cfg: ShmConfig) -> Result<Self, TransportError> {
        check_shm_space(
            &cfg.shm_dir,
            weight_slices(&cfg) * grown(cfg.initial_slice_bytes) as u64,
        )?;
        let (req_tx, req_rx) = flume::unbounded::<PublishRequest>();
        let (ready_tx, ready_rx) = flume::bounded(1);
        let thread = std::thread::Builder::new()
            .name("shm-weights".into())
            .spawn(move || {
                let mut port = match WeightPort::open(cfg) {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                loop {
                    match req_rx.recv_timeout(Duration::from_millis(5)) {
                        Ok((w, reply)) => {
                            let _ = reply.send(port.publish(&w));
                        }
                        Err(flume::RecvTimeoutError::Timeout) => port.serve_new_subscribers(),
                        Err(flume::RecvTimeoutError::Disconnected) => return,
                    }
                }
            })
            .map_err(|e| shm_err("spawn weight publisher thread", e))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(ShmWeightPublisher {
                requests: Some(req_tx),
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(TransportError::Closed(
                "shared-memory weight publisher thread",
            )),
        }
    }
}

impl Drop for ShmWeightPublisher {
    fn drop(&mut self) {
        self.requests = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl WeightPublisher for ShmWeightPublisher {
    fn publish(&mut self, w: &Weights) -> Result<(), TransportError> {
        let closed = || TransportError::Closed("shared-memory weight publisher thread");
        let (tx, rx) = flume::bounded(1);
        self.requests
            .as_ref()
            .ok_or_else(closed)?
            .send((w.clone(), tx))
            .map_err(|_| closed())?;
        rx.recv().map_err(|_| closed())?
    }
}

impl WeightPort {
    fn open(cfg: ShmConfig) -> Result<Self, TransportError> {
        let node = open_node("descrl-learner-weights")?;
        let service = weight_service(&node, &cfg)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(cfg.initial_slice_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| shm_err("weight publisher", e))?;
        let notifier = event_service(&node, &cfg, "weights.wake")?
            .notifier_builder()
            .create()
            .map_err(|e| shm_err("weight notifier", e))?;
        Ok(WeightPort {
            checked_slice: grown(cfg.initial_slice_bytes),
            subscribers: 0,
            cfg,
            publisher,
            notifier,
            service,
            _node: node,
        })
    }

    /// Delivers the history to subscribers that came up since the last call, and
    /// wakes them (history delivery alone fires no event).
    fn serve_new_subscribers(&mut self) {
        let n = self.service.dynamic_config().number_of_subscribers();
        if let Err(e) = self.publisher.update_connections() {
            tracing::warn!(error = ?e, "weight publisher: connection update failed");
        }
        if n > self.subscribers {
            if let Err(e) = self.notifier.notify() {
                tracing::warn!(error = ?e, "weight publisher: wake-up failed");
            }
        }
        self.subscribers = n;
    }

    fn publish(&mut self, w: &Weights) -> Result<(), TransportError> {
        let chunk = WeightChunk {
            version: w.version,
            chunk_index: 0,
            total_chunks: 1,
            total_bytes: w.bytes.len() as u64,
            bytes: w.bytes.clone(),
            checksum: checksum(&w.bytes),
            format: w.format.clone(),
        };
        let len = chunk.encoded_len();
        if grown(len) > self.checked_slice {
            check_shm_space(
                &self.cfg.shm_dir,
                weight_slices(&self.cfg) * grown(len) as u64,
            )?;
            self.checked_slice = grown(len);
        }
        publish(&self.publisher, &chunk, (), "weights")?;
        self.notifier
            .notify()
            .map_err(|e| shm_err("notify actors", e))?;
        Ok(())
    }
}

/// An actor's weight subscriber over shared memory.
pub struct ShmWeightSubscriber {
    subscriber: Subscriber<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    have_version: u64,
    _service: WeightService,
    _node: Node<ipc::Service>,
}

impl ShmWeightSubscriber {
    /// Subscribes for versions above `have_version`; the newest published version (if
    /// any) arrives from the service's history.
    pub fn new(cfg: ShmConfig, actor_id: u64, have_version: u64) -> Result<Self, TransportError> {
        let node = open_node(&format!("descrl-actor-{actor_id}-weights"))?;
        let service = weight_service(&node, &cfg)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .history_request(1)
            .create()
            .map_err(|e| shm_err("weight subscriber", e))?;
        let listener = event_service(&node, &cfg, "weights.wake")?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("weight listener", e))?;
        Ok(ShmWeightSubscriber {
            subscriber,
            listener,
            have_version,
            _service: service,
            _node: node,
        })
    }

    /// The newest version newer than `have_version` already delivered, if any.
    fn take_newest(&mut self) -> Result<Option<Weights>, TransportError> {
        let mut newest: Option<Weights> = None;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| shm_err("receive weights", e))?
        {
            let chunk = WeightChunk::decode(bytes::Bytes::copy_from_slice(sample.payload()))
                .map_err(|e| TransportError::Decode {
                    what: "WeightChunk",
                    reason: e.to_string(),
                })?;
            drop(sample);
            // The assembler checks totals and the CRC even for a single chunk.
            if let Some(w) = Assembler::new().push(chunk)? {
                if w.version > self.have_version {
                    newest = Some(w);
                }
            }
        }
        if let Some(w) = &newest {
            self.have_version = w.version;
        }
        Ok(newest)
    }
}

impl WeightSubscriber for ShmWeightSubscriber {
    fn latest(&mut self, timeout: Duration) -> Result<Option<Weights>, TransportError> {
        if let Some(w) = self.take_newest()? {
            return Ok(Some(w));
        }
        if timeout.is_zero() {
            return Ok(None);
        }
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            wait_events(&self.listener, left, "wait for weights")?;
            if let Some(w) = self.take_newest()? {
                return Ok(Some(w));
            }
        }
    }
}
