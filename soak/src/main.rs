//! `descrl-soak`: a chaos soak of the real services, and its ledger.
//!
//! Runs a learner (`--journal`), a teacher and actors over shared memory and gRPC
//! (each with `--journal`) for `--minutes`, injecting faults from a fixed `--seed`
//! (`driver`), then balances the journals segment by segment and label by label
//! (`ledger`) and writes `OUT/soak.md` and `OUT/soak.json`: the faults, the ledger,
//! the learner's lives and weight versions, resident memory, and whether training
//! went on rising. Exits 1 when the ledger does not balance, a weight version held a
//! NaN, or a service exited by itself. `scripts/soak` builds the binaries and runs it.

mod driver;
mod ledger;
mod procs;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use serde_json::{json, Value};

use driver::{Kind, Outcome, Settings};
use ledger::Ledger;

#[derive(Parser)]
#[command(name = "descrl-soak", version, about)]
struct Cli {
    /// Run config the learner trains.
    #[arg(long, default_value = "configs/pdescrl-tiny.toml")]
    config: PathBuf,
    /// Learner config overrides (repeatable), after the soak's own: checkpoints every
    /// 5 updates, no periodic evaluation, a step budget the soak does not reach.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// How long the soak runs.
    #[arg(long, default_value_t = 30.0)]
    minutes: f64,
    /// Seed of the fault schedule and its moments.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Faults of each kind.
    #[arg(long, default_value_t = 22)]
    faults_per_kind: usize,
    /// Actors over shared memory.
    #[arg(long, default_value_t = 2)]
    shm_actors: usize,
    /// Actors over gRPC.
    #[arg(long, default_value_t = 1)]
    grpc_actors: usize,
    /// The ADGenerator checkpoint the teacher serves.
    #[arg(long, default_value = "models/adgen-tiny")]
    teacher_checkpoint: PathBuf,
    /// Run without a teacher (a config without descriptions).
    #[arg(long)]
    no_teacher: bool,
    /// Where descrl-learner, descrl-actor and descrl-teacher are (default: next to
    /// this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Output directory (created): logs/, journals/, run/, soak.md, soak.json.
    #[arg(long)]
    out: PathBuf,
    /// Only balance the journals of the soak in --out (no run).
    #[arg(long)]
    ledger_only: bool,
}

fn main() {
    let cli = Cli::parse();
    match real_main(&cli) {
        Ok(true) => {}
        Ok(false) => std::process::exit(1),
        Err(e) => {
            eprintln!("descrl-soak: error: {e:#}");
            std::process::exit(2);
        }
    }
}

fn real_main(cli: &Cli) -> anyhow::Result<bool> {
    if cli.ledger_only {
        let ledger = read_ledger(&cli.out.join("run"), &cli.out.join("journals"))?;
        let md = ledger_md(&ledger);
        println!("{md}");
        return Ok(ledger.balances());
    }
    if cli.out.join("journals").exists() {
        anyhow::bail!(
            "{} already holds a soak (journals/); give a new --out",
            cli.out.display()
        );
    }
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the binary's directory")?
            .to_path_buf(),
    };
    let mut overrides = vec![
        "learner.checkpoint_every=5".to_string(),
        "eval.every=0".into(),
        "run.total_env_steps=1000000000".into(),
    ];
    overrides.extend(cli.overrides.iter().cloned());
    let settings = Settings {
        config: cli.config.clone(),
        overrides,
        minutes: cli.minutes,
        seed: cli.seed,
        out: cli.out.clone(),
        bin_dir,
        shm_actors: cli.shm_actors,
        grpc_actors: cli.grpc_actors,
        teacher_checkpoint: (!cli.no_teacher).then(|| cli.teacher_checkpoint.clone()),
        faults_per_kind: cli.faults_per_kind,
    };
    std::fs::create_dir_all(&cli.out)?;
    let outcome = driver::run(&settings)?;
    let ledger = read_ledger(&outcome.run_dir, &outcome.journals)?;
    let learning = learning(&outcome.run_dir.join("metrics.jsonl"));
    let mut md = format!(
        "# Chaos soak: {} for {:.0} min (seed {}); actors: {} over shared memory, {} over gRPC{}\n\n",
        cli.config.display(),
        cli.minutes,
        cli.seed,
        cli.shm_actors,
        cli.grpc_actors,
        if cli.no_teacher { ", no teacher" } else { ", a teacher (ADGenerator)" }
    );
    md += &faults_md(&outcome);
    md += &ledger_md(&ledger);
    md += &memory_md(&outcome);
    md += &learning_md(&learning);
    let ok = ledger.balances() && outcome.unexpected.is_empty();
    let _ = writeln!(
        md,
        "\n**{}**",
        if ok {
            "The ledger balances, no weight version held a NaN, no service exited by itself."
        } else {
            "FAILED: see the unaccounted entries, non-finite weights or unexpected exits above."
        }
    );
    std::fs::write(cli.out.join("soak.md"), &md)?;
    std::fs::write(
        cli.out.join("soak.json"),
        serde_json::to_string_pretty(&summary_json(&outcome, &ledger, &learning))?,
    )?;
    println!("{md}");
    Ok(ok)
}

fn read_ledger(run_dir: &Path, journals: &Path) -> anyhow::Result<Ledger> {
    let path = run_dir.join("journal.jsonl");
    let (learner, mut broken) = descrl_transport::journal::read(&path)
        .with_context(|| format!("the learner's journal {}", path.display()))?;
    let mut actors = Vec::new();
    for p in driver::actor_journals(journals) {
        let (events, b) = descrl_transport::journal::read(&p)?;
        broken += b;
        let name = p
            .file_stem()
            .map_or(String::new(), |s| s.to_string_lossy().into_owned());
        actors.push((name, events));
    }
    let mut ledger = ledger::balance(&learner, &actors);
    ledger.broken_lines = broken;
    Ok(ledger)
}

fn faults_md(o: &Outcome) -> String {
    let mut md = format!(
        "## Faults ({} in {:.0} s)\n\n| fault | count | down (s), mean | down (s), max |\n|---|---|---|---|\n",
        o.faults.len(),
        o.wall_s
    );
    for k in Kind::ALL {
        let d: Vec<f64> = o
            .faults
            .iter()
            .filter(|f| f.kind == k)
            .map(|f| f.down_s)
            .collect();
        if d.is_empty() {
            continue;
        }
        let _ = writeln!(
            md,
            "| `{}` | {} | {:.1} | {:.1} |",
            k.name(),
            d.len(),
            d.iter().sum::<f64>() / d.len() as f64,
            d.iter().cloned().fold(0.0, f64::max)
        );
    }
    let _ = writeln!(
        md,
        "\nExits no fault caused: {}\n",
        if o.unexpected.is_empty() {
            "none".to_string()
        } else {
            o.unexpected
                .iter()
                .map(|(n, t, how)| format!("{n} at {t:.0} s ({how})"))
                .collect::<Vec<_>>()
                .join("; ")
        }
    );
    md
}

fn ledger_md(l: &Ledger) -> String {
    let mut md = format!(
        "## Segments: {} made by the actors\n\n| what became of them | segments |\n|---|---|\n",
        l.made
    );
    for (k, n) in &l.segments {
        let _ = writeln!(md, "| {k} | {n} |");
    }
    let _ = writeln!(md, "| **unaccounted** | **{}** |", l.unaccounted_count);
    let _ = write!(
        md,
        "\n## Label requests: {} made by the actors\n\n| what became of them | requests |\n|---|---|\n",
        l.labels_requested
    );
    for (k, n) in &l.labels {
        let _ = writeln!(md, "| {k} | {n} |");
    }
    let _ = writeln!(
        md,
        "\n(and {} answers that came after their request had ended, not counted again)",
        l.labels_late
    );
    if !l.unaccounted.is_empty() {
        let _ = writeln!(md, "\nUnaccounted (first {}):", l.unaccounted.len());
        for u in &l.unaccounted {
            let _ = writeln!(md, "- {u}");
        }
    }
    let last = l.learner_lives.last();
    let _ = writeln!(
        md,
        "\n## The learner\n\n{} lives ({} killed); updates {} to {}, {} across resumes; {} weight versions published, {} with a NaN or ∞; {} journal lines that did not parse.\n",
        l.learner_lives.len(),
        l.learner_lives.iter().filter(|x| !x.ended).count(),
        l.learner_lives.first().map_or(0, |x| x.start_update),
        last.and_then(|x| x.last_update).unwrap_or(0),
        if l.updates_continuous { "continuous" } else { "NOT continuous" },
        l.weight_versions,
        l.weight_versions_non_finite,
        l.broken_lines
    );
    md
}

fn mib(b: u64) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

/// The resident memory of a life `age_s` after its start (its first sample from then,
/// else its last).
fn rss_at(life: &procs::Life, age_s: f64) -> u64 {
    life.rss
        .iter()
        .find(|(t, _)| t - life.started_s >= age_s)
        .or(life.rss.last())
        .map_or(0, |&(_, b)| b)
}

fn peak(life: &procs::Life) -> u64 {
    life.rss.iter().map(|&(_, b)| b).max().unwrap_or(0)
}

/// Per service: the peak of its first and its last life (a leak across restarts, in
/// shared memory or files, shows as a later life that needs more), and its longest
/// life from 2 minutes in to its end (a leak within a life; the first minutes are the
/// allocator and libtorch warming up).
fn memory_md(o: &Outcome) -> String {
    let mut md = String::from(
        "## Resident memory\n\n| service | lives | peak of the first life (MiB) | peak of the last life (MiB) | longest life: length (s), at 2 min → at its end (MiB) |\n|---|---|---|---|---|\n",
    );
    for p in &o.procs {
        let (Some(first), Some(last)) = (p.lives.first(), p.lives.last()) else {
            continue;
        };
        let span = |l: &procs::Life| l.rss.last().map_or(0.0, |(t, _)| t - l.started_s);
        let longest = p
            .lives
            .iter()
            .max_by(|a, b| span(a).total_cmp(&span(b)))
            .unwrap_or(first);
        let _ = writeln!(
            md,
            "| {} | {} | {:.0} | {:.0} | {:.0}: {:.0} → {:.0} |",
            p.name,
            p.lives.len(),
            mib(peak(first)),
            mib(peak(last)),
            span(longest),
            mib(rss_at(longest, 120.0)),
            mib(longest.rss.last().map_or(0, |&(_, b)| b)),
        );
    }
    let _ = writeln!(
        md,
        "\n/dev/shm (iceoryx2's segments) before the soak {:.1} MiB, after it {:.1} MiB.\n",
        mib(o.dev_shm_bytes.0),
        mib(o.dev_shm_bytes.1)
    );
    md
}

/// The training's success and return over its first and last tenth of updates (the
/// learner's `metrics.jsonl`, in the order written, across its lives).
struct Learning {
    lines: usize,
    env_steps: u64,
    first: (f64, f64),
    last: (f64, f64),
}

fn learning(metrics: &Path) -> Option<Learning> {
    let text = std::fs::read_to_string(metrics).ok()?;
    let rows: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .filter(|v: &Value| v.get("success_20").is_some())
        .collect();
    if rows.len() < 10 {
        return None;
    }
    let n = (rows.len() / 10).max(1);
    let mean = |rs: &[Value]| {
        let f = |k: &str| rs.iter().filter_map(|r| r[k].as_f64()).sum::<f64>() / rs.len() as f64;
        (f("success_20"), f("mean_return_20"))
    };
    Some(Learning {
        lines: rows.len(),
        env_steps: rows
            .iter()
            .filter_map(|r| r["env_steps"].as_u64())
            .max()
            .unwrap_or(0),
        first: mean(&rows[..n]),
        last: mean(&rows[rows.len() - n..]),
    })
}

fn learning_md(l: &Option<Learning>) -> String {
    match l {
        None => "## Training\n\nFewer than 10 updates in metrics.jsonl.\n".into(),
        Some(l) => format!(
            "## Training\n\n{} update lines, {} env steps at the end. Training episodes (last 20 at each update), mean over the first and the last tenth of the updates: success {:.3} → {:.3}, return {:.2} → {:.2}.\n",
            l.lines, l.env_steps, l.first.0, l.last.0, l.first.1, l.last.1
        ),
    }
}

fn summary_json(o: &Outcome, l: &Ledger, learning: &Option<Learning>) -> Value {
    json!({
        "wall_s": o.wall_s,
        "faults": Kind::ALL
            .iter()
            .map(|k| (k.name().to_string(), json!(o.faults.iter().filter(|f| f.kind == *k).count())))
            .collect::<serde_json::Map<_, _>>(),
        "fault_log": o.faults.iter().map(|f| json!({"at_s": f.at_s, "kind": f.kind.name(), "target": f.target, "down_s": f.down_s})).collect::<Vec<_>>(),
        "unexpected_exits": o.unexpected.iter().map(|(n, t, h)| json!({"service": n, "at_s": t, "how": h})).collect::<Vec<_>>(),
        "segments_made": l.made,
        "segments": l.segments,
        "labels_requested": l.labels_requested,
        "labels": l.labels,
        "labels_late": l.labels_late,
        "unaccounted": l.unaccounted_count,
        "unaccounted_examples": l.unaccounted,
        "weight_versions": l.weight_versions,
        "weight_versions_non_finite": l.weight_versions_non_finite,
        "learner_lives": l.learner_lives.len(),
        "updates_continuous": l.updates_continuous,
        "balances": l.balances(),
        "rss": o.procs.iter().map(|p| json!({
            "service": p.name,
            "lives": p.lives.iter().map(|x| json!({"pid": x.pid, "started_s": x.started_s, "ended": x.ended, "rss": x.rss})).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "dev_shm_bytes": [o.dev_shm_bytes.0, o.dev_shm_bytes.1],
        "training": learning.as_ref().map(|x| json!({"update_lines": x.lines, "env_steps": x.env_steps, "success_first": x.first.0, "success_last": x.last.0, "return_first": x.first.1, "return_last": x.last.1})),
    })
}
