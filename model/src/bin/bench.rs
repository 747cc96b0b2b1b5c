//! `descrl-model-bench`: forward+backward samples/s of one DescRL training step (the
//! policy, the ADPredictor's teacher-forced CE and the goal descriptor's losses) on CPU, side by side with
//! the same network in PyTorch (`bench/twin.py`, same threads, batch and inputs), as
//! a ratio rust/pytorch (target >= 1.0: Rust must not add overhead to libtorch).
//!
//!     descrl-model-bench --preset tiny --preset paper --threads 2 --json
//!
//! The twin needs the `full` torch install (`scripts/setup-torch.sh full`); without a
//! Python that can `import torch` the Rust numbers are reported alone.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use descrl_model::goal_descriptor::goal_losses;
use descrl_model::loss::ce_hard;
use descrl_model::obs::{names, ObsTensors};
use descrl_model::{Policy, PolicyConfig, PolicyInput};
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};
use tch::{nn, Device, Kind, Tensor};

#[derive(Parser, Debug)]
#[command(about = "Forward+backward samples/s of the DescRL policy, Rust (tch) vs PyTorch")]
struct Args {
    /// Presets to run: tiny, paper (repeatable).
    #[arg(long = "preset", default_values = ["tiny", "paper"])]
    presets: Vec<String>,
    /// Samples per step.
    #[arg(long, default_value_t = 8)]
    batch: i64,
    /// Memory window (steps per sample).
    #[arg(long, default_value_t = 8)]
    window: i64,
    /// Description length (tokens).
    #[arg(long, default_value_t = 16)]
    words: i64,
    /// Sensor resolution (frames are resized to the preset's input size).
    #[arg(long, default_value_t = 64)]
    resolution: i64,
    /// libtorch intra-op threads, for both sides.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    #[arg(long, default_value_t = 10)]
    iters: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Rounds per preset, Rust and the twin alternating within each (the figures are
    /// medians over rounds; the ratio is the median of the rounds' ratios).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Skip the PyTorch twin.
    #[arg(long)]
    no_twin: bool,
    /// One JSON object per preset on stdout.
    #[arg(long)]
    json: bool,
}

fn config(preset: &str) -> Result<PolicyConfig> {
    let mut c = match preset {
        "tiny" => PolicyConfig::tiny(),
        "paper" => PolicyConfig::savi(),
        other => bail!("preset `{other}`: allowed are tiny, paper"),
    };
    // The twin trains the category head too.
    c.goal_descriptor.freeze_category = false;
    Ok(c)
}

fn spec(r: usize) -> ObsSpec {
    let f = |n: &str, s: &[usize], d| FieldSpec::new(n, s, d, false, "");
    ObsSpec {
        fields: vec![
            f(names::POSE, &[4], DType::F32),
            f(names::PREV_ACTION, &[1], DType::I64),
            f(names::RGB, &[r, r, 3], DType::U8),
            f(names::DEPTH, &[r, r, 1], DType::F32),
            f(names::SPECTROGRAM, &[2, 65, 26], DType::F32),
        ],
    }
}

fn rust_samples_per_s(a: &Args, preset: &str) -> Result<(f64, i64)> {
    tch::manual_seed(0);
    let c = config(preset)?;
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = Policy::new(&vs.root(), &c, &spec(a.resolution as usize))?;
    let (b, m, r) = (a.batch, a.window, a.resolution);
    let f = (Kind::Float, Device::Cpu);
    let mut obs = ObsTensors::default();
    obs.insert(
        names::RGB,
        Tensor::randint(256, [b, m, r, r, 3], (Kind::Uint8, Device::Cpu)),
    );
    obs.insert(names::DEPTH, Tensor::rand([b, m, r, r, 1], f));
    obs.insert(
        names::SPECTROGRAM,
        Tensor::rand([b, m, 2, 65, 26], f).log1p(),
    );
    obs.insert(
        names::PREV_ACTION,
        Tensor::randint(5, [b, m, 1], (Kind::Int64, Device::Cpu)),
    );
    obs.insert(names::POSE, Tensor::rand([b, m, 4], f));
    let mask = Tensor::ones([b, m], (Kind::Bool, Device::Cpu));
    let words = Tensor::randint_low(
        4,
        c.ad_predictor.vocab_size,
        [b, a.words],
        (Kind::Int64, Device::Cpu),
    );
    let actions = Tensor::randint(4, [b], (Kind::Int64, Device::Cpu));
    let goal = Tensor::rand([b * m, 2], f);
    let gcat = Tensor::randint(21, [b * m], (Kind::Int64, Device::Cpu));
    let all_b = Tensor::ones([b], (Kind::Bool, Device::Cpu));
    let all_bm = Tensor::ones([b * m], (Kind::Bool, Device::Cpu));
    let step = || -> Result<()> {
        for v in vs.trainable_variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let out = policy.forward(
            &PolicyInput::Window {
                obs: &obs,
                mask: &mask,
            },
            true,
        )?;
        let logits = policy.describe_logits(&out, &words, true)?;
        let pred = out.goal.as_ref().context("goal descriptor output")?;
        let (l, cat) = goal_losses(pred, &goal, &gcat, &all_bm);
        let loss = out.logits.cross_entropy_for_logits(&actions)
            + out.value.square().mean(Kind::Float)
            + ce_hard(&logits, &words, &all_b) * 0.1
            + l
            + cat;
        loss.backward();
        Ok(())
    };
    for _ in 0..a.warmup {
        step()?;
    }
    let t0 = Instant::now();
    for _ in 0..a.iters {
        step()?;
    }
    let params: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    Ok((
        (b as usize * a.iters) as f64 / t0.elapsed().as_secs_f64(),
        params,
    ))
}

fn twin(a: &Args, preset: &str) -> Result<serde_json::Value> {
    let python = std::env::var("DESCRL_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../bench/twin.py");
    let out = std::process::Command::new(&python)
        .arg(script)
        .args(["--preset", preset, "--json"])
        .args([
            "--batch",
            &a.batch.to_string(),
            "--window",
            &a.window.to_string(),
        ])
        .args([
            "--words",
            &a.words.to_string(),
            "--resolution",
            &a.resolution.to_string(),
        ])
        .args([
            "--threads",
            &a.threads.to_string(),
            "--iters",
            &a.iters.to_string(),
            "--warmup",
            &a.warmup.to_string(),
        ])
        .output()
        .with_context(|| format!("running {python} {script}"))?;
    if !out.status.success() {
        bail!(
            "{python} {script} failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    serde_json::from_slice(&out.stdout).context("the twin's JSON")
}

fn main() -> Result<()> {
    let a = Args::parse();
    descrl_model::device::cap_onednn_isa();
    descrl_model::device::keep_freed_tensor_memory();
    tch::set_num_threads(a.threads);
    tch::set_num_interop_threads(1);
    for preset in &a.presets {
        let mut rusts = Vec::new();
        let mut torches = Vec::new();
        let mut ratios = Vec::new();
        let mut params = 0;
        let mut note = None;
        for _ in 0..a.repeats.max(1) {
            let (rust, p) = rust_samples_per_s(&a, preset)?;
            params = p;
            rusts.push(rust);
            if a.no_twin || note.is_some() {
                continue;
            }
            match twin(&a, preset) {
                Err(e) => note = Some(format!("twin skipped: {e:#}")),
                Ok(t) if t["params"].as_i64() != Some(params) => {
                    note = Some(format!(
                        "parameter counts differ: rust {params}, pytorch {:?}",
                        t["params"].as_i64()
                    ))
                }
                Ok(t) => {
                    if let Some(torch) = t["samples_per_s"].as_f64() {
                        torches.push(torch);
                        ratios.push(rust / torch);
                    }
                }
            }
        }
        let rust = median(&rusts).unwrap_or(0.0);
        let torch = median(&torches);
        let ratio = median(&ratios);
        let row = serde_json::json!({
            "preset": preset, "batch": a.batch, "window": a.window, "words": a.words,
            "threads": a.threads, "iters": a.iters, "repeats": a.repeats, "params": params,
            "rust_samples_per_s": rust, "pytorch_samples_per_s": torch,
            "ratio_rust_over_pytorch": ratio, "note": note,
            "rounds": {"rust": rusts, "pytorch": torches, "ratio": ratios},
        });
        if a.json {
            println!("{row}");
        } else {
            println!(
                "{preset:>6}: rust {rust:8.2} samples/s | pytorch {} | ratio {}{}",
                torch.map_or("-".into(), |t| format!("{t:8.2} samples/s")),
                ratio.map_or("-".into(), |r| format!("{r:.3}")),
                note.map_or(String::new(), |n| format!("  ({n})"))
            );
        }
    }
    Ok(())
}

/// The median of `v` (None when empty).
fn median(v: &[f64]) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => None,
        n if n % 2 == 1 => Some(s[n / 2]),
        n => Some((s[n / 2 - 1] + s[n / 2]) / 2.0),
    }
}
