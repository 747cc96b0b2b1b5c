//! Vectorized stepping: many envs, stepped in one call across threads, with auto-reset.
//!
//! Each env has its own random stream (from the run seed and the env's index) and its
//! own episode source, so a run is the same whatever the thread count: threads only
//! decide which envs are stepped where. A step first checks every action, so a bad
//! batch changes nothing. With auto-reset on, an env whose episode ended starts the
//! next one in the same call and its observation is the new episode's first; the
//! ended episode's report is in [`StepBatch::reports`].

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cartpole::{CartPoleConfig, CARTPOLE_NUM_ACTIONS};
use crate::env::{
    nav_spec, CartPoleEnv, EpisodeReport, LookAhead, NavEnv, NavLayout, ObsConfig, StepOutcome,
};
use crate::episode::{generate_episode, EpisodeSet};
use crate::graph::Action;
use crate::house::HouseConfig;
use crate::obs::{ObsBatch, ObsChunk, ObsSpec};
use crate::rng::{mix_seed, SimRng};
use crate::scene::ScenePool;
use crate::sensors::SensorPool;
use crate::sound::SoundSplit;
use crate::split::Split;
use crate::task::{TaskConfig, TaskKind};
use crate::{Result, SimError};

/// How a vector env is set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VecEnvConfig {
    pub task: TaskKind,
    pub num_envs: usize,
    /// Worker threads (1 steps on the calling thread's pool of one).
    pub threads: usize,
    pub seed: u64,
    /// Scenes are drawn from this split.
    pub split: Split,
    /// How many scenes of the split to use.
    pub num_scenes: usize,
    /// Start the next episode as soon as one ends.
    pub auto_reset: bool,
    /// Heard clips (train) or unheard (val/test); default by split.
    pub sounds: Option<SoundSplit>,
    pub obs: ObsConfig,
}

impl Default for VecEnvConfig {
    fn default() -> Self {
        VecEnvConfig {
            task: TaskKind::SavNav,
            num_envs: 8,
            threads: 1,
            seed: 0,
            split: Split::Train,
            num_scenes: 50,
            auto_reset: true,
            sounds: None,
            obs: ObsConfig::default(),
        }
    }
}

impl VecEnvConfig {
    pub fn validate(&self) -> Result<()> {
        if self.num_envs == 0 {
            return Err(SimError::config("num_envs", 0, "must be >= 1"));
        }
        if self.threads == 0 || self.threads > 256 {
            return Err(SimError::config(
                "threads",
                self.threads,
                "must be in 1..=256",
            ));
        }
        if self.num_scenes == 0 {
            return Err(SimError::config("num_scenes", 0, "must be >= 1"));
        }
        if self.task == TaskKind::External {
            return Err(SimError::config(
                "task",
                "external",
                "is run by a simulator of its own behind the Simulator service; the embedded simulator runs savnav, audionav, objnav, vln, cartpole",
            ));
        }
        Ok(())
    }
}

/// Where an env's next episode comes from.
#[derive(Debug, Clone)]
enum Source {
    /// Fresh episodes drawn from the split's scenes.
    Generate {
        seeds: Arc<Vec<u64>>,
        sounds: SoundSplit,
    },
    /// A fixed episode set; env `i` of `n` plays episodes `i, i + n, ...`, cycling.
    Set {
        set: Arc<EpisodeSet>,
        next: usize,
        stride: usize,
    },
}

#[derive(Debug, Clone)]
enum EnvKind {
    Nav(Box<NavEnv>),
    CartPole(CartPoleEnv),
}

#[derive(Debug, Clone)]
struct Slot {
    index: usize,
    rng: SimRng,
    source: Source,
    env: EnvKind,
    episodes_started: u64,
    outcome: StepOutcome,
    report: Option<EpisodeReport>,
}

/// Results of one batched step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepBatch {
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The report of each episode that ended in this step.
    pub reports: Vec<Option<EpisodeReport>>,
}

impl StepBatch {
    /// Zeros for `n` envs (no episode ended).
    pub fn new(n: usize) -> StepBatch {
        StepBatch {
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            reports: vec![None; n],
        }
    }
}

/// What an actor steps: N envs of one task in lock-step, with auto-reset. The embedded
/// [`VecEnv`] is one; a client of a remote `Simulator` service is another.
pub trait BatchEnv: Send {
    fn num_envs(&self) -> usize;
    /// Number of discrete actions.
    fn num_actions(&self) -> usize;
    fn spec(&self) -> &ObsSpec;
    /// The envs' current observations `[N, ...]`.
    fn obs(&self) -> &ObsBatch;
    /// Steps every env with its action; envs whose episode ended start the next.
    fn step(&mut self, actions: &[i64]) -> Result<&StepBatch>;
    /// Groups of envs that step apart: contiguous ranges, in order, covering every
    /// env. Remote envs have one per `Simulator` server, so the actor can choose one
    /// group's next actions while another's servers step
    /// ([`BatchEnv::start_group_step`], [`BatchEnv::finish_group_step`]). One group
    /// (the default): the envs step as a whole.
    #[allow(clippy::single_range_in_vec_init)] // one group of every env
    fn step_groups(&self) -> Vec<std::ops::Range<usize>> {
        vec![0..self.num_envs()]
    }
    /// Sends group `g`'s actions (one per env of the group) and returns without
    /// waiting for the step. Envs of one group do not implement it.
    fn start_group_step(&mut self, g: usize, _actions: &[i64]) -> Result<()> {
        Err(SimError::config(
            "step group",
            g,
            "this env steps as a whole (one group): use step",
        ))
    }
    /// Waits for group `g`'s step; then its envs' rows of [`BatchEnv::obs`] and of
    /// the returned batch are those after it (the other groups' rows are whatever
    /// their own last step left).
    fn finish_group_step(&mut self, g: usize) -> Result<&StepBatch> {
        Err(SimError::config(
            "step group",
            g,
            "this env steps as a whole (one group): use step",
        ))
    }
    /// The embedded navigation env behind env `index`, where there is one (the
    /// F-DescRL oracle look-ahead renders from it); None for remote envs.
    fn nav_env(&self, _index: usize) -> Option<&NavEnv> {
        None
    }
    /// Whether [`BatchEnv::look_ahead`] works here (F-DescRL needs it).
    fn offers_look_ahead(&self) -> bool {
        self.num_envs() > 0
            && self
                .nav_env(0)
                .and_then(|e| e.sensors())
                .is_some_and(|s| s.renderer.is_some())
    }
    /// F-DescRL's oracle look-ahead from env `index`'s current state
    /// ([`NavEnv::look_ahead`]): rendered here for embedded envs, asked of the server
    /// for remote ones.
    fn look_ahead(&self, index: usize, k: usize, after_now: bool) -> Result<LookAhead> {
        match self.nav_env(index) {
            Some(e) => e.look_ahead(k, after_now),
            None => Err(SimError::config(
                "descrl.variant",
                "future",
                "the look-ahead needs a navigation task (and, for remote envs, a server that offers it)",
            )),
        }
    }
}

impl BatchEnv for VecEnv {
    fn num_envs(&self) -> usize {
        VecEnv::num_envs(self)
    }
    fn num_actions(&self) -> usize {
        VecEnv::num_actions(self)
    }
    fn spec(&self) -> &ObsSpec {
        VecEnv::spec(self)
    }
    fn obs(&self) -> &ObsBatch {
        VecEnv::obs(self)
    }
    fn step(&mut self, actions: &[i64]) -> Result<&StepBatch> {
        VecEnv::step(self, actions)
    }
    fn nav_env(&self, index: usize) -> Option<&NavEnv> {
        VecEnv::nav_env(self, index)
    }
}

/// Many envs of one task.
pub struct VecEnv {
    config: VecEnvConfig,
    world: World,
    slots: Vec<Slot>,
    layout: NavLayout,
    obs: ObsBatch,
    batch: StepBatch,
    threads: rayon::ThreadPool,
}

impl VecEnv {
    /// Envs drawing fresh episodes from the split's scenes.
    pub fn new(
        config: VecEnvConfig,
        house: HouseConfig,
        task_config: TaskConfig,
        cartpole: CartPoleConfig,
    ) -> Result<VecEnv> {
        config.validate()?;
        task_config.validate()?;
        let sounds = config.sounds.unwrap_or(match config.split {
            Split::Train => SoundSplit::Heard,
            _ => SoundSplit::Unheard,
        });
        let seeds = Arc::new(config.split.scene_seeds(config.num_scenes));
        let source = Source::Generate { seeds, sounds };
        VecEnv::build(config, house, task_config, cartpole, source)
    }

    /// Envs playing a fixed episode set.
    pub fn from_set(mut config: VecEnvConfig, set: Arc<EpisodeSet>) -> Result<VecEnv> {
        if set.episodes.is_empty() {
            return Err(SimError::NoEpisode("the episode set is empty".to_string()));
        }
        config.task = set.task;
        config.split = set.split;
        config.sounds = Some(set.sounds);
        let source = Source::Set {
            set: set.clone(),
            next: 0,
            stride: config.num_envs,
        };
        VecEnv::build(
            config,
            set.house.clone(),
            set.task_config.clone(),
            CartPoleConfig::default(),
            source,
        )
    }

    fn build(
        config: VecEnvConfig,
        house: HouseConfig,
        task_config: TaskConfig,
        cartpole: CartPoleConfig,
        source: Source,
    ) -> Result<VecEnv> {
        config.validate()?;
        let spec = if config.task == TaskKind::CartPole {
            CartPoleEnv::spec()
        } else {
            nav_spec(config.task, &config.obs, &task_config)
        };
        let threads = rayon::ThreadPoolBuilder::new()
            .num_threads(config.threads)
            .thread_name(|i| format!("descrl-sim-{i}"))
            .build()
            .map_err(|e| SimError::config("threads", config.threads, &e.to_string()))?;
        let world = World {
            scenes: Arc::new(ScenePool::new(house)?),
            sensors: Arc::new(SensorPool::new(config.obs.sensors.clone())?),
            config: Arc::new(task_config),
            task: config.task,
        };
        let mut slots = Vec::with_capacity(config.num_envs);
        for index in 0..config.num_envs {
            let mut rng = SimRng::seed_from_u64(mix_seed(config.seed, index as u64));
            let mut source = source.clone();
            if let Source::Set { next, .. } = &mut source {
                // Env `index` starts at episode `index` and strides by the env count.
                *next = index;
            }
            let env = if config.task == TaskKind::CartPole {
                let mut env = CartPoleEnv::new(cartpole);
                env.reset(&mut rng, 0);
                EnvKind::CartPole(env)
            } else {
                let episode = next_episode(&world, &mut source, &mut rng, 0, index)?;
                EnvKind::Nav(Box::new(episode))
            };
            slots.push(Slot {
                index,
                rng,
                source,
                env,
                episodes_started: 1,
                outcome: StepOutcome::default(),
                report: None,
            });
        }
        let layout = NavLayout::of(&spec);
        let n = config.num_envs;
        let mut vec_env = VecEnv {
            obs: ObsBatch::new(spec, n),
            batch: StepBatch::new(n),
            config,
            world,
            slots,
            layout,
            threads,
        };
        vec_env.write_all_obs()?;
        Ok(vec_env)
    }

    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }
    pub fn spec(&self) -> &ObsSpec {
        &self.obs.spec
    }
    pub fn obs(&self) -> &ObsBatch {
        &self.obs
    }
    pub fn config(&self) -> &VecEnvConfig {
        &self.config
    }
    pub fn scenes(&self) -> &Arc<ScenePool> {
        &self.world.scenes
    }

    /// The per-scene sensors (renderers, view and audio caches).
    pub fn sensors(&self) -> &Arc<SensorPool> {
        &self.world.sensors
    }

    /// Number of actions of the task.
    pub fn num_actions(&self) -> usize {
        match self.config.task {
            TaskKind::CartPole => CARTPOLE_NUM_ACTIONS,
            _ => crate::graph::NUM_ACTIONS,
        }
    }

    /// The navigation env at `index` (None for CartPole or out of range).
    pub fn nav_env(&self, index: usize) -> Option<&NavEnv> {
        match &self.slots.get(index)?.env {
            EnvKind::Nav(env) => Some(env),
            EnvKind::CartPole(_) => None,
        }
    }

    /// Starts a new episode in env `index` (needed when auto-reset is off).
    pub fn reset_env(&mut self, index: usize) -> Result<()> {
        self.reset_envs(&[index], None)
    }

    /// Starts a new episode in each env of `indices` (all when empty). With `seed`,
    /// each of them first takes the random stream a fresh `VecEnv` of that seed gives
    /// it (and starts its episode count and episode set over), so resetting every env
    /// with seed `s` plays what a new `VecEnv` with `seed = s` plays. Every index is
    /// checked first: a bad one changes nothing.
    pub fn reset_envs(&mut self, indices: &[usize], seed: Option<u64>) -> Result<()> {
        let n = self.slots.len();
        if let Some(&bad) = indices.iter().find(|&&i| i >= n) {
            return Err(SimError::config(
                "env index",
                bad,
                &format!("must be < {n} (the number of envs)"),
            ));
        }
        let all: Vec<usize> = (0..n).collect();
        let indices = if indices.is_empty() { &all } else { indices };
        for &i in indices {
            let slot = &mut self.slots[i];
            if let Some(seed) = seed {
                slot.rng = SimRng::seed_from_u64(mix_seed(seed, i as u64));
                slot.episodes_started = 0;
                if let Source::Set { next, .. } = &mut slot.source {
                    *next = i;
                }
            }
            reset_slot(slot, &self.world)?;
            slot.outcome = StepOutcome::default();
            slot.report = None;
        }
        self.write_all_obs()
    }

    /// Steps every env with its action. All actions are checked first: a bad batch
    /// is refused whole and changes nothing.
    pub fn step(&mut self, actions: &[i64]) -> Result<&StepBatch> {
        if actions.len() != self.slots.len() {
            return Err(SimError::BatchSize {
                got: actions.len(),
                expected: self.slots.len(),
            });
        }
        let num_actions = self.num_actions();
        for (slot, &a) in self.slots.iter().zip(actions) {
            if !(0..num_actions as i64).contains(&a) {
                return Err(match self.config.task {
                    TaskKind::CartPole => SimError::ActionOutOfRange {
                        action: a,
                        num_actions,
                        task: "cartpole".to_string(),
                        allowed: "0 = push left, 1 = push right".to_string(),
                    },
                    task => {
                        Action::from_index(a, task.name())
                            .err()
                            .unwrap_or(SimError::BatchSize {
                                got: 0,
                                expected: 0,
                            })
                    }
                });
            }
            let done = match &slot.env {
                EnvKind::Nav(env) => env.is_done(),
                EnvKind::CartPole(env) => env.is_done(),
            };
            if done {
                return Err(SimError::EpisodeEnded { env: slot.index });
            }
        }
        let chunk = self.slots.len().div_ceil(self.config.threads);
        let world = &self.world;
        let auto_reset = self.config.auto_reset;
        let layout = self.layout;
        let mut obs_chunks = self.obs.chunks(chunk);
        let slots = &mut self.slots;
        let results: Vec<Result<()>> = self.threads.install(|| {
            slots
                .par_chunks_mut(chunk)
                .zip(actions.par_chunks(chunk))
                .zip(obs_chunks.par_iter_mut())
                .map(|((slots, actions), out)| {
                    for (i, (slot, &a)) in slots.iter_mut().zip(actions).enumerate() {
                        step_slot(slot, a, world, auto_reset)?;
                        write_slot_obs(slot, &layout, out, i)?;
                    }
                    Ok(())
                })
                .collect()
        });
        drop(obs_chunks);
        for r in results {
            r?;
        }
        for (i, slot) in self.slots.iter_mut().enumerate() {
            self.batch.rewards[i] = slot.outcome.reward;
            self.batch.terminated[i] = slot.outcome.terminated;
            self.batch.truncated[i] = slot.outcome.truncated;
            self.batch.reports[i] = slot.report.take();
        }
        Ok(&self.batch)
    }

    fn write_all_obs(&mut self) -> Result<()> {
        let layout = self.layout;
        let chunk = self.slots.len();
        let mut chunks = self.obs.chunks(chunk);
        if let Some(out) = chunks.first_mut() {
            for (i, slot) in self.slots.iter().enumerate() {
                write_slot_obs(slot, &layout, out, i)?;
            }
        }
        Ok(())
    }
}

/// What an env needs to start episodes: the scenes, their sensors, the task.
struct World {
    scenes: Arc<ScenePool>,
    sensors: Arc<SensorPool>,
    config: Arc<TaskConfig>,
    task: TaskKind,
}

fn next_episode(
    world: &World,
    source: &mut Source,
    rng: &mut SimRng,
    episode_id: u64,
    env_index: usize,
) -> Result<NavEnv> {
    let (scene, episode) = match source {
        Source::Generate { seeds, sounds } => {
            let seed = seeds[rng.random_range(0..seeds.len())];
            let scene = world.scenes.get(seed)?;
            let id = (env_index as u64) << 32 | episode_id;
            let episode = generate_episode(&scene, world.task, &world.config, *sounds, id, rng)?;
            (scene, episode)
        }
        Source::Set { set, next, stride } => {
            let episode = set.episodes[*next % set.episodes.len()].clone();
            *next += *stride;
            (world.scenes.get(episode.scene_seed)?, episode)
        }
    };
    let sensors = world.sensors.get(&scene)?;
    Ok(NavEnv::new(scene, world.config.clone(), episode)?.with_sensors(sensors))
}

fn reset_slot(slot: &mut Slot, world: &World) -> Result<()> {
    let id = slot.episodes_started;
    slot.env = match &slot.env {
        EnvKind::CartPole(env) => {
            let mut env = env.clone();
            env.reset(&mut slot.rng, id);
            EnvKind::CartPole(env)
        }
        EnvKind::Nav(_) => EnvKind::Nav(Box::new(next_episode(
            world,
            &mut slot.source,
            &mut slot.rng,
            id,
            slot.index,
        )?)),
    };
    slot.episodes_started += 1;
    Ok(())
}

fn step_slot(slot: &mut Slot, action: i64, world: &World, auto_reset: bool) -> Result<()> {
    let outcome = match &mut slot.env {
        EnvKind::Nav(env) => env.step(Action::ALL[action as usize], slot.index)?,
        EnvKind::CartPole(env) => env.step(action as u32, slot.index)?,
    };
    slot.outcome = outcome;
    slot.report = None;
    if outcome.terminated || outcome.truncated {
        slot.report = Some(match &slot.env {
            EnvKind::Nav(env) => env.report(),
            EnvKind::CartPole(env) => env.report(),
        });
        if auto_reset {
            reset_slot(slot, world)?;
        }
    }
    Ok(())
}

fn write_slot_obs(slot: &Slot, layout: &NavLayout, out: &mut ObsChunk<'_>, i: usize) -> Result<()> {
    match &slot.env {
        EnvKind::Nav(env) => env.write_obs(layout, out, i),
        EnvKind::CartPole(env) => {
            env.write_obs(out, i);
            Ok(())
        }
    }
}
