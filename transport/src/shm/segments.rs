//! Segments over iceoryx2: the actor's [`ShmSegmentSender`] and the learner's
//! [`ShmIngest`] thread, with acks flowing back on a per-actor service.
//!
//! The learner decodes each segment in place: its tensors' `Bytes` point into the
//! actor's shared-memory sample, which goes back to the actor's pool when the learner
//! drops the segment (an actor cannot write a sample it has sent, so what was
//! validated is what the learner reads). Copying a segment out cost the learner as
//! much as the actor's encoding, and it was the slower side. So that a learner holding
//! segments never starves an actor of samples, it holds at most
//! [`ShmConfig::window`] of each actor's samples at once; past that, a segment is
//! copied out into a reused buffer ([`ReceiveBuffers`]) and its sample returned at
//! once.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::{Buf, Bytes};
use descrl_proto::v1::{Ack, AckCode, Segment};
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::Service;
use prost::Message;

use super::{
    check_shm_space, event_service, grown, open_node, open_node_of, publish, publish_sized,
    shm_err, ShmConfig,
};
use crate::ingest::{Ingest, Via};
use crate::interface::{SegmentSender, TransportError};

/// The learner's side runs on `ipc_threadsafe`: the samples it holds are dropped on
/// the learner's thread, not the ingest thread that received them. Both variants
/// share one shared-memory layout, so actors stay on plain `ipc`.
type Learner = ipc_threadsafe::Service;

fn segment_service<S: Service>(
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

fn ack_service<S: Service>(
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
fn held_per_actor(cfg: &ShmConfig) -> usize {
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
    publisher: Publisher<Learner, [u8], ()>,
    notifier: Notifier<Learner>,
    _service: PortFactory<Learner, [u8], ()>,
}

fn run_ingest(
    cfg: ShmConfig,
    ingest: Ingest,
    stop: Arc<AtomicBool>,
    ready: flume::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let setup = || -> Result<_, TransportError> {
        let node = open_node_of::<Learner>("descrl-learner-ingest")?;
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
    let mut holds = Holds::new(held_per_actor(&cfg), cfg.max_actors);
    let buffers = ReceiveBuffers::default();
    while !stop.load(Ordering::Acquire) {
        listener
            .timed_wait(|_| {}, Duration::from_millis(50))
            .map_err(|e| shm_err("wait for segments", e))?;
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| shm_err("receive segment", e))?
        {
            let actor = *sample.user_header();
            let bytes = match holds.try_hold(&sample) {
                Some(held) => Bytes::from_owner(HeldSample {
                    sample: Some(sample),
                    held,
                }),
                // This actor's samples held in place are used up: one copy out, and
                // the sample goes back to the actor's pool at once.
                None => {
                    let copy = buffers.copy_out(sample.payload());
                    drop(sample);
                    copy
                }
            };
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
    node: &Node<Learner>,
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
    node: &Node<Learner>,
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

/// How many samples of each publisher (actor) the learner holds in place. Only the
/// ingest thread adds to a count; whoever drops a held segment's last part takes one
/// off.
struct Holds {
    per_publisher: HashMap<UniquePublisherId, Arc<AtomicUsize>>,
    limit: usize,
    max_actors: usize,
}

impl Holds {
    fn new(limit: usize, max_actors: usize) -> Self {
        Holds {
            per_publisher: HashMap::new(),
            limit,
            max_actors,
        }
    }

    /// Counts `sample` as held and returns its publisher's count, or `None` when that
    /// publisher's samples held are at the limit.
    fn try_hold(&mut self, sample: &Sample<Learner, [u8], u64>) -> Option<Arc<AtomicUsize>> {
        if self.per_publisher.len() > 2 * self.max_actors {
            // Actors come and go: forget publishers none of whose samples are held.
            self.per_publisher
                .retain(|_, held| held.load(Ordering::Acquire) > 0);
        }
        let held = self.per_publisher.entry(sample.origin()).or_default();
        if held.load(Ordering::Acquire) >= self.limit {
            return None;
        }
        held.fetch_add(1, Ordering::AcqRel);
        Some(held.clone())
    }
}

/// A segment's sample, held in place while any part of the segment lives.
struct HeldSample {
    /// `Some` until dropped; taken out first so the count drops after the sample.
    sample: Option<Sample<Learner, [u8], u64>>,
    held: Arc<AtomicUsize>,
}

impl AsRef<[u8]> for HeldSample {
    fn as_ref(&self) -> &[u8] {
        self.sample.as_ref().map_or(&[], |s| s.payload())
    }
}

impl Drop for HeldSample {
    fn drop(&mut self) {
        // Return the sample first: the ingest thread may hold another of this
        // publisher's as soon as the count drops.
        drop(self.sample.take());
        self.held.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Most bytes of idle receive buffers [`ReceiveBuffers`] keeps for reuse: a learner
/// batch of small segments, or a few of the largest.
const IDLE_BUFFER_BYTES: usize = 64 << 20;

/// The buffers segments are copied into out of shared memory (when their actor's
/// samples held in place are used up), reused once the learner drops every part of
/// a segment.
///
/// A fresh allocation per segment costs more than the copy itself: glibc hands
/// segments of 1 MiB and up out of freshly mapped pages (a page fault and a zeroed
/// page per 4 KiB) and consolidates its free lists for the smaller ones. A buffer that
/// comes back is mapped and warm. Idle buffers are capped at [`IDLE_BUFFER_BYTES`]
/// so a burst of large segments does not pin memory for good.
#[derive(Clone, Default)]
struct ReceiveBuffers {
    idle: Arc<Mutex<IdleBuffers>>,
}

#[derive(Default)]
struct IdleBuffers {
    buffers: Vec<Vec<u8>>,
    bytes: usize,
}

/// A receive buffer on loan to a [`Bytes`]; goes back to its pool on drop.
struct Loaned {
    buffer: Vec<u8>,
    pool: ReceiveBuffers,
}

impl AsRef<[u8]> for Loaned {
    fn as_ref(&self) -> &[u8] {
        &self.buffer
    }
}

impl Drop for Loaned {
    fn drop(&mut self) {
        self.pool.give_back(std::mem::take(&mut self.buffer));
    }
}

impl ReceiveBuffers {
    /// A copy of `payload` in a reused buffer (a new one when none is big enough).
    fn copy_out(&self, payload: &[u8]) -> Bytes {
        let mut buffer = self.take(payload.len());
        buffer.extend_from_slice(payload);
        Bytes::from_owner(Loaned {
            buffer,
            pool: self.clone(),
        })
    }

    /// An empty buffer with room for `len` bytes.
    fn take(&self, len: usize) -> Vec<u8> {
        let reused = {
            let mut idle = self.lock();
            let found = idle.buffers.iter().rposition(|b| b.capacity() >= len);
            found.map(|i| {
                let b = idle.buffers.swap_remove(i);
                idle.bytes -= b.capacity();
                b
            })
        };
        reused.unwrap_or_else(|| Vec::with_capacity(len))
    }

    fn give_back(&self, mut buffer: Vec<u8>) {
        buffer.clear();
        let mut idle = self.lock();
        if idle.bytes + buffer.capacity() <= IDLE_BUFFER_BYTES {
            idle.bytes += buffer.capacity();
            idle.buffers.push(buffer);
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, IdleBuffers> {
        // A panic while holding the lock leaves the list valid: keep using it.
        self.idle.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Held samples are counted per publisher up to the limit; the count drops only
    /// once the last `Bytes` of a held segment is gone.
    #[test]
    fn holds_count_per_publisher_and_free_a_slot_when_the_last_part_drops() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let cfg = ShmConfig::new(format!("descrl-unit/holds-{}-{nanos}", std::process::id()));
        let node = open_node_of::<Learner>("descrl-unit-holds").expect("node");
        let service = segment_service(&node, &cfg).expect("service");
        let subscriber = service.subscriber_builder().create().expect("subscriber");
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(64)
            .create()
            .expect("publisher");
        let send = |byte: u8| {
            let mut sample = publisher.loan_slice(8).expect("loan");
            sample.payload_mut().fill(byte);
            sample.send().expect("send");
        };
        let mut holds = Holds::new(2, cfg.max_actors);
        let mut held = Vec::new();
        for byte in 1..=3 {
            send(byte);
            let sample = subscriber.receive().expect("ok").expect("a sample");
            match holds.try_hold(&sample) {
                Some(count) => held.push(Bytes::from_owner(HeldSample {
                    sample: Some(sample),
                    held: count,
                })),
                None => assert_eq!(byte, 3, "only the third is past the limit"),
            }
        }
        assert_eq!(held.len(), 2);
        let part = held[0].slice(2..4);
        drop(held.remove(0));
        send(4);
        let sample = subscriber.receive().expect("ok").expect("a sample");
        assert!(
            holds.try_hold(&sample).is_none(),
            "a part of the first segment still lives"
        );
        drop(sample);
        assert_eq!(&part[..], &[1, 1]);
        drop(part);
        send(5);
        let sample = subscriber.receive().expect("ok").expect("a sample");
        assert!(
            holds.try_hold(&sample).is_some(),
            "the first one's slot is free"
        );
        assert_eq!(&held[0][..], &[2; 8]);
    }
}
