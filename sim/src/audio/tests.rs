//! Tests of `SceneAudio` (`scene_audio.rs`): cues, distance, silence, exactness of the FFT convolution and
//! of the caches, determinism and errors.

use super::*;
use crate::graph::{Action, AgentState};
use crate::house::HouseConfig;
use crate::oracle::lookahead;
use crate::scene::Scene;

fn scene(seed: u64) -> Scene {
    Scene::generate(&HouseConfig::default(), seed).unwrap()
}

fn source(node: u32, name: &str, clip: u32) -> SoundSource {
    SoundSource {
        node,
        category: Category::from_name(name).unwrap(),
        clip,
        gain: 1.0,
    }
}

fn ear_energy(spec: &[f32]) -> [f32; 2] {
    let half = SPEC_LEN / 2;
    [spec[..half].iter().sum(), spec[half..].iter().sum()]
}

/// A (listener, source) pair in line of sight with the source 2 cells east.
fn east_pair(scene: &Scene) -> (u32, u32) {
    let g = &scene.graph;
    g.nodes()
        .find_map(|n| {
            let m = g.neighbour(n, 1).and_then(|m| g.neighbour(m, 1))?;
            (scene.house.walls_crossed(g.position(n), g.position(m)) == 0).then_some((n, m))
        })
        .expect("some free stretch of three cells")
}

#[test]
fn level_difference_flips_when_the_agent_turns_around() {
    for seed in 0..3 {
        let scene = scene(seed);
        let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
        let (listener, src) = east_pair(&scene);
        let sources = [source(src, "tv_monitor", 0)];
        let mut spec = vec![0.0; SPEC_LEN];
        let mut wave = [Vec::new(), Vec::new()];
        let mut rms = |heading: u8| {
            let state = AgentState {
                node: listener,
                heading,
            };
            audio
                .binaural(&scene, state, &sources, 3, &mut wave)
                .unwrap();
            wave.each_ref()
                .map(|w| (w.iter().map(|v| v * v).sum::<f32>() / w.len() as f32).sqrt())
        };
        // Facing north the source is on the right; facing south, on the left.
        let north = rms(0);
        let south = rms(2);
        assert!(north[1] > 1.2 * north[0], "seed {seed}: {north:?}");
        assert!(south[0] > 1.2 * south[1], "seed {seed}: {south:?}");
        for (heading, right_louder) in [(0u8, true), (2, false)] {
            let state = AgentState {
                node: listener,
                heading,
            };
            audio
                .spectrogram(&scene, state, &sources, 3, false, &mut spec)
                .unwrap();
            let [l, r] = ear_energy(&spec);
            assert_eq!(
                r > l,
                right_louder,
                "seed {seed} heading {heading}: {l} {r}"
            );
        }
    }
}

#[test]
fn spectrogram_energy_grows_along_the_shortest_path_to_the_source() {
    let mut rising = 0;
    let mut episodes = 0;
    let mut mean_gain = 0.0;
    for seed in 0..8u64 {
        let scene = scene(seed);
        let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
        let g = &scene.graph;
        let src = (seed as u32 * 37) % g.len() as u32;
        let dist = scene.distances(&[src]);
        let start = g
            .nodes()
            .max_by_key(|&n| (dist.moves[n as usize], n))
            .unwrap();
        let names = ["shower", "sofa", "sink", "gym_equipment"];
        let sources = [source(src, names[seed as usize % 4], seed as u32 % 4)];
        let mut state = AgentState {
            node: start,
            heading: 0,
        };
        let mut energies = Vec::new();
        let mut spec = vec![0.0; SPEC_LEN];
        let path = lookahead(g, &dist, state, 500);
        for (t, (action, next)) in path.iter().enumerate() {
            audio
                .spectrogram(&scene, state, &sources, t as u32, false, &mut spec)
                .unwrap();
            energies.push(spec.iter().sum::<f32>());
            if *action == Action::Stop {
                break;
            }
            state = *next;
        }
        assert!(energies.len() >= 6, "a long enough path");
        let third = energies.len() / 3;
        let mean = |x: &[f32]| x.iter().sum::<f32>() / x.len() as f32;
        let (first, last) = (
            mean(&energies[..third]),
            mean(&energies[energies.len() - third..]),
        );
        rising += (last > first) as usize;
        mean_gain += (last / first) as f64;
        episodes += 1;
    }
    assert!(
        rising * 10 >= episodes * 9,
        "{rising}/{episodes} episodes get louder"
    );
    assert!(
        mean_gain / episodes as f64 > 2.0,
        "mean last/first energy {}",
        mean_gain / episodes as f64
    );
}

#[test]
fn silence_is_exactly_zero_and_computes_nothing() {
    let scene = scene(1);
    let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let state = AgentState {
        node: 0,
        heading: 1,
    };
    let sources = [source(3, "sink", 0)];
    let mut spec = vec![7.0; SPEC_LEN];
    audio
        .spectrogram(&scene, state, &sources, 40, true, &mut spec)
        .unwrap();
    assert!(spec.iter().all(|&v| v == 0.0));
    let stats = audio.cache_stats();
    assert_eq!(
        stats,
        AudioCacheStats::default().with_capacities(&stats),
        "no cache touched"
    );
    // No sources at all is silence too.
    audio
        .spectrogram(&scene, state, &[], 2, false, &mut spec)
        .unwrap();
    assert!(spec.iter().all(|&v| v == 0.0));
}

impl AudioCacheStats {
    /// Zero counters with the capacities of `other`.
    fn with_capacities(mut self, other: &AudioCacheStats) -> AudioCacheStats {
        self.brir.capacity_bytes = other.brir.capacity_bytes;
        self.segment.capacity_bytes = other.segment.capacity_bytes;
        self.spectrogram.capacity_bytes = other.spectrogram.capacity_bytes;
        self
    }
}

/// The FFT convolution equals the direct sum `y[n] = Σ_j h[j]·x[t·16000 + n − j]` over
/// the looping clip (silent before step 0), at both ends of the second, at step 0, in
/// the middle of the clip and across its loop point.
#[test]
fn binaural_is_the_exact_convolution_of_the_looping_clip_with_the_brir() {
    let scene = scene(4);
    let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let g = &scene.graph;
    let state = AgentState {
        node: g.len() as u32 / 3,
        heading: 3,
    };
    let src = source(g.len() as u32 - 1, "fireplace", 5);
    let h = audio.brir(&scene, state, src.node).unwrap();
    let x = clip(src.category, src.clip).unwrap();
    let mut wave = [Vec::new(), Vec::new()];
    for t in [0u32, 1, 7, 10, 23] {
        audio.binaural(&scene, state, &[src], t, &mut wave).unwrap();
        for n in [0usize, 1, 17, 2500, 3999, 4000, 9000, 15999] {
            for ear in 0..2 {
                let mut want = 0.0f64;
                for (j, &hj) in h[ear].iter().enumerate() {
                    let i = (t as usize * SAMPLE_RATE + n) as i64 - j as i64;
                    if i >= 0 {
                        want += hj as f64 * x[i as usize % CLIP_LEN] as f64;
                    }
                }
                let got = wave[ear][n] as f64;
                assert!(
                    (got - want).abs() <= 1e-5 + 1e-4 * want.abs(),
                    "t {t} n {n} ear {ear}: fft {got} vs direct {want}"
                );
            }
        }
    }
}

#[test]
fn cached_spectrograms_equal_computed_ones_and_output_is_deterministic() {
    let scene = scene(2);
    let a = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let b = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let sources = [source(5, "chair", 1), source(20, "toilet", 4)];
    let state = AgentState {
        node: 11,
        heading: 2,
    };
    let (mut first, mut again, mut other) = (
        vec![0.0; SPEC_LEN],
        vec![0.0; SPEC_LEN],
        vec![0.0; SPEC_LEN],
    );
    a.spectrogram(&scene, state, &sources, 12, false, &mut first)
        .unwrap();
    a.spectrogram(&scene, state, &sources, 12, false, &mut again)
        .unwrap();
    b.spectrogram(&scene, state, &sources, 12, false, &mut other)
        .unwrap();
    assert_eq!(first, again);
    assert_eq!(first, other);
    let stats = a.cache_stats();
    assert_eq!((stats.spectrogram.hits, stats.spectrogram.misses), (1, 1));
    // The same clip second ten steps later (the clip is 10 s) is the same sound.
    a.spectrogram(&scene, state, &sources, 22, false, &mut again)
        .unwrap();
    assert_eq!(first, again);
    assert_eq!(a.cache_stats().spectrogram.hits, 2);
    // A cache miss path recomputes to the same floats.
    let nocache = SceneAudio::new(
        &scene,
        &AudioConfig {
            cache_bytes: 0,
            ..AudioConfig::default()
        },
    )
    .unwrap();
    nocache
        .spectrogram(&scene, state, &sources, 12, false, &mut other)
        .unwrap();
    assert_eq!(first, other);
    assert_eq!(nocache.cache_bytes(), 0);
    // Another second differs; step 0 (no tail yet) differs from step 10.
    a.spectrogram(&scene, state, &sources, 13, false, &mut other)
        .unwrap();
    assert_ne!(first, other);
    let (mut s0, mut s10) = (vec![0.0; SPEC_LEN], vec![0.0; SPEC_LEN]);
    a.spectrogram(&scene, state, &sources, 0, false, &mut s0)
        .unwrap();
    a.spectrogram(&scene, state, &sources, 10, false, &mut s10)
        .unwrap();
    assert_ne!(s0, s10);
}

#[test]
fn a_distractor_adds_its_own_sound() {
    let scene = scene(3);
    let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let state = AgentState {
        node: 8,
        heading: 0,
    };
    let goal = source(30, "bathtub", 0);
    let distractor = source(60, "counter", 2);
    let (mut g, mut d, mut both) = (
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
    );
    audio.binaural(&scene, state, &[goal], 4, &mut g).unwrap();
    audio
        .binaural(&scene, state, &[distractor], 4, &mut d)
        .unwrap();
    audio
        .binaural(&scene, state, &[goal, distractor], 4, &mut both)
        .unwrap();
    let scale = g[0].iter().fold(0.0f32, |m, v| m.max(v.abs()));
    for ear in 0..2 {
        for n in 0..SAMPLE_RATE {
            assert!((both[ear][n] - g[ear][n] - d[ear][n]).abs() <= 1e-5 * scale.max(1.0));
        }
    }
    assert!(
        d[0].iter().any(|v| v.abs() > 1e-4),
        "the distractor is heard"
    );
}

#[test]
fn caches_stay_within_their_budget() {
    let scene = scene(6);
    let budget = 4 << 20;
    let audio = SceneAudio::new(
        &scene,
        &AudioConfig {
            cache_bytes: budget,
            ..AudioConfig::default()
        },
    )
    .unwrap();
    let mut spec = vec![0.0; SPEC_LEN];
    let sources = [source(1, "plant", 0)];
    for i in 0..60u32 {
        let state = AgentState {
            node: (i * 7) % scene.graph.len() as u32,
            heading: (i % 4) as u8,
        };
        audio
            .spectrogram(&scene, state, &sources, i, false, &mut spec)
            .unwrap();
        assert!(
            audio.cache_bytes() <= budget,
            "{} > {budget}",
            audio.cache_bytes()
        );
    }
    let stats = audio.cache_stats();
    assert!(
        stats.brir.evictions > 0,
        "the BRIR cache had to evict: {stats:?}"
    );
    assert!(stats.spectrogram.entries > 0);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let scene = scene(0);
    let other = Scene::generate(&HouseConfig::default(), 99).unwrap();
    let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let ok = AgentState {
        node: 0,
        heading: 0,
    };
    let mut spec = vec![0.0; SPEC_LEN];
    let err = |r: Result<()>| r.unwrap_err().to_string();
    let e = err(audio.spectrogram(&scene, ok, &[source(1, "bed", 6)], 0, false, &mut spec));
    assert!(e.contains("clip indices are 0..6"), "{e}");
    let e = err(audio.spectrogram(&scene, ok, &[], 0, true, &mut spec[..100]));
    assert!(e.contains("3380"), "{e}");
    let far = scene.graph.len() as u32;
    let e = err(audio.spectrogram(&scene, ok, &[source(far, "bed", 0)], 0, false, &mut spec));
    assert!(e.contains("node ids of this scene"), "{e}");
    let e = err(audio.spectrogram(
        &scene,
        AgentState {
            node: 0,
            heading: 4,
        },
        &[],
        0,
        false,
        &mut spec,
    ));
    assert!(e.contains("headings are 0..4"), "{e}");
    let e = err(audio.spectrogram(&other, ok, &[], 0, false, &mut spec));
    assert!(e.contains("belongs to scene seed 0"), "{e}");
    let five = [source(1, "bed", 0); 5];
    assert!(err(audio.spectrogram(&scene, ok, &five, 0, false, &mut spec)).contains("at most 4"));
    let mut nan = source(1, "bed", 0);
    nan.gain = f32::NAN;
    assert!(audio
        .spectrogram(&scene, ok, &[nan], 0, false, &mut spec)
        .is_err());
    assert!(clip(Category::from_name("bed").unwrap(), 6).is_err());
    let bad = AudioConfig {
        max_ir_seconds: 0.0,
        ..AudioConfig::default()
    };
    assert!(SceneAudio::new(&scene, &bad).is_err());
}

#[test]
fn wav_round_trips_and_a_mismatched_pair_of_ears_is_refused() {
    let scene = scene(1);
    let audio = SceneAudio::new(&scene, &AudioConfig::default()).unwrap();
    let state = AgentState {
        node: 4,
        heading: 1,
    };
    let sources = [source(9, "stool", 3)];
    let mut wave = [Vec::new(), Vec::new()];
    audio
        .binaural(&scene, state, &sources, 2, &mut wave)
        .unwrap();
    let dir = std::env::temp_dir().join(format!("descrl-audio-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("step.wav");
    write_wav(&path, &wave).unwrap();
    let mut reader = hound::WavReader::open(&path).unwrap();
    assert_eq!(reader.spec().channels, 2);
    assert_eq!(reader.spec().sample_rate, 16_000);
    let samples: Vec<f32> = reader.samples::<f32>().map(|s| s.unwrap()).collect();
    assert_eq!(samples.len(), 2 * SAMPLE_RATE);
    assert_eq!(samples[0], wave[0][0]);
    assert_eq!(samples[2 * 100 + 1], wave[1][100]);
    assert!(write_wav(&path, &[vec![0.0; 3], vec![0.0; 2]]).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bench_runs_and_reports_its_parts() {
    let scene = Scene::generate(&HouseConfig::preset("tiny").unwrap(), 0).unwrap();
    let b = bench_audio(&scene, 60, 1).unwrap();
    assert_eq!(b.steps, 60);
    assert!(
        b.cold_steps_per_sec > 0.0 && b.warm_steps_per_sec > 0.0 && b.uncached_steps_per_sec > 0.0
    );
    assert!(b.cold_caches.spectrogram.misses > 0);
    assert!(b.stft_us > 0.0 && b.convolution_us > 0.0 && b.brir_us > 0.0);
    assert!(bench_steps_per_sec(&scene, 0, 1).is_nan());
}

#[test]
fn scenes_can_share_one_cache_budget_without_mixing_their_sounds() {
    let (a, b) = (scene(10), scene(11));
    let caches = AudioCaches::new(64 << 20);
    let config = AudioConfig::default();
    let audio_a = SceneAudio::with_caches(&a, &config, caches.clone()).unwrap();
    let audio_b = SceneAudio::with_caches(&b, &config, caches.clone()).unwrap();
    let own_b = SceneAudio::new(&b, &config).unwrap();
    let state = AgentState {
        node: 3,
        heading: 1,
    };
    let sources = [source(12, "sofa", 2)];
    let (mut sa, mut sb, mut sb_own) = (
        vec![0.0; SPEC_LEN],
        vec![0.0; SPEC_LEN],
        vec![0.0; SPEC_LEN],
    );
    audio_a
        .spectrogram(&a, state, &sources, 5, false, &mut sa)
        .unwrap();
    audio_b
        .spectrogram(&b, state, &sources, 5, false, &mut sb)
        .unwrap();
    own_b
        .spectrogram(&b, state, &sources, 5, false, &mut sb_own)
        .unwrap();
    assert_ne!(sa, sb, "another house sounds different");
    assert_eq!(sb, sb_own, "sharing changes nothing");
    let stats = caches.stats();
    assert_eq!(stats.spectrogram.misses, 2);
    assert_eq!(
        stats.segment.hits, 1,
        "the clip segment is the same in every scene"
    );
    assert_eq!(audio_a.cache_bytes(), audio_b.cache_bytes());
    // Another propagation config does not reuse the first one's entries.
    let dry = AudioConfig {
        reverb: false,
        ..config
    };
    let audio_dry = SceneAudio::with_caches(&a, &dry, caches.clone()).unwrap();
    let mut sd = vec![0.0; SPEC_LEN];
    audio_dry
        .spectrogram(&a, state, &sources, 5, false, &mut sd)
        .unwrap();
    assert_ne!(sa, sd);
}
