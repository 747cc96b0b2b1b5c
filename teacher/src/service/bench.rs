//! `descrl-teacher bench`: labels/s of the adgen backend at each batch size (the
//! backend called directly, greedy words plus top-k soft targets; beside it, batch
//! for batch, the reference decoding that re-runs the whole prefix at every word), and
//! what a label costs through the service on loopback: a burst of requests on one
//! `Label` stream (labels/s, and each request's time to its answer, p50/p99), then
//! requests one at a time (the latency a label adds when the teacher is not loaded).
//! Windows are real: the frames and actions of speaker paths in held-out tiny scenes,
//! cut to `frames`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::teacher_client::TeacherClient;
use descrl_proto::v1::teacher_server::TeacherServer;
use descrl_proto::v1::{LabelRequest, ObservationWindow, WindowMode};
use descrl_sim::split::Split;
use serde_json::json;
use tch::Device;
use tokio_stream::StreamExt;

use super::adgen::{AdgenBackend, Backend};
use super::batcher::{Batcher, BatcherConfig};
use super::grpc::TeacherService;
use super::window;
use crate::generator::data::{DataSpec, Dataset};
use crate::generator::train;

pub struct BenchConfig {
    pub checkpoint: PathBuf,
    pub batches: Vec<usize>,
    pub frames: usize,
    pub windows: usize,
    pub soft_top_k: usize,
    pub requests: usize,
    pub threads: i32,
    pub json: bool,
}

/// Real windows from held-out speaker paths, as the actor would send them.
fn windows(
    spec: &DataSpec,
    max_frames: usize,
    frames: usize,
    n: usize,
) -> anyhow::Result<Vec<ObservationWindow>> {
    let mut spec = spec.clone();
    spec.samples = n.clamp(16, 512);
    let data = Dataset::build(&spec, Split::Val, max_frames, 64)?;
    let r = spec.resolution as usize;
    let px = r * r;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let w = data.window(i % data.len())?;
        let t = w.frames.min(frames);
        out.push(window::encode(
            r,
            &w.rgb[..t * px * 3],
            &w.depth[..t * px],
            &w.semantic[..t * px],
            &w.actions[..t],
            WindowMode::Past,
        )?);
    }
    Ok(out)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn run(c: &BenchConfig) -> anyhow::Result<()> {
    tch::set_num_threads(c.threads.max(1));
    let loaded = train::load(&c.checkpoint, Device::Cpu)?;
    let spec = loaded.checkpoint.spec.clone();
    let max_frames = spec.model.max_frames as usize;
    let frames = c.frames.min(max_frames);
    let pool = windows(
        &spec.val,
        max_frames,
        frames,
        c.windows.max(*c.batches.iter().max().unwrap_or(&1)),
    )?;
    let mut backend = AdgenBackend::load(&c.checkpoint, Device::Cpu)?;
    let checked: Vec<window::Window> = pool
        .iter()
        .map(|w| window::decode(w, backend.spec()).map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<_>>()?;
    for &b in &c.batches {
        let b = b.max(1);
        let batches = c.windows.div_ceil(b).max(1);
        // One warm-up batch each, then the clock, the cached decoding and the
        // reference (the whole prefix re-run at every word) alternating batch by batch.
        let refs: Vec<&window::Window> = checked.iter().take(b).collect();
        for uncached in [false, true] {
            backend.uncached = uncached;
            backend.label(&refs, &DecodeStrategy::Greedy, c.soft_top_k)?;
        }
        let mut times = [Vec::with_capacity(batches), Vec::with_capacity(batches)];
        for i in 0..batches {
            let refs: Vec<&window::Window> = (0..b)
                .map(|j| &checked[(i * b + j) % checked.len()])
                .collect();
            for (k, uncached) in [false, true].into_iter().enumerate() {
                backend.uncached = uncached;
                let t = Instant::now();
                backend.label(&refs, &DecodeStrategy::Greedy, c.soft_top_k)?;
                times[k].push(t.elapsed().as_secs_f64());
            }
        }
        backend.uncached = false;
        for t in &mut times {
            t.sort_by(f64::total_cmp);
        }
        let median = percentile(&times[0], 0.5);
        let reference = percentile(&times[1], 0.5);
        let row = json!({
            "bench": "backend", "batch": b, "frames": frames, "soft_top_k": c.soft_top_k,
            "batches": batches, "median_batch_s": median, "labels_per_s": b as f64 / median,
            "uncached_median_batch_s": reference, "uncached_labels_per_s": b as f64 / reference,
            "speedup": reference / median, "threads": c.threads,
        });
        if c.json {
            println!("{row}");
        } else {
            println!(
                "backend  batch {b:3}: {:8.1} labels/s (median batch {:.1} ms, {frames} frames/window); re-running the prefix: {:8.1} labels/s ({:.2}x)",
                b as f64 / median,
                median * 1e3,
                b as f64 / reference,
                reference / median
            );
        }
    }
    let latency = service_latency(c, &pool)?;
    if c.json {
        println!("{latency}");
    } else {
        let f = |k: &str| latency[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "service: {:.1} labels/s under a burst of {} (latency p50 {:.0} ms, p99 {:.0} ms); one at a time p50 {:.1} ms, p99 {:.1} ms",
            f("labels_per_s"),
            c.requests,
            f("burst_latency_p50_ms"),
            f("burst_latency_p99_ms"),
            f("unloaded_latency_p50_ms"),
            f("unloaded_latency_p99_ms")
        );
    }
    Ok(())
}

/// Streams `requests` windows through the gRPC service; per-request latency.
fn service_latency(
    c: &BenchConfig,
    pool: &[ObservationWindow],
) -> anyhow::Result<serde_json::Value> {
    let dir = c.checkpoint.clone();
    let threads = c.threads.max(1);
    let batcher = Batcher::start(
        BatcherConfig {
            max_batch: 64,
            max_delay: Duration::from_millis(5),
            queue: 1024,
            cache_entries: 0,
        },
        move || {
            tch::set_num_threads(threads);
            AdgenBackend::load(&dir, Device::Cpu)
        },
    )?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let n = c.requests.max(1);
    let soft = c.soft_top_k as u32;
    let pool = pool.to_vec();
    let pool2 = pool.clone();
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(TeacherServer::new(TeacherService::new(batcher)))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        let mut client = TeacherClient::connect(format!("http://{addr}")).await?;
        let sent: std::sync::Arc<std::sync::Mutex<Vec<Instant>>> =
            std::sync::Arc::new(std::sync::Mutex::new(vec![Instant::now(); n]));
        let stamps = sent.clone();
        let requests = tokio_stream::iter(0..n).map(move |i| {
            stamps.lock().expect("stamps")[i] = Instant::now();
            LabelRequest {
                request_id: i as u64,
                window: Some(pool[i % pool.len()].clone()),
                soft_top_k: soft,
                ..Default::default()
            }
        });
        let start = Instant::now();
        let mut answers = client.label(requests).await?.into_inner();
        let mut lat = Vec::with_capacity(n);
        let mut failed = 0;
        while let Some(a) = answers.next().await {
            let a = a?;
            if !a.ok {
                failed += 1;
            }
            let t0 = sent.lock().expect("stamps")[a.request_id as usize];
            lat.push(t0.elapsed().as_secs_f64());
        }
        let wall = start.elapsed().as_secs_f64();
        lat.sort_by(f64::total_cmp);
        // Unloaded: one request outstanding at a time on one stream.
        let (req_tx, req_rx) = tokio::sync::mpsc::channel(1);
        let mut answers = client
            .label(tokio_stream::wrappers::ReceiverStream::new(req_rx))
            .await?
            .into_inner();
        let m = n.min(32);
        let mut one = Vec::with_capacity(m);
        for i in 0..m {
            let t = Instant::now();
            req_tx
                .send(LabelRequest {
                    request_id: i as u64,
                    window: Some(pool2[i % pool2.len()].clone()),
                    soft_top_k: soft,
                    ..Default::default()
                })
                .await?;
            answers.next().await.transpose()?;
            one.push(t.elapsed().as_secs_f64());
        }
        one.sort_by(f64::total_cmp);
        server.abort();
        anyhow::Ok(json!({
            "bench": "service", "requests": n, "failed": failed, "labels_per_s": n as f64 / wall,
            "burst_latency_p50_ms": percentile(&lat, 0.5) * 1e3,
            "burst_latency_p99_ms": percentile(&lat, 0.99) * 1e3,
            "unloaded_requests": m,
            "unloaded_latency_p50_ms": percentile(&one, 0.5) * 1e3,
            "unloaded_latency_p99_ms": percentile(&one, 0.99) * 1e3,
            "max_batch": 64, "max_delay_ms": 5,
        }))
    })
}
