//! Audio at 16 kHz for the embedded simulator, as SoundSpaces does it.
//!
//! A sound source stands at a graph node and plays one of its category's synthetic
//! clips ([`clip`]) in a loop. Step `t` of an episode hears the next second of it:
//! samples `[t·16000, (t+1)·16000)` of the looping clip convolved with the binaural
//! room impulse response (BRIR) of the listener's (node, heading) and the source node,
//! including the tail of the previous second through the same response (SoundSpaces'
//! `mode='valid'` convolution of the last `len(BRIR) − 1` samples too), so the sound is
//! continuous. Before step 0 the source was silent; across the clip's end the loop
//! carries on (SoundSpaces 1.0 drops the wrapped tail, its continuous simulator keeps
//! it, as here). After the episode's `duration` the task passes `silent` and the
//! spectrogram is exactly zero, computed from nothing. Several sources (a goal and a
//! distractor) add up.
//!
//! What repeats, and is cached (each cache bounded in bytes, with hit/miss counters,
//! [`SceneAudio::cache_stats`]):
//! - the BRIR spectrum per (listener node, heading, source node): built by
//!   `propagation` and transformed once;
//! - the spectrum of each clip segment, per (clip, second of the clip, whether a
//!   previous second exists): the clip cycles every [`CLIP_SECONDS`];
//! - the finished spectrogram per (listener state, sources, segment): the listener
//!   stands on one of nodes × 4 headings, so a revisit at the same clip second is a
//!   copy.
//!
//! Everything cached is exactly what would be recomputed (the same floats), so caching
//! changes no output. A miss costs two inverse FFTs of ~20 k points (the convolution,
//! both sources summed in the frequency domain) plus the 2 × 101 STFT frames.
//!
//! Not here: when the sound stops and which sources an episode has (the task and the
//! episode sets), or the picture of a whole episode.

mod bench;
mod cache;
mod clips;
mod config;
mod propagation;
mod recipes;
mod scene_audio;
mod spectrogram;

use std::path::Path;

use serde::{Deserialize, Serialize};

pub use bench::{bench_audio, bench_steps_per_sec, AudioBench, EPISODE_STEPS};
pub use cache::CacheStats;
pub use clips::{clip, CLIP_LEN, CLIP_SECONDS};
pub use config::AudioConfig;
pub use propagation::{
    paths, render_brir, render_brir_with_noise, reverb_noise, sabine_rt60, woodworth_itd, Arrival,
    Paths, Reverb,
};
pub use spectrogram::{
    spectrogram_of, spectrogram_with_pad, StftPad, HOP, N_FFT, POOL, SAMPLE_RATE, SPEC_FREQ,
    SPEC_LEN, SPEC_SHAPE, SPEC_TIME, STFT_BINS, STFT_FRAMES, WIN,
};

pub use scene_audio::{AudioCaches, SceneAudio};

use crate::category::Category;
use crate::{Result, SimError};

/// Most sound sources one step may mix (a goal and distractors).
pub const MAX_SOURCES: usize = 4;

/// A sound source of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SoundSource {
    /// Graph node it plays at.
    pub node: u32,
    pub category: Category,
    /// Clip index, `0..CLIPS_PER_CATEGORY`.
    pub clip: u32,
    /// Amplitude gain (1 = the clip as normalised).
    pub gain: f32,
}

/// Counters of a scene's three audio caches.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct AudioCacheStats {
    pub brir: CacheStats,
    pub segment: CacheStats,
    pub spectrogram: CacheStats,
}

/// Writes a binaural waveform as a 16 kHz stereo WAV (32-bit float samples).
pub fn write_wav(path: &Path, binaural: &[Vec<f32>; 2]) -> Result<()> {
    if binaural[0].len() != binaural[1].len() {
        return Err(SimError::config(
            "wav channels",
            format!("{} and {} samples", binaural[0].len(), binaural[1].len()),
            "both ears must have the same number of samples",
        ));
    }
    let spec = hound::WavSpec {
        channels: 2,
        sample_rate: SAMPLE_RATE as u32,
        bits_per_sample: 32,
        sample_format: hound::SampleFormat::Float,
    };
    let mut writer = hound::WavWriter::create(path, spec).map_err(|e| SimError::io(path, e))?;
    for (l, r) in binaural[0].iter().zip(&binaural[1]) {
        writer.write_sample(*l).map_err(|e| SimError::io(path, e))?;
        writer.write_sample(*r).map_err(|e| SimError::io(path, e))?;
    }
    writer.finalize().map_err(|e| SimError::io(path, e))
}

#[cfg(test)]
mod tests;
