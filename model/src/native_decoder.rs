//! The ADGenerator's decoder in plain Rust, for greedy labelling on the CPU.
//!
//! At the teacher's sizes (d_model 64, two decoder layers, 172 words) one word of one
//! window costs ~0.1 M multiply-adds. Through libtorch a word is ~60 small ops (norms,
//! projections, attention, concatenation of the key/value cache, re-indexing when a
//! window ends), each with its own dispatch and allocation, and those cost many times
//! the arithmetic (issue 15: 66–93 % of a batch's time was decoding). Here a word of a
//! batch is a few matrix products into buffers allocated once per batch; each window's
//! keys and values live in its own slot, so a window leaving at its EOS moves nothing.
//! The products keep a block of sums in registers while the inputs go by (4 rows × 16
//! columns, or 1 × 64; AVX2 with fused multiply-adds where the CPU has them, weights
//! padded to whole blocks); attention keeps keys transposed per head, so scores come
//! 8 positions at a time; the softmaxes' `exp` has no float-to-int conversion, so its
//! loops vectorise; the top-k soft targets come from one pass over the logits.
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

/// Columns of a product computed together for one input row: eight 8-float vectors,
/// enough independent multiply-add chains to hide their latency. Weights are padded to a
/// multiple of it with zero columns, so every block is whole.
const COLS_1: usize = 64;
/// Columns computed together for four input rows (8 vectors of accumulators again).
const COLS_4: usize = 16;

/// `y = x Wᵀ + b`, the weights kept transposed (`[in, out]`, row-major, each row padded
/// with zeros to `stride` = a multiple of [`COLS_1`]) so that a block of output columns
/// is a sum of weight-row pieces scaled by the inputs, kept in registers from the first
/// input to the last.
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    /// `Wᵀ [in, stride]`, columns from `out` on zero.
    wt: Vec<f32>,
    /// `[stride]`, zero from `out` on.
    b: Vec<f32>,
    inp: usize,
    out: usize,
    stride: usize,
}

impl Linear {
    pub(crate) fn of(l: &nn::Linear) -> Result<Linear> {
        let s = l.ws.size();
        let (out, inp) = (s[0] as usize, s[1] as usize);
        let b = match &l.bs {
            Some(b) => values(b)?,
            None => vec![0.0; out],
        };
        Ok(Linear::padded(&values(&l.ws.tr())?, &b, inp, out))
    }

    /// From `wt [inp, out]` and `b [out]`, padded to the kernels' column blocks.
    fn padded(wt: &[f32], b: &[f32], inp: usize, out: usize) -> Linear {
        let stride = out.div_ceil(COLS_1) * COLS_1;
        let mut padded = vec![0.0; inp * stride];
        for (row, w) in padded.chunks_exact_mut(stride).zip(wt.chunks_exact(out)) {
            row[..out].copy_from_slice(w);
        }
        let mut bias = vec![0.0; stride];
        bias[..out].copy_from_slice(b);
        Linear {
            wt: padded,
            b: bias,
            inp,
            out,
            stride,
        }
    }

    /// Several layers over the same input as one (their outputs side by side).
    fn stacked(parts: &[Linear]) -> Linear {
        let inp = parts[0].inp;
        let out: usize = parts.iter().map(|p| p.out).sum();
        let mut wt = Vec::with_capacity(inp * out);
        for k in 0..inp {
            for p in parts {
                wt.extend_from_slice(&p.wt[k * p.stride..k * p.stride + p.out]);
            }
        }
        let b: Vec<f32> = parts
            .iter()
            .flat_map(|p| p.b[..p.out].iter().copied())
            .collect();
        Linear::padded(&wt, &b, inp, out)
    }

    /// `y [n, out] = x [n, in] · Wᵀ + b`.
    fn apply(&self, x: &[f32], n: usize, y: &mut [f32]) {
        let (i, o) = (self.inp, self.out);
        assert!(
            x.len() >= n * i && y.len() >= n * o,
            "linear: buffer too small"
        );
        let (x, y) = (&x[..n * i], &mut y[..n * o]);
        product(self, x, y, false);
    }
}

/// Whether this CPU has AVX2 and fused multiply-adds: the kernels of [`simd`] and the
/// AVX2 builds of [`attention`] and [`exp_sum`].
fn fused() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `y [n, out] = x [n, in] · Wᵀ + b`: four rows at a time in blocks of [`COLS_4`]
/// columns, the rest one at a time in blocks of [`COLS_1`]; in AVX2 with fused
/// multiply-adds where the CPU has them, unless `portable`.
fn product(l: &Linear, x: &[f32], y: &mut [f32], portable: bool) {
    let (i, o) = (l.inp, l.out);
    let simd = !portable && fused();
    let mut xs = x.chunks_exact(4 * i);
    let mut ys = y.chunks_exact_mut(4 * o);
    for (x4, y4) in (&mut xs).zip(&mut ys) {
        #[cfg(target_arch = "x86_64")]
        if simd {
            // SAFETY: this CPU has AVX2 and FMA (`fused`).
            unsafe { simd::rows4(l, x4, y4) };
            continue;
        }
        rows4(l, x4, y4);
    }
    for (x1, y1) in xs
        .remainder()
        .chunks_exact(i)
        .zip(ys.into_remainder().chunks_exact_mut(o))
    {
        #[cfg(target_arch = "x86_64")]
        if simd {
            // SAFETY: this CPU has AVX2 and FMA (`fused`).
            unsafe { simd::row1(l, x1, y1) };
            continue;
        }
        row1(l, x1, y1);
    }
}

/// `y [4, out] = x [4, in] · Wᵀ + b`, [`COLS_4`] columns at a time: the 4 × 16 sums
/// stay together while the inputs go by, each weight-row piece loaded once for the four.
fn rows4(l: &Linear, x: &[f32], y: &mut [f32]) {
    const C: usize = COLS_4;
    let (i, o, stride) = (l.inp, l.out, l.stride);
    let (x0, rest) = x.split_at(i);
    let (x1, rest) = rest.split_at(i);
    let (x2, x3) = rest.split_at(i);
    for c in (0..o).step_by(C) {
        let bias: [f32; C] = l.b[c..c + C].try_into().expect("padded bias");
        let mut acc = [bias; 4];
        let ws = l.wt.chunks_exact(stride);
        for ((((w, &a0), &a1), &a2), &a3) in ws.zip(x0).zip(x1).zip(x2).zip(x3) {
            let w = &w[c..c + C];
            for (acc, a) in acc.iter_mut().zip([a0, a1, a2, a3]) {
                for (s, &w) in acc.iter_mut().zip(w) {
                    *s += a * w;
                }
            }
        }
        let width = C.min(o - c);
        for (r, acc) in acc.iter().enumerate() {
            y[r * o + c..r * o + c + width].copy_from_slice(&acc[..width]);
        }
    }
}

/// `y [out] = x [in] · Wᵀ + b`, [`COLS_1`] columns at a time.
fn row1(l: &Linear, x: &[f32], y: &mut [f32]) {
    const C: usize = COLS_1;
    let (o, stride) = (l.out, l.stride);
    for c in (0..o).step_by(C) {
        let mut acc: [f32; C] = l.b[c..c + C].try_into().expect("padded bias");
        for (w, &a) in l.wt.chunks_exact(stride).zip(x) {
            for (s, &w) in acc.iter_mut().zip(&w[c..c + C]) {
                *s += a * w;
            }
        }
        let width = C.min(o - c);
        y[c..c + width].copy_from_slice(&acc[..width]);
    }
}

/// [`rows4`] and [`row1`] in AVX2 with fused multiply-adds: the compiler does not keep
/// the sums of the portable code in vector registers once they are fused, so the
/// registers are named here (8 accumulators of 8 floats each).
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::{
        __m256, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_storeu_ps,
    };

    use super::{Linear, COLS_1, COLS_4};

    /// Stores `acc` (the sums of one row, `8 × N` columns from `c`) into `y`'s first
    /// `out - c` places at most.
    ///
    /// # Safety
    /// AVX2 must be available; `y` must hold `min(8 N, out - c)` floats.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store<const N: usize>(acc: &[__m256; N], y: &mut [f32], width: usize) {
        let mut row = [0f32; COLS_1];
        for (v, a) in acc.iter().enumerate() {
            // SAFETY: `row` holds 8 N ≤ COLS_1 floats.
            unsafe { _mm256_storeu_ps(row.as_mut_ptr().add(8 * v), *a) };
        }
        y[..width].copy_from_slice(&row[..width]);
    }

    /// [`super::rows4`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA. Buffer sizes are checked.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows4(l: &Linear, x: &[f32], y: &mut [f32]) {
        let (i, o, stride) = (l.inp, l.out, l.stride);
        assert!(x.len() == 4 * i && y.len() == 4 * o && l.wt.len() == i * stride);
        assert!(stride % COLS_4 == 0 && l.b.len() == stride);
        for c in (0..o).step_by(COLS_4) {
            // SAFETY (every load below): c + 16 ≤ stride, since stride is a multiple of
            // 16 above `out`; weight rows k < i lie inside `wt [i, stride]`; input
            // places r i + k < 4 i lie inside `x`.
            unsafe {
                let b = l.b.as_ptr().add(c);
                let (b0, b1) = (_mm256_loadu_ps(b), _mm256_loadu_ps(b.add(8)));
                let mut acc = [[b0, b1]; 4];
                let mut w = l.wt.as_ptr().add(c);
                for k in 0..i {
                    let (w0, w1) = (_mm256_loadu_ps(w), _mm256_loadu_ps(w.add(8)));
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let a = _mm256_set1_ps(*x.get_unchecked(r * i + k));
                        acc[0] = _mm256_fmadd_ps(a, w0, acc[0]);
                        acc[1] = _mm256_fmadd_ps(a, w1, acc[1]);
                    }
                    w = w.add(stride);
                }
                let width = COLS_4.min(o - c);
                for (r, acc) in acc.iter().enumerate() {
                    store(acc, &mut y[r * o + c..], width);
                }
            }
        }
    }

    /// [`super::row1`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA. Buffer sizes are checked.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row1(l: &Linear, x: &[f32], y: &mut [f32]) {
        let (i, o, stride) = (l.inp, l.out, l.stride);
        assert!(x.len() == i && y.len() == o && l.wt.len() == i * stride);
        assert!(stride % COLS_1 == 0 && l.b.len() == stride);
        for c in (0..o).step_by(COLS_1) {
            // SAFETY (every load below): c + 64 ≤ stride (a multiple of 64 above
            // `out`); weight rows k < i lie inside `wt [i, stride]`.
            unsafe {
                let b = l.b.as_ptr().add(c);
                let mut acc: [__m256; 8] = std::array::from_fn(|v| _mm256_loadu_ps(b.add(8 * v)));
                let mut w = l.wt.as_ptr().add(c);
                for &a in x {
                    let a = _mm256_set1_ps(a);
                    for (v, acc) in acc.iter_mut().enumerate() {
                        *acc = _mm256_fmadd_ps(a, _mm256_loadu_ps(w.add(8 * v)), *acc);
                    }
                    w = w.add(stride);
                }
                store(&acc, &mut y[c..], COLS_1.min(o - c));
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
                let row = &mut logits[j * self.vocab..(j + 1) * self.vocab];
                let id = if k > 0 {
                    top_k_probs(row, k, &mut soft[r])
                } else {
                    argmax(row)
                } as i64;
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
    // n is a whole number in [-126, 128]: added to 1.5 · 2^23 it sits in the low bits of
    // the sum's mantissa, read off without a float-to-int conversion (whose saturation
    // and NaN rules keep the loop from being vectorised).
    let whole = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    let scale = f32::from_bits(whole.wrapping_add(127) << 23);
    if x < -87.0 {
        0.0
    } else {
        e * scale
    }
}

/// Appends softmax(row)'s k largest probabilities and their ids, largest first (the
/// earlier id first among equal values), and returns the largest's id (torch's argmax).
/// One pass keeps the k best so far, so most values cost one comparison with the k-th;
/// `row` is left holding `exp(v - max)`.
fn top_k_probs(row: &mut [f32], k: usize, into: &mut (Vec<f32>, Vec<i64>)) -> usize {
    let base = into.1.len();
    for (i, &v) in row.iter().enumerate() {
        let filled = into.1.len() - base;
        if filled == k && v <= into.0[base + k - 1] {
            continue;
        }
        let at = base + into.0[base..].partition_point(|&u| u >= v);
        into.0.insert(at, v);
        into.1.insert(at, i as i64);
        into.0.truncate(base + k);
        into.1.truncate(base + k);
    }
    let max = into.0[base];
    let inv = 1.0 / exp_total(row, max);
    for p in &mut into.0[base..] {
        *p = exp(*p - max) * inv;
    }
    into.1[base] as usize
}

/// `Σ exp(v - max)` over `row`, vectorised where the CPU allows; `row` is left holding
/// the terms.
fn exp_total(row: &mut [f32], max: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if fused() {
        // SAFETY: this CPU has AVX2 and FMA (`fused`).
        return unsafe { exp_total_avx2(row, max) };
    }
    exp_sum(row, max)
}

/// [`exp_sum`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_total_avx2(row: &mut [f32], max: f32) -> f32 {
    exp_sum(row, max)
}

/// What [`exp_total`] computes: the terms in place (a loop the compiler vectorises),
/// then their sum.
#[inline(always)]
fn exp_sum(row: &mut [f32], max: f32) -> f32 {
    for v in row.iter_mut() {
        *v = exp(*v - max);
    }
    sum(row)
}

/// One batch part-way through decoding: the caches and the work buffers.
///
/// Keys are kept transposed per head (`[H, dh, positions]`), so a head's scores over
/// all positions are `dh` unit-stride multiply-adds across positions; values stay
/// row-major (`[positions, D]`), so a position adds its value row for all heads at once.
struct Run<'a> {
    dec: &'a NativeDecoder,
    /// Positions per window in the cross-attention's memory.
    s: usize,
    /// `S` rounded up to whole [`LANES`]: the memory keys' stride.
    s_stride: usize,
    /// `max_len` rounded up to whole [`LANES`]: the word keys' stride.
    ml_stride: usize,
    /// Per layer: the windows' cross-attention keys, transposed, `[B, H, dh, s_stride]`.
    memory_k: Vec<Vec<f32>>,
    /// Per layer: the windows' cross-attention values `[B, S, D]`.
    memory_v: Vec<Vec<f32>>,
    mask: Vec<u8>,
    /// Per layer: each window's self-attention keys, transposed,
    /// `[B, H, dh, ml_stride]`.
    words_k: Vec<Vec<f32>>,
    /// Per layer: each window's self-attention values `[B, max_len, D]`.
    words_v: Vec<Vec<f32>>,
    x: Vec<f32>,
    h: Vec<f32>,
    qkv: Vec<f32>,
    a: Vec<f32>,
    ff: Vec<f32>,
    logits: Vec<f32>,
    /// `[H, max(max_len, S)]`.
    scores: Vec<f32>,
}

impl<'a> Run<'a> {
    fn new(dec: &'a NativeDecoder, b: usize, s: usize, memory: &[f32], mask: Vec<u8>) -> Run<'a> {
        let d = dec.d;
        let (s_stride, ml_stride) = (
            s.div_ceil(LANES) * LANES,
            dec.max_len.div_ceil(LANES) * LANES,
        );
        let mut kv = vec![0.0; b * s * 2 * d];
        let (mut memory_k, mut memory_v) = (Vec::new(), Vec::new());
        for l in &dec.layers {
            l.cross_kv.apply(memory, b * s, &mut kv);
            let mut k = vec![0.0; b * s_stride * d];
            let mut v = vec![0.0; b * s * d];
            for (t, row) in kv.chunks_exact(2 * d).enumerate() {
                let (w, p) = (t / s, t % s);
                for (c, &key) in row[..d].iter().enumerate() {
                    k[(w * d + c) * s_stride + p] = key;
                }
                v[t * d..(t + 1) * d].copy_from_slice(&row[d..]);
            }
            memory_k.push(k);
            memory_v.push(v);
        }
        let ff_dim = dec.layers.first().map_or(0, |l| l.ff1.out);
        let layers = dec.layers.len();
        Run {
            dec,
            s,
            s_stride,
            ml_stride,
            memory_k,
            memory_v,
            mask,
            words_k: vec![vec![0.0; b * ml_stride * d]; layers],
            words_v: vec![vec![0.0; b * dec.max_len * d]; layers],
            x: vec![0.0; b * d],
            h: vec![0.0; b * d],
            qkv: vec![0.0; b * 3 * d],
            a: vec![0.0; b * d],
            ff: vec![0.0; b * ff_dim],
            logits: vec![0.0; b * dec.vocab],
            scores: vec![0.0; dec.heads * dec.max_len.max(s)],
        }
    }

    /// Feeds `last[j]` at `pos` to window `active[j]`; the next-word logits `[n, V]`.
    fn step(&mut self, active: &[usize], last: &[i64], pos: usize) -> &mut [f32] {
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
        &mut self.logits[..n * dec.vocab]
    }

    fn layer(&mut self, li: usize, active: &[usize], pos: usize) {
        let dec = self.dec;
        let l = &dec.layers[li];
        let (n, d, ml, mls) = (active.len(), dec.d, dec.max_len, self.ml_stride);
        // Self-attention over this window's words so far.
        l.norm1.apply(&self.x, n, &mut self.h);
        l.qkv.apply(&self.h, n, &mut self.qkv);
        let (keys, vals) = (&mut self.words_k[li], &mut self.words_v[li]);
        for (j, &r) in active.iter().enumerate() {
            let row = &self.qkv[j * 3 * d..(j + 1) * 3 * d];
            for (c, &key) in row[d..2 * d].iter().enumerate() {
                keys[(r * d + c) * mls + pos] = key;
            }
            vals[(r * ml + pos) * d..(r * ml + pos + 1) * d].copy_from_slice(&row[2 * d..]);
        }
        for (j, &r) in active.iter().enumerate() {
            attend(
                Attend {
                    q: &self.qkv[j * 3 * d..j * 3 * d + d],
                    keys: &keys[r * d * mls..(r + 1) * d * mls],
                    stride: mls,
                    values: &vals[r * ml * d..(r * ml + pos + 1) * d],
                    mask: None,
                    heads: dec.heads,
                },
                &mut self.scores,
                &mut self.a[j * d..(j + 1) * d],
            );
        }
        add_linear(&l.self_out, &self.a, n, &mut self.h, &mut self.x);
        // Cross-attention to the window.
        l.norm2.apply(&self.x, n, &mut self.h);
        l.cross_q.apply(&self.h, n, &mut self.qkv);
        let (s, ss) = (self.s, self.s_stride);
        for (j, &r) in active.iter().enumerate() {
            attend(
                Attend {
                    q: &self.qkv[j * d..(j + 1) * d],
                    keys: &self.memory_k[li][r * d * ss..(r + 1) * d * ss],
                    stride: ss,
                    values: &self.memory_v[li][r * s * d..(r + 1) * s * d],
                    mask: Some(&self.mask[r * s..(r + 1) * s]),
                    heads: dec.heads,
                },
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

/// One query's attention: `q [D]` against the first `L = values.len() / D` positions of
/// `keys [H, dh, stride]` (transposed per head; `stride` ≥ `L` rounded up to whole
/// [`LANES`]) and `values [L, D]`; `mask [L]`
/// (non-zero = may attend) where given. A head with no position it may attend to gives
/// zeros.
struct Attend<'a> {
    q: &'a [f32],
    keys: &'a [f32],
    stride: usize,
    values: &'a [f32],
    mask: Option<&'a [u8]>,
    heads: usize,
}

/// Writes [`Attend`]'s result to `out [D]`, with `scores [H, ≥ L]` as work space.
fn attend(a: Attend<'_>, scores: &mut [f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: this CPU has AVX-512F (checked just above).
            unsafe { attend_avx512(a, scores, out) };
            return;
        }
        if fused() {
            // SAFETY: this CPU has AVX2 and FMA (`fused`).
            unsafe { attend_avx2(a, scores, out) };
            return;
        }
    }
    attention(a, scores, out)
}

/// [`attention`] compiled for AVX-512.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn attend_avx512(a: Attend<'_>, scores: &mut [f32], out: &mut [f32]) {
    attention(a, scores, out)
}

/// [`attention`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(a: Attend<'_>, scores: &mut [f32], out: &mut [f32]) {
    attention(a, scores, out)
}

/// Positions (or value columns) summed together in registers by [`attention`]; key
/// strides are multiples of it.
const LANES: usize = 8;

/// What [`attend`] computes: per head the scaled scores, [`LANES`] positions at a time
/// with the sums over the head's dimensions in registers, the softmax, then the
/// weighted values, [`LANES`] columns at a time with two sums (even and odd positions)
/// in registers.
#[inline(always)]
fn attention(a: Attend<'_>, scores: &mut [f32], out: &mut [f32]) {
    let d = a.q.len();
    let dh = d / a.heads;
    let len = a.values.len() / d;
    let scale = 1.0 / (dh as f32).sqrt();
    for h in 0..a.heads {
        let sh = &mut scores[h * len..(h + 1) * len];
        let keys = &a.keys[h * dh * a.stride..(h + 1) * dh * a.stride];
        let q = &a.q[h * dh..(h + 1) * dh];
        for t0 in (0..len).step_by(LANES) {
            let mut acc = [0f32; LANES];
            for (&qc, row) in q.iter().zip(keys.chunks_exact(a.stride)) {
                let k = &row[t0..t0 + LANES];
                for (s, &k) in acc.iter_mut().zip(k) {
                    *s += qc * k;
                }
            }
            let width = LANES.min(len - t0);
            sh[t0..t0 + width].copy_from_slice(&acc[..width]);
        }
        let mut max = f32::NEG_INFINITY;
        match a.mask {
            Some(m) => {
                for (s, &m) in sh.iter_mut().zip(&m[..len]) {
                    *s = if m != 0 {
                        *s * scale
                    } else {
                        f32::NEG_INFINITY
                    };
                    max = max.max(*s);
                }
            }
            None => {
                for s in sh.iter_mut() {
                    *s *= scale;
                    max = max.max(*s);
                }
            }
        }
        let o = &mut out[h * dh..(h + 1) * dh];
        if max == f32::NEG_INFINITY {
            // Nothing to attend to.
            o.fill(0.0);
            continue;
        }
        for s in sh.iter_mut() {
            *s = exp(*s - max);
        }
        let inv = 1.0 / sum(sh);
        let whole = dh - dh % LANES;
        for c0 in (0..whole).step_by(LANES) {
            let col = h * dh + c0;
            let (mut even, mut odd) = ([0f32; LANES], [0f32; LANES]);
            let mut rows = a.values.chunks_exact(d).zip(sh.iter());
            while let (Some((v0, &w0)), next) = (rows.next(), rows.next()) {
                let v0: &[f32; LANES] = v0[col..col + LANES].try_into().expect("lanes");
                for (s, &v) in even.iter_mut().zip(v0) {
                    *s += w0 * v;
                }
                if let Some((v1, &w1)) = next {
                    let v1: &[f32; LANES] = v1[col..col + LANES].try_into().expect("lanes");
                    for (s, &v) in odd.iter_mut().zip(v1) {
                        *s += w1 * v;
                    }
                }
            }
            for ((o, e), od) in o[c0..c0 + LANES].iter_mut().zip(even).zip(odd) {
                *o = (e + od) * inv;
            }
        }
        for (c, o) in o.iter_mut().enumerate().skip(whole) {
            let col = h * dh + c;
            let total: f32 = a
                .values
                .chunks_exact(d)
                .zip(sh.iter())
                .map(|(v, &w)| w * v[col])
                .sum();
            *o = total * inv;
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

    /// The blocked product against the textbook sum, over row counts that use the
    /// four-row and the one-row kernels and widths that are not whole column blocks.
    #[test]
    fn blocked_products_are_the_plain_sums() {
        let mut seed = 7u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        for (inp, out) in [(64, 172), (5, 20), (64, 192), (3, 1)] {
            let wt: Vec<f32> = (0..inp * out).map(|_| next()).collect();
            let b: Vec<f32> = (0..out).map(|_| next()).collect();
            let lin = Linear::padded(&wt, &b, inp, out);
            let two = Linear::stacked(&[lin.clone(), lin.clone()]);
            for n in [1, 3, 4, 7, 9] {
                let x: Vec<f32> = (0..n * inp).map(|_| next()).collect();
                let mut y = vec![f32::NAN; n * out];
                lin.apply(&x, n, &mut y);
                let mut y2 = vec![f32::NAN; n * 2 * out];
                two.apply(&x, n, &mut y2);
                // The portable path (no fused multiply-add) as well.
                let mut plain = vec![f32::NAN; n * out];
                product(&lin, &x, &mut plain, true);
                for r in 0..n {
                    for c in 0..out {
                        let want: f32 = b[c]
                            + (0..inp)
                                .map(|k| x[r * inp + k] * wt[k * out + c])
                                .sum::<f32>();
                        let got = y[r * out + c];
                        assert!((got - want).abs() < 1e-5, "[{r}, {c}] of {n}x{inp}x{out}");
                        assert!(
                            (plain[r * out + c] - want).abs() < 1e-5,
                            "portable [{r}, {c}]"
                        );
                        assert_eq!(y2[r * 2 * out + c], got);
                        assert_eq!(y2[r * 2 * out + out + c], got);
                    }
                }
            }
        }
    }

    /// Blocked attention (as compiled for this CPU and portable) against the textbook softmax, with a mask,
    /// a head width that is not whole [`LANES`] and a head with nothing to attend to.
    #[test]
    fn blocked_attention_is_the_plain_softmax() {
        let mut seed = 11u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        for (d, heads, len) in [(24usize, 2usize, 13usize), (64, 4, 20), (32, 4, 1)] {
            let dh = d / heads;
            let stride = len.div_ceil(LANES) * LANES;
            let q: Vec<f32> = (0..d).map(|_| next()).collect();
            let k: Vec<f32> = (0..len * d).map(|_| next()).collect();
            let values: Vec<f32> = (0..len * d).map(|_| next()).collect();
            let mut keys = vec![0.0; d * stride];
            for t in 0..len {
                for c in 0..d {
                    keys[c * stride + t] = k[t * d + c];
                }
            }
            let mask: Vec<u8> = (0..len).map(|t| u8::from(t % 3 != 1)).collect();
            for masked in [false, true] {
                let mut want = vec![0.0f32; d];
                for h in 0..heads {
                    let allowed = |t: usize| !masked || mask[t] != 0;
                    let score = |t: usize| {
                        (0..dh)
                            .map(|c| q[h * dh + c] * k[t * d + h * dh + c])
                            .sum::<f32>()
                            / (dh as f32).sqrt()
                    };
                    let ts: Vec<usize> = (0..len).filter(|&t| allowed(t)).collect();
                    let m = ts
                        .iter()
                        .map(|&t| score(t))
                        .fold(f32::NEG_INFINITY, f32::max);
                    let z: f32 = ts.iter().map(|&t| (score(t) - m).exp()).sum();
                    for c in 0..dh {
                        want[h * dh + c] = ts
                            .iter()
                            .map(|&t| (score(t) - m).exp() / z * values[t * d + h * dh + c])
                            .sum();
                    }
                }
                let run = |fused: bool| {
                    let a = Attend {
                        q: &q,
                        keys: &keys,
                        stride,
                        values: &values,
                        mask: masked.then_some(&mask[..]),
                        heads,
                    };
                    let (mut scores, mut out) = (vec![0.0; heads * len], vec![f32::NAN; d]);
                    if fused {
                        attend(a, &mut scores, &mut out);
                    } else {
                        attention(a, &mut scores, &mut out);
                    }
                    out
                };
                for fused in [false, true] {
                    for (c, (g, w)) in run(fused).iter().zip(&want).enumerate() {
                        assert!(
                            (g - w).abs() < 1e-5,
                            "d {d} len {len} masked {masked}: [{c}]"
                        );
                    }
                }
            }
        }
        // A head whose every position is masked gives zeros.
        let (q, keys, values) = (vec![1.0; 8], vec![1.0; 8 * LANES], vec![1.0; 8]);
        let mut out = vec![f32::NAN; 8];
        let a = Attend {
            q: &q,
            keys: &keys,
            stride: LANES,
            values: &values,
            mask: Some(&[0]),
            heads: 2,
        };
        attend(a, &mut [0.0; 2], &mut out);
        assert_eq!(out, vec![0.0; 8]);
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
        let mut got = (vec![0.25], vec![9]);
        assert_eq!(top_k_probs(&mut row.clone(), 3, &mut got), 1);
        assert_eq!(got.0.remove(0), 0.25, "what was there before stays");
        assert_eq!(got.1.remove(0), 9);
        assert_eq!(got.1, vec![1, 3, 4]);
        let z: f32 = row.iter().map(|v| v.exp()).sum();
        for (p, &i) in got.0.iter().zip(&got.1) {
            assert!((p - row[i as usize].exp() / z).abs() < 1e-6);
        }
        assert_eq!(argmax(&row), 1);
        // Ties at the k-th place go to the earlier id; k = the whole row sorts it.
        let mut ties = (Vec::new(), Vec::new());
        assert_eq!(top_k_probs(&mut [1.0, 3.0, 3.0, 3.0, 0.0], 2, &mut ties), 1);
        assert_eq!(ties.1, vec![1, 2]);
        let mut all = (Vec::new(), Vec::new());
        top_k_probs(&mut row.clone(), row.len(), &mut all);
        assert_eq!(all.1, vec![1, 3, 4, 0, 2]);
        assert!((all.0.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }
}
