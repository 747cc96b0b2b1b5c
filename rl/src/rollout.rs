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
use descrl_sim::vec_env::{BatchEnv, StepBatch};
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
    #[error("imitation: {0}")]
    Imitation(String),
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

/// An action drawn from log-probabilities `row` (`probs`: scratch of the same length).
fn sample_log_probs(row: &[f32], probs: &mut [f32], rng: &mut SimRng) -> usize {
    for (p, l) in probs.iter_mut().zip(row) {
        *p = l.exp();
    }
    sample(probs, rng)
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
    act_mixed(agent, obs, state, greedy, None, rng)
}

/// The oracle's share of the acting (DAgger's β): each env takes the oracle's action
/// (the privileged `oracle_action` field) with probability `beta`, else the policy's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OracleMix {
    pub beta: f64,
}

/// The field a mixed rollout reads the oracle's actions from.
pub const ORACLE_ACTION: &str = descrl_sim::obs::names::ORACLE_ACTION;

/// The envs' oracle actions and β, when a mix asks for them (β > 0).
fn oracle_ids(obs: &ObsBatch, mix: Option<OracleMix>) -> Result<Option<(Vec<i64>, f64)>> {
    let Some(m) = mix.filter(|m| m.beta > 0.0) else {
        return Ok(None);
    };
    let ids = obs
        .get(ORACLE_ACTION)
        .ok()
        .and_then(|b| b.as_i64())
        .ok_or_else(|| {
            RolloutError::Imitation(format!(
                "il.beta = {} asks for the oracle's actions, but the envs give no \
                 `{ORACLE_ACTION}` field (set env.obs.privileged = true)",
                m.beta
            ))
        })?;
    Ok(Some((ids.to_vec(), m.beta)))
}

/// One env's action from its log-probabilities `row`: the oracle's `o` with
/// probability β when `mixed` is `Some((o, β))` (else sampled), the argmax when
/// `greedy` and unmixed, sampled otherwise; and the behaviour's log-probability of it.
fn choose(
    row: &[f32],
    mixed: Option<(usize, f64)>,
    greedy: bool,
    probs: &mut [f32],
    rng: &mut SimRng,
) -> (usize, f32) {
    let i = match mixed {
        Some((o, beta)) if rng.random::<f64>() < beta => o,
        None if greedy => row
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.total_cmp(y.1))
            .map(|(i, _)| i)
            .unwrap_or(0),
        _ => sample_log_probs(row, probs, rng),
    };
    let logp = match mixed {
        Some((o, beta)) => {
            let own = f64::from(row[i].exp()) * (1.0 - beta);
            let behaviour = own + if i == o { beta } else { 0.0 };
            behaviour.max(1e-30).ln() as f32
        }
        None => row[i],
    };
    (i, logp)
}

/// [`act_with_forward`], with each env's action the oracle's with probability
/// `mix.beta`. The log-probability kept is the behaviour's, `ln(β·[a = oracle] +
/// (1 − β)·π(a))`, so an RL term beside imitation weighs the steps by what chose
/// them.
pub fn act_mixed(
    agent: &Agent,
    obs: &ObsBatch,
    state: Option<&Tensor>,
    greedy: bool,
    mix: Option<OracleMix>,
    rng: &mut SimRng,
) -> Result<(Acted, crate::agent::Forward)> {
    let oracle = oracle_ids(obs, mix)?;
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
        for (env, row) in logp.chunks_exact(a).enumerate() {
            // The oracle's action here and β, in a mixed rollout.
            let mixed = oracle
                .as_ref()
                .map(|(ids, beta)| (ids[env].clamp(0, a as i64 - 1) as usize, *beta));
            let (i, logp) = choose(row, mixed, greedy, &mut probs, rng);
            actions.push(i as i64);
            log_probs.push(logp);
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
    /// `state`: the recurrent state the policy acted from (`[L, N, H]`), if it has one.
    fn before_step(
        &mut self,
        segment_id: u64,
        step: usize,
        env: &dyn BatchEnv,
        actions: &[i64],
        state: Option<&Tensor>,
    ) -> std::result::Result<(), String>;
    /// After the envs stepped: `done[i]` when env i's episode ended on that action.
    fn after_step(&mut self, done: &[bool]);
}

/// The actor's rollout state over its vector env.
pub struct Collector {
    env: Box<dyn BatchEnv>,
    spec: ObsSpec,
    steps: u32,
    state: Option<Tensor>,
    ep_return: Vec<f32>,
    ep_len: Vec<u32>,
    rng: SimRng,
    /// Env steps taken so far.
    pub env_steps: u64,
    next_segment_id: u64,
    /// The oracle's share of the acting (imitation runs; None: the policy acts).
    oracle_mix: Option<OracleMix>,
    /// Overlap one step group's step with another's inference, where the env has
    /// groups (`actor.overlap_steps`).
    overlap: bool,
}

impl Collector {
    /// Wraps `env` (the embedded `VecEnv` or a remote one); T = `steps`; actions are
    /// drawn from `seed`.
    pub fn new(env: impl BatchEnv + 'static, steps: u32, seed: u64, agent: &Agent) -> Collector {
        Collector::from_boxed(Box::new(env), steps, seed, agent)
    }

    /// [`Collector::new`] over an env already boxed.
    pub fn from_boxed(env: Box<dyn BatchEnv>, steps: u32, seed: u64, agent: &Agent) -> Collector {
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
            oracle_mix: None,
            overlap: false,
        }
    }

    /// From the next segment on, overlap the envs' step groups (one per `Simulator`
    /// server) with inference: while one group's servers step, the policy chooses the
    /// next group's actions. Each env's trajectory is the same as without it (the
    /// same draws in the same order); only when its step runs differs. Segments with
    /// a step hook (descriptions: the labeler sees every env at the same step) and
    /// envs of one group step as a whole.
    pub fn set_overlap(&mut self, on: bool) {
        self.overlap = on;
    }

    /// Whether segments collected without a step hook overlap steps with inference.
    pub fn overlaps(&self) -> bool {
        self.overlap && self.env.step_groups().len() >= 2
    }

    /// From the next step on, each env acts as the oracle with probability
    /// `mix.beta` (DAgger; `il.beta`); None: the policy alone.
    pub fn set_oracle_mix(&mut self, mix: Option<OracleMix>) {
        self.oracle_mix = mix;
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
        if hook.is_none() && self.overlaps() {
            return self.collect_overlapped(agent, actor_id, policy_version);
        }
        let t_len = self.steps as usize;
        let initial_state = self.start_state(agent)?;
        let mut traj = Trajectory::new(&self.env.obs().buffers, t_len, self.env.num_envs());
        for step in 0..t_len {
            for (c, b) in traj.columns.iter_mut().zip(&self.env.obs().buffers) {
                c.push(b);
            }
            let (acted, _) = act_mixed(
                agent,
                self.env.obs(),
                self.state.as_ref(),
                false,
                self.oracle_mix,
                &mut self.rng,
            )?;
            if let Some(h) = hook.as_mut() {
                h.before_step(
                    self.next_segment_id,
                    step,
                    self.env.as_ref(),
                    &acted.actions,
                    self.state.as_ref(),
                )
                .map_err(RolloutError::Hook)?;
            }
            let out = self.env.step(&acted.actions)?;
            let done = track_episodes(
                out,
                0..out.rewards.len(),
                step,
                &mut self.ep_return,
                &mut self.ep_len,
                &mut traj.episodes,
            );
            traj.record(out, 0..out.rewards.len(), &acted);
            self.state = acted.hidden.map(|h| reset_done(&h, &done));
            if let Some(h) = hook.as_mut() {
                h.after_step(&done);
            }
        }
        self.finish_segment(agent, traj, initial_state, actor_id, policy_version)
    }

    /// [`Collector::collect`] over the env's step groups, each group's step overlapped
    /// with the next group's inference. Row-major `[T, N]` as ever: at every step the
    /// groups come in env order, and so do the action draws.
    fn collect_overlapped(
        &mut self,
        agent: &Agent,
        actor_id: u64,
        policy_version: u64,
    ) -> Result<Segment> {
        let groups = self.env.step_groups();
        let t_len = self.steps as usize;
        let initial_state = self.start_state(agent)?;
        let mut traj = Trajectory::new(&self.env.obs().buffers, t_len, self.env.num_envs());
        let mut states: Vec<Option<Tensor>> = groups
            .iter()
            .map(|r| {
                self.state
                    .as_ref()
                    .map(|s| s.narrow(1, r.start as i64, r.len() as i64))
            })
            .collect();
        let mut in_flight: Vec<Option<Acted>> = groups.iter().map(|_| None).collect();
        // Every group's first step.
        for (g, rows) in groups.iter().enumerate() {
            in_flight[g] = Some(self.start_group(agent, g, rows, &mut traj, &states[g])?);
        }
        for step in 0..t_len {
            for (g, rows) in groups.iter().enumerate() {
                let acted = in_flight[g].take().expect("every group's step was started");
                let out = self.env.finish_group_step(g)?;
                let done = track_episodes(
                    out,
                    rows.clone(),
                    step,
                    &mut self.ep_return,
                    &mut self.ep_len,
                    &mut traj.episodes,
                );
                traj.record(out, rows.clone(), &acted);
                states[g] = acted.hidden.map(|h| reset_done(&h, &done));
                // While this group's servers step, the loop goes on to the next group.
                if step + 1 < t_len {
                    in_flight[g] = Some(self.start_group(agent, g, rows, &mut traj, &states[g])?);
                }
            }
        }
        if self.state.is_some() {
            let parts: Vec<Tensor> = states.into_iter().flatten().collect();
            self.state = Some(Tensor::cat(&parts, 1));
        }
        self.finish_segment(agent, traj, initial_state, actor_id, policy_version)
    }

    /// Records group `g`'s observations, chooses its actions and sends its step.
    fn start_group(
        &mut self,
        agent: &Agent,
        g: usize,
        rows: &std::ops::Range<usize>,
        traj: &mut Trajectory,
        state: &Option<Tensor>,
    ) -> Result<Acted> {
        let obs = self.env.obs().rows(rows.clone());
        for (c, b) in traj.columns.iter_mut().zip(&obs.buffers) {
            c.push(b);
        }
        let (acted, _) = act_mixed(
            agent,
            &obs,
            state.as_ref(),
            false,
            self.oracle_mix,
            &mut self.rng,
        )?;
        self.env.start_group_step(g, &acted.actions)?;
        Ok(acted)
    }

    /// The bootstrap value of every env and the wire segment of `traj`.
    fn finish_segment(
        &mut self,
        agent: &Agent,
        traj: Trajectory,
        initial_state: Vec<NamedTensor>,
        actor_id: u64,
        policy_version: u64,
    ) -> Result<Segment> {
        self.env_steps += (self.steps as usize * self.env.num_envs()) as u64;
        let boot = act(
            agent,
            self.env.obs(),
            self.state.as_ref(),
            false,
            &mut self.rng,
        )?;
        let segment = traj.into_segment(
            &self.spec,
            SegmentHeader {
                actor_id,
                segment_id: self.next_segment_id,
                policy_version,
                steps: self.steps,
                num_envs: self.env.num_envs(),
            },
            initial_state,
            &boot.values,
        )?;
        self.next_segment_id += 1;
        Ok(segment)
    }

    /// The recurrent state as it stands before the segment's first step, env-major
    /// `[N, L, H]` under the agent's state field name; empty for a stateless policy.
    fn start_state(&self, agent: &Agent) -> Result<Vec<NamedTensor>> {
        Ok(match (&self.state, agent.state_spec().first()) {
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
        })
    }
}

/// Adds one step's rewards of envs `rows` to the running episodes and, for each of
/// them whose episode ended on it, files its summary and starts the count again.
/// Returns which of `rows` ended an episode (terminated or truncated).
fn track_episodes(
    out: &StepBatch,
    rows: std::ops::Range<usize>,
    step: usize,
    ep_return: &mut [f32],
    ep_len: &mut [u32],
    episodes: &mut Vec<EpisodeSummary>,
) -> Vec<bool> {
    let mut done = vec![false; rows.len()];
    for (i, d) in rows.zip(done.iter_mut()) {
        ep_return[i] += out.rewards[i];
        ep_len[i] += 1;
        *d = out.terminated[i] || out.truncated[i];
        if *d {
            let m = out.reports[i].as_ref().map(|r| r.metrics);
            episodes.push(EpisodeSummary {
                env_index: i as u32,
                step: step as u32,
                episode_return: ep_return[i],
                length: ep_len[i],
                success: m.as_ref().map_or(0.0, |m| m.success),
                spl: m.as_ref().map_or(0.0, |m| m.spl),
                sna: m.as_ref().map_or(0.0, |m| m.sna),
                dtg: m.as_ref().map_or(0.0, |m| m.dtg),
                sws: m.as_ref().map_or(0.0, |m| m.sws),
                truncated: out.truncated[i],
            });
            ep_return[i] = 0.0;
            ep_len[i] = 0;
        }
    }
    done
}

/// Who sent a segment and what it covers.
struct SegmentHeader {
    actor_id: u64,
    segment_id: u64,
    policy_version: u64,
    steps: u32,
    num_envs: usize,
}

/// What a segment's T steps gathered, row-major `[T, N]`, before it is packed.
struct Trajectory {
    columns: Vec<Column>,
    actions: Vec<i64>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    episodes: Vec<EpisodeSummary>,
}

impl Trajectory {
    /// Room for T steps of N envs whose observations are shaped like `buffers`.
    fn new(buffers: &[Buffer], t_len: usize, n: usize) -> Trajectory {
        let steps = t_len * n;
        Trajectory {
            columns: buffers
                .iter()
                .map(|b| Column::for_buffer(b, Column::buffer_len(b) * t_len))
                .collect(),
            actions: Vec::with_capacity(steps),
            log_probs: Vec::with_capacity(steps),
            values: Vec::with_capacity(steps),
            rewards: Vec::with_capacity(steps),
            terminated: Vec::with_capacity(steps),
            truncated: Vec::with_capacity(steps),
            episodes: Vec::new(),
        }
    }

    /// One step of envs `rows`: what the env returned for them and what they chose.
    fn record(&mut self, out: &StepBatch, rows: std::ops::Range<usize>, acted: &Acted) {
        self.rewards.extend_from_slice(&out.rewards[rows.clone()]);
        self.terminated
            .extend_from_slice(&out.terminated[rows.clone()]);
        self.truncated.extend_from_slice(&out.truncated[rows]);
        self.actions.extend_from_slice(&acted.actions);
        self.log_probs.extend_from_slice(&acted.log_probs);
        self.values.extend_from_slice(&acted.values);
    }

    /// The wire segment: observations shaped `[T, N, ...]` by `spec`, and V(s_T) per
    /// env as the bootstrap.
    fn into_segment(
        self,
        spec: &ObsSpec,
        head: SegmentHeader,
        initial_state: Vec<NamedTensor>,
        bootstrap: &[f32],
    ) -> Result<Segment> {
        let (t_len, n) = (head.steps as usize, head.num_envs);
        let mut observations = Vec::with_capacity(self.columns.len());
        for (field, col) in spec.fields.iter().zip(&self.columns) {
            let mut shape = vec![t_len, n];
            shape.extend_from_slice(&field.shape);
            observations.push(NamedTensor {
                name: field.name.clone(),
                tensor: Some(col.to_tensor(&shape)?),
            });
        }
        let tn = [t_len, n];
        Ok(Segment {
            actor_id: head.actor_id,
            segment_id: head.segment_id,
            policy_version: head.policy_version,
            steps: head.steps,
            num_envs: n as u32,
            observations,
            embeddings: Vec::new(),
            actions: Some(from_i64(&tn, &self.actions)?),
            log_probs: Some(from_f32(&tn, &self.log_probs)?),
            values: Some(from_f32(&tn, &self.values)?),
            rewards: Some(from_f32(&tn, &self.rewards)?),
            terminated: Some(from_bool(&tn, &self.terminated)?),
            truncated: Some(from_bool(&tn, &self.truncated)?),
            initial_state,
            bootstrap_value: Some(from_f32(&[n], bootstrap)?),
            truncation_values: None,
            labels: None,
            created_unix_ms: unix_ms(),
            episodes: self.episodes,
            labels_only: false,
        })
    }
}

/// One step kept for a description that may come after its segment has shipped: the
/// observation the policy saw there (one env's row) and the recurrent state before
/// it (`[L, 1, H]`, None for a network without one).
pub struct KeptStep {
    pub obs: ObsBatch,
    pub state: Option<Tensor>,
}

/// The labels-only segment (`Segment.labels_only`, T = 1) of `kept` (N = its length,
/// in order): their observations and start states (the state's wire field is
/// `state_field`), zeros for what a real step returns, and no labels yet (the caller
/// fills them).
pub fn labels_only_segment(
    spec: &ObsSpec,
    kept: &[KeptStep],
    state_field: Option<&str>,
    actor_id: u64,
    segment_id: u64,
    policy_version: u64,
) -> Result<Segment> {
    let n = kept.len();
    let first = kept
        .first()
        .ok_or_else(|| RolloutError::Hook("a labels-only segment of no steps".into()))?;
    let mut traj = Trajectory::new(&first.obs.buffers, 1, n);
    for k in kept {
        for (c, b) in traj.columns.iter_mut().zip(&k.obs.buffers) {
            c.push(b);
        }
    }
    traj.actions = vec![0; n];
    traj.log_probs = vec![0.0; n];
    traj.values = vec![0.0; n];
    traj.rewards = vec![0.0; n];
    traj.terminated = vec![false; n];
    traj.truncated = vec![false; n];
    let states: Vec<Tensor> = kept
        .iter()
        .filter_map(|k| k.state.as_ref().map(|t| t.shallow_clone()))
        .collect();
    let initial_state = match state_field {
        Some(name) if states.len() == n => {
            // [L, 1, H] each -> env-major [N, L, H], as `Collector::start_state`.
            let s = Tensor::cat(&states, 1)
                .permute([1, 0, 2])
                .contiguous()
                .to_device(Device::Cpu);
            let shape: Vec<usize> = s.size().iter().map(|&d| d as usize).collect();
            let data: Vec<f32> = Vec::try_from(s.view([-1]))?;
            vec![NamedTensor {
                name: name.to_string(),
                tensor: Some(from_f32(&shape, &data)?),
            }]
        }
        _ => Vec::new(),
    };
    let head = SegmentHeader {
        actor_id,
        segment_id,
        policy_version,
        steps: 1,
        num_envs: n,
    };
    let mut seg = traj.into_segment(spec, head, initial_state, &vec![0.0; n])?;
    seg.labels_only = true;
    Ok(seg)
}

/// Milliseconds since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}
