//! One navigation env: an episode being played, step by step.
//!
//! [`NavEnv`] applies actions on the navigation graph, pays the task's reward, ends
//! the episode at STOP or after `max_steps`, writes the observation fields of the
//! spec, and on the last step reports the episode's metrics and log record.
//! [`CartPoleEnv`] wraps CartPole-v1 behind the same shape. Batching across envs
//! and threads, and auto-reset, live in `vec_env`.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::cartpole::{CartPole, CartPoleConfig};
use crate::category::NUM_CATEGORIES;
use crate::episode::Episode;
use crate::graph::{Action, AgentState, NUM_ACTIONS};
use crate::metrics::{self, EpisodeMetrics};
use crate::obs::{names, DType, FieldSpec, ObsChunk, ObsSpec};
use crate::oracle;
use crate::render::ViewMut;
use crate::scene::{GoalDistances, Scene};
use crate::sensors::{SceneSensors, SensorConfig};
use crate::task::{SuccessBonus, TaskConfig, TaskKind};
use crate::{Result, SimError};

/// `prev_action` before the first action of an episode.
pub const NO_ACTION: i64 = NUM_ACTIONS as i64;

/// Which observation fields to produce.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObsConfig {
    /// Produce the privileged training-only fields (point goal, goal category,
    /// geodesic distance, oracle action, is_silent).
    pub privileged: bool,
    /// Camera and audio sensors (none by default).
    pub sensors: SensorConfig,
}

impl Default for ObsConfig {
    fn default() -> Self {
        ObsConfig {
            privileged: true,
            sensors: SensorConfig::default(),
        }
    }
}

/// The observation spec of a navigation task.
pub fn nav_spec(task: TaskKind, obs: &ObsConfig, config: &TaskConfig) -> ObsSpec {
    let mut fields = obs.sensors.fields(task);
    fields.extend([
        FieldSpec::new(
            names::POSE,
            &[4],
            DType::F32,
            false,
            "x (right, m), y (forward, m), heading (rad), t (steps), relative to the start (SMT)",
        ),
        FieldSpec::new(
            names::PREV_ACTION,
            &[1],
            DType::I64,
            false,
            "previous action 0..4, or 4 before the first",
        ),
    ]);
    if task == TaskKind::ObjNav {
        fields.push(FieldSpec::new(
            names::CATEGORY,
            &[NUM_CATEGORIES],
            DType::F32,
            false,
            "goal category, one-hot over the 21 categories",
        ));
    }
    if task == TaskKind::Vln {
        fields.push(FieldSpec::new(
            names::INSTRUCTION,
            &[config.instruction_len],
            DType::I64,
            false,
            "instruction token ids (BOS ... EOS, PAD-padded), speaker vocabulary",
        ));
    }
    if obs.privileged {
        fields.extend([
            FieldSpec::new(
                names::POINT_GOAL,
                &[2],
                DType::F32,
                true,
                "goal location in the agent frame: x right, y forward, metres",
            ),
            FieldSpec::new(
                names::GOAL_CATEGORY,
                &[1],
                DType::I64,
                true,
                "goal category index 0..21, or -1 (VLN)",
            ),
            FieldSpec::new(
                names::GEODESIC_DISTANCE,
                &[1],
                DType::F32,
                true,
                "geodesic distance to the nearest goal node, metres",
            ),
            FieldSpec::new(
                names::ORACLE_ACTION,
                &[1],
                DType::I64,
                true,
                "the shortest-path oracle's action",
            ),
            FieldSpec::new(
                names::IS_SILENT,
                &[1],
                DType::U8,
                true,
                "1 once the goal sound has stopped",
            ),
        ]);
    }
    ObsSpec { fields }
}

/// Field indices of a navigation spec, resolved once.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct NavLayout {
    rgb: Option<usize>,
    depth: Option<usize>,
    semantic: Option<usize>,
    spectrogram: Option<usize>,
    pose: Option<usize>,
    prev_action: Option<usize>,
    category: Option<usize>,
    instruction: Option<usize>,
    point_goal: Option<usize>,
    goal_category: Option<usize>,
    geodesic: Option<usize>,
    oracle_action: Option<usize>,
    is_silent: Option<usize>,
}

impl NavLayout {
    pub(crate) fn of(spec: &ObsSpec) -> NavLayout {
        NavLayout {
            rgb: spec.index(names::RGB),
            depth: spec.index(names::DEPTH),
            semantic: spec.index(names::SEMANTIC),
            spectrogram: spec.index(names::SPECTROGRAM),
            pose: spec.index(names::POSE),
            prev_action: spec.index(names::PREV_ACTION),
            category: spec.index(names::CATEGORY),
            instruction: spec.index(names::INSTRUCTION),
            point_goal: spec.index(names::POINT_GOAL),
            goal_category: spec.index(names::GOAL_CATEGORY),
            geodesic: spec.index(names::GEODESIC_DISTANCE),
            oracle_action: spec.index(names::ORACLE_ACTION),
            is_silent: spec.index(names::IS_SILENT),
        }
    }
}

/// A finished episode: what the JSONL episode log holds — the episode as it was drawn
/// (its fields at the top level of the record: id, scene, start, goal, sounds,
/// instruction, d0, n*), then what the agent did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    #[serde(flatten)]
    pub episode: Episode,
    /// States visited, the start first, one per action.
    pub path: Vec<AgentState>,
    pub actions: Vec<Action>,
    pub metrics: EpisodeMetrics,
    /// Action descriptions (filled by the actor / teacher: `(step, text)`).
    pub descriptions: Vec<(u32, String)>,
}

impl EpisodeReport {
    /// A report that carries metrics only: no scene, path or goal (CartPole's, or an
    /// episode a remote simulator reported).
    pub fn metrics_only(task: TaskKind, episode_id: u64, metrics: EpisodeMetrics) -> EpisodeReport {
        EpisodeReport {
            episode: Episode {
                geodesic: metrics.geodesic,
                optimal_actions: metrics.optimal_actions,
                ..Episode::empty(task, episode_id, 0)
            },
            path: Vec::new(),
            actions: Vec::new(),
            metrics,
            descriptions: Vec::new(),
        }
    }
}

/// What one step returned.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// The episode ended by the task's rule (STOP, the pole fell).
    pub terminated: bool,
    /// The episode ran into the step limit.
    pub truncated: bool,
}

/// The frames of a look-ahead ([`NavEnv::look_ahead`]): W views of `resolution`²
/// pixels, row-major, frame after frame, and the action at each.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LookAhead {
    pub resolution: usize,
    /// `[W, r, r, 3]`.
    pub rgb: Vec<u8>,
    /// `[W, r, r]` (one channel), metres.
    pub depth: Vec<f32>,
    /// `[W, r, r]` semantic ids.
    pub semantic: Vec<u8>,
    /// `[W]`: the oracle's move at each frame, STOP at the path's end.
    pub actions: Vec<i64>,
}

impl LookAhead {
    /// W, the number of frames.
    pub fn frames(&self) -> usize {
        self.actions.len()
    }
}

/// A navigation env playing one episode.
#[derive(Debug, Clone)]
pub struct NavEnv {
    scene: Arc<Scene>,
    config: Arc<TaskConfig>,
    episode: Episode,
    dist: Arc<GoalDistances>,
    state: AgentState,
    t: u32,
    prev_action: i64,
    done: bool,
    path: Vec<AgentState>,
    actions: Vec<Action>,
    path_length: f32,
    collisions: u32,
    d_prev: f32,
    /// The least distance to the goal so far (oracle success).
    d_min: f32,
    episode_return: f32,
    success: bool,
    goal_point: [f32; 2],
    instruction_ids: Vec<i64>,
    sensors: Option<Arc<SceneSensors>>,
}

fn dir(heading: u8) -> [f32; 2] {
    match heading % 4 {
        0 => [0.0, -1.0],
        1 => [1.0, 0.0],
        2 => [0.0, 1.0],
        _ => [-1.0, 0.0],
    }
}

fn dot(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

impl NavEnv {
    /// Starts `episode` in `scene`.
    pub fn new(scene: Arc<Scene>, config: Arc<TaskConfig>, episode: Episode) -> Result<NavEnv> {
        if episode.scene_seed != scene.seed {
            return Err(SimError::NoEpisode(format!(
                "episode {} is for scene {}, not scene {}",
                episode.id, episode.scene_seed, scene.seed
            )));
        }
        let n = scene.graph.len() as u32;
        if episode.start.node >= n || episode.goal_nodes.iter().any(|&g| g >= n) {
            return Err(SimError::NoEpisode(format!(
                "episode {} names nodes outside scene {} (0..{n})",
                episode.id, scene.seed
            )));
        }
        let dist = scene.distances(&episode.goal_nodes);
        let goal_point = match (episode.task, episode.goal_objects.first()) {
            (TaskKind::Vln, _) | (_, None) => scene.graph.position(episode.goal_nodes[0]),
            (_, Some(&o)) => scene.house.objects[o as usize].center,
        };
        let instruction_ids = match &episode.instruction {
            Some(text) => crate::speaker::tokenize(text, config.instruction_len),
            None => Vec::new(),
        };
        let d0 = dist.geodesic(episode.start.node);
        Ok(NavEnv {
            state: episode.start,
            t: 0,
            prev_action: NO_ACTION,
            done: false,
            path: vec![episode.start],
            actions: Vec::new(),
            path_length: 0.0,
            collisions: 0,
            d_prev: d0,
            d_min: d0,
            episode_return: 0.0,
            success: false,
            goal_point,
            instruction_ids,
            sensors: None,
            scene,
            config,
            episode,
            dist,
        })
    }

    /// Gives the env its scene's sensors (views and audio).
    pub fn with_sensors(mut self, sensors: Arc<SceneSensors>) -> NavEnv {
        self.sensors = Some(sensors);
        self
    }

    /// The scene's sensors, when the env renders views.
    pub fn sensors(&self) -> Option<&Arc<SceneSensors>> {
        self.sensors.as_ref()
    }
    pub fn episode(&self) -> &Episode {
        &self.episode
    }
    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }
    pub fn state(&self) -> AgentState {
        self.state
    }
    pub fn steps(&self) -> u32 {
        self.t
    }
    pub fn is_done(&self) -> bool {
        self.done
    }
    pub fn distances(&self) -> &GoalDistances {
        &self.dist
    }

    /// F-DescRL's look-ahead from the current state: the view now (unless
    /// `after_now`) and the views along the oracle's shortest path, `k + 1` frames in
    /// all (fewer when the path ends sooner), each with the action taken there (the
    /// oracle's next move; STOP at the path's end). The episode is not touched.
    pub fn look_ahead(&self, k: usize, after_now: bool) -> Result<LookAhead> {
        let Some(renderer) = self.sensors.as_ref().and_then(|s| s.renderer.as_ref()) else {
            return Err(SimError::config(
                "env.obs.sensors",
                "no camera",
                "the look-ahead renders views: turn on rgb, depth or semantic",
            ));
        };
        let sensors = self.sensors.as_ref().expect("checked above");
        let now = self.state;
        let path = oracle::lookahead(&self.scene.graph, &self.dist, now, k);
        // (state, action taken there): now with the first move, then each state
        // reached with the move after it; the last one STOP or the window's end.
        let mut states = vec![now];
        states.extend(path.iter().map(|(_, s)| *s));
        let mut actions: Vec<i64> = path.iter().map(|(a, _)| *a as i64).collect();
        actions.push(Action::Stop as i64);
        let r = renderer.camera().resolution as usize;
        let px = r * r;
        let mut out = LookAhead {
            resolution: r,
            ..LookAhead::default()
        };
        let skip = usize::from(after_now);
        for (s, a) in states.iter().zip(&actions).take(k + 1).skip(skip) {
            let (r0, d0, s0) = (out.rgb.len(), out.depth.len(), out.semantic.len());
            out.rgb.resize(r0 + px * 3, 0);
            out.depth.resize(d0 + px, 0.0);
            out.semantic.resize(s0 + px, 0);
            sensors.view(
                &self.scene,
                *s,
                ViewMut {
                    rgb: Some(&mut out.rgb[r0..]),
                    depth: Some(&mut out.depth[d0..]),
                    semantic: Some(&mut out.semantic[s0..]),
                },
            )?;
            out.actions.push(*a);
        }
        Ok(out)
    }

    /// Whether the goal sound has stopped (observation after `t` actions).
    pub fn is_silent(&self) -> bool {
        match &self.episode.sound {
            Some(s) => s.duration.is_some_and(|d| self.t >= d),
            None => false,
        }
    }

    /// The oracle's action from the current state.
    pub fn oracle_action(&self) -> Action {
        oracle::oracle_action(&self.scene.graph, &self.dist, self.state)
    }

    /// Plays one action.
    pub fn step(&mut self, action: Action, env: usize) -> Result<StepOutcome> {
        if self.done {
            return Err(SimError::EpisodeEnded { env });
        }
        let task = self.episode.task;
        let reward_spec = task.reward();
        self.t += 1;
        self.actions.push(action);
        self.prev_action = action as i64;
        let stopped = action == Action::Stop;
        if !stopped {
            let (next, collided) = self.scene.graph.apply(self.state, action);
            if next.node != self.state.node {
                self.path_length += self.scene.graph.spacing;
            }
            self.collisions += collided as u32;
            self.state = next;
        }
        self.path.push(self.state);
        let d_cur = self.dist.geodesic(self.state.node);
        let mut reward = reward_spec.slack + (self.d_prev - d_cur);
        self.d_prev = d_cur;
        self.d_min = self.d_min.min(d_cur);
        let threshold = self.success_threshold();
        if stopped {
            self.success = d_cur < threshold;
            let bonus = match self.config.success_bonus {
                SuccessBonus::SourceNode if task.is_audio() => {
                    Some(self.state.node) == self.episode.source_node
                }
                _ => self.success,
            };
            if bonus {
                reward += reward_spec.success;
            }
        }
        let truncated = !stopped && self.t >= self.config.max_steps;
        self.done = stopped || truncated;
        self.episode_return += reward;
        Ok(StepOutcome {
            reward,
            terminated: stopped,
            truncated,
        })
    }

    /// The distance under which STOP succeeds: VLN's navigation error bound, or the
    /// object tasks' success distance.
    fn success_threshold(&self) -> f32 {
        match self.episode.task {
            TaskKind::Vln => self.config.vln_success_distance,
            _ => self.config.success_distance,
        }
    }

    /// The metrics of the episode so far (final once it is done).
    pub fn metrics(&self) -> EpisodeMetrics {
        let d_end = self.dist.geodesic(self.state.node);
        let duration = self.episode.sound.as_ref().and_then(|s| s.duration);
        EpisodeMetrics {
            success: self.success as u8 as f32,
            spl: metrics::spl(self.success, self.episode.geodesic, self.path_length),
            sna: metrics::sna(self.success, self.episode.optimal_actions, self.t),
            dtg: d_end,
            sws: metrics::sws(self.success, self.t, duration),
            ne: d_end,
            oracle_success: (self.d_min < self.success_threshold()) as u8 as f32,
            steps: self.t,
            path_length: self.path_length,
            geodesic: self.episode.geodesic,
            optimal_actions: self.episode.optimal_actions,
            collisions: self.collisions,
            episode_return: self.episode_return,
        }
    }

    /// The log record of the episode.
    pub fn report(&self) -> EpisodeReport {
        EpisodeReport {
            episode: self.episode.clone(),
            path: self.path.clone(),
            actions: self.actions.clone(),
            metrics: self.metrics(),
            descriptions: Vec::new(),
        }
    }

    /// Writes the observation of the current state into env `env` of `out`.
    pub(crate) fn write_obs(
        &self,
        layout: &NavLayout,
        out: &mut ObsChunk<'_>,
        env: usize,
    ) -> Result<()> {
        if let Some(sensors) = &self.sensors {
            if layout.rgb.is_some() || layout.depth.is_some() || layout.semantic.is_some() {
                let (rgb, depth, semantic) =
                    out.view_fields(layout.rgb, layout.depth, layout.semantic, env);
                sensors.view(
                    &self.scene,
                    self.state,
                    ViewMut {
                        rgb,
                        depth,
                        semantic,
                    },
                )?;
            }
            if let Some(f) = layout.spectrogram {
                sensors.spectrogram(
                    &self.scene,
                    &self.episode,
                    self.state,
                    self.t,
                    out.f32(f, env),
                )?;
            }
        }
        let g = &self.scene.graph;
        let p = g.position(self.state.node);
        if let Some(f) = layout.pose {
            let start = self.episode.start;
            let p0 = g.position(start.node);
            let d = [p[0] - p0[0], p[1] - p0[1]];
            let rel = (self.state.heading + 4 - start.heading) % 4;
            let yaw = match rel {
                0 => 0.0,
                1 => -std::f32::consts::FRAC_PI_2,
                2 => std::f32::consts::PI,
                _ => std::f32::consts::FRAC_PI_2,
            };
            out.f32(f, env).copy_from_slice(&[
                dot(d, dir(start.heading + 1)),
                dot(d, dir(start.heading)),
                yaw,
                self.t as f32,
            ]);
        }
        if let Some(f) = layout.prev_action {
            out.i64(f, env)[0] = self.prev_action;
        }
        if let Some(f) = layout.category {
            let one_hot = out.f32(f, env);
            one_hot.fill(0.0);
            if let Some(c) = self.episode.goal_category {
                one_hot[c.index()] = 1.0;
            }
        }
        if let Some(f) = layout.instruction {
            let ids = out.i64(f, env);
            ids.fill(crate::speaker::PAD);
            let n = ids.len().min(self.instruction_ids.len());
            ids[..n].copy_from_slice(&self.instruction_ids[..n]);
        }
        if let Some(f) = layout.point_goal {
            let d = [self.goal_point[0] - p[0], self.goal_point[1] - p[1]];
            let h = self.state.heading;
            out.f32(f, env)
                .copy_from_slice(&[dot(d, dir(h + 1)), dot(d, dir(h))]);
        }
        if let Some(f) = layout.goal_category {
            out.i64(f, env)[0] = self.episode.goal_category.map_or(-1, |c| c.index() as i64);
        }
        if let Some(f) = layout.geodesic {
            out.f32(f, env)[0] = self.dist.geodesic(self.state.node);
        }
        if let Some(f) = layout.oracle_action {
            out.i64(f, env)[0] = self.oracle_action() as i64;
        }
        if let Some(f) = layout.is_silent {
            out.u8(f, env)[0] = self.is_silent() as u8;
        }
        Ok(())
    }
}

/// CartPole-v1 as an env of a vector env.
#[derive(Debug, Clone)]
pub struct CartPoleEnv {
    pub(crate) inner: CartPole,
    episode_return: f32,
    episode_id: u64,
    done: bool,
}

impl CartPoleEnv {
    pub fn new(config: CartPoleConfig) -> CartPoleEnv {
        CartPoleEnv {
            inner: CartPole::new(config),
            episode_return: 0.0,
            episode_id: 0,
            done: false,
        }
    }

    /// Whether the episode has ended (terminated or truncated).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Its observation spec: the four state variables.
    pub fn spec() -> ObsSpec {
        ObsSpec {
            fields: vec![FieldSpec::new(
                names::STATE,
                &[4],
                DType::F32,
                false,
                "cart position, cart velocity, pole angle, pole angular velocity",
            )],
        }
    }

    pub(crate) fn reset(&mut self, rng: &mut crate::rng::SimRng, episode_id: u64) {
        self.inner.reset(rng);
        self.episode_return = 0.0;
        self.episode_id = episode_id;
        self.done = false;
    }

    pub(crate) fn step(&mut self, action: u32, env: usize) -> Result<StepOutcome> {
        let s = self.inner.step(action).map_err(|e| match e {
            SimError::EpisodeEnded { .. } => SimError::EpisodeEnded { env },
            other => other,
        })?;
        self.episode_return += s.reward;
        self.done = s.terminated || s.truncated;
        Ok(StepOutcome {
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated && !s.terminated,
        })
    }

    pub(crate) fn write_obs(&self, out: &mut ObsChunk<'_>, env: usize) {
        out.f32(0, env).copy_from_slice(&self.inner.obs());
    }

    pub(crate) fn report(&self) -> EpisodeReport {
        EpisodeReport::metrics_only(
            TaskKind::CartPole,
            self.episode_id,
            EpisodeMetrics {
                steps: self.inner.steps(),
                episode_return: self.episode_return,
                ..EpisodeMetrics::default()
            },
        )
    }
}
