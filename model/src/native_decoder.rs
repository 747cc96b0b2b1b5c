//! The ADGenerator's decoder in plain Rust, for greedy labelling on the CPU.
//!
//! At the teacher's sizes (d_model 64, two decoder layers, 172 words) one word of one
//! window costs ~0.1 M multiply-adds. Through libtorch a word is ~60 small ops (norms,
//! projections, attention, concatenation of the key/value cache, re-indexing when a
//! window ends), each with its own dispatch and allocation, and those cost many times
//! the arithmetic (issue 15: 66–93 % of a batch's time was decoding). Here a word of a
//! batch is a few matrix products (unit-stride loops, compiled for AVX2/FMA where the
//! CPU has them) into buffers allocated once per batch; each window's keys and values
//! live in its own slot, so a window leaving at its EOS moves nothing.
//!
//! The maths is [`AdGenerator::generate_with_soft_targets`]'s with greedy words, pre-norm
//! layers and all; sums run in another order, so values agree to float rounding (a test
//! compares ids and soft targets to 1e-5). Built from a loaded generator
//! ([`AdGenerator::native_decoder`]); the weights are copied, so it does not follow
//! later changes to them.
//!
//! [`AdGenerator::generate_with_soft_targets`]: crate::ad_generator::AdGenerator::generate_with_soft_targets
//! [`AdGenerator::native_decoder`]: crate::ad_generator::AdGenerator::native_decoder

use tch::{nn, Kind, Tensor};

use crate::memory::Context;
use crate::vocab::{EOS, PAD};
use crate::{ModelError, Result};

/// A tensor's values as f32, row-major.
fn values(t: &Tensor) -> Result<Vec<f32>> {
    let t = t
        .detach()
        .to_device(tch::Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous();
    Ok(Vec::<f32>::try_from(t.flatten(0, -1))?)
}

/// `y = x Wᵀ + b`, the weights kept transposed (`[in, out]`, row-major) so that a row
/// of the product is a sum of weight rows scaled by the input: unit-stride loops that
/// the compiler vectorises.
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    /// `Wᵀ [in, out]`.
    wt: Vec<f32>,
    b: Vec<f32>,
    inp: usize,
    out: usize,
}

impl Linear {
    pub(crate) fn of(l: &nn::Linear) -> Result<Linear> {
        let s = l.ws.size();
        let (out, inp) = (s[0] as usize, s[1] as usize);
        let b = match &l.bs {
            Some(b) => values(b)?,
            None => vec![0.0; out],
        };
        Ok(Linear {
            wt: values(&l.ws.tr())?,
            b,
            inp,
            out,
        })
    }

    /// Several layers over the same input as one (their outputs side by side).
    fn stacked(parts: &[Linear]) -> Linear {
        let inp = parts[0].inp;
        let out: usize = parts.iter().map(|p| p.out).sum();
        let mut wt = Vec::with_capacity(inp * out);
        for k in 0..inp {
            for p in parts {
                wt.extend_from_slice(&p.wt[k * p.out..(k + 1) * p.out]);
            }
        }
        Linear {
            wt,
            b: parts.iter().flat_map(|p| p.b.iter().copied()).collect(),
            inp,
            out,
        }
    }

    /// `y [n, out] = x [n, in] · Wᵀ + b`.
    fn apply(&self, x: &[f32], n: usize, y: &mut [f32]) {
        let (i, o) = (self.inp, self.out);
        assert!(
            x.len() >= n * i && y.len() >= n * o,
            "linear: buffer too small"
        );
        let (x, y) = (&x[..n * i], &mut y[..n * o]);
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: this CPU has AVX-512F (checked just above).
                unsafe { product_avx512(&self.wt, &self.b, i, o, x, y) };
                return;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: this CPU has AVX2 and FMA (checked just above).
                unsafe { product_avx2(&self.wt, &self.b, i, o, x, y) };
                return;
            }
        }
        product(&self.wt, &self.b, i, o, x, y);
    }
}

/// [`product`] compiled for AVX-512 (16 floats per instruction).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn product_avx512(wt: &[f32], b: &[f32], i: usize, o: usize, x: &[f32], y: &mut [f32]) {
    product(wt, b, i, o, x, y)
}

/// [`product`] compiled for AVX2 + FMA (8 floats per instruction).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn product_avx2(wt: &[f32], b: &[f32], i: usize, o: usize, x: &[f32], y: &mut [f32]) {
    product(wt, b, i, o, x, y)
}

/// `y [n, o] = x [n, i] · wt [i, o] + b`, four rows at a time so each weight row is
/// loaded once per four.
#[inline(always)]
fn product(wt: &[f32], b: &[f32], i: usize, o: usize, x: &[f32], y: &mut [f32]) {
    let mut xs = x.chunks_exact(4 * i);
    let mut ys = y.chunks_exact_mut(4 * o);
    for (x4, y4) in (&mut xs).zip(&mut ys) {
        let (y01, y23) = y4.split_at_mut(2 * o);
        let (y0, y1) = y01.split_at_mut(o);
        let (y2, y3) = y23.split_at_mut(o);
        for y in [&mut *y0, &mut *y1, &mut *y2, &mut *y3] {
            y.copy_from_slice(b);
        }
        for (k, w) in wt.chunks_exact(o).enumerate() {
            let (a0, a1, a2, a3) = (x4[k], x4[i + k], x4[2 * i + k], x4[3 * i + k]);
            for ((((y0, y1), y2), y3), w) in y0
                .iter_mut()
                .zip(y1.iter_mut())
                .zip(y2.iter_mut())
                .zip(y3.iter_mut())
                .zip(w)
            {
                *y0 += a0 * w;
                *y1 += a1 * w;
                *y2 += a2 * w;
                *y3 += a3 * w;
            }
        }
    }
    for (x1, y1) in xs
        .remainder()
        .chunks_exact(i)
        .zip(ys.into_remainder().chunks_exact_mut(o))
    {
        y1.copy_from_slice(b);
        for (a, w) in x1.iter().zip(wt.chunks_exact(o)) {
            for (y, w) in y1.iter_mut().zip(w) {
                *y += a * w;
            }
        }
    }
}

/// `Σ a_i b_i` in eight independent partial sums (a float sum in one chain is not
/// vectorised: the compiler keeps its order), added up at the end.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `Σ a_i`, as [`dot`].
#[inline(always)]
fn sum(a: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let c = a.chunks_exact(8);
    let tail: f32 = c.remainder().iter().sum();
    for x in c {
        for l in 0..8 {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Layer normalisation over the last dimension (biased variance, as torch).
#[derive(Debug, Clone)]
pub(crate) struct Norm {
    g: Vec<f32>,
    b: Vec<f32>,
    eps: f32,
}

impl Norm {
    pub(crate) fn of(l: &nn::LayerNorm, eps: f64) -> Result<Norm> {
        let d = *l.normalized_shape.last().unwrap_or(&0) as usize;
        Ok(Norm {
            g: match &l.ws {
                Some(w) => values(w)?,
                None => vec![1.0; d],
            },
            b: match &l.bs {
                Some(b) => values(b)?,
                None => vec![0.0; d],
            },
            eps: eps as f32,
        })
    }

    fn apply(&self, x: &[f32], n: usize, y: &mut [f32]) {
        let d = self.g.len();
        for (xr, yr) in x[..n * d]
            .chunks_exact(d)
            .zip(y[..n * d].chunks_exact_mut(d))
        {
            let mean = sum(xr) / d as f32;
            for (y, x) in yr.iter_mut().zip(xr) {
                *y = x - mean;
            }
            let var = dot(yr, yr) / d as f32;
            let inv = 1.0 / (var + self.eps).sqrt();
            for ((y, g), b) in yr.iter_mut().zip(&self.g).zip(&self.b) {
                *y = *y * inv * g + b;
            }
        }
    }
}

/// One pre-norm decoder layer's weights (see `nn::attention::DecoderLayer`).
#[derive(Debug, Clone)]
pub(crate) struct Layer {
    pub(crate) norm1: Norm,
    /// The self-attention's q, k and v side by side: `[3D, D]`.
    pub(crate) qkv: Linear,
    pub(crate) self_out: Linear,
    pub(crate) norm2: Norm,
    pub(crate) cross_q: Linear,
    /// The cross-attention's k and v side by side, applied to the window once.
    pub(crate) cross_kv: Linear,
    pub(crate) cross_out: Linear,
    pub(crate) norm3: Norm,
    pub(crate) ff1: Linear,
    pub(crate) ff2: Linear,
}

impl Layer {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        norm1: Norm,
        q: Linear,
        k: Linear,
        v: Linear,
        self_out: Linear,
        norm2: Norm,
        cross: [Linear; 4],
        norm3: Norm,
        ff1: Linear,
        ff2: Linear,
    ) -> Layer {
        let [cq, ck, cv, co] = cross;
        Layer {
            norm1,
            qkv: Linear::stacked(&[q, k, v]),
            self_out,
            norm2,
            cross_q: cq,
            cross_kv: Linear::stacked(&[ck, cv]),
            cross_out: co,
            norm3,
            ff1,
            ff2,
        }
    }
}

/// The ADGenerator's decoder: word table, positions, layers and output projection.
#[derive(Debug, Clone)]
pub struct NativeDecoder {
    /// `[V, D]`: each word's embedding already through `word_proj`.
    words: Vec<f32>,
    /// `[max_len, D]`.
    positions: Vec<f32>,
    layers: Vec<Layer>,
    out: Linear,
    d: usize,
    heads: usize,
    vocab: usize,
    max_len: usize,
}

/// Each window's words and, with `soft_top_k` > 0, its soft targets: at every position
/// of its sentence (the words, then the token that ended it) the k most likely words'
/// probabilities and ids, row-major `[positions, k]`.
pub type Generated = (Vec<Vec<i64>>, Vec<(Vec<f32>, Vec<i64>)>);

impl NativeDecoder {
    /// `words [V, D]` (embedding through `word_proj`), `positions [max_len, D]`.
    pub(crate) fn new(
        words: &Tensor,
        positions: &Tensor,
        layers: Vec<Layer>,
        out: Linear,
        heads: usize,
    ) -> Result<NativeDecoder> {
        let s = words.size();
        let (vocab, d) = (s[0] as usize, s[1] as usize);
        let max_len = positions.size()[0] as usize;
        if heads == 0 || d % heads != 0 || out.inp != d || out.out != vocab {
            return Err(ModelError::config(
                "attention.heads",
                heads,
                "must divide d_model, with the output layer [vocab, d_model]",
            ));
        }
        Ok(NativeDecoder {
            words: values(words)?,
            positions: values(positions)?,
            layers,
            out,
            d,
            heads,
            vocab,
            max_len,
        })
    }

    /// Greedy words for the encoded windows `ctx` (context `[B, S, D]`, mask `[B, S]`),
    /// each window leaving at EOS (or PAD), at most `max_len` words; with
    /// `soft_top_k` > 0 also the soft targets (see [`Generated`]).
    pub fn generate(&self, ctx: &Context, soft_top_k: usize) -> Result<Generated> {
        let size = ctx.context.size();
        if size.len() != 3 || size[2] as usize != self.d {
            return Err(ModelError::input(
                "context",
                format!("[B, S, {}]", self.d),
                format!("{size:?}"),
            ));
        }
        let (b, s) = (size[0] as usize, size[1] as usize);
        let memory = values(&ctx.context)?;
        let mask: Vec<u8> = Vec::try_from(
            ctx.mask
                .to_device(tch::Device::Cpu)
                .to_kind(Kind::Uint8)
                .contiguous()
                .flatten(0, -1),
        )?;
        let mut run = Run::new(self, b, s, &memory, mask);
        let k = soft_top_k.min(self.vocab);
        let mut words: Vec<Vec<i64>> = vec![Vec::new(); b];
        let mut soft: Vec<(Vec<f32>, Vec<i64>)> = vec![(Vec::new(), Vec::new()); b];
        let mut active: Vec<usize> = (0..b).collect();
        let mut last: Vec<i64> = vec![crate::vocab::BOS; b];
        for pos in 0..self.max_len {
            if active.is_empty() {
                break;
            }
            let logits = run.step(&active, &last, pos);
            let mut still = Vec::with_capacity(active.len());
            let mut next = Vec::with_capacity(active.len());
            for (j, &r) in active.iter().enumerate() {
                let row = &logits[j * self.vocab..(j + 1) * self.vocab];
                if k > 0 {
                    top_k_probs(row, k, &mut soft[r]);
                }
                let id = argmax(row) as i64;
                if id != EOS && id != PAD {
                    words[r].push(id);
                    still.push(r);
                    next.push(id);
                }
            }
            active = still;
            last = next;
        }
        Ok((words, soft))
    }
}

/// The first index of the largest value (torch's argmax on the CPU).
fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

/// `e^x` for the softmaxes here (x ≤ 0 after the maximum is taken off): Cephes' expf
/// (x = n ln 2 + r, a degree-5 polynomial in r, 2^n from the exponent bits), within
/// ~1 ulp of libm's, without branches, so loops over it vectorise; 0 below -87.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    let z = x.clamp(-87.0, 88.0);
    let n = (z * LOG2E + 0.5).floor();
    let r = z - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        e * scale
    }
}

/// Appends softmax(row)'s k largest probabilities and their ids, largest first.
fn top_k_probs(row: &[f32], k: usize, into: &mut (Vec<f32>, Vec<i64>)) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let total: f32 = row.iter().map(|&v| exp(v - max)).sum();
    let mut idx: Vec<usize> = (0..row.len()).collect();
    idx.select_nth_unstable_by(k - 1, |&a, &b| row[b].total_cmp(&row[a]));
    let top = &mut idx[..k];
    top.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
    for &i in top.iter() {
        into.0.push(exp(row[i] - max) / total);
        into.1.push(i as i64);
    }
}

/// One batch part-way through decoding: the caches and the work buffers.
struct Run<'a> {
    dec: &'a NativeDecoder,
    /// Positions per window in the cross-attention's memory.
    s: usize,
    /// Per layer: the windows' cross-attention keys and values `[B, S, 2D]`.
    memory_kv: Vec<Vec<f32>>,
    mask: Vec<u8>,
    /// Per layer: each window's self-attention keys and values `[B, max_len, 2D]`.
    words_kv: Vec<Vec<f32>>,
    x: Vec<f32>,
    h: Vec<f32>,
    qkv: Vec<f32>,
    a: Vec<f32>,
    ff: Vec<f32>,
    logits: Vec<f32>,
    scores: Vec<f32>,
}

impl<'a> Run<'a> {
    fn new(dec: &'a NativeDecoder, b: usize, s: usize, memory: &[f32], mask: Vec<u8>) -> Run<'a> {
        let d = dec.d;
        let memory_kv = dec
            .layers
            .iter()
            .map(|l| {
                let mut kv = vec![0.0; b * s * 2 * d];
                l.cross_kv.apply(memory, b * s, &mut kv);
                kv
            })
            .collect();
        let ff_dim = dec.layers.first().map_or(0, |l| l.ff1.out);
        Run {
            dec,
            s,
            memory_kv,
            mask,
            words_kv: vec![vec![0.0; b * dec.max_len * 2 * d]; dec.layers.len()],
            x: vec![0.0; b * d],
            h: vec![0.0; b * d],
            qkv: vec![0.0; b * 3 * d],
            a: vec![0.0; b * d],
            ff: vec![0.0; b * ff_dim],
            logits: vec![0.0; b * dec.vocab],
            scores: vec![0.0; dec.max_len.max(s)],
        }
    }

    /// Feeds `last[j]` at `pos` to window `active[j]`; the next-word logits `[n, V]`.
    fn step(&mut self, active: &[usize], last: &[i64], pos: usize) -> &[f32] {
        let dec = self.dec;
        let (n, d) = (active.len(), dec.d);
        let p = &dec.positions[pos * d..(pos + 1) * d];
        for (j, &w) in last.iter().enumerate() {
            let e = &dec.words[w as usize * d..(w as usize + 1) * d];
            for (k, x) in self.x[j * d..(j + 1) * d].iter_mut().enumerate() {
                *x = e[k] + p[k];
            }
        }
        for li in 0..dec.layers.len() {
            self.layer(li, active, pos);
        }
        dec.out.apply(&self.x, n, &mut self.logits);
        &self.logits[..n * dec.vocab]
    }

    fn layer(&mut self, li: usize, active: &[usize], pos: usize) {
        let dec = self.dec;
        let l = &dec.layers[li];
        let (n, d, ml) = (active.len(), dec.d, dec.max_len);
        // Self-attention over this window's words so far.
        l.norm1.apply(&self.x, n, &mut self.h);
        l.qkv.apply(&self.h, n, &mut self.qkv);
        let cache = &mut self.words_kv[li];
        for (j, &r) in active.iter().enumerate() {
            let at = (r * ml + pos) * 2 * d;
            cache[at..at + 2 * d].copy_from_slice(&self.qkv[j * 3 * d + d..(j + 1) * 3 * d]);
        }
        for (j, &r) in active.iter().enumerate() {
            let q = &self.qkv[j * 3 * d..j * 3 * d + d];
            let kv = &cache[r * ml * 2 * d..(r * ml + pos + 1) * 2 * d];
            attend(
                q,
                kv,
                None,
                dec.heads,
                &mut self.scores,
                &mut self.a[j * d..(j + 1) * d],
            );
        }
        add_linear(&l.self_out, &self.a, n, &mut self.h, &mut self.x);
        // Cross-attention to the window.
        l.norm2.apply(&self.x, n, &mut self.h);
        l.cross_q.apply(&self.h, n, &mut self.qkv);
        let s = self.s;
        for (j, &r) in active.iter().enumerate() {
            let q = &self.qkv[j * d..(j + 1) * d];
            let kv = &self.memory_kv[li][r * s * 2 * d..(r + 1) * s * 2 * d];
            let mask = &self.mask[r * s..(r + 1) * s];
            attend(
                q,
                kv,
                Some(mask),
                dec.heads,
                &mut self.scores,
                &mut self.a[j * d..(j + 1) * d],
            );
        }
        add_linear(&l.cross_out, &self.a, n, &mut self.h, &mut self.x);
        // Feed-forward.
        l.norm3.apply(&self.x, n, &mut self.h);
        l.ff1.apply(&self.h, n, &mut self.ff);
        for v in &mut self.ff[..n * l.ff1.out] {
            *v = v.max(0.0);
        }
        add_linear(&l.ff2, &self.ff, n, &mut self.h, &mut self.x);
    }
}

/// `x += lin(input)`, with `tmp` as the product's buffer.
fn add_linear(lin: &Linear, input: &[f32], n: usize, tmp: &mut [f32], x: &mut [f32]) {
    lin.apply(input, n, tmp);
    for (x, t) in x[..n * lin.out].iter_mut().zip(&tmp[..n * lin.out]) {
        *x += t;
    }
}

/// One query `q [D]` attends, per head, to positions whose keys and values are
/// `kv [L, 2D]` (key then value); `mask [L]` (non-zero = may attend) where given.
/// A head with no position it may attend to gives zeros.
fn attend(
    q: &[f32],
    kv: &[f32],
    mask: Option<&[u8]>,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: this CPU has AVX-512F (checked just above).
            unsafe { attend_avx512(q, kv, mask, heads, scores, out) };
            return;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: this CPU has AVX2 and FMA (checked just above).
            unsafe { attend_avx2(q, kv, mask, heads, scores, out) };
            return;
        }
    }
    attention(q, kv, mask, heads, scores, out)
}

/// [`attention`] compiled for AVX-512.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn attend_avx512(
    q: &[f32],
    kv: &[f32],
    mask: Option<&[u8]>,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    attention(q, kv, mask, heads, scores, out)
}

/// [`attention`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(
    q: &[f32],
    kv: &[f32],
    mask: Option<&[u8]>,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    attention(q, kv, mask, heads, scores, out)
}

/// What [`attend`] computes.
#[inline(always)]
fn attention(
    q: &[f32],
    kv: &[f32],
    mask: Option<&[u8]>,
    heads: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    let d = q.len();
    let dh = d / heads;
    let len = kv.len() / (2 * d);
    let scale = 1.0 / (dh as f32).sqrt();
    for h in 0..heads {
        let qh = &q[h * dh..(h + 1) * dh];
        let mut max = f32::NEG_INFINITY;
        for t in 0..len {
            let allowed = mask.is_none_or(|m| m[t] != 0);
            scores[t] = if allowed {
                dot(qh, &kv[t * 2 * d + h * dh..t * 2 * d + (h + 1) * dh]) * scale
            } else {
                f32::NEG_INFINITY
            };
            max = max.max(scores[t]);
        }
        let o = &mut out[h * dh..(h + 1) * dh];
        o.fill(0.0);
        if max == f32::NEG_INFINITY {
            continue;
        }
        for s in &mut scores[..len] {
            *s = exp(*s - max);
        }
        let total = sum(&scores[..len]);
        for t in 0..len {
            let w = scores[t];
            if w > 0.0 {
                let v = &kv[t * 2 * d + d + h * dh..t * 2 * d + d + (h + 1) * dh];
                for (o, v) in o.iter_mut().zip(v) {
                    *o += w * v;
                }
            }
        }
        for o in o.iter_mut() {
            *o /= total;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ad_generator::{AdGenerator, AdGeneratorConfig};
    use crate::decoding::DecodeStrategy;

    /// A random generator's greedy words and top-5 soft targets, native against the
    /// libtorch cached decoding, on windows of different lengths (masked positions).
    #[test]
    fn native_decoding_equals_the_libtorch_decoding() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut c = AdGeneratorConfig::tiny();
        c.max_len = 12;
        let g = AdGenerator::new(&vs.root(), &c).unwrap();
        let (b, t) = (5i64, 6i64);
        let f = Tensor::randn([b, t, c.frame.out_dim], (Kind::Float, tch::Device::Cpu));
        let actions = Tensor::randint(c.num_actions, [b, t], (Kind::Int64, tch::Device::Cpu));
        let lens = [6i64, 1, 3, 6, 2];
        let mask = Tensor::from_slice(
            &(0..b * t)
                .map(|i| i % t < lens[(i / t) as usize])
                .collect::<Vec<bool>>(),
        )
        .view([b, t]);
        let ctx = tch::no_grad(|| g.encode_features(&f, &actions, &mask, false)).unwrap();
        let (want_words, want_soft) =
            tch::no_grad(|| g.generate_with_soft_targets(&ctx, &DecodeStrategy::Greedy, 5))
                .unwrap();
        let native = g.native_decoder().unwrap();
        let (words, soft) = native.generate(&ctx, 5).unwrap();
        assert_eq!(words, want_words);
        assert!(
            words.iter().any(|w| !w.is_empty()),
            "every sentence empty: {words:?}"
        );
        for (i, ((p, ids), (wp, wids))) in soft.iter().zip(&want_soft).enumerate() {
            assert_eq!(ids, wids, "window {i}");
            for (a, b) in p.iter().zip(wp) {
                assert!((a - b).abs() < 1e-5, "window {i}: {a} against {b}");
            }
        }
        let (no_soft_words, no_soft) = native.generate(&ctx, 0).unwrap();
        assert_eq!(no_soft_words, want_words);
        assert!(no_soft
            .iter()
            .all(|(p, ids)| p.is_empty() && ids.is_empty()));
    }

    #[test]
    fn exp_is_libm_exp_to_float_rounding() {
        for i in 0..=20_000 {
            let x = -90.0 + i as f32 * 0.0046;
            let (got, want) = (exp(x), x.exp());
            assert!(
                (got - want).abs() <= 2e-7 * want + 1e-37,
                "exp({x}) = {got}, libm {want}"
            );
        }
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn top_k_probs_are_the_softmax_largest_first() {
        let row = [0.5f32, 2.0, -1.0, 2.0, 1.0];
        let mut got = (Vec::new(), Vec::new());
        top_k_probs(&row, 3, &mut got);
        assert_eq!(got.1, vec![1, 3, 4]);
        let z: f32 = row.iter().map(|v| v.exp()).sum();
        for (p, &i) in got.0.iter().zip(&got.1) {
            assert!((p - row[i as usize].exp() / z).abs() < 1e-6);
        }
        assert_eq!(argmax(&row), 1);
    }
}
