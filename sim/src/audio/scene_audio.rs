//! `SceneAudio`: the binaural sound of one scene, step by step, with its caches.
//!
//! For each step it gathers the BRIR spectrum of every source (cached per listener
//! node, heading and source node), the spectrum of the clip stretch the step hears
//! (cached per clip, clip second and whether a previous second exists), multiplies and
//! sums them in the frequency domain, and runs one inverse FFT per ear; the
//! spectrogram of the result is cached per (listener state, sources, clip segment).
//! The module root (`audio`) says what is heard when; this file is how.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};

use realfft::num_complex::Complex;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};

use super::cache::ByteCache;
use super::{
    clip, paths, render_brir, render_brir_with_noise, reverb_noise, spectrogram_with_pad,
    AudioCacheStats, AudioConfig, SoundSource, CLIP_LEN, CLIP_SECONDS, MAX_SOURCES, SAMPLE_RATE,
    SPEC_LEN,
};
use crate::graph::AgentState;
use crate::scene::Scene;
use crate::sound::CLIPS_PER_CATEGORY;
use crate::{Result, SimError};

/// Which stretch of a looping clip a step hears.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Segment {
    /// Second of the clip (`t mod CLIP_SECONDS`).
    second: u16,
    /// Whether the previous second was played (false only at step 0).
    tail: bool,
}

impl Segment {
    fn of_step(t: u32) -> Segment {
        Segment {
            second: (t as usize % CLIP_SECONDS) as u16,
            tail: t > 0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct BrirKey {
    scene: u64,
    config: u64,
    listener: u32,
    heading: u8,
    source: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct SegmentKey {
    /// Taps of the impulse response (the segment holds that much history).
    ir_len: u32,
    category: u8,
    clip: u8,
    segment: Segment,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
struct SourceKey {
    node: u32,
    category: u8,
    clip: u8,
    gain_bits: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct SpectrogramKey {
    scene: u64,
    config: u64,
    listener: u32,
    heading: u8,
    segment: Segment,
    count: u8,
    sources: [SourceKey; MAX_SOURCES],
}

/// The two ears' BRIR spectra, scaled by 1/N (realfft does not normalise).
type BrirSpectrum = [Vec<Complex<f32>>; 2];

/// Buffers of one convolution, reused across calls.
pub(super) struct Scratch {
    acc: [Vec<Complex<f32>>; 2],
    time: Vec<f32>,
    fft_scratch: Vec<Complex<f32>>,
    wave: [Vec<f32>; 2],
    taps: [Vec<f32>; 3],
}

/// The three audio caches, bounded together by one byte budget: half for finished
/// spectrograms, 3/8 for BRIR spectra, 1/8 for clip-segment spectra. A `SceneAudio`
/// makes its own, or several scenes share one (keys carry the scene and a fingerprint
/// of the audio config, and clip segments are the same in every scene).
pub struct AudioCaches {
    brirs: ByteCache<BrirKey, BrirSpectrum>,
    segments: ByteCache<SegmentKey, Vec<Complex<f32>>>,
    spectrograms: ByteCache<SpectrogramKey, Vec<f32>>,
}

impl AudioCaches {
    /// Caches holding at most `budget` bytes in all.
    pub fn new(budget: usize) -> Arc<AudioCaches> {
        Arc::new(AudioCaches {
            brirs: ByteCache::new(budget / 8 * 3),
            segments: ByteCache::new(budget / 8),
            spectrograms: ByteCache::new(budget / 2),
        })
    }

    /// Bytes held now.
    pub fn bytes(&self) -> usize {
        self.brirs.bytes() + self.segments.bytes() + self.spectrograms.bytes()
    }

    /// Hits, misses, evictions and bytes of each cache.
    pub fn stats(&self) -> AudioCacheStats {
        AudioCacheStats {
            brir: self.brirs.stats(),
            segment: self.segments.stats(),
            spectrogram: self.spectrograms.stats(),
        }
    }
}

/// The audio of one scene. Shared between envs (`&self` methods, internally locked).
pub struct SceneAudio {
    config: AudioConfig,
    /// Fingerprint of `config` in cache keys.
    config_id: u64,
    scene_seed: u64,
    nodes: usize,
    ir_len: usize,
    fft_len: usize,
    forward: Arc<dyn RealToComplex<f32>>,
    inverse: Arc<dyn ComplexToReal<f32>>,
    caches: Arc<AudioCaches>,
    /// The reverberation noise of each room (by its seed), both ears, drawn once: a
    /// room's tail is the same noise under every path's envelope.
    reverb_noise: RwLock<HashMap<u64, Arc<[Vec<f32>; 2]>>>,
    scratch: Mutex<Vec<Scratch>>,
}

impl std::fmt::Debug for SceneAudio {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneAudio")
            .field("scene_seed", &self.scene_seed)
            .field("nodes", &self.nodes)
            .field("ir_len", &self.ir_len)
            .field("fft_len", &self.fft_len)
            .field("cache_bytes", &self.cache_bytes())
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// Smallest `2^a`, `3·2^a` or `5·2^a` ≥ `n` (a ≥ 1): sizes realfft's power-of-two
/// kernels transform fast (for 1 s and a 0.25 s response, 20480 takes three quarters
/// of the time of 20000 = 2^5·5^4).
fn fft_size(n: usize) -> usize {
    [1, 3, 5]
        .into_iter()
        .map(|odd| {
            let mut m = 2 * odd;
            while m < n {
                m *= 2;
            }
            m
        })
        .min()
        .unwrap_or(n)
}

impl SceneAudio {
    /// The audio of `scene` under `config` (validated here), with its own caches of
    /// `config.cache_bytes`.
    pub fn new(scene: &Scene, config: &AudioConfig) -> Result<SceneAudio> {
        SceneAudio::with_caches(scene, config, AudioCaches::new(config.cache_bytes))
    }

    /// The audio of `scene` using `caches` (shared with other scenes: one budget for
    /// all; `config.cache_bytes` is then not used).
    pub fn with_caches(
        scene: &Scene,
        config: &AudioConfig,
        caches: Arc<AudioCaches>,
    ) -> Result<SceneAudio> {
        config.validate()?;
        let ir_len = config.ir_len();
        let fft_len = fft_size(SAMPLE_RATE + ir_len - 1);
        let mut planner = RealFftPlanner::<f32>::new();
        // Everything but the budget changes what is cached.
        let fingerprint = AudioConfig {
            cache_bytes: 0,
            ..config.clone()
        };
        let config_id = std::hash::BuildHasher::hash_one(
            &std::hash::BuildHasherDefault::<std::collections::hash_map::DefaultHasher>::default(),
            format!("{fingerprint:?}"),
        );
        Ok(SceneAudio {
            config: config.clone(),
            config_id,
            scene_seed: scene.seed,
            nodes: scene.graph.len(),
            ir_len,
            fft_len,
            forward: planner.plan_fft_forward(fft_len),
            inverse: planner.plan_fft_inverse(fft_len),
            caches,
            reverb_noise: RwLock::new(HashMap::new()),
            scratch: Mutex::new(Vec::new()),
        })
    }

    pub fn config(&self) -> &AudioConfig {
        &self.config
    }

    /// Taps of each ear's impulse response.
    pub fn ir_len(&self) -> usize {
        self.ir_len
    }

    /// Bytes its caches hold now (all scenes' if they are shared).
    pub fn cache_bytes(&self) -> usize {
        self.caches.bytes()
    }

    /// Hits, misses, evictions and bytes of each cache (all scenes' if shared).
    pub fn cache_stats(&self) -> AudioCacheStats {
        self.caches.stats()
    }

    /// The caches, to share with other scenes.
    pub fn caches(&self) -> &Arc<AudioCaches> {
        &self.caches
    }

    fn check_scene(&self, scene: &Scene) -> Result<()> {
        if scene.seed == self.scene_seed && scene.graph.len() == self.nodes {
            Ok(())
        } else {
            Err(SimError::config(
                "scene",
                scene.seed,
                &format!(
                    "this SceneAudio belongs to scene seed {} ({} nodes); use that scene's",
                    self.scene_seed, self.nodes
                ),
            ))
        }
    }

    fn check_node(&self, what: &str, node: u32) -> Result<()> {
        if (node as usize) < self.nodes {
            Ok(())
        } else {
            Err(SimError::config(
                what,
                node,
                &format!("node ids of this scene are 0..{}", self.nodes),
            ))
        }
    }

    fn check_inputs(
        &self,
        scene: &Scene,
        listener: AgentState,
        sources: &[SoundSource],
    ) -> Result<()> {
        self.check_scene(scene)?;
        self.check_node("listener node", listener.node)?;
        if listener.heading >= 4 {
            return Err(SimError::config(
                "listener heading",
                listener.heading,
                "headings are 0..4 (0 north, 1 east, 2 south, 3 west)",
            ));
        }
        if sources.len() > MAX_SOURCES {
            return Err(SimError::config(
                "sound sources",
                sources.len(),
                "at most 4 sources per step",
            ));
        }
        for s in sources {
            self.check_node("sound source node", s.node)?;
            if s.clip >= CLIPS_PER_CATEGORY {
                return Err(SimError::config(
                    "sound source clip",
                    s.clip,
                    "clip indices are 0..6 per category (0..4 heard, 4..6 unheard)",
                ));
            }
            if !(s.gain.is_finite() && s.gain >= 0.0) {
                return Err(SimError::config(
                    "sound source gain",
                    s.gain,
                    "must be a finite number >= 0",
                ));
            }
        }
        Ok(())
    }

    /// The binaural room impulse response `[left, right]` (each [`SceneAudio::ir_len`]
    /// taps) from `source` to `listener`, freshly computed (for inspection and WAVs).
    pub fn brir(&self, scene: &Scene, listener: AgentState, source: u32) -> Result<[Vec<f32>; 2]> {
        self.check_inputs(scene, listener, &[])?;
        self.check_node("sound source node", source)?;
        let p = paths(scene, listener.node, source, &self.config);
        let (mut l, mut r, mut tmp) = (
            vec![0.0; self.ir_len],
            vec![0.0; self.ir_len],
            vec![0.0; self.ir_len],
        );
        render_brir(
            &p,
            listener.heading,
            &self.config,
            [&mut l, &mut r],
            &mut tmp,
        );
        Ok([l, r])
    }

    pub(super) fn take_scratch(&self) -> Scratch {
        let popped = self.scratch.lock().unwrap_or_else(|e| e.into_inner()).pop();
        popped.unwrap_or_else(|| Scratch {
            acc: [
                self.forward.make_output_vec(),
                self.forward.make_output_vec(),
            ],
            time: self.forward.make_input_vec(),
            fft_scratch: vec![
                Complex::default();
                self.forward
                    .get_scratch_len()
                    .max(self.inverse.get_scratch_len())
            ],
            wave: [vec![0.0; SAMPLE_RATE], vec![0.0; SAMPLE_RATE]],
            taps: [
                vec![0.0; self.ir_len],
                vec![0.0; self.ir_len],
                vec![0.0; self.ir_len],
            ],
        })
    }

    fn put_scratch(&self, s: Scratch) {
        self.scratch
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(s);
    }

    fn fft_error(e: impl std::fmt::Display) -> SimError {
        SimError::config(
            "audio fft",
            e,
            "internal FFT buffer sizes must match the plan",
        )
    }

    /// The reverberation noise of the room of seed `seed`, drawn on first use.
    fn room_noise(&self, seed: u64) -> Arc<[Vec<f32>; 2]> {
        if let Some(n) = self
            .reverb_noise
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&seed)
        {
            return n.clone();
        }
        let noise = Arc::new([0, 1].map(|ear| reverb_noise(seed, ear, self.ir_len, &self.config)));
        self.reverb_noise
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .entry(seed)
            .or_insert(noise)
            .clone()
    }

    /// The BRIR spectrum of (listener, source), cached.
    pub(super) fn brir_spectrum(
        &self,
        scene: &Scene,
        listener: AgentState,
        source: u32,
        s: &mut Scratch,
    ) -> Result<Arc<BrirSpectrum>> {
        let key = BrirKey {
            scene: self.scene_seed,
            config: self.config_id,
            listener: listener.node,
            heading: listener.heading,
            source,
        };
        let bins = self.fft_len / 2 + 1;
        self.caches.brirs.get_or_try_insert(
            key,
            |_| 2 * bins * std::mem::size_of::<Complex<f32>>(),
            || {
                let p = paths(scene, listener.node, source, &self.config);
                let noise = p.reverb.map(|rev| self.room_noise(rev.seed));
                let [l, r, tmp] = &mut s.taps;
                render_brir_with_noise(
                    &p,
                    listener.heading,
                    &self.config,
                    [l, r],
                    tmp,
                    noise.as_ref().map(|n| [&n[0][..], &n[1][..]]),
                );
                let scale = 1.0 / self.fft_len as f32;
                // An evicted spectrum's buffers if one is spare (of this FFT size).
                let mut spectra: BrirSpectrum = self
                    .caches
                    .brirs
                    .take_spare()
                    .filter(|v| v.iter().all(|e| e.len() == bins))
                    .unwrap_or_else(|| {
                        [
                            self.forward.make_output_vec(),
                            self.forward.make_output_vec(),
                        ]
                    });
                for (ear, spectrum) in spectra.iter_mut().enumerate() {
                    s.time[..self.ir_len].copy_from_slice(&s.taps[ear]);
                    s.time[self.ir_len..].fill(0.0);
                    self.forward
                        .process_with_scratch(&mut s.time, spectrum, &mut s.fft_scratch)
                        .map_err(Self::fft_error)?;
                    spectrum.iter_mut().for_each(|c| *c *= scale);
                }
                Ok(spectra)
            },
        )
    }

    /// The spectrum of the clip samples a step convolves: the second itself and the
    /// `ir_len − 1` samples before it (zeros before step 0), cached.
    fn segment_spectrum(
        &self,
        source: &SoundSource,
        segment: Segment,
        s: &mut Scratch,
    ) -> Result<Arc<Vec<Complex<f32>>>> {
        let key = SegmentKey {
            ir_len: self.ir_len as u32,
            category: source.category.index() as u8,
            clip: source.clip as u8,
            segment,
        };
        self.caches.segments.get_or_try_insert(
            key,
            |v| v.len() * std::mem::size_of::<Complex<f32>>(),
            || {
                let samples = clip(source.category, source.clip)?;
                let history = self.ir_len - 1;
                let start = segment.second as i64 * SAMPLE_RATE as i64 - history as i64;
                s.time.fill(0.0);
                for (i, v) in s.time[..SAMPLE_RATE + history].iter_mut().enumerate() {
                    let n = start + i as i64;
                    if n >= 0 || segment.tail {
                        *v = samples[n.rem_euclid(CLIP_LEN as i64) as usize];
                    }
                }
                let bins = self.fft_len / 2 + 1;
                let mut out = self
                    .caches
                    .segments
                    .take_spare()
                    .filter(|v| v.len() == bins)
                    .unwrap_or_else(|| self.forward.make_output_vec());
                self.forward
                    .process_with_scratch(&mut s.time, &mut out, &mut s.fft_scratch)
                    .map_err(Self::fft_error)?;
                Ok(out)
            },
        )
    }

    /// Convolves the sources into `s.wave`.
    fn render(
        &self,
        scene: &Scene,
        listener: AgentState,
        sources: &[SoundSource],
        t: u32,
        s: &mut Scratch,
    ) -> Result<()> {
        let segment = Segment::of_step(t);
        let mut any = false;
        for source in sources.iter().filter(|src| src.gain > 0.0) {
            let h = self.brir_spectrum(scene, listener, source.node, s)?;
            let x = self.segment_spectrum(source, segment, s)?;
            for (acc, h) in s.acc.iter_mut().zip(h.iter()) {
                let terms = acc.iter_mut().zip(h).zip(x.iter());
                // The first source sets the sum (no pass to zero it first).
                if any {
                    terms.for_each(|((a, &hk), &xk)| *a += hk * xk * source.gain);
                } else {
                    terms.for_each(|((a, &hk), &xk)| *a = hk * xk * source.gain);
                }
            }
            any = true;
        }
        for ear in 0..2 {
            if !any {
                s.wave[ear].fill(0.0);
                continue;
            }
            // A real signal's spectrum has real DC and Nyquist bins; rounding leaves a
            // trace of imaginary part that realfft would refuse.
            let acc = &mut s.acc[ear];
            acc[0].im = 0.0;
            if let Some(last) = acc.last_mut() {
                last.im = 0.0;
            }
            self.inverse
                .process_with_scratch(acc, &mut s.time, &mut s.fft_scratch)
                .map_err(Self::fft_error)?;
            // Output n of the step is full-convolution index n + ir_len − 1.
            let from = self.ir_len - 1;
            s.wave[ear].copy_from_slice(&s.time[from..from + SAMPLE_RATE]);
        }
        Ok(())
    }

    /// The binaural 1 s waveform heard at step `t` (`out[0]` left, `out[1]` right, each
    /// resized to [`SAMPLE_RATE`] samples), for WAV output and for the spectrogram.
    pub fn binaural(
        &self,
        scene: &Scene,
        listener: AgentState,
        sources: &[SoundSource],
        t: u32,
        out: &mut [Vec<f32>; 2],
    ) -> Result<()> {
        self.check_inputs(scene, listener, sources)?;
        let mut s = self.take_scratch();
        let result = self.render(scene, listener, sources, t, &mut s);
        if result.is_ok() {
            for (o, w) in out.iter_mut().zip(&s.wave) {
                o.clear();
                o.extend_from_slice(w);
            }
        }
        self.put_scratch(s);
        result
    }

    /// The 2 × 65 × 26 spectrogram at step `t` into `out` ([`SPEC_LEN`] floats,
    /// channels-first: SoundSpaces stacks the ears last, 65 × 26 × 2). `silent` (the
    /// sound has stopped) gives exact zeros without computing anything.
    pub fn spectrogram(
        &self,
        scene: &Scene,
        listener: AgentState,
        sources: &[SoundSource],
        t: u32,
        silent: bool,
        out: &mut [f32],
    ) -> Result<()> {
        if out.len() != SPEC_LEN {
            return Err(SimError::config(
                "spectrogram output buffer length",
                out.len(),
                "must be 2·65·26 = 3380 floats",
            ));
        }
        if silent {
            out.fill(0.0);
            return Ok(());
        }
        self.check_inputs(scene, listener, sources)?;
        let mut key = SpectrogramKey {
            scene: self.scene_seed,
            config: self.config_id,
            listener: listener.node,
            heading: listener.heading,
            segment: Segment::of_step(t),
            count: sources.len() as u8,
            sources: [SourceKey::default(); MAX_SOURCES],
        };
        for (k, s) in key.sources.iter_mut().zip(sources) {
            *k = SourceKey {
                node: s.node,
                category: s.category.index() as u8,
                clip: s.clip as u8,
                gain_bits: s.gain.to_bits(),
            };
        }
        if let Some(cached) = self.caches.spectrograms.get(&key) {
            out.copy_from_slice(&cached);
            return Ok(());
        }
        let mut s = self.take_scratch();
        let result = self
            .render(scene, listener, sources, t, &mut s)
            .and_then(|()| {
                spectrogram_with_pad(&[&s.wave[0], &s.wave[1]], self.config.stft_pad, out)
            });
        self.put_scratch(s);
        result?;
        let mut kept = self
            .caches
            .spectrograms
            .take_spare()
            .filter(|v| v.len() == SPEC_LEN)
            .unwrap_or_else(|| vec![0.0; SPEC_LEN]);
        kept.copy_from_slice(out);
        self.caches
            .spectrograms
            .insert(key, Arc::new(kept), SPEC_LEN * std::mem::size_of::<f32>());
        Ok(())
    }
}
