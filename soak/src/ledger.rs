//! The soak's ledger: what became of every segment the actors made and every label
//! request they made, from the services' journals (`descrl-learner train --journal`,
//! `descrl-actor --journal`), segment by segment.
//!
//! A journal outlives a SIGKILL (see `descrl_transport::journal`), so a killed
//! process's last moments are in it, and the next incarnation of the same service
//! appends after a `start` line. Each segment (actor id, segment id) ends in exactly
//! one category below; one that fits none, or two, is *unaccounted* and named, and a
//! soak whose ledger has any fails.
//!
//! Not here: running the soak (`driver`), the report's layout (`main`).

use std::collections::{BTreeMap, HashMap, HashSet};

use serde_json::Value;

/// (actor id, segment id): unique over a soak (actor ids start from the learner's
/// start time in microseconds, so a restarted learner gives new ones).
pub type Key = (u64, u64);

/// The balance of one soak.
#[derive(Debug, Default)]
pub struct Ledger {
    /// Segments the actors made.
    pub made: u64,
    /// What became of them, by category; sums to `made` less the unaccounted.
    pub segments: BTreeMap<String, u64>,
    /// Label requests the actors made.
    pub labels_requested: u64,
    /// What became of them; sums to `labels_requested` less the unaccounted.
    pub labels: BTreeMap<String, u64>,
    /// Answers that came after their request had ended (timed out or reset): not an
    /// outcome of their own.
    pub labels_late: u64,
    /// Everything that does not balance, one line each (the first 20 kept).
    pub unaccounted: Vec<String>,
    pub unaccounted_count: u64,
    /// Weight versions the learner published, and how many held a NaN or ∞.
    pub weight_versions: u64,
    pub weight_versions_non_finite: u64,
    /// The learner's lives: the update it started from, its first and last update,
    /// whether it ended by itself (else it was killed).
    pub learner_lives: Vec<Life>,
    /// Whether every life's updates followed on from the update it started at, one
    /// by one, and every restart went on from at most where the last life got to.
    pub updates_continuous: bool,
    /// Lines of any journal that did not parse (a line cut short).
    pub broken_lines: usize,
}

/// One incarnation of the learner.
#[derive(Debug, Clone, PartialEq)]
pub struct Life {
    pub start_update: u64,
    pub first_update: Option<u64>,
    pub last_update: Option<u64>,
    pub ended: bool,
}

impl Ledger {
    fn fault(&mut self, what: String) {
        self.unaccounted_count += 1;
        if self.unaccounted.len() < 20 {
            self.unaccounted.push(what);
        }
    }

    fn segment(&mut self, category: &str) {
        *self.segments.entry(category.to_string()).or_default() += 1;
    }

    fn label(&mut self, category: &str, n: u64) {
        if n > 0 {
            *self.labels.entry(category.to_string()).or_default() += n;
        }
    }

    /// Whether nothing is unaccounted and no weights were non-finite.
    pub fn balances(&self) -> bool {
        self.unaccounted_count == 0
            && self.weight_versions_non_finite == 0
            && self.segments.values().sum::<u64>() == self.made
            && self.labels.values().sum::<u64>() == self.labels_requested
            && self.broken_lines == 0
    }
}

/// Splits a journal into lives at its `start` lines (lines before the first belong to
/// none and are refused as unaccounted by the callers' checks).
fn lives(events: &[Value]) -> Vec<&[Value]> {
    let starts: Vec<usize> = events
        .iter()
        .enumerate()
        .filter(|(_, e)| e["ev"] == "start")
        .map(|(i, _)| i)
        .collect();
    starts
        .iter()
        .enumerate()
        .map(|(n, &i)| &events[i..starts.get(n + 1).copied().unwrap_or(events.len())])
        .collect()
}

fn key(e: &Value) -> Option<Key> {
    Some((e["actor"].as_u64()?, e["seg"].as_u64()?))
}

fn keys(e: &Value) -> Vec<Key> {
    e["segs"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some((p[0].as_u64()?, p[1].as_u64()?)))
                .collect()
        })
        .unwrap_or_default()
}

/// What the learner's journal says of each segment it saw.
#[derive(Default)]
struct LearnerBook {
    /// The last receipt line of a segment: its life, and `None` if accepted or the
    /// refusal's kind.
    receipts: HashMap<Key, (usize, Option<String>)>,
    /// Trained: the life and the update.
    trained: HashMap<Key, (usize, u64)>,
    dropped: HashMap<Key, (usize, String)>,
    lives: Vec<Life>,
}

fn read_learner(events: &[Value], ledger: &mut Ledger) -> LearnerBook {
    let mut book = LearnerBook::default();
    for (n, life) in lives(events).into_iter().enumerate() {
        let mut l = Life {
            start_update: life[0]["update"].as_u64().unwrap_or(0),
            first_update: None,
            last_update: None,
            ended: false,
        };
        for e in life {
            match e["ev"].as_str().unwrap_or("") {
                "in" => {
                    if let Some(k) = key(e) {
                        let refused = (e["ok"] != true)
                            .then(|| e["kind"].as_str().unwrap_or("?").to_string());
                        book.receipts.insert(k, (n, refused));
                    }
                }
                "trained" => {
                    let u = e["update"].as_u64().unwrap_or(0);
                    l.first_update.get_or_insert(u);
                    l.last_update = Some(u);
                    for k in keys(e) {
                        if book.trained.insert(k, (n, u)).is_some() {
                            ledger.fault(format!("segment {k:?} trained twice"));
                        }
                    }
                }
                "dropped" => {
                    let why = e["why"].as_str().unwrap_or("?").to_string();
                    for k in keys(e) {
                        book.dropped.insert(k, (n, why.clone()));
                    }
                }
                "weights" => {
                    ledger.weight_versions += 1;
                    if e["finite"] != true {
                        ledger.weight_versions_non_finite += 1;
                    }
                }
                "end" => l.ended = true,
                _ => {}
            }
        }
        book.lives.push(l);
    }
    book
}

/// Whether each life's updates run on one by one from its start, and each restart
/// starts at or before where the previous life got to (a checkpoint it wrote).
fn continuous(lives: &[Life], trained_updates: &[Vec<u64>]) -> bool {
    let mut ok = true;
    for (n, l) in lives.iter().enumerate() {
        let us = &trained_updates[n];
        ok &= us
            .iter()
            .enumerate()
            .all(|(i, &u)| u == l.start_update + 1 + i as u64);
        if n > 0 {
            let before = lives[n - 1]
                .last_update
                .unwrap_or(lives[n - 1].start_update);
            ok &= l.start_update <= before && l.start_update >= lives[n - 1].start_update;
        }
    }
    ok
}

/// The learner's fate of an accepted segment `k`, received in life `life`.
fn accepted_fate(book: &LearnerBook, k: Key, life: usize) -> Result<&'static str, String> {
    if let Some(&(n, u)) = book.trained.get(&k) {
        if n != life {
            return Err(format!(
                "segment {k:?} received in learner life {life}, trained in life {n}"
            ));
        }
        let undone = book
            .lives
            .get(n + 1)
            .is_some_and(|next| !book.lives[n].ended && u > next.start_update);
        return Ok(if undone {
            "trained, in updates a learner kill undid"
        } else {
            "trained"
        });
    }
    if let Some((_, why)) = book.dropped.get(&k) {
        return Ok(match why.as_str() {
            "stale_in_queue" => "dropped by the learner: stale in its queue",
            "untrainable" => "dropped by the learner: untrainable batch",
            "shutdown" => "dropped by the learner: in its queue at the end",
            _ => "dropped by the learner: other",
        });
    }
    if book.lives[life].ended {
        Err(format!(
            "segment {k:?} accepted by a learner that ended, then neither trained nor dropped"
        ))
    } else {
        Ok("accepted, in the learner's queue when it was killed")
    }
}

/// What one actor's life did with its segments and label requests.
#[derive(Default)]
struct ActorLife {
    made: Vec<Key>,
    sent: HashSet<Key>,
    send_failed: HashSet<Key>,
    acks: HashMap<Key, bool>,
    dropped: HashSet<Key>,
    waiting_at_end: HashSet<Key>,
    ended: bool,
    labels_requested: u64,
    labels_unsent: BTreeMap<&'static str, u64>,
    labels_sent: HashMap<u64, Option<String>>,
    labels_late: u64,
}

fn read_actor_life(life: &[Value], name: &str, ledger: &mut Ledger) -> ActorLife {
    let mut a = ActorLife::default();
    for e in life {
        match e["ev"].as_str().unwrap_or("") {
            "made" => a.made.extend(key(e)),
            "sent" => a.sent.extend(key(e)),
            "send_failed" => a.send_failed.extend(key(e)),
            "ack" => {
                if let Some(k) = key(e) {
                    a.acks.insert(k, e["ok"] == true);
                }
            }
            "dropped" => a.dropped.extend(keys(e)),
            "end" => {
                a.ended = true;
                a.waiting_at_end
                    .extend(keys(&serde_json::json!({"segs": e["waiting"]})));
            }
            "label" => {
                let req = e["req"].as_u64();
                match (e["out"].as_str().unwrap_or(""), req) {
                    ("requested", _) => a.labels_requested += 1,
                    ("unavailable", None) => {
                        *a.labels_unsent
                            .entry("not sent: no teacher link")
                            .or_default() += 1
                    }
                    ("busy", None) => {
                        *a.labels_unsent
                            .entry("not sent: too many in flight")
                            .or_default() += 1
                    }
                    ("failed", None) => {
                        *a.labels_unsent
                            .entry("not sent: no window (look-ahead failed)")
                            .or_default() += 1
                    }
                    ("sent", Some(id)) => {
                        if a.labels_sent.insert(id, None).is_some() {
                            ledger.fault(format!("{name}: label request {id} sent twice"));
                        }
                    }
                    ("late", Some(_)) => a.labels_late += 1,
                    // A step kept for a late answer (descrl.late_labels) that never came.
                    ("expired", Some(_)) => {
                        ledger.label("kept for a late answer that did not come in time", 1)
                    }
                    (out @ ("ok" | "failed" | "timed_out" | "reset" | "orphaned"), Some(id)) => {
                        match a.labels_sent.get_mut(&id) {
                            Some(end @ None) => *end = Some(out.to_string()),
                            Some(Some(prev)) => ledger.fault(format!(
                                "{name}: label request {id} ended twice ({prev}, then {out})"
                            )),
                            None => ledger.fault(format!(
                                "{name}: label request {id} ended ({out}) but was never sent"
                            )),
                        }
                    }
                    (out, _) => {
                        ledger.fault(format!("{name}: a label line `{out}` with request {req:?}"))
                    }
                }
            }
            _ => {}
        }
    }
    a
}

/// The fate of segment `k`, made by an actor's life `a`.
fn segment_fate(a: &ActorLife, k: Key, book: &LearnerBook) -> Result<String, String> {
    if let Some((life, refused)) = book.receipts.get(&k) {
        if !a.sent.contains(&k) {
            return Err(format!(
                "segment {k:?} received by the learner but never sent"
            ));
        }
        if let Some(&ok) = a.acks.get(&k) {
            if ok != refused.is_none() {
                return Err(format!(
                    "segment {k:?}: the actor's ack says accepted = {ok}, the learner's journal {refused:?}"
                ));
            }
        }
        return match refused {
            Some(kind) => Ok(format!("refused by the learner: {kind}")),
            None => accepted_fate(book, k, *life).map(str::to_string),
        };
    }
    if a.acks.contains_key(&k) {
        return Err(format!(
            "segment {k:?} acked, but not in the learner's journal"
        ));
    }
    Ok(if a.send_failed.contains(&k) {
        "not delivered: its send failed (the link was down)"
    } else if a.sent.contains(&k) {
        if a.ended {
            "in flight when the learner was killed or the link dropped"
        } else {
            "in flight when its actor was killed"
        }
    } else if a.dropped.contains(&k) {
        "dropped by the actor: waiting for labels at a reconnect"
    } else if a.waiting_at_end.contains(&k) {
        "held by the actor: waiting for labels when it stopped"
    } else if !a.ended {
        "held by the actor when it was killed"
    } else {
        return Err(format!(
            "segment {k:?} made by an actor that ended, then neither sent nor dropped"
        ));
    }
    .to_string())
}

fn book_labels(a: &ActorLife, name: &str, ledger: &mut Ledger) {
    ledger.labels_requested += a.labels_requested;
    ledger.labels_late += a.labels_late;
    let unsent: u64 = a.labels_unsent.values().sum();
    let mut booked = unsent + a.labels_sent.len() as u64;
    // A request and its outcome are two lines of one call: a SIGKILL between them
    // leaves one request of a killed life with neither.
    if !a.ended && a.labels_requested == booked + 1 {
        ledger.label("being made when the actor was killed", 1);
        booked += 1;
    }
    if booked != a.labels_requested {
        for _ in 0..booked.abs_diff(a.labels_requested) {
            ledger.fault(format!(
                "{name}: {} label requests, {booked} of them sent or refused",
                a.labels_requested
            ));
        }
    }
    for (&what, &n) in &a.labels_unsent {
        ledger.label(what, n);
    }
    for end in a.labels_sent.values() {
        let what = match end.as_deref() {
            Some("ok") => "labelled",
            Some("failed") => "failed: the teacher answered an error (e.g. its deadline passed) or an unreadable label",
            Some("timed_out") => "timed out: its segment shipped without it",
            Some("reset") => "forgotten at a reconnect to the learner",
            Some("orphaned") => "answered after its segment was gone",
            Some(_) => "other",
            None if a.ended => "in flight when the actor stopped",
            None => "in flight when the actor was killed",
        };
        ledger.label(what, 1);
    }
}

/// Balances the learner's journal against every actor's (name, journal).
pub fn balance(learner: &[Value], actors: &[(String, Vec<Value>)]) -> Ledger {
    let mut ledger = Ledger::default();
    let book = read_learner(learner, &mut ledger);
    let trained_updates: Vec<Vec<u64>> = lives(learner)
        .iter()
        .map(|life| {
            life.iter()
                .filter(|e| e["ev"] == "trained")
                .filter_map(|e| e["update"].as_u64())
                .collect()
        })
        .collect();
    ledger.updates_continuous = continuous(&book.lives, &trained_updates);
    ledger.learner_lives = book.lives.clone();
    let mut all_sent: HashSet<Key> = HashSet::new();
    for (name, events) in actors {
        let mut seen: HashSet<Key> = HashSet::new();
        for life in lives(events) {
            let a = read_actor_life(life, name, &mut ledger);
            for &k in &a.made {
                ledger.made += 1;
                if !seen.insert(k) {
                    ledger.fault(format!("{name}: segment {k:?} made twice"));
                    continue;
                }
                match segment_fate(&a, k, &book) {
                    Ok(c) => ledger.segment(&c),
                    Err(e) => ledger.fault(format!("{name}: {e}")),
                }
            }
            for k in &a.sent {
                if !a.made.contains(k) {
                    ledger.fault(format!("{name}: segment {k:?} sent but never made"));
                }
            }
            all_sent.extend(a.sent.iter().copied());
            book_labels(&a, name, &mut ledger);
        }
    }
    let strangers: Vec<Key> = book
        .receipts
        .keys()
        .filter(|k| !all_sent.contains(k))
        .copied()
        .collect();
    for k in strangers {
        ledger.fault(format!(
            "segment {k:?} in the learner's journal, sent by no actor"
        ));
    }
    ledger
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// Two learner lives (the first killed after update 3, the second resumed from
    /// update 2 and stopped) and two actor lives (the first killed).
    fn journals() -> (Vec<Value>, Vec<Value>) {
        let learner = vec![
            json!({"ev": "start", "update": 0}),
            json!({"ev": "in", "actor": 1, "seg": 0, "ok": true, "kind": ""}),
            json!({"ev": "in", "actor": 1, "seg": 1, "ok": true, "kind": ""}),
            json!({"ev": "trained", "update": 1, "segs": [[1, 0], [1, 1]]}),
            json!({"ev": "weights", "version": 1, "finite": true}),
            json!({"ev": "in", "actor": 1, "seg": 2, "ok": false, "kind": "stale"}),
            json!({"ev": "in", "actor": 1, "seg": 3, "ok": true, "kind": ""}),
            json!({"ev": "trained", "update": 2, "segs": [[1, 3]]}),
            json!({"ev": "in", "actor": 1, "seg": 4, "ok": true, "kind": ""}),
            json!({"ev": "trained", "update": 3, "segs": [[1, 4]]}),
            json!({"ev": "in", "actor": 1, "seg": 5, "ok": true, "kind": ""}),
            // killed here: update 3 is lost (resume from 2), segment 5 was queued
            json!({"ev": "start", "update": 2}),
            json!({"ev": "in", "actor": 2, "seg": 0, "ok": true, "kind": ""}),
            json!({"ev": "trained", "update": 3, "segs": [[2, 0]]}),
            json!({"ev": "in", "actor": 2, "seg": 1, "ok": true, "kind": ""}),
            json!({"ev": "dropped", "why": "shutdown", "segs": [[2, 1]]}),
            json!({"ev": "end", "update": 3}),
        ];
        let actor = vec![
            json!({"ev": "start"}),
            json!({"ev": "made", "actor": 1, "seg": 0}),
            json!({"ev": "sent", "actor": 1, "seg": 0}),
            json!({"ev": "made", "actor": 1, "seg": 1}),
            json!({"ev": "sent", "actor": 1, "seg": 1}),
            json!({"ev": "ack", "actor": 1, "seg": 0, "ok": true}),
            json!({"ev": "label", "out": "requested", "req": null}),
            json!({"ev": "label", "out": "sent", "req": 0}),
            json!({"ev": "label", "out": "ok", "req": 0}),
            json!({"ev": "label", "out": "requested", "req": null}),
            json!({"ev": "label", "out": "busy", "req": null}),
            json!({"ev": "label", "out": "requested", "req": null}),
            json!({"ev": "label", "out": "sent", "req": 1}),
            json!({"ev": "made", "actor": 1, "seg": 2}),
            json!({"ev": "sent", "actor": 1, "seg": 2}),
            json!({"ev": "ack", "actor": 1, "seg": 2, "ok": false}),
            json!({"ev": "made", "actor": 1, "seg": 3}),
            json!({"ev": "sent", "actor": 1, "seg": 3}),
            json!({"ev": "made", "actor": 1, "seg": 4}),
            json!({"ev": "sent", "actor": 1, "seg": 4}),
            json!({"ev": "made", "actor": 1, "seg": 5}),
            json!({"ev": "sent", "actor": 1, "seg": 5}),
            json!({"ev": "made", "actor": 1, "seg": 6}),
            json!({"ev": "sent", "actor": 1, "seg": 6}),
            json!({"ev": "made", "actor": 1, "seg": 7}),
            json!({"ev": "label", "out": "requested", "req": null}),
            // killed: request 1 in flight, request 2 being made, segment 6 in flight,
            // 7 held
            json!({"ev": "start"}),
            json!({"ev": "made", "actor": 2, "seg": 0}),
            json!({"ev": "sent", "actor": 2, "seg": 0}),
            json!({"ev": "ack", "actor": 2, "seg": 0, "ok": true}),
            json!({"ev": "made", "actor": 2, "seg": 1}),
            json!({"ev": "sent", "actor": 2, "seg": 1}),
            json!({"ev": "made", "actor": 2, "seg": 2}),
            json!({"ev": "dropped", "why": "reconnect", "segs": [[2, 2]]}),
            json!({"ev": "made", "actor": 2, "seg": 3}),
            json!({"ev": "end", "waiting": [[2, 3]], "labels_in_flight": 0}),
        ];
        (learner, actor)
    }

    #[test]
    fn every_segment_and_label_of_killed_and_resumed_services_lands_in_one_place() {
        let (learner, actor) = journals();
        let l = balance(&learner, &[("a0".into(), actor)]);
        assert_eq!(l.unaccounted, Vec::<String>::new());
        assert!(l.balances(), "{l:?}");
        assert_eq!(l.made, 12);
        let c = |k: &str| l.segments.get(k).copied().unwrap_or(0);
        assert_eq!(c("trained"), 4, "{:?}", l.segments); // 1/0, 1/1, 1/3, 2/0
        assert_eq!(c("trained, in updates a learner kill undid"), 1); // 1/4 (update 3 of life 0)
        assert_eq!(c("refused by the learner: stale"), 1);
        assert_eq!(c("accepted, in the learner's queue when it was killed"), 1);
        assert_eq!(c("dropped by the learner: in its queue at the end"), 1);
        assert_eq!(c("in flight when its actor was killed"), 1);
        assert_eq!(c("held by the actor when it was killed"), 1);
        assert_eq!(
            c("dropped by the actor: waiting for labels at a reconnect"),
            1
        );
        assert_eq!(
            c("held by the actor: waiting for labels when it stopped"),
            1
        );
        assert_eq!(l.labels_requested, 4);
        assert_eq!(l.labels["being made when the actor was killed"], 1);
        assert_eq!(l.labels["labelled"], 1);
        assert_eq!(l.labels["not sent: too many in flight"], 1);
        assert_eq!(l.labels["in flight when the actor was killed"], 1);
        assert!(l.updates_continuous);
        assert_eq!(l.learner_lives.len(), 2);
        assert_eq!((l.weight_versions, l.weight_versions_non_finite), (1, 0));
    }

    #[test]
    fn a_lost_segment_a_double_booking_or_a_disagreeing_ack_does_not_balance() {
        let (learner, actor) = journals();
        // The learner ends, but a segment it accepted is neither trained nor dropped.
        let mut lost = learner.clone();
        lost.insert(
            lost.len() - 1,
            json!({"ev": "in", "actor": 2, "seg": 9, "ok": true, "kind": ""}),
        );
        let mut a = actor.clone();
        a.insert(a.len() - 1, json!({"ev": "made", "actor": 2, "seg": 9}));
        a.insert(a.len() - 1, json!({"ev": "sent", "actor": 2, "seg": 9}));
        let l = balance(&lost, &[("a0".into(), a)]);
        assert!(!l.balances());
        assert!(
            l.unaccounted[0].contains("neither trained nor dropped"),
            "{:?}",
            l.unaccounted
        );

        // A segment trained twice.
        let mut twice = learner.clone();
        twice.insert(4, json!({"ev": "trained", "update": 2, "segs": [[1, 0]]}));
        let l = balance(&twice, &[("a0".into(), actor.clone())]);
        assert!(
            l.unaccounted[0].contains("trained twice"),
            "{:?}",
            l.unaccounted
        );
        assert!(!l.updates_continuous);

        // The actor was told "accepted", the learner's journal says refused.
        let mut disagree = actor.clone();
        disagree.insert(16, json!({"ev": "ack", "actor": 1, "seg": 3, "ok": true}));
        let mut refused = learner.clone();
        refused[6] = json!({"ev": "in", "actor": 1, "seg": 3, "ok": false, "kind": "stale"});
        refused[7] = json!({"ev": "weights", "version": 2, "finite": false});
        let l = balance(&refused, &[("a0".into(), disagree)]);
        assert!(!l.balances());
        assert_eq!(l.weight_versions_non_finite, 1);
        assert!(
            l.unaccounted
                .iter()
                .any(|u| u.contains("ack says accepted = true")),
            "{:?}",
            l.unaccounted
        );

        // A label request that vanished: requested, never sent nor refused.
        let mut vanished = actor.clone();
        vanished.insert(
            vanished.len() - 1,
            json!({"ev": "label", "out": "requested", "req": null}),
        );
        let l = balance(&learner, &[("a0".into(), vanished)]);
        assert!(!l.balances());
        assert!(
            l.unaccounted[0].contains("label requests"),
            "{:?}",
            l.unaccounted
        );

        // A segment the learner got that no actor sent.
        let mut stranger = learner.clone();
        stranger.insert(
            1,
            json!({"ev": "in", "actor": 7, "seg": 0, "ok": false, "kind": "shape"}),
        );
        let l = balance(&stranger, &[("a0".into(), actor)]);
        assert!(
            l.unaccounted[0].contains("sent by no actor"),
            "{:?}",
            l.unaccounted
        );
    }

    #[test]
    fn a_restart_ahead_of_its_last_update_or_a_gap_in_updates_is_not_continuous() {
        let life = |s, f, l| Life {
            start_update: s,
            first_update: Some(f),
            last_update: Some(l),
            ended: false,
        };
        assert!(continuous(
            &[life(0, 1, 3), life(2, 3, 5)],
            &[vec![1, 2, 3], vec![3, 4, 5]]
        ));
        assert!(!continuous(
            &[life(0, 1, 3), life(4, 5, 5)],
            &[vec![1, 2, 3], vec![5]]
        ));
        assert!(!continuous(&[life(0, 1, 4)], &[vec![1, 2, 4]]));
    }
}
