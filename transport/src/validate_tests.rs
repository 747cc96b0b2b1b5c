//! One test per way a segment can be refused, each checking the message names the
//! field, what was expected and what came.

use super::*;
use crate::fixture::{segment_for, spec_of_size};
use crate::spec::LabelSpec;
use crate::tensor::{from_f32, from_i64, from_u8};
use bytes::Bytes;
use descrl_proto::v1::{Dtype, LabelSlots};

fn spec() -> SegmentSpec {
    spec_of_size(4096, 4, 2)
}

fn good() -> Segment {
    segment_for(&spec(), 1, 0).expect("fixture builds")
}

fn err(seg: &Segment) -> String {
    validate_segment(seg, &spec())
        .expect_err("segment must be refused")
        .to_string()
}

fn obs_mut<'a>(seg: &'a mut Segment, name: &str) -> &'a mut Tensor {
    seg.observations
        .iter_mut()
        .find(|nt| nt.name == name)
        .and_then(|nt| nt.tensor.as_mut())
        .expect("field exists")
}

#[test]
fn fixture_segment_is_valid() {
    validate_segment(&good(), &spec()).expect("valid");
}

#[test]
fn wrong_steps_or_envs() {
    let mut s = good();
    s.steps = 5;
    assert_eq!(err(&s), "steps: expected 4, got 5");
    let mut s = good();
    s.num_envs = 3;
    assert_eq!(err(&s), "num_envs: expected 1..=2, got 3");
}

#[test]
fn labels_only_segments_are_one_labelled_step_of_a_run_with_descriptions() {
    // One step of the fixture's spec: what an actor ships for late labels.
    let one = SegmentSpec { steps: 1, ..spec() };
    let mut s = segment_for(&one, 1, 7).expect("fixture builds");
    s.labels_only = true;
    validate_segment(&s, &spec()).expect("a labelled step is accepted");
    // Not one step.
    let mut long = good();
    long.labels_only = true;
    assert_eq!(
        err(&long),
        "steps: expected 1 (a labels-only segment), got 4"
    );
    // No label at all.
    let mut bare = s.clone();
    bare.labels = None;
    assert_eq!(
        err(&bare),
        "labels: missing; expected a labels-only segment labels at least one of its steps"
    );
    let mut masked = s.clone();
    if let Some(m) = masked.labels.as_mut().and_then(|l| l.mask.as_mut()) {
        m.bytes = Bytes::from(vec![0u8; m.bytes.len()]);
    }
    assert!(
        err(&masked).starts_with("labels: missing"),
        "{}",
        err(&masked)
    );
    // Episodes end in real steps only.
    let mut ep = s.clone();
    ep.episodes.push(Default::default());
    assert_eq!(
        err(&ep),
        "episodes: not expected; allowed are none in a labels-only segment"
    );
    // A run without a description loss has no use for it.
    let no_ce = SegmentSpec {
        labels: None,
        ..spec()
    };
    let e = validate_segment(&s, &no_ce).unwrap_err().to_string();
    assert_eq!(
        e,
        "labels_only: not expected; allowed are false (this run has no description loss)"
    );
}

#[test]
fn missing_field() {
    let mut s = good();
    s.observations.retain(|nt| nt.name != "depth");
    let e = err(&s);
    assert!(
        e.starts_with("observations.depth: missing; expected f32 [4, 2, "),
        "{e}"
    );
    let mut s = good();
    s.rewards = None;
    assert_eq!(err(&s), "rewards: missing; expected f32 [4, 2]");
}

#[test]
fn unknown_and_duplicate_field() {
    let mut s = good();
    let extra = s.observations[0].clone();
    s.observations.push(NamedTensor {
        name: "lidar".into(),
        ..extra.clone()
    });
    assert_eq!(
        err(&s),
        "observations.lidar: not expected; allowed are rgb, depth, pose"
    );
    let mut s = good();
    s.observations.push(extra);
    assert_eq!(err(&s), "observations.rgb: appears more than once");
}

#[test]
fn wrong_dtype() {
    let mut s = good();
    let t = obs_mut(&mut s, "pose");
    t.dtype = Dtype::I64 as i32;
    assert_eq!(err(&s), "observations.pose: expected dtype f32, got i64");
    let mut s = good();
    obs_mut(&mut s, "pose").dtype = 42;
    assert_eq!(
        err(&s),
        "observations.pose: expected dtype f32, got unknown (42)"
    );
}

#[test]
fn wrong_shape() {
    let mut s = good();
    s.values = Some(from_f32(&[2, 4], &[0.0; 8]).expect("tensor"));
    assert_eq!(err(&s), "values: expected shape [4, 2], got [2, 4]");
}

#[test]
fn wrong_byte_length() {
    let mut s = good();
    let t = obs_mut(&mut s, "pose");
    t.bytes = t.bytes.slice(..t.bytes.len() - 1);
    assert_eq!(
        err(&s),
        "observations.pose: shape [4, 2, 4] of f32 needs 128 bytes, got 127"
    );
}

#[test]
fn nan_and_inf_are_found_with_their_index() {
    let mut s = good();
    let mut v = vec![0.0f32; 8];
    v[5] = f32::NAN;
    s.rewards = Some(from_f32(&[4, 2], &v).expect("tensor"));
    assert_eq!(
        err(&s),
        "rewards: element 5 is NaN, expected a finite number"
    );
    let mut s = good();
    let t = obs_mut(&mut s, "depth");
    let mut raw = t.bytes.to_vec();
    let last = raw.len() - 4;
    raw[last..].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes());
    let idx = last / 4;
    t.bytes = Bytes::from(raw);
    assert_eq!(
        err(&s),
        format!("observations.depth: element {idx} is -inf, expected a finite number")
    );
}

#[test]
fn first_non_finite_scans_across_blocks() {
    let mut v = vec![1.0f32; 5000];
    assert_eq!(
        first_non_finite(&from_f32(&[5000], &v).expect("t").bytes),
        None
    );
    v[4321] = f32::INFINITY;
    let t = from_f32(&[5000], &v).expect("t");
    assert_eq!(first_non_finite(&t.bytes), Some((4321, f32::INFINITY)));
}

#[test]
fn action_out_of_range() {
    let mut s = good();
    s.actions = Some(from_i64(&[4, 2], &[0, 1, 2, 3, 4, 0, 0, 0]).expect("t"));
    assert_eq!(err(&s), "actions: element 4 is 4, expected 0..4");
    let mut s = good();
    s.actions = Some(from_i64(&[4, 2], &[0, -1, 0, 0, 0, 0, 0, 0]).expect("t"));
    assert_eq!(err(&s), "actions: element 1 is -1, expected 0..4");
}

#[test]
fn done_flag_not_boolean() {
    let mut s = good();
    s.terminated = Some(from_u8(&[4, 2], &[0, 0, 2, 0, 0, 0, 0, 0]).expect("t"));
    assert_eq!(err(&s), "terminated: element 2 is 2, expected 0 or 1");
}

#[test]
fn initial_state_shape_is_env_major() {
    let mut s = good();
    s.initial_state[0].tensor = Some(from_f32(&[1, 2, 8], &[0.0; 16]).expect("t"));
    assert_eq!(
        err(&s),
        "initial_state.gru_h: expected shape [2, 1, 8], got [1, 2, 8]"
    );
}

#[test]
fn labels_checked_when_present() {
    let mut s = good();
    let labels = s.labels.as_mut().expect("fixture has labels");
    labels.token_ids = Some(from_i64(&[4, 2, 4], &[100; 32]).expect("t"));
    assert_eq!(
        err(&s),
        "labels.token_ids: element 0 is 100, expected 0..100"
    );

    let mut s = good();
    s.labels = None;
    validate_segment(&s, &spec()).expect("labels are optional");

    let mut no_labels = spec();
    no_labels.labels = None;
    let e = validate_segment(&good(), &no_labels).expect_err("refused");
    assert_eq!(
        e.to_string(),
        "labels: not expected; allowed are none (this run has no description loss)"
    );
}

#[test]
fn soft_targets_need_both_halves_and_probabilities() {
    let mut sp = spec();
    sp.labels = Some(LabelSpec {
        max_tokens: 4,
        vocab_size: 100,
        soft_top_k: Some(2),
    });
    let mut s = segment_for(&sp, 1, 0).expect("fixture");
    let l: &mut LabelSlots = s.labels.as_mut().expect("labels");
    l.soft_ids = Some(from_i64(&[4, 2, 4, 2], &[1; 64]).expect("t"));
    let e = validate_segment(&s, &sp).expect_err("half");
    assert_eq!(
        e.to_string(),
        "labels.soft_probs: missing; expected f32 probabilities alongside labels.soft_ids"
    );
    let l = s.labels.as_mut().expect("labels");
    let mut p = vec![0.5f32; 64];
    p[9] = 1.5;
    l.soft_probs = Some(from_f32(&[4, 2, 4, 2], &p).expect("t"));
    let e = validate_segment(&s, &sp).expect_err("range");
    assert_eq!(
        e.to_string(),
        "labels.soft_probs: element 9 is 1.5, expected a probability in [0, 1]"
    );
    p[9] = 0.5;
    s.labels.as_mut().expect("labels").soft_probs = Some(from_f32(&[4, 2, 4, 2], &p).expect("t"));
    validate_segment(&s, &sp).expect("valid soft targets");
}
