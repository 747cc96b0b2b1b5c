//! `descrl-teacher bench`: labels/s of the adgen backend at each batch size (the
//! backend called directly, greedy words plus top-k soft targets; beside it, batch
//! for batch, the reference decoding that re-runs the whole prefix at every word), and
//! what a label costs through the service on loopback: a burst of requests on one
//! `Label` stream (labels/s, and each request's time to its answer, p50/p99), then
//! requests one at a time (the latency a label adds when the teacher is not loaded).
//! Windows are real: the frames and actions of speaker paths in held-out tiny scenes,
//! cut to `frames`; two patterns: unrelated windows (every frame through the CNN) and
//! the actors' stream at label stride 1 (consecutive windows of an env share all
//! frames but one, so the frame cache serves the rest).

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

use super::adgen::{AdgenBackend, Backend, Decoder};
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

/// `envs` streams of windows as P-DescRL actors send them at label stride 1: per env a
/// long run of real frames (held-out speaker paths one after another) and, at each
/// step, the window of its last `frames` frames, so consecutive windows of an env
/// share all frames but one. `streams[s][e]`: env `e`'s window at step `s`.
fn streams(
    spec: &DataSpec,
    max_frames: usize,
    frames: usize,
    envs: usize,
    steps: usize,
) -> anyhow::Result<Vec<Vec<ObservationWindow>>> {
    let mut spec = spec.clone();
    let need = envs * (frames + steps - 1);
    spec.samples = need.div_ceil(8).clamp(16, 4096);
    let data = Dataset::build(&spec, Split::Val, max_frames, 64)?;
    let r = spec.resolution as usize;
    let px = r * r;
    let (mut rgb, mut depth, mut sem, mut act) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut i = 0;
    while act.len() < need {
        let w = data.window(i % data.len())?;
        rgb.extend_from_slice(&w.rgb);
        depth.extend_from_slice(&w.depth);
        sem.extend_from_slice(&w.semantic);
        act.extend_from_slice(&w.actions);
        i += 1;
        anyhow::ensure!(
            i <= 64 * data.len(),
            "the held-out paths hold too few frames"
        );
    }
    let len = frames + steps - 1;
    (0..steps)
        .map(|s| {
            (0..envs)
                .map(|e| {
                    let from = e * len + s;
                    let to = from + frames;
                    window::encode(
                        r,
                        &rgb[from * px * 3..to * px * 3],
                        &depth[from * px..to * px],
                        &sem[from * px..to * px],
                        &act[from..to],
                        WindowMode::Past,
                    )
                    .map_err(anyhow::Error::from)
                })
                .collect()
        })
        .collect()
}

/// How the benchmark's windows relate to each other.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pattern {
    /// Unrelated windows, the frame cache emptied before each batch: every frame goes
    /// through the CNN.
    Independent,
    /// The actors' pattern (see [`streams`]): one new frame per window.
    Stream,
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
    for pattern in [Pattern::Independent, Pattern::Stream] {
        for &b in &c.batches {
            let b = b.max(1);
            let batches = c.windows.div_ceil(b).max(8);
            // Batch i's windows (one extra at the front: the warm-up batch).
            let batch_windows: Vec<Vec<window::Window>> = match pattern {
                Pattern::Independent => (0..=batches)
                    .map(|i| {
                        (0..b)
                            .map(|j| checked[(i * b + j) % checked.len()].clone())
                            .collect()
                    })
                    .collect(),
                Pattern::Stream => streams(&spec.val, max_frames, frames, b, batches + 1)?
                    .iter()
                    .map(|step| {
                        step.iter()
                            .map(|w| window::decode(w, backend.spec()).map_err(anyhow::Error::msg))
                            .collect::<anyhow::Result<Vec<_>>>()
                    })
                    .collect::<anyhow::Result<_>>()?,
            };
            backend.clear_frame_cache();
            // The warm-up batch, then the clock: the plain-Rust decoder (what `serve`
            // runs), libtorch's cached decoding and the reference, batch by batch.
            const DECODERS: [Decoder; 3] = [Decoder::Native, Decoder::Libtorch, Decoder::Reference];
            let refs: Vec<&window::Window> = batch_windows[0].iter().collect();
            for decoder in DECODERS {
                backend.decoder = decoder;
                backend.label(&refs, &DecodeStrategy::Greedy, c.soft_top_k)?;
            }
            let mut times: [Vec<f64>; 3] = Default::default();
            // Per fast decoder: encode, words, soft targets.
            let mut stages: [[Vec<f64>; 3]; 2] = Default::default();
            let (mut frames_cached, mut frames_computed) = (0, 0);
            for ws in &batch_windows[1..] {
                let refs: Vec<&window::Window> = ws.iter().collect();
                for (k, decoder) in DECODERS.into_iter().enumerate() {
                    if pattern == Pattern::Independent {
                        backend.clear_frame_cache();
                    }
                    backend.decoder = decoder;
                    let t = Instant::now();
                    backend.label(&refs, &DecodeStrategy::Greedy, c.soft_top_k)?;
                    times[k].push(t.elapsed().as_secs_f64());
                    let s = backend.last_stages;
                    if k == 0 {
                        frames_cached += s.frames_cached;
                        frames_computed += s.frames_computed;
                    }
                    if let Some(st) = stages.get_mut(k) {
                        for (v, x) in st.iter_mut().zip([s.encode_s, s.decode_s, s.soft_s]) {
                            v.push(x);
                        }
                    }
                }
            }
            backend.decoder = Decoder::Native;
            for t in times.iter_mut().chain(stages.iter_mut().flatten()) {
                t.sort_by(f64::total_cmp);
            }
            let [[encode_s, decode_s, soft_s], [_, libtorch_decode_s, _]] =
                stages.map(|st| st.map(|v| percentile(&v, 0.5)));
            let median = percentile(&times[0], 0.5);
            let libtorch = percentile(&times[1], 0.5);
            let reference = percentile(&times[2], 0.5);
            let pattern_name = match pattern {
                Pattern::Independent => "independent",
                Pattern::Stream => "stream",
            };
            let row = json!({
                "bench": "backend", "pattern": pattern_name, "batch": b, "frames": frames,
                "soft_top_k": c.soft_top_k, "batches": batches, "median_batch_s": median,
                "labels_per_s": b as f64 / median,
                "libtorch_median_batch_s": libtorch, "libtorch_labels_per_s": b as f64 / libtorch,
                "libtorch_median_decode_s": libtorch_decode_s,
                "speedup_over_libtorch": libtorch / median,
                "uncached_median_batch_s": reference, "uncached_labels_per_s": b as f64 / reference,
                "speedup": reference / median, "threads": c.threads,
                "median_encode_s": encode_s, "median_decode_s": decode_s, "median_soft_s": soft_s,
                "frames_cached": frames_cached, "frames_computed": frames_computed,
            });
            if c.json {
                println!("{row}");
            } else {
                println!(
                    "backend  {pattern_name:11} batch {b:3}: {:8.1} labels/s (median batch {:.1} ms: encode {:.1}, words {:.1}, soft targets {:.1}; {frames} frames/window, {:.0} % of frames cached); libtorch decoding: {:8.1} labels/s (words {:.1} ms; {:.2}x); reference: {:8.1} labels/s ({:.2}x)",
                    b as f64 / median,
                    median * 1e3,
                    encode_s * 1e3,
                    decode_s * 1e3,
                    soft_s * 1e3,
                    100.0 * frames_cached as f64 / (frames_cached + frames_computed).max(1) as f64,
                    b as f64 / libtorch,
                    libtorch_decode_s * 1e3,
                    libtorch / median,
                    b as f64 / reference,
                    reference / median
                );
            }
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
