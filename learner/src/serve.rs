//! The distributed learner: serve actors, train on their segments, broadcast weights.
//!
//! Threads: tokio runs the gRPC server (Register, PushSegments, WatchWeights,
//! Health); the shared-memory ingest thread reads iceoryx2 segments; both feed the
//! one checked, bounded [`Ingest`] queue. This (main) thread takes
//! `segments_per_update` segments from it, drops those more than `max_policy_lag`
//! versions behind, updates, and publishes the new weights on both transports.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use descrl_proto::v1::{ConfigFormat, Segment};
use descrl_rl::ppo::PpoError;
use descrl_rl::segment_spec;
use descrl_transport::grpc::{self, GrpcLimits, LearnerService, WeightBroadcast};
use descrl_transport::ingest::SegmentReceiver;
use descrl_transport::journal::Journal;
use descrl_transport::shm::{self, ShmConfig, ShmIngest, ShmWeightPublisher};
use descrl_transport::spec::obs_spec_to_proto;
use descrl_transport::{
    Ingest, Registry, RegistryLimits, RunInfo, SegmentGate, Via, WeightPublisher, Weights,
};
use serde_json::json;

use crate::report::{self, Progress};
use crate::run_dir::{self, Start};
use crate::schedule;
use crate::RunArgs;

/// Format tag of weight blobs (safetensors, every variable by name).
pub const WEIGHTS_FORMAT: &str = "safetensors";

/// Where and how the learner serves its actors.
pub struct Listen {
    /// gRPC address (`--grpc-addr`).
    pub grpc_addr: SocketAddr,
    /// Prefix of the iceoryx2 services (default: descrl/<pid>).
    pub shm_prefix: Option<String>,
    /// Whether to open the shared-memory services.
    pub use_shm: bool,
    /// TLS and the run's token on the gRPC service.
    pub security: descrl_security::Security,
    /// Whether to keep `<run-dir>/journal.jsonl` (`--journal`).
    pub journal: bool,
}

/// Serves actors and trains until `run.total_env_steps`, the wall budget, or a signal.
pub fn train(args: &RunArgs, listen: Listen) -> anyhow::Result<()> {
    let config = args.config()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("learner-io")
        .build()?;
    let _guard = runtime.enter();
    let Start {
        run_dir,
        mut trainer,
        stop,
        deadline,
    } = run_dir::start(args, &config, "learner")?;
    let journal = open_journal(&run_dir.root, &trainer, listen.journal)?;
    let mut server = Server::start(&runtime, &trainer, listen, journal.clone())?;
    server.announce(&run_dir.root);
    let (mut schedule, mut progress) = schedule::reporting(args, &config, &run_dir, &trainer)?;
    let mut batch = Vec::with_capacity(config.learner.segments_per_update);
    let mut interrupted = false;
    while trainer.counters.env_steps < config.run.total_env_steps && !deadline.passed() {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let t = Instant::now();
        server.next_batch(&mut batch, &trainer, &mut progress, &stop);
        server.times.wait_s += t.elapsed().as_secs_f64();
        if batch.len() < config.learner.segments_per_update {
            continue;
        }
        let Some(stats) = server.update(&mut trainer, &mut batch)? else {
            continue;
        };
        progress.update(&trainer, &stats, server.update_line())?;
        schedule.after_update(&trainer, &run_dir, &mut progress)?;
    }
    server.drop_leftovers(&mut batch);
    schedule.at_end(&trainer, &run_dir, &mut progress)?;
    let summary = progress.summary(
        &trainer,
        &run_dir,
        server.summary(interrupted, deadline.passed() && !interrupted),
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    server.shutdown(runtime);
    if let Some(j) = &journal {
        j.write(json!({"ev": "end", "update": trainer.counters.updates}));
    }
    eprintln!("descrl-learner: run directory {}", run_dir.root.display());
    Ok(())
}

/// `<run-dir>/journal.jsonl` (`--journal`), opened for appending, with this start
/// booked.
fn open_journal(
    root: &std::path::Path,
    trainer: &descrl_rl::Trainer,
    enabled: bool,
) -> anyhow::Result<Option<Journal>> {
    if !enabled {
        return Ok(None);
    }
    let path = root.join("journal.jsonl");
    let j = Journal::open(&path).with_context(|| format!("--journal: {}", path.display()))?;
    j.write(json!({
        "ev": "start",
        "pid": std::process::id(),
        "update": trainer.counters.updates,
        "policy_version": trainer.counters.policy_version,
    }));
    Ok(Some(j))
}

/// Seconds spent waiting for segments and updating, and segments dropped stale.
#[derive(Default)]
struct Times {
    wait_s: f64,
    learn_s: f64,
    dropped_stale: u64,
    /// Segments in batches the updates trained on.
    trained: u64,
    /// Segments in batches the update refused (`PpoError::Untrainable`).
    dropped_untrainable: u64,
    /// Accepted segments no update took: the batch being filled and the queue at the
    /// end.
    dropped_shutdown: u64,
    /// Labels-only segments (late descriptions): kept, trained on, dropped as the
    /// store filled.
    late_stored: u64,
    late_trained: u64,
    late_evicted: u64,
}

/// The learner's serving side: the registry of actors, the receiving end of the one
/// checked queue both transports feed, the weight broadcasts, and what to stop.
struct Server {
    registry: Arc<Registry>,
    receiver: SegmentReceiver,
    broadcast: WeightBroadcast,
    /// The shared-memory ingest thread and weight publisher (with shared memory).
    shm: Option<(ShmIngest, ShmWeightPublisher)>,
    shm_prefix: Option<String>,
    /// The update count the gRPC service reports.
    updates: Arc<AtomicU64>,
    bound: SocketAddr,
    stop_grpc: tokio::sync::oneshot::Sender<()>,
    max_lag: u64,
    last_dead_check: Instant,
    times: Times,
    journal: Option<Journal>,
    /// Labels-only segments for the next update, and their steps.
    late: Vec<Segment>,
    late_steps: usize,
}

impl Server {
    /// Registers the run, publishes the first weights, and starts the gRPC service
    /// and (with `use_shm`) the shared-memory ingest.
    fn start(
        runtime: &tokio::runtime::Runtime,
        trainer: &descrl_rl::Trainer,
        listen: Listen,
        journal: Option<Journal>,
    ) -> anyhow::Result<Server> {
        let Listen {
            grpc_addr,
            shm_prefix,
            use_shm,
            security,
            journal: _,
        } = listen;
        let config = &trainer.config;
        let spec = segment_spec(config, &trainer.agent);
        let prefix = shm_prefix.unwrap_or_else(|| format!("descrl/{}", std::process::id()));
        let info = RunInfo {
            run_config: config.to_toml(),
            config_format: ConfigFormat::Toml,
            obs_spec: obs_spec_to_proto(&spec.observations),
            segment_steps: spec.steps,
            max_envs: spec.max_envs,
            default_envs: config.actor.num_envs as u32,
            shm_prefix: if use_shm {
                prefix.clone()
            } else {
                String::new()
            },
            max_policy_lag: Some(config.learner.max_policy_lag),
        };
        let registry = Arc::new(Registry::with_limits(info, registry_limits(config)));
        registry.set_policy_version(trainer.counters.policy_version);
        let gate: Arc<dyn SegmentGate> = registry.clone();
        let (ingest, receiver) = Ingest::new(spec, Some(gate), config.learner.queue_capacity);
        let ingest = ingest.with_journal(journal.clone());

        let mut broadcast = WeightBroadcast::new();
        let weights = current_weights(trainer)?;
        broadcast.publish(&weights)?;
        let service = LearnerService::new(
            registry.clone(),
            ingest.clone(),
            broadcast.clone(),
            grpc_limits(config),
        );
        let updates = service.updates();
        updates.store(trainer.counters.updates, Ordering::Relaxed);
        let (bound, stop_grpc) = runtime
            .block_on(grpc::spawn(service, grpc_addr, security))
            .with_context(|| format!("cannot listen on {grpc_addr} (--grpc-addr)"))?;
        let shm = if use_shm {
            Some(start_shm(&prefix, &ingest, &weights)?)
        } else {
            None
        };
        Ok(Server {
            registry,
            receiver,
            broadcast,
            shm,
            shm_prefix: use_shm.then_some(prefix),
            updates,
            bound,
            stop_grpc,
            max_lag: config.learner.max_policy_lag,
            last_dead_check: Instant::now(),
            times: Times::default(),
            journal,
            late: Vec::new(),
            late_steps: 0,
        })
    }

    /// Where it listens, on stderr.
    fn announce(&self, run_dir: &std::path::Path) {
        eprintln!(
            "descrl-learner: serving gRPC on {}{}; run directory {}",
            self.bound,
            self.shm_prefix
                .as_ref()
                .map(|p| format!(", shared memory prefix `{p}`"))
                .unwrap_or_default(),
            run_dir.display()
        );
    }

    /// A labels-only segment (late descriptions) kept for the next update; past
    /// `capacity` labelled steps the oldest are dropped (booked and counted).
    fn keep_late(&mut self, segment: Segment, capacity: usize) {
        metrics::counter!("descrl_late_labels_total", "outcome" => "stored")
            .increment(u64::from(segment.num_envs));
        self.times.late_stored += 1;
        self.late_steps += segment.num_envs as usize;
        self.late.push(segment);
        while self.late_steps > capacity.max(1) && self.late.len() > 1 {
            let old = self.late.remove(0);
            self.late_steps -= old.num_envs as usize;
            self.times.late_evicted += 1;
            metrics::counter!("descrl_late_labels_total", "outcome" => "evicted")
                .increment(u64::from(old.num_envs));
            self.book(
                "dropped",
                json!({"why": "late_evicted"}),
                std::slice::from_ref(&old),
            );
        }
    }

    /// One update on `batch` (emptied) and the late labels kept so far, then the new
    /// weights published; None when the update refused the batch as untrainable
    /// (dropped, booked and counted).
    fn update(
        &mut self,
        trainer: &mut descrl_rl::Trainer,
        batch: &mut Vec<Segment>,
    ) -> anyhow::Result<Option<descrl_rl::ppo::UpdateStats>> {
        let t = Instant::now();
        let late = std::mem::take(&mut self.late);
        self.late_steps = 0;
        let stats = match trainer.update_with_late(batch, &late) {
            Ok(stats) => stats,
            Err(PpoError::Untrainable(why)) => {
                report::refused_batch(&why, batch.len() + late.len());
                self.times.dropped_untrainable += (batch.len() + late.len()) as u64;
                self.book("dropped", json!({"why": "untrainable"}), batch);
                self.book("dropped", json!({"why": "untrainable"}), &late);
                batch.clear();
                return Ok(None);
            }
            Err(e) => return Err(e.into()),
        };
        self.times.trained += batch.len() as u64;
        self.times.late_trained += late.len() as u64;
        if stats.late_labelled_steps > 0 {
            metrics::counter!("descrl_late_labels_total", "outcome" => "trained")
                .increment(stats.late_labelled_steps);
        }
        self.book(
            "trained",
            json!({"update": trainer.counters.updates}),
            batch,
        );
        self.book(
            "trained",
            json!({"update": trainer.counters.updates, "labels_only": true}),
            &late,
        );
        batch.clear();
        self.publish(trainer)?;
        let dt = t.elapsed().as_secs_f64();
        self.times.learn_s += dt;
        metrics::histogram!("descrl_update_seconds").record(dt);
        Ok(Some(stats))
    }

    /// At the end: the batch being filled and whatever is still queued are dropped,
    /// booked and counted. The queue is closed before it is emptied: a transport could
    /// otherwise slip a segment in (and ack it) after the last look, and no one would
    /// train or count it.
    fn drop_leftovers(&mut self, batch: &mut Vec<Segment>) {
        batch.extend(self.receiver.close().into_iter().map(|r| r.segment));
        batch.append(&mut self.late);
        let leftover = batch.len() as u64;
        self.book("dropped", json!({"why": "shutdown"}), batch);
        self.times.dropped_shutdown = leftover;
        if leftover > 0 {
            metrics::counter!("descrl_segments_dropped_total", "reason" => "shutdown")
                .increment(leftover);
        }
        batch.clear();
    }

    /// Fills `batch` up to `learner.segments_per_update` segments from the queue (or
    /// until `stop`), dropping those more than `max_policy_lag` versions behind.
    fn next_batch(
        &mut self,
        batch: &mut Vec<Segment>,
        trainer: &descrl_rl::Trainer,
        progress: &mut Progress,
        stop: &AtomicBool,
    ) {
        let need = trainer.config.learner.segments_per_update;
        while batch.len() < need && !stop.load(Ordering::Relaxed) {
            metrics::gauge!("descrl_ingest_queue_depth").set(self.receiver.len() as f64);
            metrics::gauge!("descrl_registered_actors").set(self.registry.len() as f64);
            if self.shm.is_some() && self.last_dead_check.elapsed() > Duration::from_secs(2) {
                self.last_dead_check = Instant::now();
                check_dead_nodes();
            }
            let Some(rec) = self.receiver.recv_timeout(Duration::from_millis(200)) else {
                continue;
            };
            let via = match rec.via {
                Via::Grpc => "grpc",
                Via::Shm => "shm",
            };
            metrics::counter!("descrl_segments_received_total", "via" => via).increment(1);
            let now = trainer.counters.policy_version;
            let lag = now - rec.segment.policy_version.min(now);
            // Late labels are supervised: no policy lag makes them stale (the registry
            // lets them through for the same reason).
            if lag > self.max_lag && !rec.segment.labels_only {
                self.times.dropped_stale += 1;
                self.book(
                    "dropped",
                    json!({"why": "stale_in_queue"}),
                    std::slice::from_ref(&rec.segment),
                );
                metrics::counter!("descrl_segments_dropped_total", "reason" => "stale_in_queue")
                    .increment(1);
                tracing::debug!(
                    actor = rec.segment.actor_id,
                    lag,
                    "segment went stale in the queue"
                );
                continue;
            }
            if rec.segment.labels_only {
                self.keep_late(rec.segment, trainer.config.learner.late_label_capacity);
                continue;
            }
            progress.lag(lag);
            progress.episodes(&rec.segment.episodes);
            batch.push(rec.segment);
        }
    }

    /// The new weights on both transports, and the version and update count the
    /// services report.
    fn publish(&mut self, trainer: &descrl_rl::Trainer) -> anyhow::Result<()> {
        let weights = current_weights(trainer)?;
        self.broadcast.publish(&weights)?;
        if let Some((_, publisher)) = self.shm.as_mut() {
            publisher.publish(&weights)?;
        }
        self.registry
            .set_policy_version(trainer.counters.policy_version);
        self.updates
            .store(trainer.counters.updates, Ordering::Relaxed);
        if let Some(j) = &self.journal {
            let finite = trainer
                .agent
                .vs
                .trainable_variables()
                .iter()
                .all(descrl_rl::ppo::batch::all_finite);
            j.write(json!({
                "ev": "weights",
                "version": trainer.counters.policy_version,
                "finite": finite,
            }));
        }
        Ok(())
    }

    /// Books what became of `segments` in the journal: `{"ev": event, ...fields,
    /// "segs": [[actor, segment], ...]}`.
    fn book(&self, event: &str, mut fields: serde_json::Value, segments: &[Segment]) {
        let Some(j) = &self.journal else { return };
        if segments.is_empty() {
            return;
        }
        fields["ev"] = json!(event);
        fields["segs"] = segments
            .iter()
            .map(|s| json!([s.actor_id, s.segment_id]))
            .collect();
        j.write(fields);
    }

    /// The serving figures of an update's `metrics.jsonl` line.
    fn update_line(&self) -> serde_json::Value {
        let ingest = self.receiver.stats();
        json!({
            "wait_s": self.times.wait_s,
            "learn_s": self.times.learn_s,
            "dropped_stale_in_queue": self.times.dropped_stale,
            "rejected_stale": ingest.stale.load(Ordering::Relaxed),
            "rejected_invalid": ingest.invalid.load(Ordering::Relaxed),
            "actors": self.registry.len(),
        })
    }

    /// The serving figures of `summary.json`.
    fn summary(&self, interrupted: bool, wall_budget_reached: bool) -> serde_json::Value {
        let ingest = self.receiver.stats();
        json!({
            "mode": "distributed",
            "interrupted": interrupted,
            "wall_budget_reached": wall_budget_reached,
            "wait_s": self.times.wait_s,
            "learn_s": self.times.learn_s,
            "segments_accepted": ingest.accepted.load(Ordering::Relaxed),
            "segments_rejected_invalid": ingest.invalid.load(Ordering::Relaxed),
            "segments_rejected_stale": ingest.stale.load(Ordering::Relaxed),
            "segments_dropped_stale_in_queue": self.times.dropped_stale,
            "segments_trained": self.times.trained,
            "segments_dropped_untrainable": self.times.dropped_untrainable,
            "segments_dropped_at_shutdown": self.times.dropped_shutdown,
            "labels_only_segments_stored": self.times.late_stored,
            "labels_only_segments_trained": self.times.late_trained,
            "labels_only_segments_evicted": self.times.late_evicted,
            "max_rss_bytes": max_rss_bytes(),
        })
    }

    /// Closes the queue first (transports blocked on a full queue get "closed" and
    /// their threads and tasks can end), then the gRPC server and shared memory.
    fn shutdown(self, runtime: tokio::runtime::Runtime) {
        drop(self.receiver);
        let _ = self.stop_grpc.send(());
        if let Some((ingest, publisher)) = self.shm {
            drop(publisher);
            if let Err(e) = ingest.stop() {
                tracing::warn!(error = %e, "shared-memory ingest stopped with an error");
            }
        }
        runtime.shutdown_timeout(Duration::from_secs(2));
    }
}

/// How many actors register at once, when an idle one is forgotten, streams per actor.
fn registry_limits(config: &descrl_rl::RunConfig) -> RegistryLimits {
    RegistryLimits {
        max_actors: config.learner.max_actors,
        expiry: Duration::from_secs_f64(config.learner.actor_expiry_s),
        max_streams_per_actor: config.learner.max_streams_per_actor,
    }
}

/// The gRPC service's limits from `[learner]`.
fn grpc_limits(config: &descrl_rl::RunConfig) -> GrpcLimits {
    GrpcLimits {
        max_concurrent_streams: config.learner.grpc_max_streams_per_connection,
        keepalive: Duration::from_secs_f64(config.learner.grpc_keepalive_s),
        small_request_bytes: config.learner.grpc_small_request_bytes,
        unary_timeout: Duration::from_secs_f64(config.learner.grpc_unary_timeout_s),
        ..GrpcLimits::default()
    }
}

/// Cleans what crashed processes left in shared memory, then starts the ingest thread
/// and the weight publisher with the first weights.
fn start_shm(
    prefix: &str,
    ingest: &Ingest,
    weights: &Weights,
) -> anyhow::Result<(ShmIngest, ShmWeightPublisher)> {
    let (dead, cleaned) = shm::cleanup_dead_nodes()?;
    if dead > 0 {
        tracing::warn!(
            dead,
            cleaned,
            "removed iceoryx2 resources of crashed processes"
        );
    }
    let cfg = ShmConfig::new(prefix.to_string());
    let shm_ingest = ShmIngest::spawn(cfg.clone(), ingest.clone())
        .context("shared-memory ingest (use --no-shm to serve gRPC actors only)")?;
    let mut publisher = ShmWeightPublisher::new(cfg)?;
    publisher.publish(weights)?;
    Ok((shm_ingest, publisher))
}

fn current_weights(trainer: &descrl_rl::Trainer) -> anyhow::Result<Weights> {
    Ok(Weights {
        version: trainer.counters.policy_version,
        format: WEIGHTS_FORMAT.to_string(),
        bytes: trainer.agent.weights_bytes()?.into(),
    })
}

/// Counts and cleans iceoryx2 nodes of processes that died (an actor killed with
/// SIGKILL leaves its node behind).
fn check_dead_nodes() {
    match shm::cleanup_dead_nodes() {
        Ok((dead, _)) if dead > 0 => {
            tracing::warn!(
                dead,
                "actors died without closing shared memory; cleaned up"
            );
            metrics::counter!("descrl_shm_dead_nodes_total").increment(dead);
        }
        Ok(_) => {}
        Err(e) => tracing::warn!(error = %e, "cannot check for dead iceoryx2 nodes"),
    }
}

/// Peak resident set size of this process (Linux `VmHWM`).
pub fn max_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
