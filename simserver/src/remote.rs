//! Envs behind one or more `descrl.v1.Simulator` servers, stepped as one
//! [`BatchEnv`]: what an actor with `env.backend = "remote"` runs.
//!
//! The envs of server k are envs `offset_k .. offset_k + N_k` of the batch. A step
//! sends each server its slice of the actions at once (the calls overlap) and
//! assembles the answers; servers that do not reset by themselves are reset here, so
//! the batch always auto-resets, as the embedded vector env does.
//!
//! A server that goes away (the call fails as unavailable, cancelled, or with a
//! broken connection, or the answer comes from another server instance than before:
//! it restarted between two calls) is a fault, not an error: the client reconnects with backoff
//! for up to `reconnect_timeout`, resets that server's envs and reports each of them
//! as truncated on this step with reward 0 and no metrics (their episodes were
//! lost), so the rollout cuts them and goes on. Each such env counts in
//! `descrl_actor_remote_env_resets_total`. A server that answers a request with an
//! error (it refused the actions) is an error: the caller stops with its message.

use std::time::{Duration, Instant};

use descrl_proto::spec::obs_spec_from_proto;
use descrl_proto::tensor::{from_i64, to_buffer, to_f32, to_i64, to_u8};
use descrl_proto::v1::simulator_client::SimulatorClient;
use descrl_proto::v1::{
    LookAheadRequest, LookAheadResponse, NamedTensor, ResetRequest, SpecRequest, SpecResponse,
    StepRequest, StepResponse,
};
use descrl_security::{AuthChannel, Security};
use descrl_sim::env::{EpisodeReport, LookAhead};
use descrl_sim::obs::{Buffer, ObsBatch, ObsSpec};
use descrl_sim::rng::mix_seed;
use descrl_sim::task::TaskKind;
use descrl_sim::vec_env::{BatchEnv, StepBatch};
use descrl_sim::{Result, SimError};

use crate::endpoint_url;

/// The most envs one server may serve.
pub const MAX_SERVER_ENVS: u32 = 4096;
/// The most bytes one step's observations of a whole remote batch may take (4 GiB).
pub const MAX_BATCH_BYTES: u64 = 4 << 30;

/// How a remote batch connects and what it expects.
#[derive(Debug, Clone)]
pub struct RemoteOptions {
    /// The task the run trains: the learner's network is built for it.
    pub task: TaskKind,
    /// The name the servers must give for it (`SpecResponse.task`): the task's own
    /// name, or an external simulator's (`env.external.name`).
    pub task_name: String,
    /// Seed of the first reset; server k gets `mix_seed(seed, k)`. None keeps each
    /// server's own stream.
    pub seed: Option<u64>,
    /// How long to keep trying a server at start.
    pub connect_timeout: Duration,
    /// How long to wait for a server that went away to come back.
    pub reconnect_timeout: Duration,
    /// Largest encoded message either side sends.
    pub max_message_bytes: usize,
    /// TLS (`https://` addresses) and the run's token.
    pub security: Security,
}

impl RemoteOptions {
    pub fn new(task: TaskKind) -> RemoteOptions {
        RemoteOptions {
            task,
            task_name: task.name().to_string(),
            seed: None,
            connect_timeout: Duration::from_secs(30),
            reconnect_timeout: Duration::from_secs(120),
            max_message_bytes: 64 << 20,
            security: Security::none(),
        }
    }
}

struct Server {
    addr: String,
    client: SimulatorClient<AuthChannel>,
    spec: SpecResponse,
    /// Its first env's index in the batch.
    offset: usize,
    num_envs: usize,
}

/// A step call on its way: the server's answer, or why the call failed.
type PendingStep = tokio::task::JoinHandle<std::result::Result<StepResponse, tonic::Status>>;

/// N envs over the `Simulator` servers of `addrs`.
pub struct RemoteEnv {
    /// One worker thread: a group's step call goes on while the actor runs inference.
    runtime: tokio::runtime::Runtime,
    servers: Vec<Server>,
    /// Server k's step call, between `start_group_step(k)` and `finish_group_step(k)`.
    pending: Vec<Option<PendingStep>>,
    num_actions: usize,
    task: TaskKind,
    obs: ObsBatch,
    batch: StepBatch,
    options: RemoteOptions,
    env_resets: u64,
}

fn remote(addr: &str, message: impl Into<String>) -> SimError {
    SimError::Remote {
        addr: addr.to_string(),
        message: message.into(),
    }
}

/// Whether a failed call means the server went away (retry) rather than refused.
fn is_fault(status: &tonic::Status) -> bool {
    use tonic::Code::*;
    matches!(
        status.code(),
        Unavailable | Unknown | Cancelled | DeadlineExceeded | Aborted
    )
}

async fn connect_once(
    addr: &str,
    options: &RemoteOptions,
) -> std::result::Result<SimulatorClient<AuthChannel>, String> {
    let channel = options
        .security
        .endpoint(&endpoint_url(addr))
        .map_err(|e| e.to_string())?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .connect()
        .await
        .map_err(|e| format!("{e} ({e:?})"))?;
    Ok(
        SimulatorClient::with_interceptor(channel, options.security.client_auth())
            .max_decoding_message_size(options.max_message_bytes)
            .max_encoding_message_size(options.max_message_bytes),
    )
}

/// Connects and asks for the spec, retrying with backoff until `within`.
async fn connect(
    addr: &str,
    options: &RemoteOptions,
    within: Duration,
) -> Result<(SimulatorClient<AuthChannel>, SpecResponse)> {
    let deadline = Instant::now() + within;
    let mut backoff = Duration::from_millis(100);
    loop {
        let attempt = async {
            let mut client = connect_once(addr, options).await?;
            let spec = client
                .get_spec(SpecRequest {})
                .await
                .map_err(|s| format!("GetSpec: {}", s.message()))?
                .into_inner();
            Ok::<_, String>((client, spec))
        };
        match attempt.await {
            Ok(ok) => return Ok(ok),
            Err(e) if Instant::now() + backoff > deadline => {
                return Err(remote(
                    addr,
                    format!("not reachable within {within:?}: {e}"),
                ))
            }
            Err(_) => {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
        }
    }
}

/// Copies the `[n, ...]` observation tensors of one server into envs
/// `offset .. offset + n` of `obs`, checking names, dtypes and shapes.
fn write_obs(
    obs: &mut ObsBatch,
    tensors: &[NamedTensor],
    offset: usize,
    n: usize,
    addr: &str,
) -> Result<()> {
    if tensors.len() != obs.spec.fields.len() {
        return Err(remote(
            addr,
            format!(
                "answered {} observation fields, the spec has {} ({})",
                tensors.len(),
                obs.spec.fields.len(),
                obs.spec
                    .fields
                    .iter()
                    .map(|f| f.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    for ((field, buf), nt) in obs
        .spec
        .fields
        .iter()
        .zip(obs.buffers.iter_mut())
        .zip(tensors)
    {
        if nt.name != field.name {
            return Err(remote(
                addr,
                format!(
                    "observation `{}` where the spec has `{}`",
                    nt.name, field.name
                ),
            ));
        }
        let t = nt
            .tensor
            .as_ref()
            .ok_or_else(|| remote(addr, format!("observation `{}` has no tensor", field.name)))?;
        let mut want: Vec<u64> = vec![n as u64];
        want.extend(field.shape.iter().map(|&d| d as u64));
        if t.shape != want {
            return Err(remote(
                addr,
                format!(
                    "observation `{}` has shape {:?}, expected {want:?}",
                    field.name, t.shape
                ),
            ));
        }
        let got =
            to_buffer(t, &field.name, field.dtype).map_err(|e| remote(addr, e.to_string()))?;
        if let Buffer::F32(v) = &got {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(remote(
                    addr,
                    format!(
                        "observation `{}` of env {} holds {}: observations must be finite",
                        field.name,
                        i / field.numel().max(1),
                        v[i]
                    ),
                ));
            }
        }
        let (from, to) = (offset * field.numel(), (offset + n) * field.numel());
        match (buf, got) {
            (Buffer::U8(dst), Buffer::U8(src)) => dst[from..to].copy_from_slice(&src),
            (Buffer::F32(dst), Buffer::F32(src)) => dst[from..to].copy_from_slice(&src),
            (Buffer::I64(dst), Buffer::I64(src)) => dst[from..to].copy_from_slice(&src),
            _ => unreachable!("to_buffer returns the spec's dtype"),
        }
    }
    Ok(())
}

/// The frames of a server's LookAhead answer, checked: rgb `[W, R, R, 3]` u8, depth
/// `[W, R, R]` f32, semantic `[W, R, R]` u8 and actions `[W]` i64, W ≤ `max_frames`.
pub fn read_look_ahead(r: &LookAheadResponse, max_frames: usize, addr: &str) -> Result<LookAhead> {
    let actions = r
        .actions
        .as_ref()
        .ok_or_else(|| remote(addr, "LookAhead answered no actions"))?;
    let actions = to_i64(actions, "actions").map_err(|e| remote(addr, e.to_string()))?;
    let w = actions.len();
    if w == 0 || w > max_frames {
        return Err(remote(
            addr,
            format!("LookAhead answered {w} frames, asked for 1..={max_frames}"),
        ));
    }
    let mut out = LookAhead {
        actions,
        ..LookAhead::default()
    };
    for name in ["rgb", "depth", "semantic"] {
        let t = r
            .frames
            .iter()
            .find(|f| f.name == name)
            .and_then(|f| f.tensor.as_ref())
            .ok_or_else(|| remote(addr, format!("LookAhead answered no `{name}` frames")))?;
        let res = t.shape.get(1).copied().unwrap_or(0) as usize;
        let mut want = vec![w as u64, res as u64, res as u64];
        if name == "rgb" {
            want.push(3);
        }
        if res == 0 || t.shape != want || (out.resolution != 0 && res != out.resolution) {
            return Err(remote(
                addr,
                format!("LookAhead's `{name}` has shape {:?}, expected [{w}, R, R{}] with one R for all frames", t.shape, if name == "rgb" { ", 3" } else { "" }),
            ));
        }
        out.resolution = res;
        let bad = |e: descrl_proto::tensor::TensorError| remote(addr, e.to_string());
        match name {
            "rgb" => out.rgb = to_u8(t, name).map_err(bad)?,
            "depth" => {
                out.depth = to_f32(t, name).map_err(bad)?;
                if let Some(v) = out.depth.iter().find(|v| !v.is_finite()) {
                    return Err(remote(
                        addr,
                        format!("LookAhead's depth holds {v}: it must be finite"),
                    ));
                }
            }
            _ => out.semantic = to_u8(t, name).map_err(bad)?,
        }
    }
    Ok(out)
}

/// The observation spec of a server's `GetSpec` answer, checked: every field known
/// and at most `MAX_FIELD_ELEMENTS` per env, 1 to [`MAX_SERVER_ENVS`] envs, one step
/// of them at most [`MAX_BATCH_BYTES`].
pub fn read_spec(spec: &SpecResponse, addr: &str) -> Result<ObsSpec> {
    let obs = obs_spec_from_proto(spec.obs_spec.as_ref().unwrap_or(&Default::default()))
        .map_err(|e| remote(addr, e.to_string()))?;
    if spec.num_envs == 0 || spec.num_envs > MAX_SERVER_ENVS {
        return Err(remote(
            addr,
            format!(
                "serves {} envs: a server may serve 1 to {MAX_SERVER_ENVS}",
                spec.num_envs
            ),
        ));
    }
    let bytes = batch_bytes(&obs, spec.num_envs as usize);
    if bytes > MAX_BATCH_BYTES as u128 {
        return Err(remote(
            addr,
            format!(
                "one step of its {} envs would take {bytes} bytes of observations: at most {MAX_BATCH_BYTES}",
                spec.num_envs
            ),
        ));
    }
    Ok(obs)
}

/// Bytes of one step's observations of `n` envs of `spec` (no overflow: u128).
pub fn batch_bytes(spec: &ObsSpec, n: usize) -> u128 {
    spec.fields
        .iter()
        .map(|f| {
            f.shape.iter().map(|&d| d as u128).product::<u128>()
                * f.dtype.size() as u128
                * n as u128
        })
        .sum()
}

/// Whether two observation specs have the same fields in the same order: names,
/// dtypes and shapes (the docs and privileged flags are for people).
pub fn same_layout(a: &ObsSpec, b: &ObsSpec) -> bool {
    a.fields.len() == b.fields.len()
        && a.fields
            .iter()
            .zip(&b.fields)
            .all(|(x, y)| x.name == y.name && x.dtype == y.dtype && x.shape == y.shape)
}

/// The per-env flags of a step answer, `[n]` u8.
fn flags(
    t: Option<&descrl_proto::v1::Tensor>,
    name: &str,
    n: usize,
    addr: &str,
) -> Result<Vec<bool>> {
    let t = t.ok_or_else(|| remote(addr, format!("Step answered no `{name}`")))?;
    if t.shape != [n as u64] {
        return Err(remote(
            addr,
            format!("`{name}` has shape {:?}, expected [{n}]", t.shape),
        ));
    }
    Ok(to_u8(t, name)
        .map_err(|e| remote(addr, e.to_string()))?
        .into_iter()
        .map(|b| b != 0)
        .collect())
}

/// Reads one server's Step answer into envs `offset .. offset + n` of `obs` and
/// `batch`, checked: every observation field as the spec has it, finite; rewards
/// `[n]` f32 and finite; the end flags `[n]`; infos for envs of this server only.
/// Returns the envs (of the server's own numbering) whose episode ended.
pub fn read_step_reply(
    obs: &mut ObsBatch,
    batch: &mut StepBatch,
    reply: &StepResponse,
    offset: usize,
    n: usize,
    addr: &str,
    task: TaskKind,
) -> Result<Vec<u32>> {
    let from = offset;
    write_obs(obs, &reply.observations, from, n, addr)?;
    let rewards = reply
        .rewards
        .as_ref()
        .ok_or_else(|| remote(addr, "Step answered no `rewards`"))?;
    if rewards.shape != [n as u64] {
        return Err(remote(
            addr,
            format!("`rewards` has shape {:?}, expected [{n}]", rewards.shape),
        ));
    }
    let rewards = to_f32(rewards, "rewards").map_err(|e| remote(addr, e.to_string()))?;
    if let Some(i) = rewards.iter().position(|r| !r.is_finite()) {
        return Err(remote(
            addr,
            format!(
                "the reward of env {i} is {}: rewards must be finite",
                rewards[i]
            ),
        ));
    }
    let terminated = flags(reply.terminated.as_ref(), "terminated", n, addr)?;
    let truncated = flags(reply.truncated.as_ref(), "truncated", n, addr)?;
    let mut ended = Vec::new();
    for i in 0..n {
        batch.rewards[from + i] = rewards[i];
        batch.terminated[from + i] = terminated[i];
        batch.truncated[from + i] = truncated[i];
        batch.reports[from + i] = None;
        if terminated[i] || truncated[i] {
            ended.push(i as u32);
        }
    }
    for info in &reply.infos {
        let i = info.env as usize;
        if i >= n {
            return Err(remote(addr, format!("an info for env {i} of {n}")));
        }
        batch.reports[from + i] = Some(EpisodeReport::metrics_only(
            task,
            0,
            crate::metrics_from_map(&info.metrics),
        ));
    }
    Ok(ended)
}

impl RemoteEnv {
    /// Connects to every server of `addrs` (in order: their envs are numbered so),
    /// checks that they agree on the spec and run `options.task`, and resets them.
    pub fn connect(addrs: &[String], options: RemoteOptions) -> Result<RemoteEnv> {
        if addrs.is_empty() {
            return Err(SimError::config(
                "env.remote",
                "[]",
                "name at least one Simulator server (host:port)",
            ));
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("descrl-remote-env")
            .enable_all()
            .build()
            .map_err(|e| remote(&addrs[0], format!("starting the client runtime: {e}")))?;
        let mut servers = Vec::with_capacity(addrs.len());
        // The first server's observation layout and action count: the others must match.
        let mut layout: Option<(ObsSpec, u32)> = None;
        let mut offset = 0;
        for addr in addrs {
            let (client, spec) =
                runtime.block_on(connect(addr, &options, options.connect_timeout))?;
            if spec.task != options.task_name {
                return Err(remote(
                    addr,
                    format!(
                        "serves task `{}`, the run trains `{}`: serve the run's task",
                        spec.task, options.task_name
                    ),
                ));
            }
            let obs = read_spec(&spec, addr)?;
            match &layout {
                None => layout = Some((obs, spec.num_actions)),
                Some((first, actions)) => {
                    if !same_layout(first, &obs) || *actions != spec.num_actions {
                        return Err(remote(
                            addr,
                            format!(
                                "its observation spec or action count differs from {}'s",
                                addrs[0]
                            ),
                        ));
                    }
                }
            }
            let num_envs = spec.num_envs as usize;
            servers.push(Server {
                addr: addr.clone(),
                client,
                spec,
                offset,
                num_envs,
            });
            offset += num_envs;
        }
        let (spec, num_actions) = layout.expect("at least one server");
        // Checked before the batch's buffers are allocated: the servers' specs decide them.
        let bytes = batch_bytes(&spec, offset);
        if bytes > MAX_BATCH_BYTES as u128 {
            return Err(remote(
                &addrs[0],
                format!(
                    "one step of the servers' {offset} envs would take {bytes} bytes of observations: at most {MAX_BATCH_BYTES}"
                ),
            ));
        }
        let mut env = RemoteEnv {
            runtime,
            pending: (0..servers.len()).map(|_| None).collect(),
            num_actions: num_actions as usize,
            task: options.task,
            obs: ObsBatch::new(spec, offset),
            batch: StepBatch::new(offset),
            servers,
            options,
            env_resets: 0,
        };
        for k in 0..env.servers.len() {
            let seed = env.options.seed.map(|s| mix_seed(s, k as u64));
            env.reset_server(k, Vec::new(), seed)?;
        }
        Ok(env)
    }

    /// Envs reset because their server went away, so far.
    pub fn env_resets(&self) -> u64 {
        self.env_resets
    }

    /// Resets envs `indices` (of server k's own numbering; empty = all) and copies
    /// the server's observations in.
    fn reset_server(&mut self, k: usize, indices: Vec<u32>, seed: Option<u64>) -> Result<()> {
        let s = &mut self.servers[k];
        let reply = self
            .runtime
            .block_on(s.client.reset(ResetRequest {
                env_indices: indices,
                seed,
            }))
            .map_err(|st| remote(&s.addr, format!("Reset: {}", st.message())))?
            .into_inner();
        write_obs(
            &mut self.obs,
            &reply.observations,
            s.offset,
            s.num_envs,
            &s.addr,
        )
    }

    /// Server k went away: wait for it, reset all its envs and mark them truncated.
    fn recover(&mut self, k: usize, why: &tonic::Status) -> Result<()> {
        let addr = self.servers[k].addr.clone();
        tracing::warn!(server = %addr, reason = %why.message(), "simulator server went away; reconnecting");
        metrics::counter!("descrl_actor_remote_server_faults_total").increment(1);
        let within = self.options.reconnect_timeout;
        let (client, spec) = self
            .runtime
            .block_on(connect(&addr, &self.options, within))?;
        let old = &self.servers[k].spec;
        if (SpecResponse {
            instance: old.instance,
            ..spec.clone()
        }) != *old
        {
            return Err(remote(
                &addr,
                "came back with another spec, env count or task",
            ));
        }
        self.servers[k].client = client;
        self.servers[k].spec = spec;
        self.reset_server(k, Vec::new(), None)?;
        let (from, n) = (self.servers[k].offset, self.servers[k].num_envs);
        for i in from..from + n {
            self.batch.rewards[i] = 0.0;
            self.batch.terminated[i] = false;
            self.batch.truncated[i] = true;
            self.batch.reports[i] = None;
        }
        self.env_resets += n as u64;
        metrics::counter!("descrl_actor_remote_env_resets_total").increment(n as u64);
        tracing::info!(server = %addr, envs = n, "simulator server back; its envs were reset");
        Ok(())
    }

    /// Server `g` as a step group (the envs step as one group when there is one server).
    fn group_server(&self, g: usize) -> Result<&Server> {
        if self.servers.len() < 2 || g >= self.servers.len() {
            return Err(SimError::config(
                "step group",
                g,
                &format!(
                    "these remote envs have {} step groups (one per server, when there are two or more)",
                    self.step_groups().len()
                ),
            ));
        }
        Ok(&self.servers[g])
    }

    /// Sends server k's step call with its envs' `actions`, without waiting.
    fn send_step(&mut self, k: usize, actions: &[i64]) -> Result<()> {
        let s = &self.servers[k];
        if self.pending[k].is_some() {
            return Err(remote(
                &s.addr,
                "a step was started before the last one was taken",
            ));
        }
        let tensor =
            from_i64(&[s.num_envs], actions).map_err(|e| remote(&s.addr, e.to_string()))?;
        let mut client = s.client.clone();
        self.pending[k] = Some(self.runtime.spawn(async move {
            client
                .step(StepRequest {
                    actions: Some(tensor),
                })
                .await
                .map(|r| r.into_inner())
        }));
        Ok(())
    }

    /// Waits for server k's step call and files its answer (or recovers the server).
    fn take_step(&mut self, k: usize) -> Result<()> {
        let call = self.pending[k]
            .take()
            .ok_or_else(|| remote(&self.servers[k].addr, "no step was started"))?;
        let reply = self
            .runtime
            .block_on(call)
            .map_err(|e| remote(&self.servers[k].addr, format!("the step call failed: {e}")))?;
        match reply {
            // An answer from another instance than before: the server restarted
            // since the last call (the channel reconnected by itself) and the
            // episodes its envs were in are gone.
            Ok(r) if r.instance != 0 && r.instance != self.servers[k].spec.instance => {
                let why = tonic::Status::aborted("it restarted since the last call");
                self.recover(k, &why)
            }
            Ok(r) => {
                let ended = self.absorb(k, r)?;
                if !ended.is_empty() {
                    self.reset_server(k, ended, None)?;
                }
                Ok(())
            }
            Err(status) if is_fault(&status) => self.recover(k, &status),
            Err(status) => Err(remote(
                &self.servers[k].addr,
                format!(
                    "refused the step ({:?}): {}",
                    status.code(),
                    status.message()
                ),
            )),
        }
    }

    /// Files server k's step answer into the batch; returns the envs it did not
    /// reset itself (server-local indices) when it does not auto-reset.
    fn absorb(&mut self, k: usize, reply: StepResponse) -> Result<Vec<u32>> {
        let s = &self.servers[k];
        let ended = read_step_reply(
            &mut self.obs,
            &mut self.batch,
            &reply,
            s.offset,
            s.num_envs,
            &s.addr,
            self.task,
        )?;
        Ok(if s.spec.auto_reset { Vec::new() } else { ended })
    }
}

impl BatchEnv for RemoteEnv {
    fn num_envs(&self) -> usize {
        self.obs.num_envs
    }
    fn num_actions(&self) -> usize {
        self.num_actions
    }
    fn spec(&self) -> &ObsSpec {
        &self.obs.spec
    }
    fn obs(&self) -> &ObsBatch {
        &self.obs
    }

    fn offers_look_ahead(&self) -> bool {
        self.servers.iter().all(|s| s.spec.look_ahead)
    }

    /// Asks the server of env `index` for the look-ahead (a server that went away
    /// fails this call only: the next step recovers it).
    fn look_ahead(&self, index: usize, k: usize, after_now: bool) -> Result<LookAhead> {
        let s = self
            .servers
            .iter()
            .find(|s| (s.offset..s.offset + s.num_envs).contains(&index))
            .ok_or_else(|| {
                SimError::config(
                    "env",
                    index,
                    &format!("the batch has envs 0..{}", self.obs.num_envs),
                )
            })?;
        let mut client = s.client.clone();
        let req = LookAheadRequest {
            env: (index - s.offset) as u32,
            k: k as u32,
            after_now,
        };
        let reply = self
            .runtime
            .block_on(async move { client.look_ahead(req).await })
            .map_err(|st| {
                remote(
                    &s.addr,
                    format!("LookAhead failed ({:?}): {}", st.code(), st.message()),
                )
            })?
            .into_inner();
        read_look_ahead(&reply, k + 1, &s.addr)
    }

    fn step(&mut self, actions: &[i64]) -> Result<&StepBatch> {
        if actions.len() != self.obs.num_envs {
            return Err(SimError::BatchSize {
                got: actions.len(),
                expected: self.obs.num_envs,
            });
        }
        // Every server's call at once.
        for k in 0..self.servers.len() {
            let s = &self.servers[k];
            let slice = &actions[s.offset..s.offset + s.num_envs];
            self.send_step(k, slice)?;
        }
        // Every call is taken, so none is left pending after an error.
        let mut first_error = None;
        for k in 0..self.servers.len() {
            if let Err(e) = self.take_step(k) {
                first_error.get_or_insert(e);
            }
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(&self.batch),
        }
    }

    /// One group per server when there are several (they step apart); else one.
    #[allow(clippy::single_range_in_vec_init)] // one group of every env
    fn step_groups(&self) -> Vec<std::ops::Range<usize>> {
        if self.servers.len() < 2 {
            return vec![0..self.obs.num_envs];
        }
        self.servers
            .iter()
            .map(|s| s.offset..s.offset + s.num_envs)
            .collect()
    }

    fn start_group_step(&mut self, g: usize, actions: &[i64]) -> Result<()> {
        let s = self.group_server(g)?;
        if actions.len() != s.num_envs {
            return Err(SimError::BatchSize {
                got: actions.len(),
                expected: s.num_envs,
            });
        }
        self.send_step(g, actions)
    }

    fn finish_group_step(&mut self, g: usize) -> Result<&StepBatch> {
        self.group_server(g)?;
        self.take_step(g)?;
        Ok(&self.batch)
    }
}
