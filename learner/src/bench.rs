//! `descrl-learner bench`: the learner's update (PPO, and λ·CE when the config trains
//! on descriptions) on real segments from the embedded simulator, timed over several
//! updates, next to what the same libtorch reaches on a large f32 matrix multiply
//! with the same threads. The segments are collected once with the fresh agent; when
//! the network has an ADPredictor, every `--label-stride`-th step of each env gets a
//! synthetic description (random words, 8 to `max_len` tokens), so the CE pass costs
//! what it costs with a teacher. The KL guard is off, so every update takes all its
//! minibatch steps. With `--set run.init_from=RUN_DIR` the segments are collected
//! with that run's weights (a trained policy's batches: its episode lengths, and how
//! many of its steps are silent, which the audio CNN does not run on one by one).
//!
//! The update's floating-point operations are counted from the layers' shapes
//! (`descrl_model::flops`: convolutions, linear layers, attention products; backward
//! = 2× forward): every epoch's forward + backward over the batch (the ADPredictor on
//! the labelled steps), and the forward pass without gradients over the batch with
//! which an update starts (the policy its KL guard and statistics measure from).

use std::time::Instant;

use anyhow::Context;
use descrl_proto::v1::LabelSlots;
use descrl_rl::{RunConfig, Trainer};
use descrl_transport::tensor::{from_i64, from_u8};
use serde_json::json;
use tch::{Device, Kind, Tensor};

/// `descrl-learner bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long)]
    pub config: std::path::PathBuf,
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Timed updates (after one untimed warm-up update).
    #[arg(long, default_value_t = 5)]
    pub updates: usize,
    /// A synthetic description every this many steps of each env (default: the
    /// config's `descrl.label_stride`; 1 = every step).
    #[arg(long)]
    pub label_stride: Option<usize>,
    /// One JSON object on stdout instead of the text lines.
    #[arg(long)]
    pub json: bool,
}

pub fn command(args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.updates >= 1, "--updates must be >= 1");
    let mut config = RunConfig::load(&args.config, &args.overrides)
        .with_context(|| format!("config {}", args.config.display()))?;
    config.ppo.target_kl = 0.0;
    let stride = args
        .label_stride
        .unwrap_or(config.descrl.label_stride as usize);
    anyhow::ensure!(stride >= 1, "--label-stride must be >= 1");
    tch::set_num_threads(config.learner.torch_threads);
    tch::manual_seed(config.run.seed as i64);
    let mut agent = crate::run_dir::new_agent(&config)?;
    if let Some(dir) = &config.run.init_from {
        descrl_rl::pretrain::init_from(&mut agent, std::path::Path::new(dir))?;
    }
    let segments = collect(&config, &agent, stride)?;
    let silent = silent_share(&segments);
    let mut trainer = Trainer::new(agent, config.clone());
    let mut times = Vec::with_capacity(args.updates);
    // The batch's steps and the labelled ones L_CE trained on, as the update counts them.
    let (mut steps, mut labelled) = (0, 0);
    for i in 0..=args.updates {
        let t = Instant::now();
        let stats = trainer.update(&segments)?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
        (steps, labelled) = (stats.batch_steps, stats.labelled_steps);
    }
    let update_s = median(&mut times);
    let passes_per_s = (steps * config.ppo.epochs as u64) as f64 / update_s;
    let peak = matmul_gflops(1024, 10, trainer.agent.device());
    let flops = trainer.agent.forward_flops();
    let update_flops = flops.map(|f| {
        let epochs = config.ppo.epochs as f64;
        3.0 * epochs * (steps as f64 * f.policy() + labelled as f64 * f.ad_predictor)
            + steps as f64 * f.policy()
    });
    let gflops = update_flops.map(|x| x / update_s / 1e9);
    let out = json!({
        "config": args.config.display().to_string(),
        "threads": config.learner.torch_threads,
        "batch_steps": steps,
        "labelled_steps": labelled,
        "label_stride": stride,
        "silent_share": silent,
        "epochs": config.ppo.epochs,
        "minibatches": config.ppo.minibatches,
        "updates": args.updates,
        "update_s_median": update_s,
        "update_s": times,
        "samples_per_s": steps as f64 / update_s,
        "sample_passes_per_s": passes_per_s,
        "matmul_1024_gflops": peak,
        "forward_mflop_per_step": flops.map(|f| json!({
            "encoders": f.encoders / 1e6,
            "memory_and_heads": f.memory_and_heads / 1e6,
            "ad_predictor_per_label": f.ad_predictor / 1e6,
        })),
        "update_gflop": update_flops.map(|x| x / 1e9),
        "update_gflops_per_s": gflops,
        "share_of_matmul_peak": gflops.map(|g| g / peak),
    });
    if args.json {
        println!("{out}");
    } else {
        print_text(&out);
    }
    Ok(())
}

/// The bench's two text lines, from its JSON object.
fn print_text(o: &serde_json::Value) {
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let peak = f(&o["matmul_1024_gflops"]);
    println!(
        "update of {} steps ({} labelled, {:.0} % silent), {} epochs x {} minibatches, {} threads: median {:.3} s ({:.0} samples/s, {:.0} sample passes/s); f32 matmul 1024^3: {peak:.1} GFLOP/s",
        o["batch_steps"],
        o["labelled_steps"],
        100.0 * o["silent_share"].as_f64().unwrap_or(0.0),
        o["epochs"],
        o["minibatches"],
        o["threads"],
        f(&o["update_s_median"]),
        f(&o["samples_per_s"]),
        f(&o["sample_passes_per_s"]),
    );
    let per_step = &o["forward_mflop_per_step"];
    if let (false, Some(g)) = (per_step.is_null(), o["update_gflops_per_s"].as_f64()) {
        println!(
            "forward per step: encoders {:.2} MFLOP, memory and heads {:.2}, ADPredictor {:.2} per label; the update: {:.1} GFLOP at {g:.1} GFLOP/s = {:.0} % of the matmul's",
            f(&per_step["encoders"]),
            f(&per_step["memory_and_heads"]),
            f(&per_step["ad_predictor_per_label"]),
            o["update_gflop"].as_f64().unwrap_or(0.0),
            100.0 * g / peak,
        );
    }
}

/// `learner.segments_per_update` segments of `actor.num_envs × actor.segment_steps`,
/// as that many actors would send them, with synthetic labels when the network has
/// an ADPredictor.
fn collect(
    config: &RunConfig,
    agent: &descrl_rl::Agent,
    stride: usize,
) -> anyhow::Result<Vec<descrl_proto::v1::Segment>> {
    let mut out = Vec::new();
    for (i, mut c) in crate::sync::collectors(config, agent)?
        .into_iter()
        .enumerate()
    {
        let i = i as u64;
        let mut seg = c.collect(agent, i + 1, 1)?;
        if let Some((vocab, max_len)) = agent.ad_dims() {
            seg.labels = Some(synthetic_labels(
                config.actor.segment_steps as usize,
                config.actor.num_envs,
                vocab,
                max_len,
                stride,
                i,
            )?);
        }
        out.push(seg);
    }
    Ok(out)
}

/// Descriptions of random words on every `stride`-th step of each env (staggered
/// across envs as the actors' are), 8 to `max_len` tokens, EOS last.
fn synthetic_labels(
    steps: usize,
    envs: usize,
    vocab: i64,
    max_len: i64,
    stride: usize,
    salt: u64,
) -> anyhow::Result<LabelSlots> {
    let l = max_len as usize;
    let mut ids = vec![0i64; steps * envs * l];
    let mut mask = vec![0u8; steps * envs * l];
    let mut rng = descrl_sim::rng::mix_seed(0x1abe1, salt);
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    for t in 0..steps {
        for b in 0..envs {
            if (t + b) % stride != 0 {
                continue;
            }
            let n = (8 + next() as usize % l.saturating_sub(7).max(1)).min(l);
            let at = (t * envs + b) * l;
            for j in 0..n {
                ids[at + j] = if j + 1 == n {
                    descrl_model::vocab::EOS
                } else {
                    4 + (next() % (vocab as u64 - 4)) as i64
                };
                mask[at + j] = 1;
            }
        }
    }
    let shape = [steps, envs, l];
    Ok(LabelSlots {
        token_ids: Some(from_i64(&shape, &ids)?),
        mask: Some(from_u8(&shape, &mask)?),
        soft_ids: None,
        soft_probs: None,
    })
}

/// The share of the segments' steps whose spectrogram is silent (all zeros); None
/// without a spectrogram.
fn silent_share(segments: &[descrl_proto::v1::Segment]) -> Option<f64> {
    let (mut silent, mut all) = (0usize, 0usize);
    for seg in segments {
        let spec = seg
            .observations
            .iter()
            .find(|nt| nt.name == descrl_model::obs::names::SPECTROGRAM)?
            .tensor
            .as_ref()?;
        let per_step = spec.shape.iter().skip(2).product::<u64>() as usize * 4;
        for step in spec.bytes.chunks(per_step.max(1)) {
            all += 1;
            silent += step
                .chunks(4)
                .all(|f| f32::from_le_bytes([f[0], f[1], f[2], f[3]]) == 0.0)
                as usize;
        }
    }
    (all > 0).then(|| silent as f64 / all as f64)
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// GFLOP/s of an `n × n × n` f32 matrix multiply through libtorch on `device`, the
/// update's (median of `reps`; reading one element back waits for the device).
fn matmul_gflops(n: i64, reps: usize, device: Device) -> f64 {
    let _guard = tch::no_grad_guard();
    let a = Tensor::randn([n, n], (Kind::Float, device));
    let b = Tensor::randn([n, n], (Kind::Float, device));
    let _ = a.mm(&b);
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            let c = a.mm(&b);
            let _ = c.double_value(&[0, 0]);
            t.elapsed().as_secs_f64()
        })
        .collect();
    2.0 * (n * n * n) as f64 / median(&mut times) / 1e9
}
