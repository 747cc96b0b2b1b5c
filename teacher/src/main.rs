//! `descrl-teacher`: the teacher's command line.
//!
//! - `train-generator`: phase 1 — trains the ADGenerator on the simulator's speaker
//!   dataset and writes a checkpoint (weights, config, vocabulary);
//! - `serve`: the `Teacher` gRPC service (ADGenerator or VLM backend);
//! - `build-dataset`: the step-1 (PT) dataset — oracle episodes of a run config,
//!   windows labelled by the ADGenerator, sharded with checksums, resumable.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use descrl_model::DeviceSpec;
use descrl_teacher::generator::train::{self, GeneratorSpec};

#[derive(Parser)]
#[command(name = "descrl-teacher", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Phase 1: train the ADGenerator on speaker data; report held-out CE, token
    /// accuracy and BLEU-4; write the checkpoint.
    TrainGenerator(TrainArgs),
    /// Serve the `Teacher` gRPC service (Label stream, Describe).
    Serve(Box<ServeArgs>),
    /// Step 1 (PT) data: oracle episodes of a run config with each window described
    /// by the ADGenerator, in checksummed shards; re-running finishes an interrupted
    /// build.
    BuildDataset(DatasetArgs),
    /// Labels/s of the adgen backend at several batch sizes, and the latency a
    /// label adds through the gRPC service on loopback (p50/p99).
    Bench(BenchArgs),
}

#[derive(clap::Args)]
struct BenchArgs {
    /// ADGenerator checkpoint directory.
    #[arg(long, default_value = "models/adgen-tiny")]
    checkpoint: PathBuf,
    /// Batch sizes for the backend alone.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    batches: Vec<usize>,
    /// Frames per window (the paper's k + 1 = 20).
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Windows labelled per batch size (at least one batch).
    #[arg(long, default_value_t = 256)]
    windows: usize,
    /// Soft targets per token asked for.
    #[arg(long, default_value_t = 5)]
    soft_top_k: usize,
    /// Requests sent through the service for the latency figures.
    #[arg(long, default_value_t = 256)]
    requests: usize,
    /// Torch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: i32,
    #[command(flatten)]
    output: Output,
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Backend: adgen (the phase-1 ADGenerator) or vlm (an OpenAI-compatible
    /// chat-completions endpoint, --vlm-url / --vlm-model).
    #[arg(long, default_value = "adgen", value_parser = ["adgen", "vlm"])]
    backend: String,
    /// vlm: base URL of the API, e.g. http://127.0.0.1:8080/v1.
    #[arg(long)]
    vlm_url: Option<String>,
    /// vlm: the `model` of each request.
    #[arg(long)]
    vlm_model: Option<String>,
    /// vlm: environment variable that holds the API key (sent as a Bearer token).
    #[arg(long)]
    vlm_api_key_env: Option<String>,
    /// vlm: what the model sees: images (PNG parts; needs a vision model) or
    /// scene-text (a text account of each frame; any LLM).
    #[arg(long, default_value = "images", value_parser = ["images", "scene-text"])]
    vlm_input: String,
    /// vlm: `max_tokens` per request.
    #[arg(long, default_value_t = 48)]
    vlm_max_tokens: u32,
    /// vlm: requests in flight at once.
    #[arg(long, default_value_t = 8)]
    vlm_concurrency: usize,
    /// vlm: limit on one HTTP attempt, in seconds.
    #[arg(long, default_value_t = 30.0)]
    vlm_timeout_s: f64,
    /// vlm: side of the frames the actors send, in pixels.
    #[arg(long, default_value_t = 32)]
    frame_size: usize,
    /// ADGenerator checkpoint directory (from train-generator).
    #[arg(long, default_value = "models/adgen-tiny")]
    checkpoint: PathBuf,
    /// gRPC address. Without --tls-cert only a loopback address is served (or any
    /// with --allow-plaintext).
    #[arg(long, default_value = "127.0.0.1:50061")]
    addr: std::net::SocketAddr,
    #[command(flatten)]
    security: descrl_security::SecurityArgs,
    /// `Label` streams one host may hold open at once (each holds up to 256 requests).
    #[arg(long, default_value_t = descrl_teacher::service::grpc::MAX_STREAMS_PER_HOST)]
    max_streams_per_host: usize,
    /// HTTP/2 streams one connection may open at once.
    #[arg(long, default_value_t = 64)]
    max_streams_per_connection: u32,
    /// On SIGTERM or Ctrl-C, how long open streams and the batch with the backend may
    /// take to finish (a VLM's requests can take minutes); then it exits without them.
    #[arg(long, default_value_t = 5.0)]
    shutdown_grace_s: f64,
    /// Also serve label requests over iceoryx2 under this prefix, for actors on this
    /// host (`--teacher shm://PREFIX`).
    #[arg(long)]
    shm_prefix: Option<String>,
    /// Serve Prometheus metrics here; off when absent.
    #[arg(long)]
    metrics_addr: Option<std::net::SocketAddr>,
    /// Largest batch the backend labels at once.
    #[arg(long, default_value_t = 64)]
    max_batch: usize,
    /// Longest wait for a batch to fill, in milliseconds.
    #[arg(long, default_value_t = 5.0)]
    max_delay_ms: f64,
    /// Requests waiting for the backend, at most (then callers wait).
    #[arg(long, default_value_t = 1024)]
    queue: usize,
    /// Cached answers, at most (0: off).
    #[arg(long, default_value_t = 4096)]
    cache: usize,
    #[command(flatten)]
    torch: Torch,
}

/// The endpoint config of `--backend vlm`, checked.
fn vlm_config(a: &ServeArgs) -> anyhow::Result<descrl_teacher::vlm::VlmConfig> {
    use descrl_teacher::vlm::{InputMode, VlmConfig};
    let (Some(url), Some(model)) = (&a.vlm_url, &a.vlm_model) else {
        anyhow::bail!("--backend vlm needs --vlm-url URL and --vlm-model NAME");
    };
    let mut c = VlmConfig::new(url.clone(), model.clone());
    c.api_key_env = a.vlm_api_key_env.clone();
    c.input_mode = match a.vlm_input.as_str() {
        "scene-text" => InputMode::SceneText,
        _ => InputMode::Images,
    };
    c.max_tokens = a.vlm_max_tokens;
    c.max_concurrency = a.vlm_concurrency;
    c.timeout_s = a.vlm_timeout_s;
    c.frame_height = a.frame_size;
    c.frame_width = a.frame_size;
    c.validate()?;
    Ok(c)
}

fn serve(a: &ServeArgs) -> anyhow::Result<()> {
    use descrl_teacher::service::{adgen::AdgenBackend, batcher, grpc::TeacherService};
    if a.max_batch == 0 {
        anyhow::bail!("--max-batch must be >= 1");
    }
    if !(a.max_delay_ms >= 0.0 && a.max_delay_ms.is_finite()) {
        anyhow::bail!("--max-delay-ms must be >= 0, got {}", a.max_delay_ms);
    }
    if let Some(addr) = a.metrics_addr {
        metrics_exporter_prometheus::PrometheusBuilder::new()
            .with_http_listener(addr)
            .add_global_label("service", "teacher")
            .install()
            .with_context(|| format!("cannot serve metrics on {addr}"))?;
    }
    let device = a.torch.device()?;
    let threads = a.torch.threads(1);
    let dir = a.checkpoint.clone();
    let config = batcher::BatcherConfig {
        max_batch: a.max_batch,
        max_delay: std::time::Duration::from_secs_f64(a.max_delay_ms / 1000.0),
        queue: a.queue,
        cache_entries: a.cache,
    };
    let batcher = match a.backend.as_str() {
        "vlm" => {
            let vc = vlm_config(a)?;
            batcher::Batcher::start(config, move || {
                descrl_teacher::service::vlm_backend::VlmBackend::new(vc)
            })?
        }
        _ => batcher::Batcher::start(config, move || {
            tch::set_num_threads(threads);
            AdgenBackend::load(&dir, device)
                .with_context(|| format!("the ADGenerator checkpoint {}", dir.display()))
        })?,
    };
    let spec = batcher.spec();
    let worker = batcher.clone();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let shm_stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let shm = match &a.shm_prefix {
        Some(prefix) => {
            let t = descrl_teacher::service::shm::spawn(
                descrl_transport::shm::ShmConfig::new(prefix.clone()),
                batcher.clone(),
                runtime.handle().clone(),
                shm_stop.clone(),
            )
            .with_context(|| {
                format!("cannot serve label requests over shared memory `{prefix}`")
            })?;
            eprintln!("descrl-teacher: serving label requests over iceoryx2 at shm://{prefix}");
            Some(t)
        }
        None => None,
    };
    let security = descrl_security::Security::from_args(&a.security)?;
    security.check_bind("descrl-teacher", a.addr)?;
    anyhow::ensure!(
        a.max_streams_per_host >= 1 && a.max_streams_per_connection >= 1,
        "--max-streams-per-host and --max-streams-per-connection must be >= 1"
    );
    anyhow::ensure!(
        a.shutdown_grace_s >= 0.0 && a.shutdown_grace_s.is_finite(),
        "--shutdown-grace-s must be >= 0, got {}",
        a.shutdown_grace_s
    );
    let grace = std::time::Duration::from_secs_f64(a.shutdown_grace_s);
    let builder = security.server_builder()?;
    let auth = security.server_auth("teacher");
    let stopped = std::sync::Arc::new(tokio::sync::Notify::new());
    let stopped_signal = stopped.clone();
    let served = runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.addr)
            .await
            .with_context(|| format!("cannot listen on {}", a.addr))?;
        eprintln!(
            "descrl-teacher: serving Teacher on {} (backend {}, frames {}×{} px, up to {} per window)",
            listener.local_addr()?,
            batcher.backend(),
            spec.resolution,
            spec.resolution,
            spec.max_frames
        );
        let stop = async {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                .expect("SIGTERM handler");
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            eprintln!("descrl-teacher: stopping");
            stopped_signal.notify_one();
        };
        let svc = descrl_proto::v1::teacher_server::TeacherServer::new(
            TeacherService::new(batcher).with_max_streams_per_host(a.max_streams_per_host),
        )
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        // Streams per connection bounded, and a peer that stops answering pings is
        // dropped (its requests' slots come back).
        let mut builder = builder
            .max_concurrent_streams(Some(a.max_streams_per_connection))
            .http2_keepalive_interval(Some(std::time::Duration::from_secs(20)))
            .http2_keepalive_timeout(Some(std::time::Duration::from_secs(20)))
            .tcp_keepalive(Some(std::time::Duration::from_secs(60)));
        let serving = builder
            .add_service(tonic::service::interceptor::InterceptedService::new(svc, auth))
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                stop,
            );
        // A stream whose requests wait on a slow backend would hold the graceful
        // shutdown open until they are answered: after the grace, stop without them.
        tokio::select! {
            r = serving => r?,
            _ = async {
                stopped.notified().await;
                tokio::time::sleep(grace).await;
            } => eprintln!(
                "descrl-teacher: streams still open {:.1} s after the stop; closing them unanswered",
                grace.as_secs_f64()
            ),
        }
        anyhow::Ok(())
    });
    shm_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(t) = shm {
        let _ = t.join();
    }
    if !worker.shutdown_within(grace) {
        eprintln!(
            "descrl-teacher: a batch is still with the backend {:.1} s after the stop; exiting without its answers",
            grace.as_secs_f64()
        );
        runtime.shutdown_background();
        served?;
        std::process::exit(0);
    }
    served
}

#[derive(clap::Args)]
struct DatasetArgs {
    /// Run config (TOML) whose task, sensors, descrl.variant / k and ADPredictor the
    /// dataset is for, e.g. configs/pdescrl-tiny.toml.
    #[arg(long)]
    config: PathBuf,
    /// Override a config field, TOML syntax: --set descrl.variant="future" (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// ADGenerator checkpoint directory.
    #[arg(long, default_value = "models/adgen-tiny")]
    checkpoint: PathBuf,
    /// Dataset directory (created; an unfinished one is resumed).
    #[arg(long)]
    out: PathBuf,
    /// Scene split of the episodes: train, or val / test for a held-out set.
    #[arg(long, default_value = "train", value_parser = ["train", "val", "test"])]
    split: String,
    /// Samples in all.
    #[arg(long, default_value_t = 20_000)]
    samples: usize,
    /// Samples per shard.
    #[arg(long, default_value_t = 2_000)]
    shard_samples: usize,
    /// A sample every this many steps of an episode.
    #[arg(long, default_value_t = 2)]
    stride: usize,
    /// Envs stepped side by side.
    #[arg(long, default_value_t = 8)]
    num_envs: usize,
    /// Soft targets per token stored (0: hard labels only).
    #[arg(long, default_value_t = 5)]
    soft_top_k: usize,
    /// Seed of the episodes and the sampled steps.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Windows labelled per ADGenerator batch.
    #[arg(long, default_value_t = 64)]
    label_batch: usize,
    #[command(flatten)]
    torch: Torch,
    #[command(flatten)]
    output: Output,
}

fn build_dataset(a: &DatasetArgs) -> anyhow::Result<()> {
    use descrl_teacher::pretrain_data::{build, BuildOptions};
    let config = descrl_rl::RunConfig::load(&a.config, &a.overrides)
        .with_context(|| format!("config {}", a.config.display()))?;
    let split = descrl_sim::split::Split::from_name(&a.split)?;
    let device = a.torch.device()?;
    tch::set_num_threads(a.torch.threads(2));
    let options = BuildOptions {
        split,
        samples: a.samples,
        shard_samples: a.shard_samples,
        stride: a.stride,
        num_envs: a.num_envs,
        soft_top_k: a.soft_top_k,
        seed: a.seed,
        label_batch: a.label_batch,
    };
    let start = std::time::Instant::now();
    let report = build(&config, &a.checkpoint, &a.out, &options, device, |s, of| {
        eprintln!(
            "[{:7.1}s] shard {}/{of}: {} samples from {} episodes, {:.1} MB, crc32 {:08x}",
            start.elapsed().as_secs_f64(),
            s.index + 1,
            s.samples,
            s.episodes,
            s.bytes as f64 / 1e6,
            s.crc32
        );
    })?;
    eprintln!(
        "descrl-teacher: {} holds {} samples in {} shards ({} kept, {} built, {} of them corrupt before; {} labels refused), {:.1} MB",
        a.out.display(),
        report.samples,
        report.shards,
        report.kept,
        report.built,
        report.rebuilt_corrupt,
        report.refused_labels,
        report.bytes as f64 / 1e6
    );
    if a.output.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Checkpoint directory to write (model.safetensors, config.json, vocab.json).
    #[arg(long)]
    out: PathBuf,
    /// A JSON spec (the `spec` of a checkpoint's config.json has this form); default:
    /// the tiny preset.
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Training steps (overrides the spec).
    #[arg(long)]
    steps: Option<usize>,
    /// Training samples (overrides the spec).
    #[arg(long)]
    train_samples: Option<usize>,
    /// Held-out samples (overrides the spec).
    #[arg(long)]
    val_samples: Option<usize>,
    /// Evaluate every this many steps (overrides the spec).
    #[arg(long)]
    eval_every: Option<usize>,
    /// Seed of the weights and the batch order (overrides the spec).
    #[arg(long)]
    seed: Option<u64>,
    /// Which evaluated weights to write (overrides the spec; the tiny preset keeps
    /// the best held-out BLEU-4).
    #[arg(long, value_enum)]
    keep: Option<train::Keep>,
    #[command(flatten)]
    torch: Torch,
    #[command(flatten)]
    output: Output,
}

fn train_generator(a: &TrainArgs) -> anyhow::Result<()> {
    let mut spec = match &a.spec {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            serde_json::from_str::<GeneratorSpec>(&text)
                .with_context(|| format!("{} is not a generator spec", p.display()))?
        }
        None => GeneratorSpec::tiny(),
    };
    if let Some(n) = a.steps {
        spec.steps = n;
    }
    if let Some(n) = a.train_samples {
        spec.train.samples = n;
    }
    if let Some(n) = a.val_samples {
        spec.val.samples = n;
    }
    if let Some(n) = a.eval_every {
        spec.eval_every = n;
    }
    if let Some(s) = a.seed {
        spec.seed = s;
    }
    if let Some(k) = a.keep {
        spec.keep = k;
    }
    spec.eval_every = spec.eval_every.max(1);
    let device = a.torch.device()?;
    tch::set_num_threads(a.torch.threads(2));
    let report = train::train(&spec, device, &a.out, |r| {
        eprintln!(
            "[{:7.1}s] step {:6}  train CE {:.3}  val CE {:.3}  token acc {:.3}  BLEU-4 {:.3}  (p1..p4 {:.2} {:.2} {:.2} {:.2}; {} examples)",
            r.elapsed_s,
            r.step,
            r.train_ce,
            r.val_ce,
            r.val_token_accuracy,
            r.val_bleu4,
            r.val_precisions[0],
            r.val_precisions[1],
            r.val_precisions[2],
            r.val_precisions[3],
            r.val_examples
        );
    })?;
    for c in report.captions.iter().take(4) {
        eprintln!("  generated: {}\n  reference: {}", c.generated, c.reference);
    }
    eprintln!(
        "descrl-teacher: wrote {} (the weights of step {}, --keep {:?})",
        a.out.display(),
        report.step,
        spec.keep
    );
    if a.output.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

/// Where torch runs: the flags of every subcommand that runs a network on a device.
#[derive(clap::Args)]
struct Torch {
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Torch intra-op threads (default: 1 to serve, 2 to train and build datasets).
    #[arg(long)]
    threads: Option<i32>,
}

impl Torch {
    /// The `--device` flag as a torch device.
    fn device(&self) -> anyhow::Result<tch::Device> {
        self.device
            .parse::<DeviceSpec>()?
            .resolve()
            .context("--device")
    }

    /// `--threads`, or the subcommand's default; at least 1.
    fn threads(&self, default: i32) -> i32 {
        self.threads.unwrap_or(default).max(1)
    }
}

/// How a report is printed.
#[derive(clap::Args)]
struct Output {
    /// Print the report as JSON on stdout (bench: one object per line).
    #[arg(long)]
    json: bool,
}

fn main() {
    descrl_transport::init_tracing();
    // Freed activations stay in the process for the next step (see the function).
    descrl_model::device::keep_freed_tensor_memory();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::TrainGenerator(a) => train_generator(a),
        Command::Serve(a) => serve(a),
        Command::BuildDataset(a) => build_dataset(a),
        Command::Bench(a) => {
            descrl_teacher::service::bench::run(&descrl_teacher::service::bench::BenchConfig {
                checkpoint: a.checkpoint.clone(),
                batches: a.batches.clone(),
                frames: a.frames,
                windows: a.windows,
                soft_top_k: a.soft_top_k,
                requests: a.requests,
                threads: a.threads,
                json: a.output.json,
            })
        }
    };
    if let Err(e) = result {
        eprintln!("descrl-teacher: error: {e:#}");
        std::process::exit(1);
    }
}
