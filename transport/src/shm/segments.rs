//! Segments over iceoryx2, the actor's side: the `P/segments` service both sides
//! open, and the actor's [`ShmSegmentSender`], which publishes a segment and waits
//! for its ack on the actor's own `P/acks/<actor>` service. The learner's side is
//! [`super::segment_ingest`].

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use descrl_proto::v1::{Ack, Segment};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::Service;
use prost::Message;

use super::{
    check_shm_space, event_service, grown, open_node, publish_sized, shm_err, wait_events,
    ShmConfig,
};
use crate::interface::{SegmentSender, TransportError};

pub(super) fn segment_service<S: Service>(
    node: &Node<S>,
    cfg: &ShmConfig,
) -> Result<PortFactory<S, [u8], u64>, TransportError> {
    node.service_builder(&cfg.name("segments")?)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .max_publishers(cfg.max_actors)
        .max_subscribers(1)
        .subscriber_max_buffer_size(cfg.window)
        // The samples the learner holds, and one more being copied out.
        .subscriber_max_borrowed_samples(held_per_actor(cfg) + 1)
        .history_size(0)
        .enable_safe_overflow(false)
        .max_nodes(cfg.max_actors + 2)
        .open_or_create()
        .map_err(|e| shm_err(format!("service `{}/segments`", cfg.prefix), e))
}

pub(super) fn ack_service<S: Service>(
    node: &Node<S>,
    cfg: &ShmConfig,
    actor: u64,
) -> Result<PortFactory<S, [u8], ()>, TransportError> {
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

/// Samples of one actor the learner may hold in place (decoded, not copied).
pub(super) fn held_per_actor(cfg: &ShmConfig) -> usize {
    cfg.window.max(1)
}

/// Slices a publisher of the segment service maps at most: one per buffered,
/// borrowed (held in place, or being copied out) and loaned sample.
fn slices_per_publisher(cfg: &ShmConfig) -> u64 {
    (cfg.window + held_per_actor(cfg) + 1 + 1) as u64
}

/// An actor's segment sender over shared memory.
pub struct ShmSegmentSender {
    actor_id: u64,
    cfg: ShmConfig,
    service: PortFactory<ipc::Service, [u8], u64>,
    publisher: Publisher<ipc::Service, [u8], u64>,
    notifier: Notifier<ipc::Service>,
    acks: Subscriber<ipc::Service, [u8], ()>,
    ack_listener: Listener<ipc::Service>,
    pending: VecDeque<Ack>,
    in_flight: usize,
    checked_slice: usize,
    _ack_service: PortFactory<ipc::Service, [u8], ()>,
    node: Node<ipc::Service>,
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
            node,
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
        // Flow control: at most `window` un-acked segments, the subscriber's buffer.
        let mut waiting_since = None;
        while self.in_flight >= self.cfg.window {
            let start = *waiting_since.get_or_insert_with(Instant::now);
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
                // No ack for a while. A learner that died leaves its subscriber behind
                // until its node is cleaned up: clean, and see whether it is still
                // there. One that is alive is only busy (its queue is full): wait on,
                // that is the back-pressure.
                let _ = self.node.try_cleanup_dead_nodes();
                if self.service.dynamic_config().number_of_subscribers() == 0 {
                    return Err(TransportError::Closed(
                        "learner's segment subscriber (its node died)",
                    ));
                }
                tracing::warn!(
                    in_flight = self.in_flight,
                    waited_s = start.elapsed().as_secs_f64(),
                    "the learner is alive but has acked none of the segments in flight; waiting"
                );
                waiting_since = Some(Instant::now());
            }
            wait_events(
                &self.ack_listener,
                Duration::from_millis(50),
                "wait for acks",
            )?;
        }
        let len = segment.encoded_len();
        if grown(len) > self.checked_slice {
            // The publisher is about to map a bigger data segment: check first.
            let need = slices_per_publisher(&self.cfg) * grown(len) as u64;
            check_shm_space(&self.cfg.shm_dir, need)?;
            self.checked_slice = grown(len);
        }
        publish_sized(&self.publisher, &segment, len, self.actor_id, "segment")?;
        self.in_flight += 1;
        self.notifier
            .notify()
            .map_err(|e| shm_err("notify learner", e))?;
        Ok(())
    }

    /// One pass over the ack subscriber (the default would make one per ack).
    fn drain_acks(&mut self) -> Result<Vec<Ack>, TransportError> {
        self.drain()?;
        Ok(self.pending.drain(..).collect())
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
            wait_events(&self.ack_listener, left, "wait for acks")?;
        }
    }
}
