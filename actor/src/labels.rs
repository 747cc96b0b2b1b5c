//! Description windows and their labels (paper §3.3, docs/ARCHITECTURE.md §2).
//!
//! Per env a ring of the last k+1 frames (RGB, depth, semantic) and actions is kept:
//! one frame is written per step in place, nothing shifts. Every `label_stride`-th
//! step the window is sent to the teacher:
//! - past (P-DescRL): the ring's frames V_{t-k..t} (fewer after an episode start);
//! - future (F-DescRL): V_t and the next k frames along the oracle's shortest path,
//!   rendered from the scene without touching the episode;
//! - past-future (PF): V_{t-k..t+k}.
//!
//! A finished segment waits for its labels at most `label_deadline_ms`, then ships
//! with what came; missing labels stay masked. Everything that can go wrong with a
//! label is counted by reason (`descrl_actor_labels_total{outcome}`).

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use descrl_proto::v1::{LabelRequest, LabelResponse, LabelSlots, Segment, WindowMode};
use descrl_rl::config::{DescrlSection, Variant};
use descrl_rl::rollout::{labels_only_segment, KeptStep, StepHook};
use descrl_sim::obs::{names, Buffer, ObsSpec};
use descrl_sim::vec_env::BatchEnv;
use descrl_transport::journal::Journal;
use descrl_transport::label::{read_label, Label};
use descrl_transport::tensor::{from_f32, from_i64, from_u8, observation_window};

use crate::teacher_link::{NotSent, TeacherLink};

/// What becomes of label requests, for the summary line and the metrics.
#[derive(Debug, Default, Clone)]
pub struct LabelStats {
    pub requested: u64,
    pub labelled: u64,
    /// The teacher answered with an error (e.g. a window it cannot read).
    pub failed: u64,
    /// Not sent: no stream to the teacher.
    pub unavailable: u64,
    /// Not sent: too many in flight.
    pub busy: u64,
    /// Sent, but the segment shipped (deadline) before the answer.
    pub timed_out: u64,
    /// Answers for segments already shipped.
    pub late: u64,
    /// Of those, shipped after all in labels-only segments (`descrl.late_labels`),
    /// and how many such segments.
    pub late_shipped: u64,
    pub late_segments: u64,
    /// Steps kept for a late answer that did not come within `descrl.late_label_ms`.
    pub late_expired: u64,
    /// Sent, and still unanswered when the session with the learner ended (the
    /// requests are forgotten with it).
    pub reset: u64,
    /// Segments that were waiting for labels when the session ended: never shipped
    /// (they carry the old registration's id), counted
    /// (`descrl_actor_segments_dropped_total{reason="reconnect"}`).
    pub segments_dropped: u64,
    /// Labels read (on time or late) that were longer than the ADPredictor's `max_len`
    /// and cut there (their EOS lost), and all labels read: the share cut.
    pub cut: u64,
    pub read: u64,
    /// Seconds each segment waited for its labels after its last step.
    pub waits: Vec<f64>,
}

impl LabelStats {
    /// p50 and p99 of the waits, in milliseconds.
    pub fn wait_percentiles_ms(&self) -> (f64, f64) {
        let mut w = self.waits.clone();
        if w.is_empty() {
            return (0.0, 0.0);
        }
        w.sort_by(f64::total_cmp);
        let at = |q: f64| w[((w.len() - 1) as f64 * q).round() as usize] * 1e3;
        (at(0.5), at(0.99))
    }
}

/// Books a label request's step in the journal: `requested`, then `sent` (with its
/// request id) or why not (`unavailable`, `busy`, `failed`), then for a sent one its
/// end (`ok`, `failed`, `timed_out`, `reset`; `late` for an answer after its end).
fn book(journal: &Option<Journal>, out: &str, req: Option<u64>) {
    if let Some(j) = journal {
        j.write(serde_json::json!({"ev": "label", "out": out, "req": req}));
    }
}

/// The last `w` frames of one env, written in place.
struct Ring {
    w: usize,
    px: usize,
    rgb: Vec<u8>,
    depth: Vec<f32>,
    semantic: Vec<u8>,
    actions: Vec<i64>,
    /// Slot the next frame goes to.
    next: usize,
    /// Frames since the episode began, at most `w`.
    len: usize,
}

impl Ring {
    fn new(w: usize, px: usize) -> Ring {
        Ring {
            w,
            px,
            rgb: vec![0; w * px * 3],
            depth: vec![0.0; w * px],
            semantic: vec![0; w * px],
            actions: vec![0; w],
            next: 0,
            len: 0,
        }
    }

    fn push(&mut self, rgb: &[u8], depth: &[f32], semantic: &[u8], action: i64) {
        let (s, px) = (self.next, self.px);
        self.rgb[s * px * 3..(s + 1) * px * 3].copy_from_slice(rgb);
        self.depth[s * px..(s + 1) * px].copy_from_slice(depth);
        self.semantic[s * px..(s + 1) * px].copy_from_slice(semantic);
        self.actions[s] = action;
        self.next = (s + 1) % self.w;
        self.len = (self.len + 1).min(self.w);
    }

    fn clear(&mut self) {
        self.len = 0;
    }

    /// Appends the frames oldest first.
    fn copy_into(&self, out: &mut Frames) {
        let px = self.px;
        for j in 0..self.len {
            let s = (self.next + self.w - self.len + j) % self.w;
            out.rgb
                .extend_from_slice(&self.rgb[s * px * 3..(s + 1) * px * 3]);
            out.depth
                .extend_from_slice(&self.depth[s * px..(s + 1) * px]);
            out.semantic
                .extend_from_slice(&self.semantic[s * px..(s + 1) * px]);
            out.actions.push(self.actions[s]);
        }
    }
}

/// A window being put together.
#[derive(Default)]
struct Frames {
    rgb: Vec<u8>,
    depth: Vec<f32>,
    semantic: Vec<u8>,
    actions: Vec<i64>,
}

impl Frames {
    fn clear(&mut self) {
        self.rgb.clear();
        self.depth.clear();
        self.semantic.clear();
        self.actions.clear();
    }
}

/// Labels of one segment as they come in: `[T, N, L]`, soft targets `[T, N, L, K]`.
struct Slots {
    ids: Vec<i64>,
    mask: Vec<u8>,
    soft_ids: Vec<i64>,
    soft_probs: Vec<f32>,
    /// Requests sent and not answered yet.
    outstanding: usize,
}

struct Finished {
    segment: Segment,
    at: Instant,
}

/// Where the frames of the observation live.
struct Fields {
    rgb: usize,
    depth: usize,
    semantic: usize,
    resolution: usize,
}

/// Writes `label` into `slots` at token position `at` (cut to `l` tokens; with `k`
/// soft targets, the teacher's or else the hard target one-hot).
fn write_label(slots: &mut Slots, at: usize, l: usize, k: usize, label: &Label) {
    for (j, &t) in label.tokens.iter().take(l).enumerate() {
        slots.ids[at + j] = t;
        slots.mask[at + j] = 1;
        if k > 0 {
            let row = (at + j) * k;
            match &label.soft {
                Some(s) => {
                    for c in 0..s.k {
                        slots.soft_ids[row + c] = s.ids[j * s.k + c];
                        slots.soft_probs[row + c] = s.probs[j * s.k + c];
                    }
                }
                // No distribution from the teacher: the hard target, one-hot.
                None => {
                    slots.soft_ids[row] = t;
                    slots.soft_probs[row] = 1.0;
                }
            }
        }
    }
}

/// Windows, requests and label slots of one actor.
pub struct Labeler {
    variant: Variant,
    k: usize,
    stride: usize,
    deadline: Duration,
    max_in_flight: usize,
    /// L and the vocabulary size of the ADPredictor.
    max_len: usize,
    vocab: i64,
    /// K of the soft targets (0: hard only).
    soft_k: usize,
    steps: usize,
    num_envs: usize,
    fields: Fields,
    /// The observations (a labels-only segment carries them as any segment).
    spec: ObsSpec,
    rings: Vec<Ring>,
    scratch: Frames,
    link: TeacherLink,
    actor_id: u64,
    next_request: u64,
    /// Request id → (segment id, step, env).
    in_flight: HashMap<u64, (u64, usize, usize)>,
    slots: HashMap<u64, Slots>,
    finished: VecDeque<Finished>,
    pub stats: LabelStats,
    warned: u32,
    /// Seconds per step (EMA), to tell the teacher when a label comes too late.
    step_s: f64,
    last_step: Option<Instant>,
    /// Where every request and segment drop is booked (`--journal`).
    pub journal: Option<Journal>,
    /// Late labels: the steps of requests in flight (their observation and state),
    /// those whose segment shipped first (with when it did), and late answers with
    /// their steps, waiting to ship as a labels-only segment.
    late: Late,
}

/// The late-label path of a labeler (`descrl.late_labels`).
struct Late {
    on: bool,
    keep: Duration,
    /// The recurrent state's wire name (the network's state field), if it has one.
    state_field: Option<String>,
    kept: HashMap<u64, KeptStep>,
    waiting: HashMap<u64, (KeptStep, Instant)>,
    ready: Vec<(KeptStep, Label)>,
    /// When the oldest of `ready` came.
    since: Option<Instant>,
    next_id: u64,
    /// The policy version of the newest segment finished (labels-only segments go out
    /// under it).
    version: u64,
    /// The teacher's answers per second as measured (None until a second of them),
    /// and the current window's count and start.
    rate: Option<f64>,
    answers: u64,
    window: Option<Instant>,
}

/// Segment ids of labels-only segments start here (an actor's own segments count
/// up from 0), so both kinds are unique per actor.
pub const LABELS_ONLY_IDS: u64 = 1 << 62;

/// A labels-only segment goes out once it has a label for every env, or its oldest
/// label has waited this long.
const LATE_SHIP_AFTER: Duration = Duration::from_millis(500);

/// Soft targets as (K', ids `[n·K']`, probabilities `[n·K']`).
impl Labeler {
    /// For an actor stepping `num_envs` envs with observations `spec`, T = `steps`,
    /// an ADPredictor of `max_len` tokens over `vocab` words.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        c: &DescrlSection,
        spec: &ObsSpec,
        steps: u32,
        num_envs: usize,
        max_len: usize,
        vocab: i64,
        link: TeacherLink,
        state_field: Option<String>,
    ) -> anyhow::Result<Labeler> {
        let find = |name: &str| {
            spec.fields
                .iter()
                .position(|f| f.name == name)
                .ok_or_else(|| anyhow::anyhow!("descrl: the observation has no `{name}` field (needed for the teacher's windows)"))
        };
        let rgb = find(names::RGB)?;
        let fields = Fields {
            rgb,
            depth: find(names::DEPTH)?,
            semantic: find(names::SEMANTIC)?,
            resolution: spec.fields[rgb].shape[0],
        };
        let px = fields.resolution * fields.resolution;
        Ok(Labeler {
            variant: c.variant,
            k: c.k,
            stride: c.label_stride as usize,
            deadline: Duration::from_millis(c.label_deadline_ms),
            max_in_flight: c.max_in_flight,
            max_len,
            vocab,
            soft_k: c.soft_top_k as usize,
            steps: steps as usize,
            num_envs,
            fields,
            spec: spec.clone(),
            rings: (0..num_envs).map(|_| Ring::new(c.k + 1, px)).collect(),
            scratch: Frames::default(),
            link,
            actor_id: 0,
            next_request: 0,
            in_flight: HashMap::new(),
            slots: HashMap::new(),
            finished: VecDeque::new(),
            stats: LabelStats::default(),
            warned: 0,
            step_s: 0.005,
            last_step: None,
            journal: None,
            late: Late {
                on: c.late_labels,
                keep: Duration::from_millis(c.late_label_ms),
                state_field,
                kept: HashMap::new(),
                waiting: HashMap::new(),
                ready: Vec::new(),
                since: None,
                next_id: LABELS_ONLY_IDS,
                version: 0,
                rate: None,
                answers: 0,
                window: None,
            },
        })
    }

    /// One label outcome: counted (`descrl_actor_labels_total{outcome}`) and booked in
    /// the journal under the same name, for request `req` where it has one.
    fn count(&self, outcome: &'static str, req: Option<u64>) {
        metrics::counter!("descrl_actor_labels_total", "outcome" => outcome).increment(1);
        book(&self.journal, outcome, req);
    }

    /// A new session with the learner: segments not shipped are dropped (their actor
    /// id is gone), windows start afresh.
    pub fn reset(&mut self, actor_id: u64) {
        self.actor_id = actor_id;
        let (lost, dropped) = (self.in_flight.len() as u64, self.finished.len() as u64);
        for &req in self.in_flight.keys() {
            book(&self.journal, "reset", Some(req));
        }
        if let Some(j) = self.journal.as_ref().filter(|_| dropped > 0) {
            let segs: Vec<_> = self
                .finished
                .iter()
                .map(|f| serde_json::json!([f.segment.actor_id, f.segment.segment_id]))
                .collect();
            j.write(serde_json::json!({"ev": "dropped", "why": "reconnect", "segs": segs}));
        }
        if lost + dropped > 0 {
            self.stats.reset += lost;
            self.stats.segments_dropped += dropped;
            metrics::counter!("descrl_actor_labels_total", "outcome" => "reset").increment(lost);
            metrics::counter!("descrl_actor_segments_dropped_total", "reason" => "reconnect")
                .increment(dropped);
            tracing::warn!(
                requests = lost,
                segments = dropped,
                "a new session: label requests in flight forgotten, segments waiting for labels dropped"
            );
        }
        let late = (self.late.waiting.len() + self.late.ready.len()) as u64;
        if late > 0 {
            self.stats.reset += late;
            metrics::counter!("descrl_actor_labels_total", "outcome" => "reset").increment(late);
        }
        self.late.kept.clear();
        self.late.waiting.clear();
        self.late.ready.clear();
        self.late.since = None;
        self.in_flight.clear();
        self.slots.clear();
        self.finished.clear();
        for r in &mut self.rings {
            r.clear();
        }
    }

    /// Segments waiting for labels.
    pub fn waiting(&self) -> usize {
        self.finished.len()
    }

    /// The (actor, segment) ids of the segments waiting for labels.
    pub fn waiting_ids(&self) -> Vec<[u64; 2]> {
        self.finished
            .iter()
            .map(|f| [f.segment.actor_id, f.segment.segment_id])
            .collect()
    }

    /// Label requests sent and not answered.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// A segment has its last step: it waits for its labels from now.
    pub fn finish(&mut self, segment: Segment) {
        self.late.version = segment.policy_version;
        self.finished.push_back(Finished {
            segment,
            at: Instant::now(),
        });
    }

    /// Segments whose labels are all in or whose deadline has passed, oldest first,
    /// with their label slots filled.
    pub fn ready(&mut self, now: Instant) -> Vec<Segment> {
        self.absorb();
        let mut out = Vec::new();
        while let Some(f) = self.finished.front() {
            let id = f.segment.segment_id;
            let outstanding = self.slots.get(&id).map_or(0, |s| s.outstanding);
            if outstanding > 0 && now.duration_since(f.at) < self.deadline {
                break;
            }
            let mut f = self.finished.pop_front().expect("front exists");
            self.stats
                .waits
                .push(now.duration_since(f.at).as_secs_f64());
            metrics::histogram!("descrl_actor_label_wait_seconds")
                .record(now.duration_since(f.at).as_secs_f64());
            if outstanding > 0 {
                self.stats.timed_out += outstanding as u64;
                metrics::counter!("descrl_actor_labels_total", "outcome" => "timed_out")
                    .increment(outstanding as u64);
                let journal = &self.journal;
                let late = &mut self.late;
                self.in_flight.retain(|&req, (s, _, _)| {
                    let keep = *s != id;
                    if !keep {
                        book(journal, "timed_out", Some(req));
                        // Its answer may still come: the step waits for it.
                        if let Some(k) = late.kept.remove(&req) {
                            late.waiting.insert(req, (k, now));
                        }
                    }
                    keep
                });
            }
            if let Some(s) = self.slots.remove(&id) {
                f.segment.labels = self.slots_to_wire(s, self.steps, self.num_envs);
            }
            out.push(f.segment);
        }
        self.expire_late(now);
        while let Some(seg) = self.late_segment(now) {
            out.push(seg);
        }
        out
    }

    /// Requests the teacher may hold for this actor (in flight, and sent for steps
    /// whose segment has shipped): `descrl.max_in_flight`, and with late labels no more
    /// than the teacher answers in half of `late_label_ms` at its measured rate (at
    /// least 4), so what is asked is answered before its step is forgotten.
    fn in_flight_cap(&self) -> usize {
        match self.late.rate {
            Some(r) if self.late.on => {
                let fits = (r * self.late.keep.as_secs_f64() / 2.0) as usize;
                fits.clamp(4, self.max_in_flight.max(4))
                    .min(self.max_in_flight)
            }
            _ => self.max_in_flight,
        }
    }

    /// Counts one answer into the teacher's measured rate (answers per second, an EMA
    /// over windows of a second or more).
    fn note_answer(&mut self, now: Instant) {
        let late = &mut self.late;
        late.answers += 1;
        let start = *late.window.get_or_insert(now);
        let dt = now.duration_since(start).as_secs_f64();
        if dt >= 1.0 {
            let r = late.answers as f64 / dt;
            late.rate = Some(late.rate.map_or(r, |old| 0.7 * old + 0.3 * r));
            late.answers = 0;
            late.window = Some(now);
        }
    }

    /// Forgets kept steps whose answer has not come within `descrl.late_label_ms`.
    fn expire_late(&mut self, now: Instant) {
        let keep = self.late.keep;
        let journal = &self.journal;
        let mut expired = 0;
        self.late.waiting.retain(|&req, (_, since)| {
            let live = now.duration_since(*since) < keep;
            if !live {
                expired += 1;
                book(journal, "expired", Some(req));
            }
            live
        });
        if expired > 0 {
            self.stats.late_expired += expired;
            metrics::counter!("descrl_actor_late_labels_total", "outcome" => "expired")
                .increment(expired);
        }
    }

    /// A labels-only segment of late answers (at most one per env slot of a segment),
    /// once there is one for every env or the oldest has waited `LATE_SHIP_AFTER`.
    fn late_segment(&mut self, now: Instant) -> Option<Segment> {
        let since = self.late.since?;
        let n = self.late.ready.len().min(self.num_envs);
        if n == 0 || (n < self.num_envs && now.duration_since(since) < LATE_SHIP_AFTER) {
            return None;
        }
        let batch: Vec<(KeptStep, Label)> = self.late.ready.drain(..n).collect();
        self.late.since = (!self.late.ready.is_empty()).then_some(now);
        let (l, k) = (self.max_len, self.soft_k);
        let mut slots = Slots {
            ids: vec![0; n * l],
            mask: vec![0; n * l],
            soft_ids: vec![0; n * l * k],
            soft_probs: vec![0.0; n * l * k],
            outstanding: 0,
        };
        for (i, (_, label)) in batch.iter().enumerate() {
            write_label(&mut slots, i * l, l, k, label);
        }
        let kept: Vec<KeptStep> = batch.into_iter().map(|(s, _)| s).collect();
        let id = self.late.next_id;
        self.late.next_id += 1;
        let built = labels_only_segment(
            &self.spec,
            &kept,
            self.late.state_field.as_deref(),
            self.actor_id,
            id,
            self.late.version,
        );
        let mut seg = match built {
            Ok(seg) => seg,
            Err(e) => {
                self.fail(&format!("labels-only segment: {e}"), None);
                return None;
            }
        };
        seg.labels = self.slots_to_wire(slots, 1, n);
        self.stats.late_shipped += n as u64;
        self.stats.late_segments += 1;
        metrics::counter!("descrl_actor_late_labels_total", "outcome" => "shipped")
            .increment(n as u64);
        if let Some(j) = &self.journal {
            j.write(serde_json::json!({"ev": "made", "actor": self.actor_id, "seg": id, "labels_only": true}));
        }
        Some(seg)
    }

    fn slots_to_wire(&self, s: Slots, t: usize, n: usize) -> Option<LabelSlots> {
        let shape = [t, n, self.max_len];
        let (soft_ids, soft_probs) = if self.soft_k > 0 {
            let k = [t, n, self.max_len, self.soft_k];
            (
                Some(from_i64(&k, &s.soft_ids).ok()?),
                Some(from_f32(&k, &s.soft_probs).ok()?),
            )
        } else {
            (None, None)
        };
        Some(LabelSlots {
            token_ids: Some(from_i64(&shape, &s.ids).ok()?),
            mask: Some(from_u8(&shape, &s.mask).ok()?),
            soft_ids,
            soft_probs,
        })
    }

    /// Takes in the answers that have come.
    fn absorb(&mut self) {
        let answers: Vec<LabelResponse> = self.link.drain();
        for a in answers {
            self.answer(a);
        }
    }

    fn answer(&mut self, a: LabelResponse) {
        self.note_answer(Instant::now());
        let req = Some(a.request_id);
        let Some((seg, step, env)) = self.in_flight.remove(&a.request_id) else {
            self.stats.late += 1;
            self.count("late", req);
            if let Some((kept, _)) = self.late.waiting.remove(&a.request_id) {
                match self.read(a) {
                    Ok(label) => {
                        self.late.since.get_or_insert_with(Instant::now);
                        self.late.ready.push((kept, label));
                    }
                    Err(why) => self.fail(&why, req),
                }
            }
            return;
        };
        self.late.kept.remove(&a.request_id);
        let Some(slots) = self.slots.get_mut(&seg) else {
            // In flight, but its segment's slots are gone (they go together in
            // `ready` and `reset`, so this should not happen): booked as its end.
            self.stats.late += 1;
            metrics::counter!("descrl_actor_labels_total", "outcome" => "late").increment(1);
            book(&self.journal, "orphaned", req);
            return;
        };
        slots.outstanding -= 1;
        let (l, k) = (self.max_len, self.soft_k);
        let Label { tokens, soft } = match self.read(a) {
            Ok(label) => label,
            Err(why) => {
                self.fail(&why, req);
                return;
            }
        };
        let Some(slots) = self.slots.get_mut(&seg) else {
            return;
        };
        let label = Label { tokens, soft };
        write_label(slots, (step * self.num_envs + env) * l, l, k, &label);
        self.stats.labelled += 1;
        self.count("ok", req);
    }

    /// Reads answer `a` ([`read_label`]), counting the labels that `max_len` cuts.
    fn read(&mut self, a: LabelResponse) -> Result<Label, String> {
        let label = read_label(a, self.vocab, self.soft_k)?;
        self.stats.read += 1;
        if label.tokens.len() > self.max_len {
            self.stats.cut += 1;
            metrics::counter!("descrl_actor_labels_cut_total").increment(1);
        }
        Ok(label)
    }

    /// A label that failed: the teacher's answer `req` could not be read, or (`None`)
    /// the window could not be made.
    fn fail(&mut self, why: &str, req: Option<u64>) {
        self.stats.failed += 1;
        self.count("failed", req);
        if self.warned < 5 {
            self.warned += 1;
            tracing::warn!(reason = %why, "label failed; the step stays masked");
        }
    }

    /// Sends env `i`'s window for `step` of segment `seg`.
    fn request(
        &mut self,
        seg: u64,
        step: usize,
        env: usize,
        vec: &dyn BatchEnv,
        state: Option<&tch::Tensor>,
    ) -> Result<(), String> {
        self.stats.requested += 1;
        book(&self.journal, "requested", None);
        if !self.link.connected() {
            self.stats.unavailable += 1;
            self.count("unavailable", None);
            return Ok(());
        }
        if self.in_flight.len() + self.late.waiting.len() >= self.in_flight_cap() {
            self.stats.busy += 1;
            self.count("busy", None);
            return Ok(());
        }
        let mut frames = std::mem::take(&mut self.scratch);
        frames.clear();
        let Some(mode) = self.gather(env, vec, &mut frames) else {
            self.scratch = frames;
            return Ok(());
        };
        let window = observation_window(
            self.fields.resolution,
            &frames.rgb,
            &frames.depth,
            &frames.semantic,
            &frames.actions,
            mode,
        )
        .map_err(|e| e.to_string());
        self.scratch = frames;
        let window = window.inspect_err(|_| book(&self.journal, "failed", None))?;
        let id = self.next_request;
        self.next_request += 1;
        let req = LabelRequest {
            request_id: id,
            actor_id: self.actor_id,
            segment_id: seg,
            step: step as u32,
            env: env as u32,
            window: Some(window),
            soft_top_k: self.soft_k as u32,
            // The segment ships after its remaining steps plus the deadline; with late
            // labels an answer is of use for `late_label_ms` after that.
            deadline_unix_ms: descrl_rl::rollout::unix_ms()
                + self.deadline.as_millis() as u64
                + ((self.steps - 1 - step) as f64 * self.step_s * 1e3) as u64
                + if self.late.on {
                    self.late.keep.as_millis() as u64
                } else {
                    0
                },
        };
        if self.send(req, seg, step, env) && self.late.on {
            let kept = KeptStep {
                obs: vec.obs().rows(env..env + 1),
                state: state.map(|s| s.narrow(1, env as i64, 1).copy()),
            };
            self.late.kept.insert(id, kept);
        }
        Ok(())
    }

    /// The frames of env `env`'s window into `frames`, and the window's mode; `None`
    /// when there is none: no variant, or a look-ahead that failed (counted; a remote
    /// server that went away mid-run fails this label only, and the step that follows
    /// notices the fault and recovers its envs).
    fn gather(
        &mut self,
        env: usize,
        vec: &dyn BatchEnv,
        frames: &mut Frames,
    ) -> Option<WindowMode> {
        match self.variant {
            Variant::Past => {
                self.rings[env].copy_into(frames);
                Some(WindowMode::Past)
            }
            Variant::Future | Variant::PastFuture => {
                let past_too = self.variant == Variant::PastFuture;
                if past_too {
                    self.rings[env].copy_into(frames);
                }
                if let Err(why) = self.future_into(env, vec, frames, past_too) {
                    self.fail(&format!("look-ahead: {why}"), None);
                    return None;
                }
                Some(if past_too {
                    WindowMode::PastFuture
                } else {
                    WindowMode::Future
                })
            }
            Variant::None => None,
        }
    }

    /// Hands the request to the teacher link; counted as in flight (true), or as not
    /// sent.
    fn send(&mut self, req: LabelRequest, seg: u64, step: usize, env: usize) -> bool {
        let id = req.request_id;
        match self.link.try_send(req) {
            Ok(()) => {
                self.in_flight.insert(id, (seg, step, env));
                if let Some(s) = self.slots.get_mut(&seg) {
                    s.outstanding += 1;
                }
                book(&self.journal, "sent", Some(id));
                true
            }
            Err(NotSent::Unavailable) => {
                self.stats.unavailable += 1;
                self.count("unavailable", None);
                false
            }
            Err(NotSent::Busy) => {
                self.stats.busy += 1;
                self.count("busy", None);
                false
            }
        }
    }

    /// Appends V_t (unless `after_now`) and the next frames along the oracle's path,
    /// k+1 frames in all (fewer when the path ends), with the oracle's actions: rendered
    /// by the embedded env, or asked of the `Simulator` server behind a remote one.
    fn future_into(
        &self,
        env: usize,
        vec: &dyn BatchEnv,
        out: &mut Frames,
        after_now: bool,
    ) -> Result<(), String> {
        let l = vec
            .look_ahead(env, self.k, after_now)
            .map_err(|e| e.to_string())?;
        if l.resolution != self.fields.resolution {
            return Err(format!(
                "the look-ahead's frames are {0}x{0}, the run's camera {1}x{1}",
                l.resolution, self.fields.resolution
            ));
        }
        out.rgb.extend_from_slice(&l.rgb);
        out.depth.extend_from_slice(&l.depth);
        out.semantic.extend_from_slice(&l.semantic);
        out.actions.extend_from_slice(&l.actions);
        Ok(())
    }
}

/// F- and PF-DescRL need the oracle's look-ahead of `env` (`what` names it): refused
/// at start, with what to do, where it is not offered.
pub fn check_look_ahead(variant: Variant, env: &dyn BatchEnv, what: &str) -> Result<(), String> {
    if variant.uses_future() && !env.offers_look_ahead() {
        return Err(format!(
            "descrl.variant = \"{}\" needs the oracle's look-ahead, which {what} do not offer (SpecResponse.look_ahead: descrl-sim serve offers it for navigation tasks with camera sensors): use descrl.variant = \"past\" or \"none\", or servers that offer it",
            variant.name()
        ));
    }
    Ok(())
}

impl StepHook for Labeler {
    fn before_step(
        &mut self,
        segment_id: u64,
        step: usize,
        env: &dyn BatchEnv,
        actions: &[i64],
        state: Option<&tch::Tensor>,
    ) -> Result<(), String> {
        self.absorb();
        let now = Instant::now();
        if let Some(prev) = self.last_step.replace(now) {
            // Pauses (waiting for weights) are not steps: clamp before averaging.
            let dt = now.duration_since(prev).as_secs_f64().min(0.1);
            self.step_s = 0.95 * self.step_s + 0.05 * dt;
        }
        let (t, n, l) = (self.steps, self.num_envs, self.max_len);
        let k = self.soft_k;
        self.slots.entry(segment_id).or_insert_with(|| Slots {
            ids: vec![0; t * n * l],
            mask: vec![0; t * n * l],
            soft_ids: vec![0; t * n * l * k],
            soft_probs: vec![0.0; t * n * l * k],
            outstanding: 0,
        });
        let obs = env.obs();
        let px = self.fields.resolution * self.fields.resolution;
        let (Buffer::U8(rgb), Buffer::F32(depth), Buffer::U8(sem)) = (
            &obs.buffers[self.fields.rgb],
            &obs.buffers[self.fields.depth],
            &obs.buffers[self.fields.semantic],
        ) else {
            return Err("descrl: rgb must be u8, depth f32 and semantic u8".into());
        };
        for (i, ring) in self.rings.iter_mut().enumerate() {
            ring.push(
                &rgb[i * px * 3..(i + 1) * px * 3],
                &depth[i * px..(i + 1) * px],
                &sem[i * px..(i + 1) * px],
                actions[i],
            );
        }
        if step.is_multiple_of(self.stride) {
            for i in 0..self.num_envs {
                self.request(segment_id, step, i, env, state)?;
            }
        }
        Ok(())
    }

    fn after_step(&mut self, done: &[bool]) {
        for (r, &d) in self.rings.iter_mut().zip(done) {
            if d {
                r.clear();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn future_windows_are_refused_where_the_envs_offer_no_look_ahead() {
        let envs = |camera: bool| {
            let mut t = descrl_simserver::server::EnvTable::default();
            t.task = descrl_sim::task::TaskKind::SavNav;
            t.num_scenes = 2;
            t.obs.sensors.depth = camera;
            t.obs.sensors.camera.resolution = 8;
            t.vec_env(2, 1, 1, descrl_sim::split::Split::Train, true)
                .unwrap()
        };
        let (blind, seeing) = (envs(false), envs(true));
        for v in [Variant::Future, Variant::PastFuture] {
            let e = check_look_ahead(v, &blind, "the servers").unwrap_err();
            assert!(
                e.contains(v.name()) && e.contains("the servers do not offer"),
                "{e}"
            );
            check_look_ahead(v, &seeing, "the servers").unwrap();
        }
        for v in [Variant::None, Variant::Past] {
            check_look_ahead(v, &blind, "the servers").unwrap();
        }
    }

    #[test]
    fn ring_keeps_the_last_w_frames_oldest_first() {
        let mut r = Ring::new(3, 1);
        let mut f = Frames::default();
        for a in 0..5i64 {
            r.push(&[a as u8; 3], &[a as f32], &[a as u8], a);
        }
        r.copy_into(&mut f);
        assert_eq!(f.actions, vec![2, 3, 4]);
        assert_eq!(f.depth, vec![2.0, 3.0, 4.0]);
        assert_eq!(f.rgb, vec![2, 2, 2, 3, 3, 3, 4, 4, 4]);
        r.clear();
        r.push(&[9; 3], &[9.0], &[9], 9);
        f.clear();
        r.copy_into(&mut f);
        assert_eq!(
            f.actions,
            vec![9],
            "an episode start forgets the old frames"
        );
    }
}
