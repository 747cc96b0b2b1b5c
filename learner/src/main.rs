//! `descrl-learner`: the learner service (docs/ARCHITECTURE.md §1). It serves the `Learner` gRPC
//! service and the run's iceoryx2 services, checks every segment, runs PPO + λ·CE
//! updates, broadcasts weights, checkpoints, evaluates and exports metrics.
//!
//! `descrl-learner sync` runs the same rollout and update code in one process,
//! alternating (the baseline the distributed run is measured against).

mod bench;
mod collapse;
mod describe;
mod eval;
mod experiment;
mod metrics_export;
mod plot;
mod pretrain;
mod pretrain_goal;
mod probe;
mod report;
mod run_dir;
mod schedule;
mod serve;
mod sync;

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use descrl_rl::RunConfig;

/// The DescRL learner.
#[derive(Parser)]
#[command(name = "descrl-learner", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// What every subcommand that trains needs.
#[derive(clap::Args, Clone)]
pub struct RunArgs {
    /// Run config (TOML), e.g. configs/cartpole.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl, config.toml, summary.json.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Override a config field, TOML syntax: --set ppo.lr=3e-4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Shorthand for --set run.seed=N.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Shorthand for --set run.total_env_steps=N.
    #[arg(long)]
    pub total_env_steps: Option<u64>,
    /// Continue from the newest good checkpoint in <run-dir>/checkpoints.
    #[arg(long)]
    pub resume: bool,
    /// Serve Prometheus metrics here (e.g. 127.0.0.1:9100); off when absent.
    #[arg(long)]
    pub metrics_addr: Option<std::net::SocketAddr>,
    /// Stop after this many minutes of wall time (final checkpoint and evaluation
    /// as at the end of `run.total_env_steps`).
    #[arg(long, value_parser = positive_minutes)]
    pub max_wall_min: Option<f64>,
    /// Print a progress line at most every this many seconds.
    #[arg(long, default_value_t = 5.0)]
    pub progress_every_s: f64,
}

fn positive_minutes(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(m) if m.is_finite() && m > 0.0 => Ok(m),
        _ => Err(format!("expected minutes > 0 (e.g. 29.5), got `{s}`")),
    }
}

impl RunArgs {
    /// The config with every override applied, validated.
    pub fn config(&self) -> anyhow::Result<RunConfig> {
        let mut ov = self.overrides.clone();
        if let Some(s) = self.seed {
            ov.push(format!("run.seed={s}"));
        }
        if let Some(n) = self.total_env_steps {
            ov.push(format!("run.total_env_steps={n}"));
        }
        Ok(RunConfig::load(&self.config, &ov)?)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Serve actors (gRPC and shared memory) and train on their segments.
    Train {
        #[command(flatten)]
        run: RunArgs,
        /// gRPC address actors connect to.
        #[arg(long, default_value = "127.0.0.1:50051")]
        grpc_addr: std::net::SocketAddr,
        /// Prefix of this run's iceoryx2 services (default: descrl/<pid>).
        #[arg(long)]
        shm_prefix: Option<String>,
        /// Do not open the shared-memory services (gRPC actors only).
        #[arg(long)]
        no_shm: bool,
        /// Book every segment's receipt and fate in <run-dir>/journal.jsonl, one line
        /// each, appended (it outlives a kill; `descrl-soak` balances it against the
        /// actors' journals).
        #[arg(long)]
        journal: bool,
        #[command(flatten)]
        security: descrl_security::SecurityArgs,
    },
    /// Act and learn in one process, alternating: the synchronous baseline.
    Sync {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Evaluate a checkpoint, or the Random baseline, on the config's episode sets;
    /// prints one JSON line per split and writes per-episode logs under <out>/eval.
    Eval {
        #[command(flatten)]
        args: eval::EvalArgs,
    },
    /// Play episodes with a trained agent and write, per step, its ADPredictor's
    /// description into the episode log and onto each episode's top-down map.
    Describe {
        #[command(flatten)]
        args: describe::DescribeArgs,
    },
    /// Step 1 (PT): train the ADPredictor, the encoders and the shared transformer on
    /// a `descrl-teacher build-dataset` set, without RL; step 2 starts from the output
    /// with `--set run.init_from=DIR`.
    Pretrain {
        #[command(flatten)]
        args: pretrain::PretrainArgs,
    },
    /// SAVi's pre-training of the goal descriptor's category classifier: its audio CNN
    /// and category head learn the goal's category from audible spectrograms (train
    /// scenes, scored on val scenes), nothing else moves; step 2 starts from the output
    /// with `--set run.init_from=DIR` and `goal_descriptor.freeze_category` keeps it.
    PretrainGoal {
        #[command(flatten)]
        args: pretrain_goal::PretrainGoalArgs,
    },
    /// Run a checkpoint's network (or a pretrain output's) on two segments of its
    /// embedded env and write the second one's observations, start state, logits,
    /// values and action probabilities (OUT/probe.safetensors) and what network it is
    /// (OUT/model.json): the reference a reader outside Rust checks itself against.
    Probe {
        #[command(flatten)]
        args: probe::ProbeArgs,
    },
    /// One of the paper's tables as a file: train every row × seed with the real
    /// services, then report means with 95 % bootstrap intervals over seeds.
    Experiment {
        #[command(flatten)]
        args: experiment::ExperimentArgs,
    },
    /// Draw learning curves (evaluation metrics against env steps) as a PNG.
    Plot {
        #[command(flatten)]
        args: plot::PlotArgs,
    },
    /// Time the learner's update on real segments (synthetic descriptions where the
    /// network has an ADPredictor) next to the f32 matmul peak of the same libtorch.
    Bench {
        #[command(flatten)]
        args: bench::BenchArgs,
    },
    /// Write a self-signed CA, server and client certificates and a token for one run
    /// (tests and small clusters): give the learner and teacher `--tls-cert
    /// DIR/server.pem --tls-key DIR/server.key`, every client `--tls-ca DIR/ca.pem`,
    /// and all of them `--token-file DIR/token` (add `--tls-client-ca DIR/ca.pem` on
    /// the servers and `--tls-cert DIR/client.pem --tls-key DIR/client.key` on the
    /// clients for mutual TLS).
    Certs {
        /// Directory to write into (created; existing files are never overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Names and addresses the servers are reached by (besides localhost and
        /// 127.0.0.1); repeat or comma-separate.
        #[arg(long = "host", value_delimiter = ',')]
        hosts: Vec<String>,
        /// Days the certificates are valid.
        #[arg(long, default_value_t = 365)]
        days: u32,
    },
    /// Check a config file and print it with every default filled in.
    CheckConfig {
        /// The run config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Overrides, `KEY=VALUE` with a TOML value (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
    },
}

fn certs(out: &std::path::Path, hosts: &[String], days: u32) -> anyhow::Result<()> {
    let set = descrl_security::self_signed(out, hosts, days)?;
    println!("CA (every client: --tls-ca):        {}", set.ca.display());
    println!(
        "server (learner, teacher, descrl-sim serve: --tls-cert / --tls-key): {} {}",
        set.server_cert.display(),
        set.server_key.display()
    );
    println!(
        "client, for mutual TLS (clients: --tls-cert / --tls-key; servers: --tls-client-ca the CA): {} {}",
        set.client_cert.display(),
        set.client_key.display()
    );
    println!(
        "token (everyone: --token-file or DESCRL_TOKEN_FILE): {}",
        set.token.display()
    );
    Ok(())
}

fn main() {
    // Before anything touches libtorch: oneDNN's AVX-512 convolution gradient
    // corrupted the heap (see the function).
    descrl_model::device::cap_onednn_isa();
    descrl_transport::init_tracing();
    // Freed activations stay in the process for the next step (see the function).
    descrl_model::device::keep_freed_tensor_memory();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Train {
            run,
            grpc_addr,
            shm_prefix,
            no_shm,
            journal,
            security,
        } => descrl_security::Security::from_args(&security)
            .map_err(anyhow::Error::from)
            .and_then(|security| {
                let listen = serve::Listen {
                    grpc_addr,
                    shm_prefix,
                    use_shm: !no_shm,
                    journal,
                    security,
                };
                serve::train(&run, listen)
            }),
        Command::Certs { out, hosts, days } => certs(&out, &hosts, days),
        Command::Sync { run } => sync::run(&run),
        Command::Eval { args } => eval::command(&args),
        Command::Describe { args } => describe::command(&args),
        Command::Experiment { args } => experiment::command(&args),
        Command::Plot { args } => plot::command(&args),
        Command::Bench { args } => bench::command(&args),
        Command::Pretrain { args } => pretrain::command(&args),
        Command::PretrainGoal { args } => pretrain_goal::command(&args),
        Command::Probe { args } => probe::command(&args),
        Command::CheckConfig { config, overrides } => RunConfig::load(&config, &overrides)
            .map(|c| print!("{}", c.to_toml()))
            .with_context(|| format!("config {}", config.display())),
    };
    if let Err(e) = result {
        eprintln!("descrl-learner: error: {e:#}");
        std::process::exit(1);
    }
}
