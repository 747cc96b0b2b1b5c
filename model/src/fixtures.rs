//! Observations from the embedded simulator for tests, examples and benchmarks.
//!
//! [`sim_batch`] steps a real `descrl-sim` vector env and converts its observations.
//! Sensor fields the simulator does not produce yet (rgb, depth, semantic, spectrogram
//! are arriving) are filled with random data of the documented shapes — rgb u8
//! `[H, W, 3]`, depth f32 `[H, W, 1]`, semantic u8 `[H, W]`, spectrogram f32
//! `[2, 65, 26]` — and added to the spec; fields it does produce are used as they are.
//! The speaker texts for a vocabulary come from `descrl_sim::speaker`.

use descrl_sim::cartpole::CartPoleConfig;
use descrl_sim::house::HouseConfig;
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};
use descrl_sim::scene::ScenePool;
use descrl_sim::speaker::{self, SpeakerConfig};
use descrl_sim::split::Split;
use descrl_sim::task::{TaskConfig, TaskKind};
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use tch::{Device, Kind, Tensor};

use crate::obs::{names, ObsTensors};
use crate::vocab::Vocab;
use crate::Result;

/// Held by a test for as long as it seeds or draws from torch's random generator.
/// The generator is one per process and a binary's tests run in parallel threads:
/// without the lock, one test's draws shift another's initial weights and batches, so
/// a test that asks for an exact resume or a loss threshold would pass or fail by
/// scheduling.
pub fn torch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Spectrogram shape (2 ears × 65 bins × 26 frames).
pub const SPECTROGRAM_SHAPE: [usize; 3] = [2, 65, 26];

/// A batch of `num_envs` observations from `task` after `steps` random steps, with
/// missing sensors filled in at `resolution` px. Returns the spec and the tensors.
pub fn sim_batch(
    task: TaskKind,
    num_envs: usize,
    steps: usize,
    resolution: usize,
    seed: u64,
) -> Result<(ObsSpec, ObsTensors)> {
    let config = VecEnvConfig {
        task,
        num_envs,
        threads: 1,
        seed,
        num_scenes: 2,
        ..VecEnvConfig::default()
    };
    let house = HouseConfig::preset("small")?;
    let mut envs = VecEnv::new(
        config,
        house,
        TaskConfig::default(),
        CartPoleConfig::default(),
    )?;
    let n_actions = envs.num_actions() as i64;
    for s in 0..steps {
        let actions: Vec<i64> = (0..num_envs as i64)
            .map(|i| 1 + (i + s as i64) % (n_actions - 1).max(1))
            .collect();
        envs.step(&actions)?;
    }
    let mut spec = envs.spec().clone();
    let mut obs = ObsTensors::from_batch(envs.obs(), Device::Cpu)?;
    add_missing_sensors(&mut spec, &mut obs, num_envs as i64, resolution, seed);
    Ok((spec, obs))
}

/// Adds random rgb/depth/semantic/spectrogram fields (and their specs) where absent.
pub fn add_missing_sensors(
    spec: &mut ObsSpec,
    obs: &mut ObsTensors,
    n: i64,
    res: usize,
    seed: u64,
) {
    tch::manual_seed(seed as i64);
    let r = res as i64;
    let opts = (Kind::Float, Device::Cpu);
    let fields: [(&str, Vec<usize>, DType); 4] = [
        (names::RGB, vec![res, res, 3], DType::U8),
        (names::DEPTH, vec![res, res, 1], DType::F32),
        (names::SEMANTIC, vec![res, res], DType::U8),
        (names::SPECTROGRAM, SPECTROGRAM_SHAPE.to_vec(), DType::F32),
    ];
    for (name, shape, dtype) in fields {
        if spec.index(name).is_some() {
            continue;
        }
        let t = match name {
            names::RGB => Tensor::randint(256, [n, r, r, 3], (Kind::Uint8, Device::Cpu)),
            names::DEPTH => Tensor::rand([n, r, r, 1], opts),
            names::SEMANTIC => Tensor::randint(22, [n, r, r], (Kind::Uint8, Device::Cpu)),
            _ => Tensor::rand([n, 2, 65, 26], opts).log1p(),
        };
        spec.fields.push(FieldSpec::new(
            name,
            &shape,
            dtype,
            false,
            "filled in by descrl-model fixtures",
        ));
        obs.insert(name, t);
    }
}

/// `n` speaker-dataset instructions from the train split.
pub fn speaker_texts(n: usize, seed: u64) -> Result<Vec<String>> {
    let pool = ScenePool::new(HouseConfig::preset("small")?)?;
    let samples = speaker::generate(
        &pool,
        &Split::Train.scene_seeds(2),
        &SpeakerConfig::default(),
        n,
        seed,
    )?;
    Ok(samples.into_iter().map(|s| s.instruction).collect())
}

/// A vocabulary from `n` speaker instructions.
pub fn speaker_vocab(n: usize, seed: u64) -> Result<(Vocab, Vec<String>)> {
    let texts = speaker_texts(n, seed)?;
    Ok((Vocab::build(texts.iter().map(String::as_str), 1), texts))
}
