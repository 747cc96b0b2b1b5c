//! Target `label_response`: a teacher's answer as the actor reads it before slotting
//! the label into a segment (`descrl_transport::label::read_label`). What it accepts
//! must be what the learner accepts: at least one token, every id in the vocabulary,
//! soft targets of 1..=K per token with probabilities in [0, 1].

use anyhow::{Context, Result};
use descrl_proto::v1::{Description, LabelResponse};
use descrl_teacher::service::adgen::{AdgenBackend, Backend};
use descrl_teacher::service::window;
use descrl_transport::label::read_label;
use prost::Message;

use crate::seeds;

/// The ADPredictor's vocabulary in `configs/pdescrl-tiny.toml` (the ADGenerator's).
pub const VOCAB: i64 = 172;
/// Soft targets per token the P-DescRL seed config asks for.
pub const SOFT_K: usize = 3;

pub fn label_response(data: &[u8]) {
    let Ok(a) = LabelResponse::decode(data) else {
        return;
    };
    let Ok(l) = read_label(a, VOCAB, SOFT_K) else {
        return;
    };
    assert!(!l.tokens.is_empty(), "an empty label accepted");
    assert!(l.tokens.iter().all(|t| (0..VOCAB).contains(t)));
    if let Some(s) = &l.soft {
        assert!((1..=SOFT_K).contains(&s.k), "K' = {} accepted", s.k);
        assert_eq!(s.ids.len(), l.tokens.len() * s.k);
        assert_eq!(s.probs.len(), s.ids.len());
        assert!(s.ids.iter().all(|t| (0..VOCAB).contains(t)));
        assert!(
            s.probs.iter().all(|p| (0.0..=1.0).contains(p)),
            "a probability outside [0, 1] accepted"
        );
    }
}

/// Seeds: the shipped ADGenerator's real answers to the seed windows (greedy, with
/// soft targets), and a refusal.
pub fn seeds() -> Result<Vec<Vec<u8>>> {
    let dir = seeds::repo_root().join("models/adgen-tiny");
    let mut backend = AdgenBackend::load(&dir, tch::Device::Cpu)
        .with_context(|| format!("loading {}", dir.display()))?;
    let spec = backend.spec();
    let requests = seeds::label_requests()?;
    let windows: Vec<_> = requests
        .iter()
        .filter_map(|r| window::decode(r.window.as_ref()?, spec).ok())
        .collect();
    let refs: Vec<_> = windows.iter().collect();
    let answers = backend.label(
        &refs,
        &descrl_model::decoding::DecodeStrategy::Greedy,
        SOFT_K,
    )?;
    let mut out: Vec<Vec<u8>> = answers
        .into_iter()
        .enumerate()
        .filter_map(|(i, a)| a.ok().map(|d: Description| (i, d)))
        .map(|(i, d)| {
            LabelResponse {
                request_id: i as u64,
                ok: true,
                error: String::new(),
                description: Some(d),
            }
            .encode_to_vec()
        })
        .collect();
    out.push(
        LabelResponse {
            request_id: 99,
            ok: false,
            error: "window.rgb: shape [3, 8, 8, 3], expected [3, 32, 32, 3]".into(),
            description: None,
        }
        .encode_to_vec(),
    );
    Ok(out)
}
