//! A teacher's answer to one label request, as the actor reads it before the label
//! goes into a segment's slots: what the learner will accept, checked at the door, so
//! a bad answer fails its one label instead of the whole segment later.

use descrl_proto::tensor::{to_f32, to_i64};
use descrl_proto::v1::{LabelResponse, SoftTargets};

/// Soft targets per token: K' (≤ the K asked for, ≥ 1), ids and probabilities
/// `[n_tokens, K']` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct SoftRows {
    pub k: usize,
    pub ids: Vec<i64>,
    pub probs: Vec<f32>,
}

/// A label the actor can slot in: word ids (EOS included, each in the vocabulary, at
/// least one) and, when asked for and well-formed, the teacher's soft targets.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    pub tokens: Vec<i64>,
    pub soft: Option<SoftRows>,
}

/// Reads answer `a` for an ADPredictor of `vocab` words that wants `soft_k` soft
/// targets per token (0: none). Err says why the label fails: the teacher refused
/// the window, an empty description, or an id outside the vocabulary. Soft targets
/// that do not fit (shapes, non-finite or out-of-range probabilities) are dropped:
/// the hard targets then count one-hot.
pub fn read_label(a: LabelResponse, vocab: i64, soft_k: usize) -> Result<Label, String> {
    let (tokens, soft) = match (a.ok, a.description) {
        (true, Some(d)) => (d.token_ids, d.soft_targets),
        (_, _) => return Err(format!("the teacher refused a window: {}", a.error)),
    };
    if tokens.is_empty() {
        return Err("the teacher answered an empty description".into());
    }
    if let Some(bad) = tokens.iter().find(|&&t| t < 0 || t >= vocab) {
        return Err(format!(
            "token id {bad} outside the ADPredictor's vocabulary of {vocab} (is the teacher's vocabulary the project's?)"
        ));
    }
    let soft = read_soft(soft.filter(|_| soft_k > 0), tokens.len(), vocab, soft_k)?;
    Ok(Label { tokens, soft })
}

fn read_soft(
    soft: Option<SoftTargets>,
    n_tokens: usize,
    vocab: i64,
    soft_k: usize,
) -> Result<Option<SoftRows>, String> {
    let Some(st) = soft else {
        return Ok(None);
    };
    let ids = st
        .ids
        .as_ref()
        .and_then(|t| to_i64(t, "soft_targets.ids").ok());
    let probs = st
        .probs
        .as_ref()
        .and_then(|t| to_f32(t, "soft_targets.probs").ok());
    let (Some(ids), Some(probs)) = (ids, probs) else {
        return Ok(None);
    };
    if ids.is_empty() || ids.len() != probs.len() || ids.len() % n_tokens != 0 {
        return Ok(None);
    }
    let k = ids.len() / n_tokens;
    if probs
        .iter()
        .any(|p| !p.is_finite() || !(0.0..=1.0).contains(p))
    {
        return Ok(None);
    }
    if ids.iter().any(|&t| t < 0 || t >= vocab) {
        return Err("a soft-target id outside the ADPredictor's vocabulary".into());
    }
    // The slots hold K per token: a teacher's K' > K keeps its first K.
    let keep = k.min(soft_k);
    let (ids, probs) = if keep == k {
        (ids, probs)
    } else {
        (first_of_rows(&ids, k, keep), first_of_rows(&probs, k, keep))
    };
    Ok(Some(SoftRows {
        k: keep,
        ids,
        probs,
    }))
}

/// The first `keep` of every row of `k` in `v`.
fn first_of_rows<T: Copy>(v: &[T], k: usize, keep: usize) -> Vec<T> {
    v.chunks(k)
        .flat_map(|r| r[..keep].iter().copied())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use descrl_proto::tensor::{from_f32, from_i64};
    use descrl_proto::v1::Description;

    fn answer(tokens: Vec<i64>, soft: Option<(Vec<i64>, Vec<f32>, usize)>) -> LabelResponse {
        LabelResponse {
            request_id: 1,
            ok: true,
            error: String::new(),
            description: Some(Description {
                soft_targets: soft.map(|(i, p, k)| SoftTargets {
                    ids: Some(from_i64(&[i.len() / k, k], &i).unwrap()),
                    probs: Some(from_f32(&[p.len() / k, k], &p).unwrap()),
                }),
                token_ids: tokens,
                text: "go".into(),
                backend: "test".into(),
            }),
        }
    }

    #[test]
    fn a_good_answer_reads_and_bad_ones_fail_or_drop_their_soft_part() {
        // Two tokens, each with K' = 2 soft targets of probabilities `probs`.
        let two = |probs: Vec<f32>| answer(vec![5, 2], Some((vec![5, 6, 2, 3], probs, 2)));
        let good = || two(vec![0.9, 0.1, 1.0, 0.0]);
        let l = read_label(good(), 10, 2).unwrap();
        assert_eq!(l.tokens, [5, 2]);
        assert_eq!(l.soft.unwrap().k, 2);
        // K' = 2 from the teacher, K = 1 in the slots: the first of each row.
        let l = read_label(good(), 10, 1).unwrap();
        assert_eq!(
            l.soft.unwrap(),
            SoftRows {
                k: 1,
                ids: vec![5, 2],
                probs: vec![0.9, 1.0]
            }
        );
        // Before: a NaN or out-of-range probability went into the slots, and the
        // learner then refused the whole segment (labels.soft_probs in [0, 1]).
        for p in [f32::NAN, -0.5, 1.5, f32::INFINITY] {
            let l = read_label(two(vec![p, 0.1, 1.0, 0.0]), 10, 2).unwrap();
            assert_eq!(l.soft, None, "{p}");
        }
        assert!(read_label(answer(vec![], None), 10, 0)
            .unwrap_err()
            .contains("empty"));
        assert!(read_label(answer(vec![11], None), 10, 0)
            .unwrap_err()
            .contains("token id 11"));
        let e = read_label(
            answer(vec![5, 2], Some((vec![5, 60, 2, 3], vec![0.5; 4], 2))),
            10,
            2,
        )
        .unwrap_err();
        assert!(e.contains("soft-target id"), "{e}");
        let refused = LabelResponse {
            ok: false,
            error: "window.rgb: bad".into(),
            ..Default::default()
        };
        assert!(read_label(refused, 10, 0)
            .unwrap_err()
            .contains("window.rgb: bad"));
    }
}
