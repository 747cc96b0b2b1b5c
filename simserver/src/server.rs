//! `descrl.v1.Simulator` over the embedded [`VecEnv`]: what `descrl-sim serve` runs.
//!
//! One server holds one vector env of N envs. Calls are answered one at a time (the
//! env is stepped under a lock, on a blocking thread, with the env's own worker
//! threads), so two clients of one server see one stream of steps; give each actor
//! its own server. Every request is checked before anything changes: a bad action,
//! a batch of the wrong size or dtype, an env index out of range or a step after an
//! episode ended (auto-reset off) is answered `INVALID_ARGUMENT` /
//! `FAILED_PRECONDITION` with the field named and what is allowed, counted in
//! `descrl_sim_refused_total{reason}`, and the envs are as they were.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use descrl_proto::spec::obs_spec_to_proto;
use descrl_proto::tensor::{from_bool, from_f32, from_i64, from_u8, obs_batch_to_tensors, to_i64};
use descrl_proto::v1::simulator_server::{Simulator, SimulatorServer};
use descrl_proto::v1::{
    EnvInfo, LookAheadRequest, LookAheadResponse, NamedTensor, ResetRequest, ResetResponse,
    SpecRequest, SpecResponse, StepRequest, StepResponse,
};
use descrl_sim::env::LookAhead;
use descrl_sim::vec_env::{BatchEnv, VecEnv};
use descrl_sim::SimError;
use tonic::{Request, Response, Status};

/// What the server accepts and how long it waits.
#[derive(Debug, Clone, Copy)]
pub struct ServeLimits {
    /// Largest encoded request or response.
    pub max_message_bytes: usize,
    /// Requests in flight per connection (the rest wait for a stream).
    pub max_concurrent_streams: u32,
    /// A request that takes longer is answered `CANCELLED`.
    pub request_timeout: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        ServeLimits {
            max_message_bytes: 64 << 20,
            max_concurrent_streams: 16,
            request_timeout: Duration::from_secs(60),
        }
    }
}

/// The service over one vector env.
#[derive(Clone)]
pub struct SimService {
    env: Arc<Mutex<VecEnv>>,
    spec: SpecResponse,
    limits: ServeLimits,
}

impl SimService {
    pub fn new(env: VecEnv, limits: ServeLimits) -> SimService {
        let spec = SpecResponse {
            obs_spec: Some(obs_spec_to_proto(env.spec())),
            num_actions: env.num_actions() as u32,
            num_envs: env.num_envs() as u32,
            task: env.config().task.name().to_string(),
            auto_reset: env.config().auto_reset,
            // Non-zero: 0 means "not told".
            instance: rand::random::<u64>() | 1,
            look_ahead: env.offers_look_ahead(),
        };
        SimService {
            env: Arc::new(Mutex::new(env)),
            spec,
            limits,
        }
    }

    /// What `GetSpec` answers.
    pub fn spec(&self) -> &SpecResponse {
        &self.spec
    }

    /// Runs `f` on the env under its lock, on a blocking thread.
    async fn with_env<T: Send + 'static>(
        &self,
        f: impl FnOnce(&mut VecEnv) -> Result<T, Status> + Send + 'static,
    ) -> Result<T, Status> {
        let env = self.env.clone();
        tokio::task::spawn_blocking(move || {
            // A panic while stepping is a bug; the next call still gets an answer.
            let mut env = env.lock().unwrap_or_else(|p| p.into_inner());
            f(&mut env)
        })
        .await
        .map_err(|e| Status::internal(format!("the simulator's step failed: {e}")))?
    }
}

/// Counts a refusal and makes its status.
fn refuse(reason: &'static str, code: tonic::Code, message: String) -> Status {
    metrics::counter!("descrl_sim_refused_total", "reason" => reason).increment(1);
    tracing::debug!(reason, %message, "request refused");
    Status::new(code, message)
}

/// The status of a simulator error a request caused.
fn sim_status(e: SimError) -> Status {
    match e {
        SimError::ActionOutOfRange { .. } => refuse(
            "action_out_of_range",
            tonic::Code::InvalidArgument,
            e.to_string(),
        ),
        SimError::BatchSize { .. } => {
            refuse("batch_size", tonic::Code::InvalidArgument, e.to_string())
        }
        SimError::EpisodeEnded { .. } => refuse(
            "episode_ended",
            tonic::Code::FailedPrecondition,
            e.to_string(),
        ),
        SimError::InvalidConfig { ref field, .. } if field == "env index" => refuse(
            "env_index",
            tonic::Code::InvalidArgument,
            format!("env_indices: {e}"),
        ),
        e => Status::internal(e.to_string()),
    }
}

fn tensor_status(e: impl std::fmt::Display) -> Status {
    Status::internal(format!("encoding the answer: {e}"))
}

/// The actions of a `StepRequest`: i64 `[N]`.
fn actions_of(req: &StepRequest, n: usize) -> Result<Vec<i64>, Status> {
    let bad = |m: String| refuse("bad_actions", tonic::Code::InvalidArgument, m);
    let t = req.actions.as_ref().ok_or_else(|| {
        bad(format!(
            "StepRequest.actions is missing: send an i64 tensor of shape [{n}]"
        ))
    })?;
    if t.shape != [n as u64] {
        return Err(bad(format!(
            "StepRequest.actions has shape {:?}: send shape [{n}], one action per env",
            t.shape
        )));
    }
    to_i64(t, "actions").map_err(|e| bad(e.to_string()))
}

#[tonic::async_trait]
impl Simulator for SimService {
    async fn get_spec(&self, _req: Request<SpecRequest>) -> Result<Response<SpecResponse>, Status> {
        metrics::counter!("descrl_sim_requests_total", "method" => "get_spec").increment(1);
        Ok(Response::new(self.spec.clone()))
    }

    async fn reset(&self, req: Request<ResetRequest>) -> Result<Response<ResetResponse>, Status> {
        metrics::counter!("descrl_sim_requests_total", "method" => "reset").increment(1);
        let req = req.into_inner();
        let n = self.spec.num_envs as usize;
        if let Some(&bad) = req.env_indices.iter().find(|&&i| i as usize >= n) {
            return Err(refuse(
                "env_index",
                tonic::Code::InvalidArgument,
                format!("env_indices: env {bad} does not exist: this server has envs 0..{n}"),
            ));
        }
        if req.env_indices.len() > n {
            return Err(refuse(
                "env_index",
                tonic::Code::InvalidArgument,
                format!(
                    "env_indices: {} indices for {n} envs: name each env at most once",
                    req.env_indices.len()
                ),
            ));
        }
        let indices: Vec<usize> = req.env_indices.iter().map(|&i| i as usize).collect();
        let observations = self
            .with_env(move |env| {
                env.reset_envs(&indices, req.seed).map_err(sim_status)?;
                obs_batch_to_tensors(env.obs()).map_err(tensor_status)
            })
            .await?;
        Ok(Response::new(ResetResponse {
            observations,
            instance: self.spec.instance,
        }))
    }

    async fn step(&self, req: Request<StepRequest>) -> Result<Response<StepResponse>, Status> {
        metrics::counter!("descrl_sim_requests_total", "method" => "step").increment(1);
        let n = self.spec.num_envs as usize;
        let instance = self.spec.instance;
        let actions = actions_of(req.get_ref(), n)?;
        let reply = self
            .with_env(move |env| {
                let out = env.step(&actions).map_err(sim_status)?;
                let infos = out
                    .reports
                    .iter()
                    .enumerate()
                    .filter_map(|(i, r)| {
                        r.as_ref().map(|r| EnvInfo {
                            env: i as u32,
                            metrics: crate::metrics_to_map(&r.metrics),
                        })
                    })
                    .collect();
                let rewards = from_f32(&[n], &out.rewards).map_err(tensor_status)?;
                let terminated = from_bool(&[n], &out.terminated).map_err(tensor_status)?;
                let truncated = from_bool(&[n], &out.truncated).map_err(tensor_status)?;
                Ok(StepResponse {
                    observations: obs_batch_to_tensors(env.obs()).map_err(tensor_status)?,
                    rewards: Some(rewards),
                    terminated: Some(terminated),
                    truncated: Some(truncated),
                    infos,
                    instance,
                })
            })
            .await?;
        Ok(Response::new(reply))
    }

    async fn look_ahead(
        &self,
        req: Request<LookAheadRequest>,
    ) -> Result<Response<LookAheadResponse>, Status> {
        metrics::counter!("descrl_sim_requests_total", "method" => "look_ahead").increment(1);
        let req = req.into_inner();
        let n = self.spec.num_envs;
        if !self.spec.look_ahead {
            return Err(refuse(
                "no_look_ahead",
                tonic::Code::FailedPrecondition,
                format!(
                    "LookAhead: this server's task `{}` has no oracle path to look along (navigation tasks with camera sensors only)",
                    self.spec.task
                ),
            ));
        }
        if req.env >= n {
            return Err(refuse(
                "env_index",
                tonic::Code::InvalidArgument,
                format!(
                    "LookAheadRequest.env: env {} does not exist: this server has envs 0..{n}",
                    req.env
                ),
            ));
        }
        if !(1..=MAX_LOOK_AHEAD).contains(&req.k) {
            return Err(refuse(
                "look_ahead_k",
                tonic::Code::InvalidArgument,
                format!(
                    "LookAheadRequest.k = {}: allowed are 1..={MAX_LOOK_AHEAD} frames after the current one",
                    req.k
                ),
            ));
        }
        let instance = self.spec.instance;
        let reply = self
            .with_env(move |env| {
                let l = env
                    .look_ahead(req.env as usize, req.k as usize, req.after_now)
                    .map_err(sim_status)?;
                look_ahead_response(&l, instance)
            })
            .await?;
        Ok(Response::new(reply))
    }
}

/// The most frames after the current one a LookAhead may ask for.
pub const MAX_LOOK_AHEAD: u32 = 64;

/// A look-ahead's frames as the service sends them.
fn look_ahead_response(l: &LookAhead, instance: u64) -> Result<LookAheadResponse, Status> {
    let (w, r) = (l.frames(), l.resolution);
    let frame = |name: &str, t| NamedTensor {
        name: name.to_string(),
        tensor: Some(t),
    };
    Ok(LookAheadResponse {
        frames: vec![
            frame(
                "rgb",
                from_u8(&[w, r, r, 3], &l.rgb).map_err(tensor_status)?,
            ),
            frame(
                "depth",
                from_f32(&[w, r, r], &l.depth).map_err(tensor_status)?,
            ),
            frame(
                "semantic",
                from_u8(&[w, r, r], &l.semantic).map_err(tensor_status)?,
            ),
        ],
        actions: Some(from_i64(&[w], &l.actions).map_err(tensor_status)?),
        instance,
    })
}

/// Serves `service` on `listener` until `shutdown` resolves, with TLS and the token
/// check as `security` says.
pub async fn serve(
    service: SimService,
    listener: tokio::net::TcpListener,
    security: &descrl_security::Security,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let limits = service.limits;
    let svc = SimulatorServer::new(service)
        .max_decoding_message_size(limits.max_message_bytes)
        .max_encoding_message_size(limits.max_message_bytes);
    let svc = tonic::service::interceptor::InterceptedService::new(
        svc,
        security.server_auth("simulator"),
    );
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    security
        .server_builder()?
        .max_concurrent_streams(limits.max_concurrent_streams)
        .timeout(limits.request_timeout)
        .http2_keepalive_interval(Some(Duration::from_secs(20)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .add_service(svc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}

/// Binds `addr` (port 0 for any), serves plaintext in a task on the current
/// runtime (tests), and returns the bound address and a sender that stops the
/// server when sent to or dropped.
pub async fn spawn(
    service: SimService,
    addr: SocketAddr,
) -> std::io::Result<(SocketAddr, tokio::sync::oneshot::Sender<()>)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        let shutdown = async {
            let _ = stop_rx.await;
        };
        if let Err(e) = serve(
            service,
            listener,
            &descrl_security::Security::none(),
            shutdown,
        )
        .await
        {
            tracing::error!(error = %e, "simulator gRPC server stopped");
        }
    });
    Ok((bound, stop_tx))
}

/// The `[env]` table of a run config: what `descrl-sim serve --config` serves, so a
/// server and the learner that expects its observations read one file.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvTable {
    pub task: descrl_sim::task::TaskKind,
    pub house: String,
    pub num_scenes: usize,
    pub obs: descrl_sim::env::ObsConfig,
    pub task_config: descrl_sim::task::TaskConfig,
    pub cartpole: descrl_sim::cartpole::CartPoleConfig,
    /// The actors' side of the table (where they find servers): not the server's.
    #[serde(rename = "backend")]
    _backend: Option<toml::Value>,
    #[serde(rename = "remote")]
    _remote: Option<toml::Value>,
}

impl Default for EnvTable {
    fn default() -> Self {
        EnvTable {
            task: descrl_sim::task::TaskKind::CartPole,
            house: "tiny".into(),
            num_scenes: 50,
            obs: Default::default(),
            task_config: Default::default(),
            cartpole: Default::default(),
            _backend: None,
            _remote: None,
        }
    }
}

impl EnvTable {
    /// The `[env]` table of the run config text `toml` (defaults where it is absent).
    pub fn from_run_config(text: &str) -> Result<EnvTable, String> {
        let table: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        match table.get("env") {
            None => Ok(EnvTable::default()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| format!("[env]: {}", e.message())),
        }
    }

    /// The vector env it describes, with `num_envs` envs of `split` from `seed`.
    pub fn vec_env(
        &self,
        num_envs: usize,
        threads: usize,
        seed: u64,
        split: descrl_sim::split::Split,
        auto_reset: bool,
    ) -> descrl_sim::Result<VecEnv> {
        let house = descrl_sim::house::HouseConfig::preset(&self.house)?;
        VecEnv::new(
            descrl_sim::vec_env::VecEnvConfig {
                task: self.task,
                num_envs,
                threads,
                seed,
                split,
                num_scenes: self.num_scenes,
                auto_reset,
                sounds: None,
                obs: self.obs.clone(),
            },
            house,
            self.task_config.clone(),
            self.cartpole,
        )
    }
}
