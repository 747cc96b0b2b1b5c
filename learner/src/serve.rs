//! The distributed learner: serve actors, train on their segments, broadcast weights.
//!
//! Threads: tokio runs the gRPC server (Register, PushSegments, WatchWeights,
//! Health); the shared-memory ingest thread reads iceoryx2 segments; both feed the
//! one checked, bounded [`Ingest`] queue. This (main) thread takes
//! `segments_per_update` segments from it, drops those more than `max_policy_lag`
//! versions behind, updates, and publishes the new weights on both transports.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use descrl_proto::v1::ConfigFormat;
use descrl_rl::segment_spec;
use descrl_transport::grpc::{self, GrpcLimits, LearnerService, WeightBroadcast};
use descrl_transport::shm::{self, ShmConfig, ShmIngest, ShmWeightPublisher};
use descrl_transport::spec::obs_spec_to_proto;
use descrl_transport::{Ingest, Registry, RunInfo, SegmentGate, Via, WeightPublisher, Weights};
use serde_json::json;

use crate::progress::{self, Start};
use crate::RunArgs;

/// Format tag of weight blobs (safetensors, every variable by name).
pub const WEIGHTS_FORMAT: &str = "safetensors";

pub fn train(
    args: &RunArgs,
    grpc_addr: SocketAddr,
    shm_prefix: Option<String>,
    use_shm: bool,
) -> anyhow::Result<()> {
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
    } = progress::start(args, &config, "learner")?;

    let spec = segment_spec(&config, &trainer.agent);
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
    let registry = Arc::new(Registry::new(info));
    registry.set_policy_version(trainer.counters.policy_version);
    let gate: Arc<dyn SegmentGate> = registry.clone();
    let (ingest, receiver) = Ingest::new(spec, Some(gate), config.learner.queue_capacity);

    let mut broadcast = WeightBroadcast::new();
    let weights = current_weights(&trainer)?;
    broadcast.publish(&weights)?;
    let service = LearnerService::new(
        registry.clone(),
        ingest.clone(),
        broadcast.clone(),
        GrpcLimits::default(),
    );
    let updates = service.updates();
    updates.store(trainer.counters.updates, Ordering::Relaxed);
    let (bound, stop_grpc) = runtime
        .block_on(grpc::spawn(service, grpc_addr))
        .with_context(|| format!("cannot listen on {grpc_addr} (--grpc-addr)"))?;

    let mut shm_parts: Option<(ShmIngest, ShmWeightPublisher)> = None;
    if use_shm {
        let (dead, cleaned) = shm::cleanup_dead_nodes()?;
        if dead > 0 {
            tracing::warn!(
                dead,
                cleaned,
                "removed iceoryx2 resources of crashed processes"
            );
        }
        let cfg = ShmConfig::new(prefix.clone());
        let shm_ingest = ShmIngest::spawn(cfg.clone(), ingest.clone())
            .context("shared-memory ingest (use --no-shm to serve gRPC actors only)")?;
        let mut publisher = ShmWeightPublisher::new(cfg)?;
        publisher.publish(&weights)?;
        shm_parts = Some((shm_ingest, publisher));
    }
    drop(ingest);
    eprintln!(
        "descrl-learner: serving gRPC on {bound}{}; run directory {}",
        if use_shm {
            format!(", shared memory prefix `{prefix}`")
        } else {
            String::new()
        },
        run_dir.root.display()
    );

    let (evaluator, mut progress) = progress::reporting(args, &config, &run_dir, &trainer)?;
    let need = config.learner.segments_per_update;
    let max_lag = config.learner.max_policy_lag;
    let mut batch = Vec::with_capacity(need);
    let (mut wait_s, mut learn_s) = (0.0, 0.0);
    let mut dropped_stale = 0u64;
    let mut last_dead_check = Instant::now();
    let mut interrupted = false;
    while trainer.counters.env_steps < config.run.total_env_steps && !deadline.passed() {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let t = Instant::now();
        while batch.len() < need && !stop.load(Ordering::Relaxed) {
            metrics::gauge!("descrl_ingest_queue_depth").set(receiver.len() as f64);
            metrics::gauge!("descrl_registered_actors").set(registry.len() as f64);
            if use_shm && last_dead_check.elapsed() > Duration::from_secs(2) {
                last_dead_check = Instant::now();
                check_dead_nodes();
            }
            let Some(rec) = receiver.recv_timeout(Duration::from_millis(200)) else {
                continue;
            };
            let via = match rec.via {
                Via::Grpc => "grpc",
                Via::Shm => "shm",
            };
            metrics::counter!("descrl_segments_received_total", "via" => via).increment(1);
            let lag = trainer.counters.policy_version
                - rec
                    .segment
                    .policy_version
                    .min(trainer.counters.policy_version);
            if lag > max_lag {
                dropped_stale += 1;
                metrics::counter!("descrl_segments_dropped_total", "reason" => "stale_in_queue")
                    .increment(1);
                tracing::debug!(
                    actor = rec.segment.actor_id,
                    lag,
                    "segment went stale in the queue"
                );
                continue;
            }
            progress.lag(lag);
            progress.episodes(&rec.segment.episodes);
            batch.push(rec.segment);
        }
        wait_s += t.elapsed().as_secs_f64();
        if batch.len() < need {
            continue;
        }
        let t = Instant::now();
        let stats = trainer.update(&batch)?;
        batch.clear();
        let weights = current_weights(&trainer)?;
        broadcast.publish(&weights)?;
        if let Some((_, publisher)) = shm_parts.as_mut() {
            publisher.publish(&weights)?;
        }
        registry.set_policy_version(trainer.counters.policy_version);
        updates.store(trainer.counters.updates, Ordering::Relaxed);
        let dt = t.elapsed().as_secs_f64();
        learn_s += dt;
        metrics::histogram!("descrl_update_seconds").record(dt);
        let ingest = receiver.stats();
        progress.update(
            &trainer,
            &stats,
            json!({
                "wait_s": wait_s,
                "learn_s": learn_s,
                "dropped_stale_in_queue": dropped_stale,
                "rejected_stale": ingest.stale.load(Ordering::Relaxed),
                "rejected_invalid": ingest.invalid.load(Ordering::Relaxed),
                "actors": registry.len(),
            }),
        )?;
        progress::after_update(&trainer, &run_dir, &mut progress, &evaluator, false)?;
    }
    if !batch.is_empty() {
        metrics::counter!("descrl_segments_dropped_total", "reason" => "shutdown")
            .increment(batch.len() as u64);
    }
    progress::after_update(&trainer, &run_dir, &mut progress, &evaluator, true)?;
    let ingest = receiver.stats();
    let summary = progress.summary(
        &trainer,
        &run_dir,
        json!({
            "mode": "distributed",
            "interrupted": interrupted,
            "wall_budget_reached": deadline.passed() && !interrupted,
            "wait_s": wait_s,
            "learn_s": learn_s,
            "segments_accepted": ingest.accepted.load(Ordering::Relaxed),
            "segments_rejected_invalid": ingest.invalid.load(Ordering::Relaxed),
            "segments_rejected_stale": ingest.stale.load(Ordering::Relaxed),
            "segments_dropped_stale_in_queue": dropped_stale,
            "max_rss_bytes": max_rss_bytes(),
        }),
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    // Close the queue first: transports blocked on a full queue get "closed" and
    // their threads and tasks can end.
    drop(receiver);
    let _ = stop_grpc.send(());
    if let Some((ingest, publisher)) = shm_parts {
        drop(publisher);
        if let Err(e) = ingest.stop() {
            tracing::warn!(error = %e, "shared-memory ingest stopped with an error");
        }
    }
    runtime.shutdown_timeout(Duration::from_secs(2));
    eprintln!("descrl-learner: run directory {}", run_dir.root.display());
    Ok(())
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
