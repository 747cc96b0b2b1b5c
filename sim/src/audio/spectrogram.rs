//! The SoundSpaces spectrogram, exactly.
//!
//! SoundSpaces (`SpectrogramSensor.compute_spectrogram`, used by AV-Nav and SAVi)
//! computes, per ear of a 1 s binaural waveform at 16 kHz:
//!
//! ```text
//! mag  = np.abs(librosa.stft(audio, n_fft=512, hop_length=160, win_length=400))  # 257 × 101
//! mag  = skimage.measure.block_reduce(mag, (4, 4), np.mean)                     # 65 × 26
//! spec = np.log1p(mag)
//! ```
//!
//! and stacks the ears channels-last (65 × 26 × 2). Here the output is channels-first,
//! 2 × 65 × 26 (docs/ARCHITECTURE.md §2: observations are channels-first), index
//! `ear·65·26 + freq·26 + time`, ear 0 = left.
//!
//! The details that make it exact:
//! - the window is scipy's *periodic* Hann of 400 samples, zero-padded centred to 512
//!   (56 zeros each side), as `librosa.filters.get_window` + `util.pad_center` do;
//! - `center=True` pads the signal by 256 samples each side. SoundSpaces pins
//!   `numba==0.48` and was used with librosa ≤ 0.8 (AV-Nav 2020, SAVi 2021), whose
//!   `stft` default is `pad_mode='reflect'`; librosa 0.9 changed the default to zero
//!   padding. [`StftPad::Reflect`] is the default here, [`StftPad::Constant`] matches a
//!   newer librosa. The two differ only in the first and last two STFT frames (0, 1,
//!   99, 100: time columns 0, 24 and 25 after pooling);
//! - `block_reduce` pads the partial last block (257 = 64·4 + 1 rows, 101 = 25·4 + 1
//!   frames) with zeros and still divides by 16.
//!
//! The FFT is `realfft`, planned once; per-thread scratch buffers mean no allocation
//! per call. This module does not know where the waveform comes from.

use std::cell::RefCell;
use std::sync::{Arc, OnceLock};

use realfft::num_complex::Complex;
use realfft::{RealFftPlanner, RealToComplex};
use serde::{Deserialize, Serialize};

use crate::{Result, SimError};

/// Samples per second of every waveform.
pub const SAMPLE_RATE: usize = 16_000;
/// STFT size (`n_fft`).
pub const N_FFT: usize = 512;
/// STFT hop (`hop_length`).
pub const HOP: usize = 160;
/// Hann window length (`win_length`).
pub const WIN: usize = 400;
/// Frequency bins of the STFT (`1 + n_fft / 2`).
pub const STFT_BINS: usize = N_FFT / 2 + 1;
/// STFT frames of 1 s (`1 + 16000 / 160`, `center=True`).
pub const STFT_FRAMES: usize = 1 + SAMPLE_RATE / HOP;
/// Mean-pooling block (`block_reduce(…, (4, 4), np.mean)`).
pub const POOL: usize = 4;
/// Frequency rows after pooling (`ceil(257 / 4)`).
pub const SPEC_FREQ: usize = STFT_BINS.div_ceil(POOL);
/// Time columns after pooling (`ceil(101 / 4)`).
pub const SPEC_TIME: usize = STFT_FRAMES.div_ceil(POOL);
/// Shape of a spectrogram observation: ears × frequency × time, channels-first.
pub const SPEC_SHAPE: [usize; 3] = [2, SPEC_FREQ, SPEC_TIME];
/// Floats in one spectrogram observation.
pub const SPEC_LEN: usize = 2 * SPEC_FREQ * SPEC_TIME;

/// How `librosa.stft(center=True)` pads the signal edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StftPad {
    /// `np.pad(mode='reflect')`: librosa ≤ 0.8, what SoundSpaces' results were made with.
    #[default]
    Reflect,
    /// Zeros: librosa ≥ 0.9's default.
    Constant,
}

/// Plan and window, shared by all threads.
struct Plan {
    fft: Arc<dyn RealToComplex<f32>>,
    /// The 400 non-zero taps of the centred, zero-padded periodic Hann window.
    window: [f32; WIN],
}

fn plan() -> &'static Plan {
    static PLAN: OnceLock<Plan> = OnceLock::new();
    PLAN.get_or_init(|| {
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(N_FFT);
        // scipy.signal.get_window('hann', 400, fftbins=True): periodic Hann.
        let window = std::array::from_fn(|n| {
            let x = 2.0 * std::f64::consts::PI * n as f64 / WIN as f64;
            (0.5 - 0.5 * x.cos()) as f32
        });
        Plan { fft, window }
    })
}

/// Per-thread buffers of one transform.
struct Scratch {
    padded: Vec<f32>,
    frame: Vec<f32>,
    spectrum: Vec<Complex<f32>>,
    fft_scratch: Vec<Complex<f32>>,
}

thread_local! {
    static SCRATCH: RefCell<Option<Scratch>> = const { RefCell::new(None) };
}

fn check_len(what: &str, got: usize, want: usize, allowed: &str) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(SimError::config(what, got, allowed))
    }
}

/// The SoundSpaces spectrogram of a 1 s binaural waveform (`[left, right]`, each
/// [`SAMPLE_RATE`] samples) into `out` ([`SPEC_LEN`] floats, 2 × 65 × 26
/// channels-first), with librosa ≤ 0.8's reflect padding.
pub fn spectrogram_of(binaural: &[&[f32]; 2], out: &mut [f32]) -> Result<()> {
    spectrogram_with_pad(binaural, StftPad::Reflect, out)
}

/// [`spectrogram_of`] with a chosen edge padding.
pub fn spectrogram_with_pad(binaural: &[&[f32]; 2], pad: StftPad, out: &mut [f32]) -> Result<()> {
    check_len(
        "spectrogram output buffer length",
        out.len(),
        SPEC_LEN,
        "must be 2·65·26 = 3380 floats",
    )?;
    for (ear, chunk) in out.chunks_exact_mut(SPEC_FREQ * SPEC_TIME).enumerate() {
        ear_spectrogram(binaural[ear], pad, chunk)?;
    }
    Ok(())
}

/// One ear: 65 × 26 pooled log1p magnitudes.
fn ear_spectrogram(signal: &[f32], pad: StftPad, out: &mut [f32]) -> Result<()> {
    out.fill(0.0);
    for_each_frame_magnitudes(signal, pad, |frame, mags| {
        let col = frame / POOL;
        // 257 = 64 full blocks of 4 bins and one bin alone.
        let (full, last) = mags.split_at(STFT_BINS - 1);
        for (row, b) in full.chunks_exact(POOL).enumerate() {
            out[row * SPEC_TIME + col] += (b[0] + b[1]) + (b[2] + b[3]);
        }
        out[(SPEC_FREQ - 1) * SPEC_TIME + col] += last[0];
    })?;
    // Mean over the full 4 × 4 block, zero padding included.
    let scale = 1.0 / (POOL * POOL) as f32;
    for v in out.iter_mut() {
        *v = (*v * scale).ln_1p();
    }
    Ok(())
}

/// Calls `f(frame, magnitudes)` for each of the 101 STFT frames of a 1 s signal, with
/// the 257 magnitudes `|X[k]|` of `librosa.stft(signal, 512, 160, 400, pad_mode)`.
pub(crate) fn for_each_frame_magnitudes(
    signal: &[f32],
    pad: StftPad,
    mut f: impl FnMut(usize, &[f32]),
) -> Result<()> {
    check_len(
        "waveform length",
        signal.len(),
        SAMPLE_RATE,
        "each ear must hold exactly 16000 samples (1 s at 16 kHz)",
    )?;
    let plan = plan();
    SCRATCH.with(|cell| {
        let mut guard = cell.borrow_mut();
        let s = guard.get_or_insert_with(|| Scratch {
            padded: vec![0.0; SAMPLE_RATE + N_FFT],
            frame: plan.fft.make_input_vec(),
            spectrum: plan.fft.make_output_vec(),
            fft_scratch: plan.fft.make_scratch_vec(),
        });
        let half = N_FFT / 2;
        let n = signal.len();
        s.padded[half..half + n].copy_from_slice(signal);
        for i in 0..half {
            let (left, right) = match pad {
                // numpy reflect: [a b c d] padded by 2 -> [c b | a b c d | c b].
                StftPad::Reflect => (signal[half - i], signal[n - 2 - i]),
                StftPad::Constant => (0.0, 0.0),
            };
            s.padded[i] = left;
            s.padded[half + n + i] = right;
        }
        let mut mags = [0.0f32; STFT_BINS];
        let lpad = (N_FFT - WIN) / 2;
        for frame in 0..STFT_FRAMES {
            let start = frame * HOP + lpad;
            // The FFT uses its input as scratch, so the zero taps are rewritten each time.
            s.frame[..lpad].fill(0.0);
            s.frame[lpad + WIN..].fill(0.0);
            for ((dst, &x), &w) in s.frame[lpad..lpad + WIN]
                .iter_mut()
                .zip(&s.padded[start..start + WIN])
                .zip(&plan.window)
            {
                *dst = x * w;
            }
            plan.fft
                .process_with_scratch(&mut s.frame, &mut s.spectrum, &mut s.fft_scratch)
                .map_err(|e| SimError::config("stft", e, "internal FFT size mismatch"))?;
            // |X| as sqrt(re² + im²) (`Complex::norm` calls hypot, ten times slower,
            // and nothing here can overflow), in two passes that vectorise.
            for (m, c) in mags.iter_mut().zip(&s.spectrum) {
                *m = c.re * c.re + c.im * c.im;
            }
            for m in mags.iter_mut() {
                *m = m.sqrt();
            }
            f(frame, &mags);
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shape_constants_are_soundspaces() {
        assert_eq!(SPEC_SHAPE, [2, 65, 26]);
        assert_eq!(STFT_FRAMES, 101);
        assert_eq!(STFT_BINS, 257);
    }

    #[test]
    fn silence_is_zero_and_a_tone_peaks_at_its_bin() {
        let zeros = vec![0.0f32; SAMPLE_RATE];
        let mut out = vec![1.0; SPEC_LEN];
        spectrogram_of(&[&zeros, &zeros], &mut out).unwrap();
        assert!(out.iter().all(|&v| v == 0.0));
        // 1 kHz is FFT bin 32 -> pooled row 8; only the right ear plays it.
        let tone: Vec<f32> = (0..SAMPLE_RATE)
            .map(|n| (2.0 * std::f32::consts::PI * 1000.0 * n as f32 / SAMPLE_RATE as f32).sin())
            .collect();
        spectrogram_of(&[&zeros, &tone], &mut out).unwrap();
        let right = &out[SPEC_FREQ * SPEC_TIME..];
        let row_energy = |r: usize| {
            right[r * SPEC_TIME..(r + 1) * SPEC_TIME]
                .iter()
                .sum::<f32>()
        };
        let best = (0..SPEC_FREQ).max_by(|&a, &b| row_energy(a).total_cmp(&row_energy(b)));
        assert_eq!(best, Some(8));
        assert!(out[..SPEC_FREQ * SPEC_TIME].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn wrong_lengths_are_typed_errors() {
        let short = vec![0.0f32; 100];
        let ok = vec![0.0f32; SAMPLE_RATE];
        let mut out = vec![0.0; SPEC_LEN];
        let err = spectrogram_of(&[&short, &ok], &mut out).unwrap_err();
        assert!(err.to_string().contains("16000 samples"), "{err}");
        let mut small = vec![0.0; 10];
        let err = spectrogram_of(&[&ok, &ok], &mut small).unwrap_err();
        assert!(err.to_string().contains("3380"), "{err}");
    }

    #[test]
    fn reflect_and_constant_padding_differ_only_at_the_edges() {
        let dc: Vec<f32> = (0..SAMPLE_RATE)
            .map(|n| 0.5 + 0.01 * (n % 7) as f32)
            .collect();
        let mut a = vec![0.0; SPEC_LEN];
        let mut b = vec![0.0; SPEC_LEN];
        spectrogram_with_pad(&[&dc, &dc], StftPad::Reflect, &mut a).unwrap();
        spectrogram_with_pad(&[&dc, &dc], StftPad::Constant, &mut b).unwrap();
        for i in 0..SPEC_LEN {
            let col = i % SPEC_TIME;
            // Frames 0, 1 and 99, 100 reach into the padding.
            if col == 0 || col >= SPEC_TIME - 2 {
                continue;
            }
            assert_eq!(a[i], b[i], "column {col} must not depend on the padding");
        }
        assert!((0..SPEC_LEN).any(|i| (a[i] - b[i]).abs() > 1e-3));
    }
}
