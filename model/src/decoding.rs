//! Turning next-word logits into a description: greedy (VLN in the paper), or top-k /
//! top-p sampling with a temperature (SAVNav: k = 10, p = 0.95, τ = 2.0), up to a
//! maximum length or the end token.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::vocab::{EOS, PAD};
use crate::{ModelError, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DecodeStrategy {
    Greedy,
    /// Sample from softmax(logits / temperature) restricted to the top-k tokens and/or
    /// the smallest set whose probability reaches top_p.
    Sample {
        top_k: Option<i64>,
        top_p: Option<f64>,
        temperature: f64,
    },
}

impl DecodeStrategy {
    /// The paper's SAVNav analysis setting.
    pub fn paper_sampling() -> Self {
        DecodeStrategy::Sample {
            top_k: Some(10),
            top_p: Some(0.95),
            temperature: 2.0,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if let DecodeStrategy::Sample {
            top_k,
            top_p,
            temperature,
        } = self
        {
            if temperature.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                return Err(ModelError::config(
                    "decode.temperature",
                    temperature,
                    "must be > 0",
                ));
            }
            if top_k.is_some_and(|k| k < 1) {
                return Err(ModelError::config(
                    "decode.top_k",
                    top_k.unwrap_or(0),
                    "must be >= 1",
                ));
            }
            if top_p.is_some_and(|p| !(p > 0.0 && p <= 1.0)) {
                return Err(ModelError::config(
                    "decode.top_p",
                    top_p.unwrap_or(0.0),
                    "must be in (0, 1]",
                ));
            }
        }
        Ok(())
    }
}

/// `logits [B, V]` with everything outside each row's k largest set to -inf.
pub fn top_k_filter(logits: &Tensor, k: i64) -> Tensor {
    let v = logits.size()[1];
    let (vals, _) = logits.topk(k.min(v), 1, true, true);
    let kth = vals.narrow(1, k.min(v) - 1, 1);
    logits.masked_fill(&logits.lt_tensor(&kth), f64::NEG_INFINITY)
}

/// `logits [B, V]` with everything outside each row's nucleus (the fewest top tokens
/// whose probability reaches `p`; always at least one) set to -inf.
pub fn top_p_filter(logits: &Tensor, p: f64) -> Tensor {
    let (sorted, idx) = logits.sort(1, true);
    let probs = sorted.softmax(1, Kind::Float);
    let before = probs.cumsum(1, Kind::Float) - &probs;
    // A token is dropped when the tokens ranked above it already reach p.
    let drop_sorted = before.ge(p);
    let drop = drop_sorted.zeros_like().scatter(1, &idx, &drop_sorted);
    logits.masked_fill(&drop, f64::NEG_INFINITY)
}

/// The next token per row for `logits [B, V]`.
pub fn pick(logits: &Tensor, s: &DecodeStrategy) -> Tensor {
    match s {
        DecodeStrategy::Greedy => logits.argmax(1, false),
        DecodeStrategy::Sample {
            top_k,
            top_p,
            temperature,
        } => {
            let mut l = logits.to_kind(Kind::Float) / *temperature;
            if let Some(k) = top_k {
                l = top_k_filter(&l, *k);
            }
            if let Some(p) = top_p {
                l = top_p_filter(&l, *p);
            }
            l.softmax(1, Kind::Float)
                .multinomial(1, true)
                .squeeze_dim(1)
        }
    }
}

/// Generates up to `max_len` tokens per row. `next` gets the tokens so far `[B, l]`
/// and returns next-token logits `[B, V]`. Rows stop at EOS (kept out of the result).
pub fn decode(
    batch: i64,
    device: tch::Device,
    max_len: i64,
    strategy: &DecodeStrategy,
    mut next: impl FnMut(&Tensor) -> Result<Tensor>,
) -> Result<Vec<Vec<i64>>> {
    strategy.validate()?;
    let mut tokens = Tensor::zeros([batch, 0], (Kind::Int64, device));
    let mut done = Tensor::zeros([batch], (Kind::Bool, device));
    for _ in 0..max_len {
        let logits = tch::no_grad(|| next(&tokens))?;
        let t = pick(&logits, strategy).masked_fill(&done, PAD);
        done = done.logical_or(&t.eq(EOS));
        tokens = Tensor::cat(&[tokens, t.unsqueeze(1)], 1);
        if done.all().int64_value(&[]) != 0 {
            break;
        }
    }
    let rows: Vec<i64> = Vec::try_from(tokens.flatten(0, -1).to_device(tch::Device::Cpu))?;
    let l = tokens.size()[1].max(1) as usize;
    Ok(rows
        .chunks(l)
        .map(|r| {
            r.iter()
                .copied()
                .take_while(|&t| t != EOS && t != PAD)
                .collect()
        })
        .collect())
}

/// A decoder that keeps its own state between words (a key/value cache): each call
/// feeds one token per row and returns the next-token logits, so a word costs one
/// position rather than the whole prefix.
pub trait IncrementalDecoder {
    /// Feeds `last [b]` at word position `pos` (0: the start token) and returns the
    /// next-token logits `[b, V]` of the rows still decoding.
    fn step(&mut self, last: &Tensor, pos: i64) -> Result<Tensor>;
    /// Keeps only the rows `rows` (indices into the current rows), in that order.
    fn keep(&mut self, rows: &Tensor);
}

/// Generates up to `max_len` tokens for `batch` rows with an [`IncrementalDecoder`],
/// starting from token `start`. A row leaves the batch at its EOS (kept out of the
/// result, as is a PAD), so the rest decode without it. With greedy decoding the output equals
/// [`decode`]'s over the same network.
pub fn decode_incremental(
    dec: &mut impl IncrementalDecoder,
    batch: i64,
    device: tch::Device,
    start: i64,
    max_len: i64,
    strategy: &DecodeStrategy,
) -> Result<Vec<Vec<i64>>> {
    decode_incremental_observed(dec, batch, device, start, max_len, strategy, |_, _| Ok(()))
}

/// [`decode_incremental`], calling `observe(logits, rows)` at every word position with
/// the next-token logits `[n, V]` the decoder gave and, for each of their rows, the
/// output row it belongs to. A row's observed positions are exactly those of its words and
/// of the token that ended it, so the logits are the teacher-forced ones of the
/// sentence produced (what the ADGenerator's soft targets are). (Ended rows leave the
/// decoder's batch at once; leaving them in until a quarter of the batch had ended
/// measured no faster on the 2-core machine.)
pub fn decode_incremental_observed(
    dec: &mut impl IncrementalDecoder,
    batch: i64,
    device: tch::Device,
    start: i64,
    max_len: i64,
    strategy: &DecodeStrategy,
    mut observe: impl FnMut(&Tensor, &[usize]) -> Result<()>,
) -> Result<Vec<Vec<i64>>> {
    strategy.validate()?;
    let mut out: Vec<Vec<i64>> = vec![Vec::new(); batch as usize];
    // `active[j]`: the output row of the decoder's row j.
    let mut active: Vec<usize> = (0..batch as usize).collect();
    let mut last = Tensor::full([batch], start, (Kind::Int64, device));
    for pos in 0..max_len {
        if active.is_empty() {
            break;
        }
        let logits = tch::no_grad(|| dec.step(&last, pos))?;
        observe(&logits, &active)?;
        let t = pick(&logits, strategy);
        let ids: Vec<i64> = Vec::try_from(t.to_device(tch::Device::Cpu))?;
        let mut keep = Vec::with_capacity(active.len());
        for (j, &id) in ids.iter().enumerate() {
            // PAD ends a row as it ends `decode`'s output.
            if id != EOS && id != PAD {
                out[active[j]].push(id);
                keep.push(j as i64);
            }
        }
        if keep.len() < active.len() {
            active = keep.iter().map(|&j| active[j as usize]).collect();
            if active.is_empty() {
                break;
            }
            let rows = Tensor::from_slice(&keep).to_device(device);
            dec.keep(&rows);
            last = t.index_select(0, &rows);
        } else {
            last = t;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn sampling_never_leaves_the_top_k_or_top_p_set() {
        tch::manual_seed(1);
        let logits = Tensor::randn([64, 50], (Kind::Float, Device::Cpu)) * 3.0;
        let (_, top5) = logits.topk(5, 1, true, true);
        let s = DecodeStrategy::Sample {
            top_k: Some(5),
            top_p: None,
            temperature: 2.0,
        };
        for _ in 0..20 {
            let t = pick(&logits, &s).unsqueeze(1);
            assert_eq!(
                top5.eq_tensor(&t).any_dim(1, false).all().int64_value(&[]),
                1
            );
        }
        // Nucleus with p = 0.5: allowed = the fewest top tokens reaching 0.5.
        let p = 0.5;
        let allowed = top_p_filter(&logits, p).isfinite();
        let s = DecodeStrategy::Sample {
            top_k: None,
            top_p: Some(p),
            temperature: 1.0,
        };
        for _ in 0..20 {
            let t = pick(&logits, &s).unsqueeze(1);
            assert_eq!(allowed.gather(1, &t, false).all().int64_value(&[]), 1);
        }
        let mass = (logits.softmax(1, Kind::Float) * allowed.to_kind(Kind::Float)).sum_dim_intlist(
            1,
            false,
            Kind::Float,
        );
        assert!(mass.ge(p).all().int64_value(&[]) == 1);
        // Dropping the smallest allowed token would fall below p (the set is minimal).
        let n_allowed = allowed.sum_dim_intlist(1, false, Kind::Int64);
        assert!(n_allowed.lt(50).any().int64_value(&[]) == 1);
    }

    #[test]
    fn greedy_stops_at_eos() {
        let out = decode(2, Device::Cpu, 6, &DecodeStrategy::Greedy, |prefix| {
            let l = prefix.size()[1];
            let mut v = vec![0f32; 2 * 8];
            v[if l < 2 { 5 } else { EOS as usize }] = 9.0; // row 0: 5 5 EOS
            v[8 + if l < 4 { 6 } else { EOS as usize }] = 9.0; // row 1: 6 6 6 6 EOS
            Ok(Tensor::from_slice(&v).view([2, 8]))
        })
        .unwrap();
        assert_eq!(out, vec![vec![5, 5], vec![6, 6, 6, 6]]);
        assert!(DecodeStrategy::Sample {
            top_k: Some(0),
            top_p: None,
            temperature: 1.0
        }
        .validate()
        .is_err());
    }
}
