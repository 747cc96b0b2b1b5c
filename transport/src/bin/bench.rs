//! `descrl-transport-bench`: segment throughput over iceoryx2 (two processes), gRPC
//! on loopback (streaming `PushSegments`), and a plain memcpy of the same bytes, in
//! one run.
//!
//! Every transport number is the whole path the learner will see: the actor encodes
//! the segment, the transport moves it, the learner side decodes it, validates it
//! against the spec (finite-value scan included), queues it, acks it, and a consumer
//! thread takes it off the queue. The clock runs at the actor from the first send to
//! the last ack. memcpy is one `copy_from_slice` of the encoded segment.
//!
//! `--json` prints one line per (transport, size) with medians over `--repeats`.

use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use descrl_proto::v1::{ConfigFormat, RegisterRequest, Segment};
use descrl_proto::PROTOCOL_VERSION;
use descrl_transport::fixture::{segment_for, spec_of_size};
use descrl_transport::grpc::{
    self, GrpcLimits, GrpcSegmentSender, LearnerService, WeightBroadcast,
};
use descrl_transport::shm::{ShmConfig, ShmIngest, ShmSegmentSender};
use descrl_transport::{
    Ingest, Registry, RunInfo, SegmentGate, SegmentReceiver, SegmentSender, SegmentSpec,
};
use prost::Message;

/// Segment transport benchmark (iceoryx2, gRPC, memcpy).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// One JSON object per line instead of a table.
    #[arg(long)]
    json: bool,
    /// Segment sizes in bytes (encoded).
    #[arg(long, value_delimiter = ',', default_values_t = [64 << 10, 1 << 20, 16 << 20])]
    sizes: Vec<usize>,
    /// Repeats per (transport, size); medians are reported.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Bytes moved per repeat (at least 8 segments).
    #[arg(long, default_value_t = 256 << 20)]
    bytes_per_repeat: usize,
    /// Transports to measure next to memcpy (e.g. `--transports iceoryx2` to profile
    /// one).
    #[arg(long, value_delimiter = ',', default_values_t = [Transport::Iceoryx2, Transport::Grpc])]
    transports: Vec<Transport>,
    /// Internal: run as the learner side of the iceoryx2 benchmark.
    #[arg(long, hide = true)]
    shm_learner: Option<String>,
    /// Internal: segment size for `--shm-learner`.
    #[arg(long, hide = true, default_value_t = 0)]
    size: usize,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    Iceoryx2,
    Grpc,
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Grpc => "grpc",
        })
    }
}

const STEPS: u32 = 8;
const ENVS: u32 = 4;

/// A spec whose encoded segments are about `size` bytes: the fixture aims at
/// observation bytes, so take off what the other fields add.
fn spec_for(size: usize) -> SegmentSpec {
    let first = spec_of_size(size, STEPS, ENVS);
    let len = segment_for(&first, 1, 0).map_or(size, |s| s.encoded_len());
    spec_of_size(size.saturating_sub(len.saturating_sub(size)), STEPS, ENVS)
}

fn registry(spec: &SegmentSpec) -> Result<(Arc<Registry>, u64)> {
    let registry = Arc::new(Registry::new(RunInfo {
        run_config: String::new(),
        config_format: ConfigFormat::Toml,
        obs_spec: descrl_transport::spec::obs_spec_to_proto(&spec.observations),
        segment_steps: spec.steps,
        max_envs: spec.max_envs,
        default_envs: 0,
        shm_prefix: String::new(),
        max_policy_lag: None,
    }));
    let id = registry
        .register(&RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            actor_name: "bench".into(),
            num_envs: spec.max_envs,
            ..Default::default()
        })?
        .actor_id;
    Ok((registry, id))
}

fn shm_config(prefix: &str, size: usize) -> ShmConfig {
    ShmConfig {
        initial_slice_bytes: size + size / 8 + 4096,
        window: 4,
        max_actors: 2,
        ..ShmConfig::new(prefix)
    }
}

/// Takes accepted segments off the queue until it closes; returns how many.
fn consume(rx: SegmentReceiver) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let mut n = 0;
        while let Some(r) = rx.recv_timeout(Duration::from_secs(3600)) {
            n += 1;
            drop(r);
        }
        n
    })
}

/// The learner side of the iceoryx2 run, in its own process: ingest until stdin
/// closes.
fn run_shm_learner(prefix: &str, size: usize) -> Result<()> {
    let spec = spec_for(size);
    let (registry, id) = registry(&spec)?;
    let gate: Arc<dyn SegmentGate> = registry;
    let (ingest, rx) = Ingest::new(spec, Some(gate), 8);
    let server = ShmIngest::spawn(shm_config(prefix, size), ingest)?;
    let consumer = consume(rx);
    // The actor id this process's registry gave out: the sender must use it.
    println!("ready {id}");
    std::io::stdout().flush()?;
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
    server.stop()?;
    let _ = consumer.join();
    Ok(())
}

/// Sends `count` segments and waits for every ack; returns the elapsed time.
fn push(
    tx: &mut dyn SegmentSender,
    seg: &Segment,
    count: usize,
    first_id: u64,
) -> Result<Duration> {
    let start = Instant::now();
    let mut acked = 0usize;
    for i in 0..count {
        let mut s = seg.clone();
        s.segment_id = first_id + i as u64;
        tx.send(s)?;
        for a in tx.drain_acks()? {
            if !a.accepted {
                bail!("segment refused: {}", a.reason);
            }
            acked += 1;
        }
    }
    while acked < count {
        match tx.recv_ack(Duration::from_secs(60))? {
            Some(a) if a.accepted => acked += 1,
            Some(a) => bail!("segment refused: {}", a.reason),
            None => bail!("no ack within 60 s ({acked} of {count})"),
        }
    }
    Ok(start.elapsed())
}

struct Sample {
    secs: Vec<f64>,
    count: usize,
    bytes: usize,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn report(args: &Args, transport: &str, size: usize, s: &Sample, memcpy_mbps: Option<f64>) {
    let mut mbps: Vec<f64> = s
        .secs
        .iter()
        .map(|t| (s.bytes * s.count) as f64 / t / 1e6)
        .collect();
    let mut sps: Vec<f64> = s.secs.iter().map(|t| s.count as f64 / t).collect();
    let (lo, hi) = (
        mbps.iter().cloned().fold(f64::INFINITY, f64::min),
        mbps.iter().cloned().fold(0.0, f64::max),
    );
    let m = median(&mut mbps);
    let sp = median(&mut sps);
    let ratio = memcpy_mbps.map(|c| m / c);
    if args.json {
        let line = serde_json::json!({
            "transport": transport,
            "size_bytes": size,
            "segment_bytes": s.bytes,
            "repeats": s.secs.len(),
            "segments_per_repeat": s.count,
            "mb_per_s_median": (m * 10.0).round() / 10.0,
            "mb_per_s_min": (lo * 10.0).round() / 10.0,
            "mb_per_s_max": (hi * 10.0).round() / 10.0,
            "segments_per_s_median": (sp * 10.0).round() / 10.0,
            "ratio_to_memcpy": ratio.map(|r| (r * 1000.0).round() / 1000.0),
        });
        println!("{line}");
    } else {
        println!(
            "{transport:>9} {:>9} B  {m:>9.1} MB/s  {sp:>9.1} seg/s{}",
            s.bytes,
            ratio.map_or(String::new(), |r| format!("  {:.0}% of memcpy", r * 100.0))
        );
    }
}

fn bench_memcpy(args: &Args, wire: &[u8], count: usize) -> Sample {
    let mut dst = vec![0u8; wire.len()];
    let mut secs = Vec::new();
    for _ in 0..args.repeats {
        let start = Instant::now();
        for _ in 0..count {
            dst.copy_from_slice(std::hint::black_box(wire));
            std::hint::black_box(&mut dst);
        }
        secs.push(start.elapsed().as_secs_f64());
    }
    Sample {
        secs,
        count,
        bytes: wire.len(),
    }
}

fn bench_shm(args: &Args, size: usize, seg: &Segment, count: usize) -> Result<Sample> {
    let prefix = format!("descrl-bench/{}-{size}", std::process::id());
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args(["--shm-learner", &prefix, "--size", &size.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .context("start the learner process")?;
    let out = child.stdout.take().context("child stdout")?;
    let Some(id) = BufReader::new(out)
        .lines()
        .map_while(Result::ok)
        .find_map(|l| {
            l.strip_prefix("ready ")
                .and_then(|id| id.parse::<u64>().ok())
        })
    else {
        bail!("the iceoryx2 learner process did not start");
    };
    let seg = &Segment {
        actor_id: id,
        ..seg.clone()
    };
    let mut tx = ShmSegmentSender::new(shm_config(&prefix, size), id)?;
    // Warm-up: touch every slice of the publisher's pool once (window + loan +
    // borrow), so page faults of first use are not timed.
    let warm = 8;
    push(&mut tx, seg, warm, 0)?;
    let mut secs = Vec::new();
    for r in 0..args.repeats {
        secs.push(push(&mut tx, seg, count, (warm + r * count) as u64)?.as_secs_f64());
    }
    drop(tx);
    drop(child.stdin.take());
    child.wait()?;
    Ok(Sample {
        secs,
        count,
        bytes: seg.encoded_len(),
    })
}

fn bench_grpc(args: &Args, spec: &SegmentSpec, seg: &Segment, count: usize) -> Result<Sample> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let (registry, id) = registry(spec)?;
    let session = registry
        .actor(id)
        .map(|a| a.session_key)
        .unwrap_or_default();
    // Segments carry the id this run's registry gave out.
    let seg = &Segment {
        actor_id: id,
        ..seg.clone()
    };
    let gate: Arc<dyn SegmentGate> = registry.clone();
    let (ingest, rx) = Ingest::new(spec.clone(), Some(gate), 8);
    let limits = GrpcLimits::default();
    let svc = LearnerService::new(registry, ingest, WeightBroadcast::new(), limits);
    let none = descrl_security::Security::none();
    let (addr, stop) = rt.block_on(grpc::spawn(svc, "127.0.0.1:0".parse()?, none.clone()))?;
    let consumer = consume(rx);
    let creds = grpc::Credentials {
        security: none,
        session: Some((id, session)),
    };
    let mut tx =
        GrpcSegmentSender::connect(rt.handle(), &format!("http://{addr}"), limits, &creds, 8)?;
    let warm = 8;
    push(&mut tx, seg, warm, 0)?;
    let mut secs = Vec::new();
    for r in 0..args.repeats {
        secs.push(push(&mut tx, seg, count, (warm + r * count) as u64)?.as_secs_f64());
    }
    drop(tx);
    let _ = stop.send(());
    drop(rt);
    let _ = consumer.join();
    Ok(Sample {
        secs,
        count,
        bytes: seg.encoded_len(),
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let Some(prefix) = &args.shm_learner {
        return run_shm_learner(prefix, args.size);
    }
    if args.repeats == 0 {
        bail!("--repeats must be at least 1");
    }
    for &size in &args.sizes {
        let spec = spec_for(size);
        let (_, actor) = registry(&spec)?;
        let seg = segment_for(&spec, actor, 0)?;
        let wire = seg.encode_to_vec();
        let count = (args.bytes_per_repeat / wire.len().max(1)).max(8);
        let memcpy = bench_memcpy(&args, &wire, count);
        let mut m: Vec<f64> = memcpy
            .secs
            .iter()
            .map(|t| (memcpy.bytes * count) as f64 / t / 1e6)
            .collect();
        let memcpy_mbps = median(&mut m);
        report(&args, "memcpy", size, &memcpy, None);
        if args.transports.contains(&Transport::Iceoryx2) {
            let shm = bench_shm(&args, size, &seg, count)
                .with_context(|| format!("iceoryx2, {size} B"))?;
            report(&args, "iceoryx2", size, &shm, Some(memcpy_mbps));
        }
        if args.transports.contains(&Transport::Grpc) {
            let g =
                bench_grpc(&args, &spec, &seg, count).with_context(|| format!("gRPC, {size} B"))?;
            report(&args, "grpc", size, &g, Some(memcpy_mbps));
        }
    }
    Ok(())
}
