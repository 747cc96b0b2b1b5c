//! Stepping a vector env with the agent and cutting the rollout into segments of T
//! steps (the proto's `Segment`), as an actor does; the synchronous loop uses the same
//! code.
//!
//! Per step the collector keeps the observation the policy saw, the sampled action,
//! its log-probability and value, and what the env returned. The recurrent state (the
//! GRU's, or the SMT's cached memory of the last M - 1 steps) is carried across
//! segments and shipped as it stood before the segment's first step, already cleared
//! for envs whose episode ended on the step before.

use descrl_model::obs::ObsTensors;
use descrl_proto::tensor::{from_bool, from_f32, from_i64, from_u8, TensorError};
use descrl_proto::v1::{EpisodeSummary, NamedTensor, Segment};
use descrl_sim::obs::{Buffer, ObsBatch, ObsSpec};
use descrl_sim::rng::SimRng;
use descrl_sim::vec_env::VecEnv;
use rand::{Rng, SeedableRng};
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, AgentError};

/// Why a rollout stopped.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("simulator: {0}")]
    Sim(#[from] descrl_sim::SimError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("model: {0}")]
    Model(#[from] descrl_model::ModelError),
    #[error("segment tensor: {0}")]
    Tensor(#[from] TensorError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("step hook: {0}")]
    Hook(String),
}

type Result<T> = std::result::Result<T, RolloutError>;

/// One field's values over the steps of a segment.
enum Column {
    U8(Vec<u8>),
    F32(Vec<f32>),
    I64(Vec<i64>),
}

impl Column {
    fn for_buffer(b: &Buffer, cap: usize) -> Column {
        match b {
            Buffer::U8(_) => Column::U8(Vec::with_capacity(cap)),
            Buffer::F32(_) => Column::F32(Vec::with_capacity(cap)),
            Buffer::I64(_) => Column::I64(Vec::with_capacity(cap)),
        }
    }

    fn buffer_len(b: &Buffer) -> usize {
        match b {
            Buffer::U8(v) => v.len(),
            Buffer::F32(v) => v.len(),
            Buffer::I64(v) => v.len(),
        }
    }

    fn push(&mut self, b: &Buffer) {
        match (self, b) {
            (Column::U8(c), Buffer::U8(v)) => c.extend_from_slice(v),
            (Column::F32(c), Buffer::F32(v)) => c.extend_from_slice(v),
            (Column::I64(c), Buffer::I64(v)) => c.extend_from_slice(v),
            _ => unreachable!("a field's dtype never changes"),
        }
    }

    fn to_tensor(
        &self,
        shape: &[usize],
    ) -> std::result::Result<descrl_proto::v1::Tensor, TensorError> {
        match self {
            Column::U8(c) => from_u8(shape, c),
            Column::F32(c) => from_f32(shape, c),
            Column::I64(c) => from_i64(shape, c),
        }
    }
}

/// Draws an index from probabilities (summing to ~1).
fn sample(probs: &[f32], rng: &mut SimRng) -> usize {
    let u: f32 = rng.random::<f32>();
    let mut acc = 0.0;
    for (i, &p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len() - 1
}

/// Actions, their log-probabilities and values for one batched step.
pub struct Acted {
    pub actions: Vec<i64>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    pub hidden: Option<Tensor>,
}

/// One inference over the envs' current observations `[N, ...]` (no gradients).
pub fn act(
    agent: &Agent,
    obs: &ObsBatch,
    state: Option<&Tensor>,
    greedy: bool,
    rng: &mut SimRng,
) -> Result<Acted> {
    act_with_forward(agent, obs, state, greedy, rng).map(|(a, _)| a)
}

/// [`act`], also returning the network's output (for the ADPredictor's descriptions).
pub fn act_with_forward(
    agent: &Agent,
    obs: &ObsBatch,
    state: Option<&Tensor>,
    greedy: bool,
    rng: &mut SimRng,
) -> Result<(Acted, crate::agent::Forward)> {
    tch::no_grad(|| {
        let t = ObsTensors::from_batch(obs, agent.device())?;
        let t = ObsTensors {
            fields: t
                .fields
                .into_iter()
                .map(|(k, v)| (k, v.unsqueeze(0)))
                .collect(),
        };
        let fwd = agent.forward(&t, state, None, false)?;
        let logp = fwd
            .logits
            .log_softmax(-1, Kind::Float)
            .to_device(Device::Cpu);
        let a = agent.num_actions as usize;
        let logp: Vec<f32> = Vec::try_from(logp.contiguous().view([-1]))?;
        let values: Vec<f32> = Vec::try_from(fwd.values.to_device(Device::Cpu).contiguous())?;
        let mut actions = Vec::with_capacity(obs.num_envs);
        let mut log_probs = Vec::with_capacity(obs.num_envs);
        let mut probs = vec![0f32; a];
        for row in logp.chunks_exact(a) {
            let i = if greedy {
                row.iter()
                    .enumerate()
                    .max_by(|x, y| x.1.total_cmp(y.1))
                    .map(|(i, _)| i)
                    .unwrap_or(0)
            } else {
                for (p, l) in probs.iter_mut().zip(row) {
                    *p = l.exp();
                }
                sample(&probs, rng)
            };
            actions.push(i as i64);
            log_probs.push(row[i]);
        }
        let hidden = fwd.hidden.as_ref().map(|h| h.shallow_clone());
        Ok((
            Acted {
                actions,
                log_probs,
                values,
                hidden,
            },
            fwd,
        ))
    })
}

/// Clears the recurrent state `[L, N, H]` (GRU state or SMT memory) of envs whose
/// episode just ended.
pub fn reset_done(state: &Tensor, done: &[bool]) -> Tensor {
    let keep: Vec<f32> = done.iter().map(|&d| if d { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::from_slice(&keep)
        .to_device(state.device())
        .view([1, -1, 1]);
    state * keep
}

/// Sees every step of a rollout (the actor's description windows hang on this).
pub trait StepHook {
    /// Before the envs step: `env.obs()` is what the policy saw at step `step` of
    /// segment `segment_id`, `actions` what it chose.
    fn before_step(
        &mut self,
        segment_id: u64,
        step: usize,
        env: &VecEnv,
        actions: &[i64],
    ) -> std::result::Result<(), String>;
    /// After the envs stepped: `done[i]` when env i's episode ended on that action.
    fn after_step(&mut self, done: &[bool]);
}

/// The actor's rollout state over its vector env.
pub struct Collector {
    env: VecEnv,
    spec: ObsSpec,
    steps: u32,
    state: Option<Tensor>,
    ep_return: Vec<f32>,
    ep_len: Vec<u32>,
    rng: SimRng,
    /// Env steps taken so far.
    pub env_steps: u64,
    next_segment_id: u64,
}

impl Collector {
    /// Wraps `env`; T = `steps`; actions are drawn from `seed`.
    pub fn new(env: VecEnv, steps: u32, seed: u64, agent: &Agent) -> Collector {
        let n = env.num_envs();
        let spec = env.spec().clone();
        Collector {
            state: agent.initial_state(n as i64),
            env,
            spec,
            steps,
            ep_return: vec![0.0; n],
            ep_len: vec![0; n],
            rng: SimRng::seed_from_u64(seed),
            env_steps: 0,
            next_segment_id: 0,
        }
    }

    pub fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    pub fn spec(&self) -> &ObsSpec {
        &self.spec
    }

    /// Starts segment numbering at `id` (after a reconnect the learner sees a new actor).
    pub fn set_next_segment_id(&mut self, id: u64) {
        self.next_segment_id = id;
    }

    /// Steps T times and returns the segment, tagged with `actor_id` and the
    /// `policy_version` of the agent's weights.
    pub fn collect(
        &mut self,
        agent: &Agent,
        actor_id: u64,
        policy_version: u64,
    ) -> Result<Segment> {
        self.collect_with(agent, actor_id, policy_version, None)
    }

    /// [`Collector::collect`], with `hook` called around every step.
    pub fn collect_with(
        &mut self,
        agent: &Agent,
        actor_id: u64,
        policy_version: u64,
        mut hook: Option<&mut dyn StepHook>,
    ) -> Result<Segment> {
        let t_len = self.steps as usize;
        let n = self.env.num_envs();
        let initial_state = match (&self.state, agent.state_spec().first()) {
            (Some(h), Some(field)) => {
                // [L, N, H] -> env-major [N, L, H].
                let s = h.permute([1, 0, 2]).contiguous().to_device(Device::Cpu);
                let shape: Vec<usize> = s.size().iter().map(|&d| d as usize).collect();
                let data: Vec<f32> = Vec::try_from(s.view([-1]))?;
                vec![NamedTensor {
                    name: field.name.clone(),
                    tensor: Some(from_f32(&shape, &data)?),
                }]
            }
            _ => Vec::new(),
        };
        let mut columns: Vec<Column> = self
            .env
            .obs()
            .buffers
            .iter()
            .map(|b| Column::for_buffer(b, Column::buffer_len(b) * t_len))
            .collect();
        let mut actions = Vec::with_capacity(t_len * n);
        let mut log_probs = Vec::with_capacity(t_len * n);
        let mut values = Vec::with_capacity(t_len * n);
        let mut rewards = Vec::with_capacity(t_len * n);
        let mut terminated = Vec::with_capacity(t_len * n);
        let mut truncated = Vec::with_capacity(t_len * n);
        let mut episodes = Vec::new();
        for step in 0..t_len {
            for (c, b) in columns.iter_mut().zip(&self.env.obs().buffers) {
                c.push(b);
            }
            let acted = act(
                agent,
                self.env.obs(),
                self.state.as_ref(),
                false,
                &mut self.rng,
            )?;
            if let Some(h) = hook.as_mut() {
                h.before_step(self.next_segment_id, step, &self.env, &acted.actions)
                    .map_err(RolloutError::Hook)?;
            }
            let out = self.env.step(&acted.actions)?;
            let mut done = vec![false; n];
            for (i, d) in done.iter_mut().enumerate() {
                self.ep_return[i] += out.rewards[i];
                self.ep_len[i] += 1;
                *d = out.terminated[i] || out.truncated[i];
                if *d {
                    let m = out.reports[i].as_ref().map(|r| r.metrics);
                    episodes.push(EpisodeSummary {
                        env_index: i as u32,
                        step: step as u32,
                        episode_return: self.ep_return[i],
                        length: self.ep_len[i],
                        success: m.as_ref().map_or(0.0, |m| m.success),
                        spl: m.as_ref().map_or(0.0, |m| m.spl),
                        sna: m.as_ref().map_or(0.0, |m| m.sna),
                        dtg: m.as_ref().map_or(0.0, |m| m.dtg),
                        sws: m.as_ref().map_or(0.0, |m| m.sws),
                        truncated: out.truncated[i],
                    });
                    self.ep_return[i] = 0.0;
                    self.ep_len[i] = 0;
                }
            }
            rewards.extend_from_slice(&out.rewards);
            terminated.extend_from_slice(&out.terminated);
            truncated.extend_from_slice(&out.truncated);
            actions.extend_from_slice(&acted.actions);
            log_probs.extend_from_slice(&acted.log_probs);
            values.extend_from_slice(&acted.values);
            self.state = acted.hidden.map(|h| reset_done(&h, &done));
            if let Some(h) = hook.as_mut() {
                h.after_step(&done);
            }
        }
        self.env_steps += (t_len * n) as u64;
        let boot = act(
            agent,
            self.env.obs(),
            self.state.as_ref(),
            false,
            &mut self.rng,
        )?;
        let mut observations = Vec::with_capacity(columns.len());
        for (field, col) in self.spec.fields.iter().zip(&columns) {
            let mut shape = vec![t_len, n];
            shape.extend_from_slice(&field.shape);
            observations.push(NamedTensor {
                name: field.name.clone(),
                tensor: Some(col.to_tensor(&shape)?),
            });
        }
        let tn = [t_len, n];
        let segment = Segment {
            actor_id,
            segment_id: self.next_segment_id,
            policy_version,
            steps: self.steps,
            num_envs: n as u32,
            observations,
            embeddings: Vec::new(),
            actions: Some(from_i64(&tn, &actions)?),
            log_probs: Some(from_f32(&tn, &log_probs)?),
            values: Some(from_f32(&tn, &values)?),
            rewards: Some(from_f32(&tn, &rewards)?),
            terminated: Some(from_bool(&tn, &terminated)?),
            truncated: Some(from_bool(&tn, &truncated)?),
            initial_state,
            bootstrap_value: Some(from_f32(&[n], &boot.values)?),
            truncation_values: None,
            labels: None,
            created_unix_ms: unix_ms(),
            episodes,
        };
        self.next_segment_id += 1;
        Ok(segment)
    }
}

/// Milliseconds since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}
