//! The learner's side of segment transport: one bounded queue that every transport
//! feeds, after the same checks.
//!
//! A segment that arrives over gRPC or over shared memory goes through
//! [`Ingest::offer`]: spec validation ([`crate::validate`]), then the learner's own
//! [`SegmentGate`] (known actor, policy version), then the bounded queue. The queue
//! is the back-pressure: when the learner falls behind, `offer` waits, the transport
//! stops reading, and the actors' sends wait in turn. The learner reads accepted
//! segments from the [`SegmentReceiver`]. Every segment gets an [`Ack`].

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use descrl_proto::v1::{Ack, AckCode, Segment};

use crate::journal::Journal;
use crate::spec::SegmentSpec;
use crate::validate::validate_segment;

/// Which transport a segment came over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    Grpc,
    Shm,
}

/// A refused segment: the code and the reason sent back in its [`Ack`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    pub code: AckCode,
    /// Short label of the cause for metrics (`shape`, `dtype`, `non_finite`,
    /// `unregistered_actor`, `future_version`, `stale`, ...).
    pub kind: &'static str,
    pub reason: String,
}

impl Rejection {
    pub fn invalid(kind: &'static str, reason: impl Into<String>) -> Self {
        Rejection {
            code: AckCode::InvalidArgument,
            kind,
            reason: reason.into(),
        }
    }
}

/// Checks that need the learner's state (registered actors, policy version, lag).
pub trait SegmentGate: Send + Sync {
    /// `Ok` to accept; a rejection otherwise. Runs after spec validation.
    fn check(&self, segment: &Segment) -> Result<(), Rejection>;
}

/// A segment that passed every check.
#[derive(Debug)]
pub struct Received {
    pub segment: Segment,
    pub via: Via,
    pub received_at: Instant,
}

/// Counts of what the ingest saw, by outcome.
#[derive(Debug, Default)]
pub struct IngestStats {
    pub accepted: AtomicU64,
    pub invalid: AtomicU64,
    pub stale: AtomicU64,
    pub unavailable: AtomicU64,
}

impl IngestStats {
    fn count(&self, code: AckCode) {
        let c = match code {
            AckCode::Ok => &self.accepted,
            AckCode::Stale => &self.stale,
            AckCode::Unavailable => &self.unavailable,
            AckCode::InvalidArgument | AckCode::Unspecified => &self.invalid,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }
}

/// Whether the queue still takes segments, and how many offers are on their way in
/// (see [`SegmentReceiver::close`]).
#[derive(Debug, Default)]
struct Door {
    closed: AtomicBool,
    offering: AtomicUsize,
}

/// An offer on its way in, from before the door's check until its segment is queued
/// or refused.
struct Entering<'a>(&'a Door);

impl Door {
    /// `None` once the door is closed: the offer is refused. The count goes up before
    /// the check, so [`SegmentReceiver::close`] sees every offer that passed it.
    fn enter(&self) -> Option<Entering<'_>> {
        self.offering.fetch_add(1, Ordering::SeqCst);
        let e = Entering(self);
        (!self.closed.load(Ordering::SeqCst)).then_some(e)
    }
}

impl Drop for Entering<'_> {
    fn drop(&mut self) {
        self.0.offering.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The checking front of the ingest queue. Cheap to clone; one per transport.
#[derive(Clone)]
pub struct Ingest {
    spec: Arc<SegmentSpec>,
    gate: Option<Arc<dyn SegmentGate>>,
    queue: flume::Sender<Received>,
    stats: Arc<IngestStats>,
    door: Arc<Door>,
    /// Every receipt's outcome, one line each (`--journal`).
    journal: Option<Journal>,
}

/// Where the learner reads accepted segments.
pub struct SegmentReceiver {
    queue: flume::Receiver<Received>,
    stats: Arc<IngestStats>,
    door: Arc<Door>,
}

impl Ingest {
    /// A checking front and its receiver; the queue holds at most `capacity`
    /// segments.
    pub fn new(
        spec: SegmentSpec,
        gate: Option<Arc<dyn SegmentGate>>,
        capacity: usize,
    ) -> (Ingest, SegmentReceiver) {
        let (tx, rx) = flume::bounded(capacity.max(1));
        let stats = Arc::new(IngestStats::default());
        let door = Arc::new(Door::default());
        (
            Ingest {
                spec: Arc::new(spec),
                gate,
                queue: tx,
                stats: stats.clone(),
                door: door.clone(),
                journal: None,
            },
            SegmentReceiver {
                queue: rx,
                stats,
                door,
            },
        )
    }

    /// Books every receipt in `journal`: `{"ev":"in","actor","seg","ok","kind"}`.
    pub fn with_journal(mut self, journal: Option<Journal>) -> Ingest {
        self.journal = journal;
        self
    }

    /// The spec segments are checked against.
    pub fn spec(&self) -> &SegmentSpec {
        &self.spec
    }

    /// Spec validation, then the gate. The reason names the segment and the field.
    pub fn check(&self, seg: &Segment) -> Result<(), Rejection> {
        validate_segment(seg, &self.spec).map_err(|e| {
            Rejection::invalid(
                e.kind(),
                format!(
                    "segment {} from actor {}: {e}",
                    seg.segment_id, seg.actor_id
                ),
            )
        })?;
        if let Some(gate) = &self.gate {
            gate.check(seg)?;
        }
        Ok(())
    }

    /// Checks and queues a segment, waiting while the queue is full (async side).
    pub async fn offer(&self, seg: Segment, via: Via) -> Ack {
        let (actor_id, segment_id) = (seg.actor_id, seg.segment_id);
        let Some(_entering) = self.door.enter() else {
            return self.ack(actor_id, segment_id, Err(closed()));
        };
        let outcome = match self.check(&seg) {
            Ok(()) => {
                self.count_in(&seg);
                let sent = self.queue.send_async(received(seg, via)).await;
                self.settle(sent.map_err(|_| closed()))
            }
            Err(r) => Err(r),
        };
        self.ack(actor_id, segment_id, outcome)
    }

    /// Counts a segment accepted before it enters the queue: the learner may take it
    /// out (and count it trained or dropped) before the sender's thread runs again,
    /// and its ledger must never see more segments out than in. The journal books it
    /// then too, for the same reason.
    fn count_in(&self, seg: &Segment) {
        self.stats.accepted.fetch_add(1, Ordering::Relaxed);
        self.book(seg.actor_id, seg.segment_id, None);
    }

    /// Takes the count back when the queue refused the segment after all (the
    /// journal's later line for it says so: the last line of a segment counts).
    fn settle(&self, sent: Result<(), Rejection>) -> Result<(), Rejection> {
        if sent.is_err() {
            self.stats.accepted.fetch_sub(1, Ordering::Relaxed);
        }
        sent
    }

    fn book(&self, actor_id: u64, segment_id: u64, refused: Option<&'static str>) {
        if let Some(j) = &self.journal {
            j.write(serde_json::json!({
                "ev": "in",
                "actor": actor_id,
                "seg": segment_id,
                "ok": refused.is_none(),
                "kind": refused.unwrap_or(""),
            }));
        }
    }

    /// Checks and queues a segment, blocking while the queue is full (thread side)
    /// until `stop` is set: a transport thread that is told to stop while the learner
    /// no longer reads (it is shutting down, or left on an error) gets "closed" instead
    /// of waiting for a reader that never comes.
    pub fn offer_blocking(&self, seg: Segment, via: Via, stop: &AtomicBool) -> Ack {
        let (actor_id, segment_id) = (seg.actor_id, seg.segment_id);
        let Some(_entering) = self.door.enter() else {
            return self.ack(actor_id, segment_id, Err(closed()));
        };
        let outcome = match self.check(&seg) {
            Ok(()) => {
                self.count_in(&seg);
                let mut item = received(seg, via);
                let sent = loop {
                    match self.queue.send_timeout(item, Duration::from_millis(50)) {
                        Ok(()) => break Ok(()),
                        Err(flume::SendTimeoutError::Timeout(back))
                            if !stop.load(Ordering::Acquire) =>
                        {
                            item = back
                        }
                        Err(_) => break Err(closed()),
                    }
                };
                self.settle(sent)
            }
            Err(r) => Err(r),
        };
        self.ack(actor_id, segment_id, outcome)
    }

    /// An ack for a segment that could not even be decoded.
    /// Refuses `seg` before it is looked at (counted under `kind`).
    pub fn refuse(&self, seg: &Segment, kind: &'static str, reason: String) -> Ack {
        self.ack(
            seg.actor_id,
            seg.segment_id,
            Err(Rejection::invalid(kind, reason)),
        )
    }

    pub fn undecodable(&self, reason: String) -> Ack {
        self.ack(0, 0, Err(Rejection::invalid("undecodable", reason)))
    }

    fn ack(&self, actor_id: u64, segment_id: u64, outcome: Result<(), Rejection>) -> Ack {
        let (code, reason) = match outcome {
            Ok(()) => (AckCode::Ok, String::new()),
            Err(r) => {
                metrics::counter!("descrl_segments_rejected_total", "reason" => r.kind)
                    .increment(1);
                self.book(actor_id, segment_id, Some(r.kind));
                (r.code, r.reason)
            }
        };
        // Accepted segments were counted as they went in (`count_in`).
        if code != AckCode::Ok {
            self.stats.count(code);
        }
        match code {
            AckCode::Ok => {}
            // Stale segments are the normal cost of acting asynchronously; they are
            // counted (`descrl_segments_rejected_total{reason="stale"}`), not shouted.
            AckCode::Stale => {
                tracing::debug!(actor_id, segment_id, %reason, "stale segment refused")
            }
            _ => tracing::warn!(actor_id, segment_id, ?code, %reason, "segment refused"),
        }
        Ack {
            actor_id,
            segment_id,
            accepted: code == AckCode::Ok,
            reason,
            code: code as i32,
        }
    }
}

fn received(segment: Segment, via: Via) -> Received {
    Received {
        segment,
        via,
        received_at: Instant::now(),
    }
}

fn closed() -> Rejection {
    Rejection {
        code: AckCode::Unavailable,
        kind: "closed",
        reason: "the learner's ingest queue is closed (shutting down)".into(),
    }
}

impl SegmentReceiver {
    /// Next accepted segment, waiting up to `timeout`; `None` on timeout or when all
    /// transports are gone.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<Received> {
        self.queue.recv_timeout(timeout).ok()
    }

    /// Next accepted segment (async); `None` when all transports are gone.
    pub async fn recv(&self) -> Option<Received> {
        self.queue.recv_async().await.ok()
    }

    /// Closes the door and takes out everything that got in: from here on every offer
    /// is refused ("closed", `Unavailable`), and the offers already past the door are
    /// waited for. What comes back is every accepted segment no one has taken, so a
    /// learner that stops can book each one (nothing is accepted after it looked).
    pub fn close(&self) -> Vec<Received> {
        self.door.closed.store(true, Ordering::SeqCst);
        let mut out = Vec::new();
        loop {
            out.extend(self.queue.try_iter());
            if self.door.offering.load(Ordering::SeqCst) == 0 && self.queue.is_empty() {
                return out;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Segments waiting in the queue (a metric: queue depth).
    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// Counts by outcome.
    pub fn stats(&self) -> &IngestStats {
        &self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixture::{segment_for, spec_of_size};

    struct NoActor7;
    impl SegmentGate for NoActor7 {
        fn check(&self, s: &Segment) -> Result<(), Rejection> {
            if s.actor_id == 7 {
                return Err(Rejection::invalid(
                    "unregistered_actor",
                    "actor 7 is not registered",
                ));
            }
            Ok(())
        }
    }

    /// A transport thread blocked on a full queue ends when told to stop, even while
    /// the receiver is alive but no longer read (the learner leaving on an error used
    /// to hang in the shared-memory ingest's join).
    #[test]
    fn a_blocked_offer_ends_when_told_to_stop() {
        let spec = spec_of_size(2048, 2, 1);
        let (ingest, _rx) = Ingest::new(spec.clone(), None, 1);
        let seg = segment_for(&spec, 1, 0).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        assert!(ingest.offer_blocking(seg.clone(), Via::Shm, &stop).accepted);
        let (i, s) = (ingest.clone(), stop.clone());
        let blocked = std::thread::spawn(move || i.offer_blocking(seg, Via::Shm, &s));
        std::thread::sleep(Duration::from_millis(200));
        assert!(!blocked.is_finished(), "the queue is full: the offer waits");
        stop.store(true, Ordering::Release);
        let ack = blocked.join().unwrap();
        assert!(!ack.accepted);
        assert_eq!(ack.code(), AckCode::Unavailable);
    }

    /// Found by the chaos soak: the learner emptied the queue at its end while the
    /// transports still ran, and a segment offered in between was accepted, acked and
    /// then neither trained nor counted. Closing takes everything in, waits for an offer
    /// already past the door (here one blocked on a full queue), and refuses the rest.
    #[test]
    fn close_takes_every_accepted_segment_and_refuses_all_after_it() {
        let spec = spec_of_size(2048, 2, 1);
        let (ingest, rx) = Ingest::new(spec.clone(), None, 1);
        let no_stop = Arc::new(AtomicBool::new(false));
        let seg = |id| segment_for(&spec, 1, id).unwrap();
        assert!(ingest.offer_blocking(seg(0), Via::Shm, &no_stop).accepted);
        let (i, s, second) = (ingest.clone(), no_stop.clone(), seg(1));
        let waiting = std::thread::spawn(move || i.offer_blocking(second, Via::Shm, &s));
        std::thread::sleep(Duration::from_millis(100));
        assert!(
            !waiting.is_finished(),
            "the queue is full: the second offer waits"
        );
        let drained: Vec<u64> = rx.close().iter().map(|r| r.segment.segment_id).collect();
        assert!(waiting.join().unwrap().accepted);
        assert_eq!(drained, [0, 1], "both accepted segments come out");
        for via in [Via::Shm, Via::Grpc] {
            let ack = ingest.offer_blocking(seg(2), via, &no_stop);
            assert!(!ack.accepted);
            assert_eq!(ack.code(), AckCode::Unavailable);
        }
        let late = block_on(ingest.offer(seg(3), Via::Grpc));
        assert_eq!(late.code(), AckCode::Unavailable);
        assert!(rx.recv_timeout(Duration::ZERO).is_none());
        assert_eq!(rx.stats().accepted.load(Ordering::Relaxed), 2);
    }

    fn block_on<F: std::future::Future>(f: F) -> F::Output {
        tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap()
            .block_on(f)
    }

    #[test]
    fn accepts_valid_refuses_bad_and_counts() {
        let spec = spec_of_size(2048, 2, 1);
        let (ingest, rx) = Ingest::new(spec.clone(), Some(Arc::new(NoActor7)), 4);
        let good = segment_for(&spec, 1, 0).unwrap();
        let ack = ingest.offer_blocking(good.clone(), Via::Shm, &AtomicBool::new(false));
        assert!(ack.accepted);
        assert_eq!(ack.code(), AckCode::Ok);

        let mut bad = good.clone();
        bad.segment_id = 1;
        bad.rewards = None;
        let ack = ingest.offer_blocking(bad, Via::Shm, &AtomicBool::new(false));
        assert!(!ack.accepted);
        assert_eq!(ack.code(), AckCode::InvalidArgument);
        assert_eq!(
            ack.reason,
            "segment 1 from actor 1: rewards: missing; expected f32 [2, 1]"
        );

        let mut stranger = good;
        stranger.actor_id = 7;
        let ack = ingest.offer_blocking(stranger, Via::Grpc, &AtomicBool::new(false));
        assert_eq!(ack.reason, "actor 7 is not registered");

        let got = rx
            .recv_timeout(Duration::from_millis(10))
            .expect("one queued");
        assert_eq!(got.segment.segment_id, 0);
        assert!(rx.recv_timeout(Duration::from_millis(10)).is_none());
        assert_eq!(rx.stats().accepted.load(Ordering::Relaxed), 1);
        assert_eq!(rx.stats().invalid.load(Ordering::Relaxed), 2);
    }
}
