//! `descrl-actor`: the rollout actor service (docs/ARCHITECTURE.md §1).
//!
//! It registers with the learner (which hands it the run config), steps
//! `actor.num_envs` embedded simulators with batched CPU inference on the newest
//! weights it has, cuts segments of T steps and ships them over shared memory
//! (iceoryx2, same host) or gRPC. When the learner goes away it reconnects with
//! exponential backoff and jitter, keeps its envs, and takes the learner's weights
//! again; SIGINT/SIGTERM stop it between segments.

mod labels;
mod teacher_link;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Parser, ValueEnum};
use descrl_proto::v1::learner_client::LearnerClient;
use descrl_proto::v1::{AckCode, DataPlane, RegisterRequest, RegisterResponse};
use descrl_proto::PROTOCOL_VERSION;
use descrl_rl::config::Variant;
use descrl_rl::rollout::{Collector, StepHook};
use descrl_rl::{Agent, RunConfig};
use descrl_sim::vec_env::VecEnv;
use descrl_transport::grpc::{GrpcLimits, GrpcSegmentSender, GrpcWeightSubscriber};
use descrl_transport::shm::{ShmConfig, ShmSegmentSender, ShmWeightSubscriber};
use descrl_transport::{SegmentSender, TransportError, WeightSubscriber};
use labels::Labeler;
use rand::Rng;
use teacher_link::TeacherLink;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Transport {
    /// iceoryx2 shared memory (the learner must be on this host).
    Shm,
    /// gRPC (any host).
    Grpc,
}

/// The DescRL rollout actor.
#[derive(Parser)]
#[command(name = "descrl-actor", version, about, long_about = None)]
struct Cli {
    /// The learner's gRPC address (Register always goes over gRPC).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    learner: String,
    /// How segments and weights move.
    #[arg(long, value_enum, default_value_t = Transport::Shm)]
    transport: Transport,
    /// Name in logs and metrics.
    #[arg(long, default_value = "actor")]
    name: String,
    /// Index of this actor: its envs are seeded from (run.seed, index).
    #[arg(long, default_value_t = 0)]
    index: u64,
    /// Serve Prometheus metrics here (e.g. 127.0.0.1:9101); off when absent.
    #[arg(long)]
    metrics_addr: Option<std::net::SocketAddr>,
    /// Give up after the learner has been unreachable this long (seconds).
    #[arg(long, default_value_t = 120.0)]
    give_up_after_s: f64,
    /// The teacher: a gRPC address (http://host:port) or, for a teacher on this host
    /// serving `--shm-prefix P`, shm://P (runs with a description variant; overrides
    /// the config's `descrl.teacher`).
    #[arg(long)]
    teacher: Option<String>,
    /// Protocol version to announce (for testing the learner's refusal only).
    #[arg(long, default_value_t = PROTOCOL_VERSION, hide = true)]
    protocol_version: u32,
}

fn main() {
    descrl_transport::init_tracing();
    // Freed activations stay in the process for the next step (see the function).
    descrl_model::device::keep_freed_tensor_memory();
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("descrl-actor {}: error: {e:#}", cli.name);
        std::process::exit(1);
    }
}

/// What a connection gives: the learner's answer, a sender and a weight subscriber.
struct Link {
    reg: RegisterResponse,
    /// When the learner started (Unix seconds, from Health at connect): a learner
    /// that answers later with a later start is another one (a restart).
    learner_started: u64,
    /// When this session registered: a learner up for less time is a new one.
    registered: Instant,
    sender: Box<dyn SegmentSender>,
    weights: Box<dyn WeightSubscriber>,
}

fn register(
    runtime: &tokio::runtime::Runtime,
    cli: &Cli,
    num_envs: u32,
) -> anyhow::Result<RegisterResponse> {
    let req = RegisterRequest {
        protocol_version: cli.protocol_version,
        actor_name: cli.name.clone(),
        host: std::env::var("HOSTNAME").unwrap_or_default(),
        num_envs,
        data_plane: match cli.transport {
            Transport::Shm => DataPlane::Shm,
            Transport::Grpc => DataPlane::Grpc,
        } as i32,
        pid: std::process::id(),
        build: env!("CARGO_PKG_VERSION").to_string(),
    };
    let endpoint = cli.learner.clone();
    runtime.block_on(async move {
        let mut client = LearnerClient::connect(endpoint.clone())
            .await
            .map_err(|e| anyhow::anyhow!("cannot connect to the learner at {endpoint}: {e}"))?;
        match client.register(req).await {
            Ok(r) => Ok(r.into_inner()),
            Err(status) if status.code() == tonic::Code::FailedPrecondition => {
                Err(anyhow::Error::new(Fatal(status.message().to_string())))
            }
            Err(status) => bail!("Register failed: {status}"),
        }
    })
}

/// An error that reconnecting cannot fix (protocol mismatch, bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Fatal(String);

fn connect(
    runtime: &tokio::runtime::Runtime,
    cli: &Cli,
    num_envs: u32,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Link> {
    let reg = register(runtime, cli, num_envs)?;
    let learner_started = unix_s().saturating_sub(health_uptime(runtime, &cli.learner)?);
    let (sender, weights): (Box<dyn SegmentSender>, Box<dyn WeightSubscriber>) = match cli.transport
    {
        Transport::Grpc => (
            Box::new(GrpcSegmentSender::connect(
                runtime.handle(),
                &cli.learner,
                GrpcLimits::default(),
                2,
            )?),
            Box::new(GrpcWeightSubscriber::connect(
                runtime.handle(),
                &cli.learner,
                GrpcLimits::default(),
                reg.actor_id,
                0,
            )?),
        ),
        Transport::Shm => {
            if reg.shm_prefix.is_empty() {
                return Err(anyhow::Error::new(Fatal(
                    "the learner serves no shared memory (started with --no-shm); use --transport grpc".into(),
                )));
            }
            let mut cfg = ShmConfig::new(reg.shm_prefix.clone());
            cfg.timeout = Duration::from_secs(30);
            cfg.stop = Some(stop.clone());
            (
                Box::new(ShmSegmentSender::new(cfg.clone(), reg.actor_id)?),
                Box::new(ShmWeightSubscriber::new(cfg, reg.actor_id, 0)?),
            )
        }
    };
    Ok(Link {
        reg,
        learner_started,
        registered: Instant::now(),
        sender,
        weights,
    })
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .thread_name("actor-io")
        .build()?;
    let _guard = runtime.enter();
    if let Some(addr) = cli.metrics_addr {
        metrics_exporter_prometheus::PrometheusBuilder::new()
            .with_http_listener(addr)
            .add_global_label("service", "actor")
            .add_global_label("actor", cli.name.clone())
            .install()
            .with_context(|| format!("cannot serve metrics on {addr}"))?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    // The first Register gives the run config; envs and network are built once and
    // kept across reconnects.
    let Some(mut link) = with_backoff(cli, &stop, || connect(&runtime, cli, 0, &stop))? else {
        return Ok(());
    };
    let config = RunConfig::from_toml(&link.reg.run_config)
        .map_err(|e| anyhow::Error::new(Fatal(format!("the learner's run config: {e}"))))?;
    tch::set_num_threads(config.actor.torch_threads);
    let mut env_config = config.vec_env_config(cli.index);
    env_config.num_envs = link.reg.num_envs as usize;
    let env = VecEnv::new(
        env_config,
        config.house()?,
        config.env.task_config.clone(),
        config.env.cartpole,
    )?;
    let spec = descrl_rl::obs_spec(&config);
    let mut agent = Agent::new(
        &config,
        &spec,
        descrl_rl::num_actions(&config),
        tch::Device::Cpu,
    )?;
    let seed = descrl_sim::rng::mix_seed(config.run.seed, 5000 + cli.index);
    let mut labeler = match config.descrl.variant {
        Variant::None => None,
        _ => {
            let (vocab, max_len) = agent.ad_dims().ok_or_else(|| {
                anyhow::Error::new(Fatal(
                    "descrl.variant needs the ADPredictor (model.preset_overrides.ad_predictor.enabled)".into(),
                ))
            })?;
            let endpoint = cli
                .teacher
                .clone()
                .unwrap_or_else(|| config.descrl.teacher.clone());
            tracing::info!(teacher = %endpoint, variant = config.descrl.variant.name(), "labelling windows");
            let link = TeacherLink::start(
                runtime.handle(),
                endpoint,
                config.descrl.max_in_flight,
                link.reg.actor_id,
            )
            .map_err(|e| anyhow::Error::new(Fatal(format!("{e:#}"))))?;
            Some(Labeler::new(
                &config.descrl,
                env.spec(),
                config.actor.segment_steps,
                env.num_envs(),
                max_len as usize,
                vocab,
                link,
            )?)
        }
    };
    let mut collector = Collector::new(env, config.actor.segment_steps, seed, &agent);
    tracing::info!(
        actor_id = link.reg.actor_id,
        num_envs = link.reg.num_envs,
        task = config.env.task.name(),
        "registered"
    );
    let mut version: Option<u64> = None;
    let mut refused = 0u64;
    let started = Instant::now();
    loop {
        let per_version = config.actor.max_segments_per_version;
        let probe = || health_uptime(&runtime, &cli.learner);
        match session(
            &mut link,
            &mut agent,
            &mut collector,
            &mut version,
            &mut refused,
            labeler.as_mut(),
            &Control {
                stop: &stop,
                max_per_version: per_version,
                probe: &probe,
            },
        ) {
            Ok(()) => break,
            Err(e) => {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                tracing::warn!(error = %format!("{e:#}"), "lost the learner; reconnecting");
                // The learner may have restarted from an older checkpoint: take its
                // weights again rather than keep ours.
                version = None;
                let num_envs = collector.num_envs() as u32;
                match with_backoff(cli, &stop, || connect(&runtime, cli, num_envs, &stop))? {
                    Some(l) => link = l,
                    None => break,
                }
                tracing::info!(actor_id = link.reg.actor_id, "re-registered");
            }
        }
    }
    eprintln!(
        "descrl-actor {}: stopped after {} env steps in {:.1} s ({} segments refused)",
        cli.name,
        collector.env_steps,
        started.elapsed().as_secs_f64(),
        refused
    );
    if let Some(l) = &labeler {
        let s = &l.stats;
        let (p50, p99) = s.wait_percentiles_ms();
        eprintln!(
            "descrl-actor {}: labels requested {} labelled {} failed {} unavailable {} busy {} timed_out {} late {}; segment wait for labels p50 {p50:.1} ms p99 {p99:.1} ms over {} segments",
            cli.name, s.requested, s.labelled, s.failed, s.unavailable, s.busy, s.timed_out, s.late, s.waits.len()
        );
    }
    Ok(())
}

/// How a session is steered from outside.
struct Control<'a> {
    stop: &'a AtomicBool,
    /// `actor.max_segments_per_version`.
    max_per_version: u32,
    /// The learner's uptime from Health.
    probe: &'a dyn Fn() -> anyhow::Result<u64>,
}

/// Steps and ships until `stop` (Ok) or a transport error (Err: reconnect).
fn session(
    link: &mut Link,
    agent: &mut Agent,
    collector: &mut Collector,
    version: &mut Option<u64>,
    refused: &mut u64,
    mut labeler: Option<&mut Labeler>,
    control: &Control,
) -> anyhow::Result<()> {
    let Control {
        stop,
        max_per_version,
        probe,
    } = *control;
    let actor_id = link.reg.actor_id;
    if let Some(l) = labeler.as_mut() {
        l.reset(actor_id);
    }
    // Wait for the learner's weights before acting.
    while version.is_none() {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        if let Some(w) = link.weights.latest(Duration::from_millis(200))? {
            agent.load_weights_bytes(&w.bytes)?;
            *version = Some(w.version);
        }
    }
    let mut credit = Credit::new(max_per_version, Instant::now());
    let mut waiting_since: Option<Instant> = None;
    let mut last_probe = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        // Throttle: with no credit left, wait for a newer version.
        let timeout = if !credit.can_send() {
            // Segments waiting for labels are looked at every 20 ms.
            match labeler.as_ref().is_some_and(|l| l.waiting() > 0) {
                true => Duration::from_millis(20),
                false => Duration::from_millis(200),
            }
        } else {
            Duration::ZERO
        };
        if let Some(w) = link.weights.latest(timeout)? {
            if Some(w.version) != *version {
                agent.load_weights_bytes(&w.bytes)?;
                let newer = w.version.saturating_sub(version.unwrap_or(0)).max(1);
                credit.on_version(newer, Instant::now());
                *version = Some(w.version);
                metrics::gauge!("descrl_actor_policy_version").set(w.version as f64);
            }
        }
        if let Some(l) = labeler.as_mut() {
            ship_ready(l, link.sender.as_mut()).map_err(map_closed)?;
        }
        if !credit.can_send() {
            // Shared memory does not tell when the learner died: while waiting for
            // weights, ask its Health now and then (a restart shows as a later start).
            let since = *waiting_since.get_or_insert_with(Instant::now);
            if since.elapsed() > Duration::from_secs(2)
                && last_probe.elapsed() > Duration::from_secs(2)
            {
                last_probe = Instant::now();
                let uptime = probe().context("the learner's Health")?;
                let started = unix_s().saturating_sub(uptime);
                // Up for less time than this session has known it: a new learner.
                if started > link.learner_started + 2
                    || uptime + 2 < link.registered.elapsed().as_secs()
                {
                    bail!(
                        "the learner restarted (up for {uptime} s; this session registered {} s ago)",
                        link.registered.elapsed().as_secs()
                    );
                }
            }
            if !credit.help_if_late(Instant::now()) {
                continue;
            }
            metrics::counter!("descrl_actor_late_version_credits_total").increment(1);
        }
        waiting_since = None;
        let v = version.unwrap_or(0);
        let t = Instant::now();
        let segment = match labeler.as_mut() {
            None => collector.collect(agent, actor_id, v)?,
            Some(l) => {
                // Segments whose labels come in while stepping ship from the hook.
                let mut hook = Shipping {
                    labeler: l,
                    sender: link.sender.as_mut(),
                    error: None,
                };
                let segment = collector.collect_with(agent, actor_id, v, Some(&mut hook))?;
                if let Some(e) = hook.error {
                    return Err(map_closed(e));
                }
                segment
            }
        };
        metrics::histogram!("descrl_actor_segment_seconds").record(t.elapsed().as_secs_f64());
        metrics::counter!("descrl_env_steps_total")
            .increment(u64::from(segment.steps) * u64::from(segment.num_envs));
        match labeler.as_mut() {
            None => link.sender.send(segment).map_err(map_closed)?,
            Some(l) => {
                l.finish(segment);
                ship_ready(l, link.sender.as_mut()).map_err(map_closed)?;
            }
        }
        credit.sent();
        for ack in link.sender.drain_acks().map_err(map_closed)? {
            if !ack.accepted {
                *refused += 1;
                let code = AckCode::try_from(ack.code).unwrap_or(AckCode::Unspecified);
                metrics::counter!("descrl_actor_segments_refused_total", "code" => code.as_str_name())
                    .increment(1);
                if code == AckCode::InvalidArgument && ack.reason.contains("not registered") {
                    bail!("the learner no longer knows this actor: {}", ack.reason);
                }
                tracing::debug!(reason = %ack.reason, ?code, "segment refused");
            }
        }
    }
    Ok(())
}

/// Sends the segments whose labels are in or whose deadline has passed.
fn ship_ready(labeler: &mut Labeler, sender: &mut dyn SegmentSender) -> Result<(), TransportError> {
    for seg in labeler.ready(Instant::now()) {
        sender.send(seg)?;
    }
    Ok(())
}

/// The labeler's step hook, which also ships segments whose labels are complete.
struct Shipping<'a> {
    labeler: &'a mut Labeler,
    sender: &'a mut dyn SegmentSender,
    error: Option<TransportError>,
}

impl StepHook for Shipping<'_> {
    fn before_step(
        &mut self,
        segment_id: u64,
        step: usize,
        env: &VecEnv,
        actions: &[i64],
    ) -> Result<(), String> {
        self.labeler.before_step(segment_id, step, env, actions)?;
        if self.error.is_none() {
            self.error = ship_ready(self.labeler, self.sender).err();
        }
        Ok(())
    }

    fn after_step(&mut self, done: &[bool]) {
        self.labeler.after_step(done);
    }
}

/// Segment credit (see `actor.max_segments_per_version`): each new version adds
/// `per_version`, banked up to twice that; one segment costs one; 0 means no limit.
/// When the next version is late (an actor died, or the learner restarted and now
/// needs more segments than the live actors' credit gives), one more segment is
/// allowed: "late" is twice the usual time between versions, learned only from
/// versions that came without such help.
struct Credit {
    per_version: u32,
    left: u32,
    last_version_at: Instant,
    last_help_at: Instant,
    interval_ema: Option<f64>,
    helped: bool,
}

impl Credit {
    fn new(per_version: u32, now: Instant) -> Credit {
        Credit {
            per_version,
            left: 2 * per_version,
            last_version_at: now,
            last_help_at: now,
            interval_ema: None,
            helped: false,
        }
    }

    fn can_send(&self) -> bool {
        self.per_version == 0 || self.left > 0
    }

    /// A version `newer` versions after the last one came.
    fn on_version(&mut self, newer: u64, now: Instant) {
        let cap = u64::from(2 * self.per_version);
        self.left = (u64::from(self.left) + newer * u64::from(self.per_version)).min(cap) as u32;
        let dt = now.duration_since(self.last_version_at).as_secs_f64();
        self.last_version_at = now;
        if !self.helped {
            self.interval_ema = Some(self.interval_ema.map_or(dt, |e| 0.8 * e + 0.2 * dt));
        }
        self.helped = false;
    }

    fn sent(&mut self) {
        self.left = self.left.saturating_sub(1);
    }

    /// With no credit: grants one segment if the next version is late; says whether.
    fn help_if_late(&mut self, now: Instant) -> bool {
        let patience = self.interval_ema.map_or(2.0, |e| (2.0 * e).max(0.5));
        let since = now.duration_since(self.last_help_at.max(self.last_version_at));
        if since.as_secs_f64() <= patience {
            return false;
        }
        self.left = 1;
        self.helped = true;
        self.last_help_at = now;
        true
    }
}

fn unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// The learner's uptime from `Health` (fails within 2 s if it is not there).
fn health_uptime(runtime: &tokio::runtime::Runtime, endpoint: &str) -> anyhow::Result<u64> {
    let endpoint = endpoint.to_string();
    runtime.block_on(async move {
        let fut = async {
            let mut client = LearnerClient::connect(endpoint.clone()).await?;
            let h = client.health(descrl_proto::v1::HealthRequest {}).await?;
            anyhow::Ok(h.into_inner().uptime_s)
        };
        tokio::time::timeout(Duration::from_secs(2), fut)
            .await
            .map_err(|_| anyhow::anyhow!("no answer from {endpoint} within 2 s"))?
    })
}

fn map_closed(e: TransportError) -> anyhow::Error {
    anyhow::Error::new(e).context("segment transport")
}

/// Retries `f` with exponential backoff (0.2 s doubling to 5 s, ±25 % jitter) until
/// it succeeds, a fatal error comes, `stop` is set (Ok(None)), or `give_up_after_s`
/// passes.
fn with_backoff<T>(
    cli: &Cli,
    stop: &AtomicBool,
    mut f: impl FnMut() -> anyhow::Result<T>,
) -> anyhow::Result<Option<T>> {
    let start = Instant::now();
    let mut delay = 0.2f64;
    let mut rng = rand::rng();
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        match f() {
            Ok(v) => return Ok(Some(v)),
            Err(e) if e.downcast_ref::<Fatal>().is_some() => return Err(e),
            Err(e) => {
                if start.elapsed().as_secs_f64() > cli.give_up_after_s {
                    return Err(e.context(format!(
                        "the learner was unreachable for {:.0} s (--give-up-after-s)",
                        cli.give_up_after_s
                    )));
                }
                let wait = delay * rng.random_range(0.75..1.25);
                tracing::warn!(error = %format!("{e:#}"), retry_in_s = wait, "learner unreachable");
                metrics::counter!("descrl_actor_reconnects_total").increment(1);
                std::thread::sleep(Duration::from_secs_f64(wait));
                delay = (delay * 2.0).min(5.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credit_banks_two_versions_and_helps_once_per_late_interval() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut c = Credit::new(1, t0);
        c.sent();
        c.sent();
        assert!(!c.can_send(), "two segments banked, then none");
        // Versions every 100 ms teach the usual interval.
        c.on_version(1, at(100));
        c.on_version(5, at(200));
        assert_eq!(c.left, 2, "the bank holds two versions' worth at most");
        c.sent();
        c.sent();
        // 0.5 s (the least patience) has not passed since the last version: wait.
        assert!(!c.help_if_late(at(600)));
        assert!(c.help_if_late(at(701)));
        assert!(c.can_send());
        c.sent();
        assert!(
            !c.help_if_late(at(1100)),
            "patience counts from the last help"
        );
        assert!(c.help_if_late(at(1202)));
        // A version that came after help does not teach the interval.
        c.on_version(1, at(3000));
        assert!((c.interval_ema.expect("learned") - 0.1).abs() < 1e-3);
        assert!(Credit::new(0, t0).can_send(), "0 means no limit");
    }
}
