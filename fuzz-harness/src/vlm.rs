//! Target `vlm_response`: a VLM server's HTTP body, parsed and mapped to a label.

use descrl_teacher::vlm::{self, UnknownWords};

/// An HTTP body from a VLM server: parsed, then mapped to a label as the client
/// does, with the settings a user may choose.
pub fn vlm_response(data: &[u8]) {
    let Ok(answer) = vlm::parse_body(data) else {
        return;
    };
    for (unknown, max_len, top_k) in [
        (UnknownWords::Unk, 24, 5),
        (UnknownWords::Drop, 64, 1),
        (UnknownWords::Unk, 3, 0),
    ] {
        let Ok(label) = vlm::label(
            &answer.text,
            answer.tokens.as_deref(),
            answer.finish_reason.clone(),
            unknown,
            max_len,
            top_k,
        ) else {
            continue;
        };
        assert!(label.ids.len() >= 2 && label.ids.len() <= max_len.max(2));
        assert_eq!(label.ids.first(), Some(&descrl_sim::speaker::BOS));
        assert_eq!(label.ids.last(), Some(&descrl_sim::speaker::EOS));
        let vocab = descrl_sim::speaker::vocab_size() as i64;
        assert!(label.ids.iter().all(|&id| (0..vocab).contains(&id)));
        if let Some(soft) = &label.soft {
            assert_eq!(soft.len(), label.ids.len() - 2, "one soft target per word");
            for s in soft {
                assert!(!s.ids.is_empty() && s.ids.len() == s.probs.len());
                assert!(s.ids.len() <= top_k.max(1));
                assert!(s.ids.iter().all(|&id| (0..vocab).contains(&id)));
                assert!(s.probs.iter().all(|p| p.is_finite() && *p >= 0.0));
                let total: f32 = s.probs.iter().sum();
                assert!((total - 1.0).abs() < 1e-3, "soft target sums to {total}");
            }
        }
    }
}
