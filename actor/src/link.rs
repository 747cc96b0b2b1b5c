//! The actor's link to the learner: Register (which hands over the run config), the
//! segment sender and weight subscriber of the chosen transport, the learner's
//! Health, and reconnecting with backoff.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::bail;
use descrl_proto::v1::{DataPlane, RegisterRequest, RegisterResponse};
use descrl_transport::grpc::{GrpcLimits, GrpcSegmentSender, GrpcWeightSubscriber};
use descrl_transport::shm::{ShmConfig, ShmSegmentSender, ShmWeightSubscriber};
use descrl_transport::{SegmentSender, WeightSubscriber};
use rand::Rng;

use crate::{Cli, Transport};

/// What a connection gives: the learner's answer, a sender and a weight subscriber.
pub struct Link {
    pub reg: RegisterResponse,
    /// When the learner started (Unix seconds, from Health at connect): a learner
    /// that answers later with a later start is another one (a restart).
    pub learner_started: u64,
    /// When this session registered: a learner up for less time is a new one.
    pub registered: Instant,
    /// The transport's sender, counted in the actor's ledger.
    pub sender: crate::ledger::Counted,
    pub weights: Box<dyn WeightSubscriber>,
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
        let mut client =
            descrl_transport::grpc::connect(&endpoint, GrpcLimits::default(), &cli.creds)
                .await
                .map_err(|e| anyhow::anyhow!("cannot connect to the learner at {endpoint}: {e}"))?;
        match client.register(req).await {
            Ok(r) => Ok(r.into_inner()),
            Err(status) if status.code() == tonic::Code::FailedPrecondition => {
                Err(anyhow::Error::new(Fatal(status.message().to_string())))
            }
            // Retrying with the same token cannot help.
            Err(status) if status.code() == tonic::Code::Unauthenticated => {
                Err(anyhow::Error::new(Fatal(format!(
                    "the learner at {endpoint} refused this actor: {}",
                    status.message()
                ))))
            }
            Err(status) => bail!("Register failed: {status}"),
        }
    })
}

/// An error that reconnecting cannot fix (protocol mismatch, bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Fatal(pub String);

pub fn connect(
    runtime: &tokio::runtime::Runtime,
    cli: &Cli,
    num_envs: u32,
    stop: &Arc<AtomicBool>,
    ledger: &Arc<std::sync::Mutex<crate::ledger::Ledger>>,
    journal: &Option<descrl_transport::journal::Journal>,
) -> anyhow::Result<Link> {
    let reg = register(runtime, cli, num_envs)?;
    let learner_started = unix_s().saturating_sub(health_uptime(runtime, cli)?);
    let creds = cli.creds.for_actor(&reg);
    let (sender, weights): (Box<dyn SegmentSender>, Box<dyn WeightSubscriber>) = match cli.transport
    {
        Transport::Grpc => (
            Box::new(GrpcSegmentSender::connect(
                runtime.handle(),
                &cli.learner,
                GrpcLimits::default(),
                &creds,
                2,
            )?),
            Box::new(GrpcWeightSubscriber::connect(
                runtime.handle(),
                &cli.learner,
                GrpcLimits::default(),
                &creds,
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
        sender: crate::ledger::Counted::new(sender, ledger.clone(), journal.clone()),
        weights,
    })
}

pub fn unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// The learner's uptime from `Health` (fails within 2 s if it is not there).
pub fn health_uptime(runtime: &tokio::runtime::Runtime, cli: &Cli) -> anyhow::Result<u64> {
    let endpoint = cli.learner.clone();
    runtime.block_on(async move {
        let fut = async {
            let mut client =
                descrl_transport::grpc::connect(&endpoint, GrpcLimits::default(), &cli.creds)
                    .await?;
            let h = client.health(descrl_proto::v1::HealthRequest {}).await?;
            anyhow::Ok(h.into_inner().uptime_s)
        };
        tokio::time::timeout(Duration::from_secs(2), fut)
            .await
            .map_err(|_| anyhow::anyhow!("no answer from {endpoint} within 2 s"))?
    })
}

/// Retries `f` with exponential backoff (0.2 s doubling to 5 s, ±25 % jitter) until
/// it succeeds, a fatal error comes, `stop` is set (Ok(None)), or `give_up_after_s`
/// passes.
pub fn with_backoff<T>(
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
