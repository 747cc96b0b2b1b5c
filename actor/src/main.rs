//! `descrl-actor`: the rollout actor service (docs/ARCHITECTURE.md §1).
//!
//! It registers with the learner (which hands it the run config), steps
//! `actor.num_envs` embedded simulators with batched CPU inference on the newest
//! weights it has, cuts segments of T steps and ships them over shared memory
//! (iceoryx2, same host) or gRPC. When the learner goes away it reconnects with
//! exponential backoff and jitter, keeps its envs, and takes the learner's weights
//! again; SIGINT/SIGTERM stop it between segments.

mod credit;
mod labels;
mod ledger;
mod link;
mod teacher_link;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Parser, ValueEnum};
use credit::Credit;
use descrl_proto::v1::AckCode;
use descrl_proto::PROTOCOL_VERSION;
use descrl_rl::config::{EnvBackend, Variant};
use descrl_rl::rollout::{Collector, StepHook};
use descrl_rl::{Agent, RunConfig};
use descrl_sim::vec_env::{BatchEnv, VecEnv};
use descrl_simserver::remote::{RemoteEnv, RemoteOptions};
use descrl_transport::journal::Journal;
use descrl_transport::{SegmentSender, TransportError};
use labels::Labeler;
use link::{connect, health_uptime, unix_s, with_backoff, Fatal, Link};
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
    /// A `Simulator` server this actor steps (host:port; repeat for several, their
    /// envs are numbered in this order). Only with `env.backend = "remote"`; replaces
    /// the run config's `env.remote[index % len]`.
    #[arg(long = "sim")]
    sim: Vec<String>,
    /// Book every segment this actor makes, sends and has acked, and every label
    /// request, in this JSON-lines file, appended (it outlives a kill; `descrl-soak`
    /// balances it against the learner's `--journal`).
    #[arg(long)]
    journal: Option<std::path::PathBuf>,
    /// Measure instead of joining a run: collect this many segments (after one to
    /// warm up) with a fresh network of `--config`, without a learner, and print the
    /// env steps/s as one JSON line (e.g. to compare `--set actor.overlap_steps=false`).
    #[arg(long, value_name = "SEGMENTS", requires = "config")]
    bench: Option<u32>,
    /// The run config of `--bench`.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Overrides of `--bench`'s config, TOML: --set actor.num_envs=4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Protocol version to announce (for testing the learner's refusal only).
    #[arg(long, default_value_t = PROTOCOL_VERSION, hide = true)]
    protocol_version: u32,
    /// TLS and the run's token, for the learner, the teacher and Simulator servers.
    #[command(flatten)]
    security: descrl_security::SecurityArgs,
    /// What `security` says, read and checked at start.
    #[arg(skip)]
    creds: descrl_transport::grpc::Credentials,
}

fn main() {
    descrl_transport::init_tracing();
    // Freed activations stay in the process for the next step (see the function).
    descrl_model::device::keep_freed_tensor_memory();
    let mut cli = Cli::parse();
    let result = descrl_security::Security::from_args(&cli.security)
        .map_err(anyhow::Error::from)
        .and_then(|s| {
            cli.creds = descrl_transport::grpc::Credentials::new(s);
            run(&cli)
        });
    if let Err(e) = result {
        eprintln!("descrl-actor {}: error: {e:#}", cli.name);
        std::process::exit(1);
    }
}

/// The actor's life: metrics, then `--bench`, or register, build, and run sessions
/// (reconnecting when the learner goes away) until a signal or the learner's end.
fn run(cli: &Cli) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .thread_name("actor-io")
        .build()?;
    let _guard = runtime.enter();
    serve_metrics(cli)?;
    if let Some(segments) = cli.bench {
        return bench(cli, segments);
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    // The first Register gives the run config; envs and network are built once and
    // kept across reconnects.
    let ledger = Arc::new(std::sync::Mutex::new(ledger::Ledger::default()));
    let journal = open_journal(cli)?;
    let reconnect = |num_envs: u32| {
        with_backoff(cli, &stop, || {
            connect(&runtime, cli, num_envs, &stop, &ledger, &journal)
        })
    };
    let Some(mut link) = reconnect(0)? else {
        return Ok(());
    };
    let mut actor = Actor::build(cli, &runtime, &link, journal.clone())?;
    let started = Instant::now();
    let probe = || health_uptime(&runtime, cli);
    let control = Control {
        stop: &stop,
        probe: &probe,
    };
    while let Err(e) = actor.session(&mut link, &control) {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        tracing::warn!(error = %format!("{e:#}"), "lost the learner; reconnecting");
        // The learner may have restarted from an older checkpoint: take its weights
        // again rather than keep ours.
        actor.version = None;
        match reconnect(actor.collector.num_envs() as u32)? {
            Some(l) => link = l,
            None => break,
        }
        tracing::info!(actor_id = link.reg.actor_id, "re-registered");
    }
    // The last session's segments still in flight are booked as it closes.
    drop(link);
    let l = *ledger.lock().unwrap_or_else(|p| p.into_inner());
    actor.report(&cli.name, started, l);
    if let Some(j) = &journal {
        // What never got an end: segments waiting for labels, requests in flight.
        let (waiting, in_flight) = actor
            .labeler
            .as_ref()
            .map_or((Vec::new(), 0), |l| (l.waiting_ids(), l.in_flight()));
        j.write(
            serde_json::json!({"ev": "end", "waiting": waiting, "labels_in_flight": in_flight}),
        );
    }
    Ok(())
}

/// Prometheus metrics on `--metrics-addr`, labelled with this actor's name.
fn serve_metrics(cli: &Cli) -> anyhow::Result<()> {
    if let Some(addr) = cli.metrics_addr {
        metrics_exporter_prometheus::PrometheusBuilder::new()
            .with_http_listener(addr)
            .add_global_label("service", "actor")
            .add_global_label("actor", cli.name.clone())
            .install()
            .with_context(|| format!("cannot serve metrics on {addr}"))?;
    }
    Ok(())
}

/// The `--journal` file, opened for appending, with this start booked.
fn open_journal(cli: &Cli) -> anyhow::Result<Option<Journal>> {
    let Some(path) = &cli.journal else {
        return Ok(None);
    };
    let j = Journal::open(path).with_context(|| format!("--journal: {}", path.display()))?;
    j.write(serde_json::json!({"ev": "start", "pid": std::process::id(), "name": cli.name}));
    Ok(Some(j))
}

/// `--bench`: the collection's env steps/s with this config's envs and network.
fn bench(cli: &Cli, segments: u32) -> anyhow::Result<()> {
    let path = cli.config.as_ref().context("--bench needs --config")?;
    let config =
        RunConfig::load(path, &cli.sets).with_context(|| format!("config {}", path.display()))?;
    tch::set_num_threads(config.actor.torch_threads);
    tch::manual_seed(config.run.seed as i64);
    let agent = Agent::for_run(&config, tch::Device::Cpu)?;
    let env = envs(cli, &config, config.actor.num_envs)?;
    let groups = env.step_groups().len();
    let mut collector = collector(cli, &config, env, &agent);
    collector.collect(&agent, 0, 0)?;
    let t = Instant::now();
    for _ in 0..segments {
        collector.collect(&agent, 0, 0)?;
    }
    let wall = t.elapsed().as_secs_f64();
    let steps =
        u64::from(segments) * u64::from(config.actor.segment_steps) * collector.num_envs() as u64;
    println!(
        "{}",
        serde_json::json!({
            "segments": segments,
            "num_envs": collector.num_envs(),
            "step_groups": groups,
            "overlap": collector.overlaps(),
            "env_steps": steps,
            "wall_s": wall,
            "env_steps_per_s": steps as f64 / wall.max(1e-9),
        })
    );
    Ok(())
}

/// The collector over this actor's envs: actions drawn from (run.seed, index), the
/// servers' steps overlapped as `actor.overlap_steps` says.
fn collector(cli: &Cli, config: &RunConfig, env: Box<dyn BatchEnv>, agent: &Agent) -> Collector {
    let seed = descrl_sim::rng::mix_seed(config.run.seed, 5000 + cli.index);
    let mut c = Collector::from_boxed(env, config.actor.segment_steps, seed, agent);
    c.set_overlap(config.actor.overlap_steps);
    c
}

/// How a session is steered from outside.
struct Control<'a> {
    stop: &'a AtomicBool,
    /// The learner's uptime from Health.
    probe: &'a dyn Fn() -> anyhow::Result<u64>,
}

/// What an actor keeps across sessions (reconnects): its network, its envs, its
/// labeler, and the weights' version it acts with.
struct Actor {
    agent: Agent,
    collector: Collector,
    labeler: Option<Labeler>,
    /// The version of the weights loaded; None until the learner's arrive.
    version: Option<u64>,
    /// The learner's run config (the imitation schedule's β is read from it).
    config: RunConfig,
    journal: Option<Journal>,
    /// Segments shipped on a late version's extra credit ([`Credit::help_if_late`]).
    late_credits: u64,
}

impl Actor {
    /// The envs, the network and (with a description variant) the labeler and its
    /// teacher link, from the run config the learner handed over.
    fn build(
        cli: &Cli,
        runtime: &tokio::runtime::Runtime,
        link: &Link,
        journal: Option<Journal>,
    ) -> anyhow::Result<Actor> {
        let config = RunConfig::from_toml(&link.reg.run_config)
            .map_err(|e| anyhow::Error::new(Fatal(format!("the learner's run config: {e}"))))?;
        tch::set_num_threads(config.actor.torch_threads);
        let env = envs(cli, &config, link.reg.num_envs as usize)?;
        let agent = Agent::for_run(&config, tch::Device::Cpu)?;
        let labeler = match config.descrl.variant {
            Variant::None => None,
            _ => {
                let mut l = labeler(
                    cli,
                    runtime,
                    &config,
                    &agent,
                    env.as_ref(),
                    link.reg.actor_id,
                )?;
                l.journal = journal.clone();
                Some(l)
            }
        };
        let collector = collector(cli, &config, env, &agent);
        if collector.overlaps() {
            let why = if labeler.is_some() {
                "off: descriptions need every env at the same step"
            } else {
                "on: one server steps while the policy chooses the next one's actions"
            };
            tracing::info!("overlapping the servers' steps with inference: {why}");
        }
        tracing::info!(
            actor_id = link.reg.actor_id,
            num_envs = link.reg.num_envs,
            task = config.env.task.name(),
            "registered"
        );
        Ok(Actor {
            agent,
            collector,
            labeler,
            version: None,
            config,
            journal,
            late_credits: 0,
        })
    }

    /// Steps and ships until `stop` (Ok) or a transport error (Err: reconnect).
    fn session(&mut self, link: &mut Link, control: &Control) -> anyhow::Result<()> {
        let stop = control.stop;
        if let Some(l) = self.labeler.as_mut() {
            l.reset(link.reg.actor_id);
        }
        // Wait for the learner's weights before acting.
        while self.version.is_none() {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            self.poll_weights(link, None, Duration::from_millis(200))?;
        }
        let mut credit = Credit::new(self.config.actor.max_segments_per_version, Instant::now());
        let mut watch = LearnerWatch::new();
        while !stop.load(Ordering::Relaxed) {
            // Throttle: with no credit left, wait for a newer version (segments
            // waiting for labels are looked at every 20 ms).
            let timeout = match (credit.can_send(), self.waiting_for_labels()) {
                (true, _) => Duration::ZERO,
                (false, true) => Duration::from_millis(20),
                (false, false) => Duration::from_millis(200),
            };
            self.poll_weights(link, Some(&mut credit), timeout)?;
            if let Some(l) = self.labeler.as_mut() {
                ship_ready(l, &mut link.sender).map_err(map_closed)?;
            }
            if !credit.can_send() {
                watch.check(link, control.probe)?;
                // A late version earns an extra segment only when the learner has
                // taken in everything this actor sent: while one waits at its door
                // (its queue is full), it is busy, not short of segments.
                self.handle_acks(link)?;
                if link.sender.in_flight() > 0 || !credit.help_if_late(Instant::now()) {
                    continue;
                }
                metrics::counter!("descrl_actor_late_version_credits_total").increment(1);
                self.late_credits += 1;
            }
            watch.waiting_since = None;
            self.collect_and_ship(link)?;
            credit.sent();
            self.handle_acks(link)?;
        }
        Ok(())
    }

    fn waiting_for_labels(&self) -> bool {
        self.labeler.as_ref().is_some_and(|l| l.waiting() > 0)
    }

    /// Loads the newest weights if they are new (waiting up to `timeout`); a newer
    /// version adds credit.
    fn poll_weights(
        &mut self,
        link: &mut Link,
        credit: Option<&mut Credit>,
        timeout: Duration,
    ) -> anyhow::Result<()> {
        let Some(w) = link.weights.latest(timeout)? else {
            return Ok(());
        };
        if Some(w.version) == self.version {
            return Ok(());
        }
        self.agent.load_weights_bytes(&w.bytes)?;
        if let Some(credit) = credit {
            let newer = w.version.saturating_sub(self.version.unwrap_or(0)).max(1);
            credit.on_version(newer, Instant::now());
            metrics::gauge!("descrl_actor_policy_version").set(w.version as f64);
        }
        self.version = Some(w.version);
        Ok(())
    }

    /// Steps one segment and ships it (with a labeler: once its labels are in or
    /// their deadline passed; segments labelled meanwhile ship from the step hook).
    fn collect_and_ship(&mut self, link: &mut Link) -> anyhow::Result<()> {
        let (actor_id, v) = (link.reg.actor_id, self.version.unwrap_or(0));
        let t = Instant::now();
        let mix = self.config.oracle_mix(v);
        self.collector.set_oracle_mix(mix);
        if let Some(m) = mix {
            metrics::gauge!("descrl_actor_oracle_beta").set(m.beta);
        }
        let segment = match self.labeler.as_mut() {
            None => self.collector.collect(&self.agent, actor_id, v)?,
            Some(l) => {
                let mut hook = Shipping {
                    labeler: l,
                    sender: &mut link.sender,
                    error: None,
                };
                let segment =
                    self.collector
                        .collect_with(&self.agent, actor_id, v, Some(&mut hook))?;
                if let Some(e) = hook.error {
                    return Err(map_closed(e));
                }
                segment
            }
        };
        if let Some(j) = &self.journal {
            j.write(
                serde_json::json!({"ev": "made", "actor": actor_id, "seg": segment.segment_id}),
            );
        }
        metrics::histogram!("descrl_actor_segment_seconds").record(t.elapsed().as_secs_f64());
        metrics::counter!("descrl_instructions_cut_total")
            .absolute(descrl_model::encoder::instruction::instructions_cut());
        metrics::counter!("descrl_env_steps_total")
            .increment(u64::from(segment.steps) * u64::from(segment.num_envs));
        match self.labeler.as_mut() {
            None => link.sender.send(segment).map_err(map_closed)?,
            Some(l) => {
                l.finish(segment);
                ship_ready(l, &mut link.sender).map_err(map_closed)?;
            }
        }
        Ok(())
    }

    /// Counts the learner's refusals; one that says this actor is unknown ends the
    /// session (re-register).
    fn handle_acks(&mut self, link: &mut Link) -> anyhow::Result<()> {
        for ack in link.sender.drain_acks().map_err(map_closed)? {
            if ack.accepted {
                continue;
            }
            let code = AckCode::try_from(ack.code).unwrap_or(AckCode::Unspecified);
            metrics::counter!("descrl_actor_segments_refused_total", "code" => code.as_str_name())
                .increment(1);
            if code == AckCode::InvalidArgument && ack.reason.contains("not registered") {
                bail!("the learner no longer knows this actor: {}", ack.reason);
            }
            tracing::debug!(reason = %ack.reason, ?code, "segment refused");
        }
        Ok(())
    }

    /// The closing lines on stderr: env steps, refusals, and the labeler's counts.
    fn report(&self, name: &str, started: Instant, l: ledger::Ledger) {
        eprintln!(
            "descrl-actor {name}: stopped after {} env steps in {:.1} s; segments sent {} = accepted {} + refused {} + unacknowledged {} (in flight when a connection or the run ended); {} of them on a late version's extra credit",
            self.collector.env_steps,
            started.elapsed().as_secs_f64(),
            l.sent,
            l.accepted,
            l.refused,
            l.unacked,
            self.late_credits
        );
        if let Some(l) = &self.labeler {
            let s = &l.stats;
            let (p50, p99) = s.wait_percentiles_ms();
            eprintln!(
                "descrl-actor {name}: labels requested {} labelled {} failed {} unavailable {} busy {} timed_out {} late {} (shipped late {} in {} labels-only segments, expired {}) reset {}; {} of {} labels read longer than max_len and cut; segments dropped unsent at a reconnect {}; segment wait for labels p50 {p50:.1} ms p99 {p99:.1} ms over {} segments",
                s.requested, s.labelled, s.failed, s.unavailable, s.busy, s.timed_out, s.late, s.late_shipped, s.late_segments, s.late_expired, s.reset, s.cut, s.read, s.segments_dropped, s.waits.len()
            );
        }
    }
}

/// The actor's envs: its own vector env of `num_envs` (what the learner assigned), or
/// with `env.backend = "remote"` the envs of its `Simulator` servers, checked against
/// what the learner expects (task, observation spec, at most `num_envs` envs).
fn envs(cli: &Cli, config: &RunConfig, num_envs: usize) -> anyhow::Result<Box<dyn BatchEnv>> {
    let fatal = |m: String| anyhow::Error::new(Fatal(m));
    match config.env.backend {
        EnvBackend::Embedded => {
            if !cli.sim.is_empty() {
                return Err(fatal(
                    "--sim names Simulator servers, but the run has env.backend = \"embedded\""
                        .into(),
                ));
            }
            let mut env_config = config.vec_env_config(cli.index);
            env_config.num_envs = num_envs;
            Ok(Box::new(VecEnv::new(
                env_config,
                config.house()?,
                config.env.task_config.clone(),
                config.env.cartpole,
            )?))
        }
        EnvBackend::Remote => remote_envs(cli, config, num_envs),
    }
}

/// The `Simulator` servers this actor steps: `--sim`, else its `env.servers_per_actor`
/// of `env.remote` (actor i takes `remote[(i·k + j) % len]`), each at most once.
fn server_addrs(cli: &Cli, config: &RunConfig) -> anyhow::Result<Vec<String>> {
    let fatal = |m: String| anyhow::Error::new(Fatal(m));
    let addrs: Vec<String> = if !cli.sim.is_empty() {
        cli.sim.clone()
    } else if config.env.remote.is_empty() {
        return Err(fatal(
            "env.backend = \"remote\" needs servers: list them in env.remote or pass --sim host:port".into(),
        ));
    } else {
        let (r, k) = (&config.env.remote, config.env.servers_per_actor);
        (0..k)
            .map(|j| r[(cli.index as usize * k + j) % r.len()].clone())
            .collect()
    };
    if let Some(a) = addrs
        .iter()
        .enumerate()
        .find_map(|(i, a)| addrs[..i].contains(a).then_some(a))
    {
        return Err(fatal(format!(
            "this actor would step the Simulator server {a} twice (servers {addrs:?}): list more servers in env.remote or lower env.servers_per_actor"
        )));
    }
    Ok(addrs)
}

/// The envs of this actor's `Simulator` servers, checked against what the learner
/// expects: the run's observation layout, the look-ahead a variant needs, and at most
/// `num_envs` envs.
fn remote_envs(
    cli: &Cli,
    config: &RunConfig,
    num_envs: usize,
) -> anyhow::Result<Box<dyn BatchEnv>> {
    let fatal = |m: String| anyhow::Error::new(Fatal(m));
    let addrs = server_addrs(cli, config)?;
    let mut options = RemoteOptions::new(config.env.task);
    if config.env.task == descrl_sim::task::TaskKind::External {
        options.task_name = config.env.external.name.clone();
    }
    options.security = cli.creds.security.clone();
    options.seed = Some(descrl_sim::rng::mix_seed(config.run.seed, 1000 + cli.index));
    tracing::info!(servers = ?addrs, "connecting to the Simulator servers");
    let env = RemoteEnv::connect(&addrs, options).map_err(|e| fatal(e.to_string()))?;
    let expected = descrl_rl::obs_spec(config);
    if !descrl_simserver::remote::same_layout(env.spec(), &expected) {
        let names = |s: &descrl_sim::obs::ObsSpec| {
            s.fields
                .iter()
                .map(|f| format!("{} {:?} {:?}", f.name, f.dtype, f.shape))
                .collect::<Vec<_>>()
                .join(", ")
        };
        return Err(fatal(format!(
            "the Simulator servers observe [{}], the run's [env] table gives [{}]: serve the run's config (descrl-sim serve --config RUN.toml)",
            names(env.spec()),
            names(&expected)
        )));
    }
    labels::check_look_ahead(
        config.descrl.variant,
        &env,
        &format!("the Simulator servers {addrs:?}"),
    )
    .map_err(fatal)?;
    if env.num_envs() > num_envs {
        return Err(fatal(format!(
            "the Simulator servers {addrs:?} have {} envs, the learner takes at most {num_envs} per actor (actor.num_envs): raise it or serve fewer",
            env.num_envs()
        )));
    }
    tracing::info!(envs = env.num_envs(), "stepping remote envs");
    Ok(Box::new(env))
}

/// The labeler of a description variant, with its link to the teacher.
fn labeler(
    cli: &Cli,
    runtime: &tokio::runtime::Runtime,
    config: &RunConfig,
    agent: &Agent,
    env: &dyn BatchEnv,
    actor_id: u64,
) -> anyhow::Result<Labeler> {
    let (vocab, max_len) = agent.ad_dims().ok_or_else(|| {
        anyhow::Error::new(Fatal(
            "descrl.variant needs the ADPredictor (model.preset_overrides.ad_predictor.enabled)"
                .into(),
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
        actor_id,
        &cli.creds.security,
    )
    .map_err(|e| anyhow::Error::new(Fatal(format!("{e:#}"))))?;
    Labeler::new(
        &config.descrl,
        env.spec(),
        config.actor.segment_steps,
        env.num_envs(),
        max_len as usize,
        vocab,
        link,
        agent.state_spec().first().map(|f| f.name.clone()),
    )
}

/// Shared memory does not tell when the learner died: while an actor waits for
/// weights, it asks the learner's Health now and then, and a restart shows as a later
/// start (or a shorter uptime than the session has known it).
struct LearnerWatch {
    waiting_since: Option<Instant>,
    last_probe: Instant,
}

impl LearnerWatch {
    fn new() -> LearnerWatch {
        LearnerWatch {
            waiting_since: None,
            last_probe: Instant::now(),
        }
    }

    /// Err when the learner restarted (or Health fails) after 2 s of waiting.
    fn check(
        &mut self,
        link: &Link,
        probe: &dyn Fn() -> anyhow::Result<u64>,
    ) -> anyhow::Result<()> {
        let since = *self.waiting_since.get_or_insert_with(Instant::now);
        if since.elapsed() <= Duration::from_secs(2)
            || self.last_probe.elapsed() <= Duration::from_secs(2)
        {
            return Ok(());
        }
        self.last_probe = Instant::now();
        let uptime = probe().context("the learner's Health")?;
        let started = unix_s().saturating_sub(uptime);
        if started > link.learner_started + 2 || uptime + 2 < link.registered.elapsed().as_secs() {
            bail!(
                "the learner restarted (up for {uptime} s; this session registered {} s ago)",
                link.registered.elapsed().as_secs()
            );
        }
        Ok(())
    }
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
        env: &dyn BatchEnv,
        actions: &[i64],
        state: Option<&tch::Tensor>,
    ) -> Result<(), String> {
        self.labeler
            .before_step(segment_id, step, env, actions, state)?;
        if self.error.is_none() {
            self.error = ship_ready(self.labeler, self.sender).err();
        }
        Ok(())
    }

    fn after_step(&mut self, done: &[bool]) {
        self.labeler.after_step(done);
    }
}

fn map_closed(e: TransportError) -> anyhow::Error {
    anyhow::Error::new(e).context("segment transport")
}
