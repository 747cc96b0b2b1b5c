//! Every segment an actor ships, and what became of it: accepted or refused by the
//! learner (its ack), or never acknowledged (the connection went away with it in
//! flight, or the run ended). `sent = accepted + refused + unacked` at every session's
//! end; the learner's own summary accounts for what it accepted (trained or dropped,
//! each by reason), so the two ends together show that nothing went missing silently.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use descrl_proto::v1::{Ack, Segment};
use descrl_transport::journal::Journal;
use descrl_transport::{SegmentSender, TransportError};

/// The counts of one actor's life (all its sessions).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Ledger {
    pub sent: u64,
    pub accepted: u64,
    pub refused: u64,
    /// Sent but not acknowledged when their session ended.
    pub unacked: u64,
}

/// A segment sender that books every send and ack in a shared [`Ledger`]; what is
/// still in flight when it is dropped (the session ended) is booked as unacked.
/// With a journal, each send is booked before it is tried (`sent`, or `send_failed`
/// after), and each ack as it comes (`ack`), by actor and segment id.
pub struct Counted {
    inner: Box<dyn SegmentSender>,
    ledger: Arc<Mutex<Ledger>>,
    in_flight: u64,
    journal: Option<Journal>,
}

impl Counted {
    pub fn new(
        inner: Box<dyn SegmentSender>,
        ledger: Arc<Mutex<Ledger>>,
        journal: Option<Journal>,
    ) -> Counted {
        Counted {
            inner,
            ledger,
            in_flight: 0,
            journal,
        }
    }

    /// Segments sent and not yet acknowledged.
    pub fn in_flight(&self) -> u64 {
        self.in_flight
    }

    fn note(&self, ev: &str, actor: u64, seg: u64, ok: Option<bool>) {
        if let Some(j) = &self.journal {
            j.write(serde_json::json!({"ev": ev, "actor": actor, "seg": seg, "ok": ok}));
        }
    }

    fn book(&mut self, ack: &Ack) {
        self.note("ack", ack.actor_id, ack.segment_id, Some(ack.accepted));
        self.in_flight = self.in_flight.saturating_sub(1);
        let mut l = self.ledger.lock().unwrap_or_else(|p| p.into_inner());
        if ack.accepted {
            l.accepted += 1;
        } else {
            l.refused += 1;
        }
    }
}

impl SegmentSender for Counted {
    fn send(&mut self, segment: Segment) -> Result<(), TransportError> {
        let (actor, seg) = (segment.actor_id, segment.segment_id);
        self.note("sent", actor, seg, None);
        if let Err(e) = self.inner.send(segment) {
            self.note("send_failed", actor, seg, None);
            return Err(e);
        }
        self.in_flight += 1;
        self.ledger.lock().unwrap_or_else(|p| p.into_inner()).sent += 1;
        metrics::counter!("descrl_actor_segments_sent_total").increment(1);
        Ok(())
    }

    fn recv_ack(&mut self, timeout: Duration) -> Result<Option<Ack>, TransportError> {
        let ack = self.inner.recv_ack(timeout)?;
        if let Some(a) = &ack {
            self.book(a);
        }
        Ok(ack)
    }

    fn drain_acks(&mut self) -> Result<Vec<Ack>, TransportError> {
        let acks = self.inner.drain_acks()?;
        for a in &acks {
            self.book(a);
        }
        Ok(acks)
    }
}

impl Drop for Counted {
    fn drop(&mut self) {
        if self.in_flight > 0 {
            self.ledger
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .unacked += self.in_flight;
            metrics::counter!("descrl_actor_segments_unacked_total").increment(self.in_flight);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    /// Acks what it was sent, in order, once told to.
    #[derive(Default)]
    struct Echo {
        sent: VecDeque<Segment>,
        release: usize,
    }

    impl SegmentSender for Echo {
        fn send(&mut self, segment: Segment) -> Result<(), TransportError> {
            self.sent.push_back(segment);
            Ok(())
        }
        fn recv_ack(&mut self, _: Duration) -> Result<Option<Ack>, TransportError> {
            if self.release == 0 {
                return Ok(None);
            }
            self.release -= 1;
            Ok(self.sent.pop_front().map(|s| Ack {
                accepted: s.segment_id % 2 == 0,
                ..Default::default()
            }))
        }
    }

    #[test]
    fn every_segment_ends_accepted_refused_or_unacked() {
        let ledger = Arc::new(Mutex::new(Ledger::default()));
        let mut c = Counted::new(
            Box::new(Echo {
                release: 3,
                ..Default::default()
            }),
            ledger.clone(),
            None,
        );
        for id in 0..5 {
            c.send(Segment {
                segment_id: id,
                ..Default::default()
            })
            .unwrap();
        }
        assert_eq!(c.drain_acks().unwrap().len(), 3);
        drop(c);
        let l = *ledger.lock().unwrap();
        assert_eq!(
            l,
            Ledger {
                sent: 5,
                accepted: 2,
                refused: 1,
                unacked: 2
            }
        );
    }
}
