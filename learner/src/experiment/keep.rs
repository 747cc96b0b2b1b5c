//! `descrl-learner experiment keep`: the records of an experiment's finished runs —
//! what made each (`harness.json`), its config, summary and `metrics.jsonl` (the
//! learning curve), and every evaluation's score — copied, without checkpoints or
//! logs, into a directory small enough to commit. A sweep that takes longer than one
//! machine lives (1M-step runs over 5 seeds) goes on elsewhere from a copy of it:
//! `run --out COPY` finds those runs finished and trains only the rest, and `report`
//! tables them with the new ones. A kept file is never overwritten: one that differs
//! is an error, and nothing more is copied. Paths under `--out` in the records (a
//! score's checkpoint) are kept as `OUT/...`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use super::run::{state, State};
use super::{eval_dir, Experiment, Target};

/// `descrl-learner experiment keep`.
#[derive(clap::Args)]
pub struct KeepArgs {
    #[command(flatten)]
    pub target: Target,
    /// Where the records go (e.g. experiments/results/NAME), in the same layout.
    #[arg(long)]
    pub to: PathBuf,
}

/// A run's files that are kept (those it has), relative to its directory.
fn kept_files(exp: &Experiment) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = [
        "harness.json",
        "config.toml",
        "summary.json",
        "metrics.jsonl",
    ]
    .iter()
    .map(PathBuf::from)
    .collect();
    for i in 0..exp.evals().count() {
        let d = PathBuf::from(eval_dir(exp, i));
        files.push(d.join("eval.jsonl"));
        files.push(d.join("spec.json"));
    }
    files
}

/// What one `keep` did.
#[derive(Debug, Default, PartialEq)]
pub struct Kept {
    /// Runs copied now.
    pub copied: usize,
    /// Runs whose records were there already, the same.
    pub already: usize,
    /// Runs not finished (not kept).
    pub unfinished: usize,
}

/// Copies the finished runs' records of `exp` from `out` to `to`.
pub fn keep(exp: &Experiment, out: &Path, to: &Path) -> anyhow::Result<Kept> {
    let files = kept_files(exp);
    let mut kept = Kept::default();
    for job in exp.jobs(out) {
        if state(exp, &job)? != State::Finished {
            kept.unfinished += 1;
            continue;
        }
        let rel = job
            .dir
            .strip_prefix(out)
            .context("run directory outside --out")?;
        let dest = to.join(rel);
        let mut copied = false;
        for f in &files {
            let src = job.dir.join(f);
            if !src.is_file() {
                continue;
            }
            let bytes =
                std::fs::read(&src).with_context(|| format!("cannot read {}", src.display()))?;
            let bytes = without_out(bytes, out);
            let dst = dest.join(f);
            match std::fs::read(&dst) {
                Ok(there) if there == bytes => continue,
                Ok(_) => bail!(
                    "{} differs from {}: a kept record is never overwritten (nothing more \
                     was copied); keep into another --to, or remove it by hand if the run \
                     there is the one to drop",
                    dst.display(),
                    src.display()
                ),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e).with_context(|| format!("cannot read {}", dst.display())),
            }
            let parent = dst.parent().unwrap_or(&dest);
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
            let tmp = dst.with_extension("keep-tmp");
            std::fs::write(&tmp, &bytes)
                .with_context(|| format!("cannot write {}", tmp.display()))?;
            std::fs::rename(&tmp, &dst)?;
            copied = true;
        }
        if copied {
            kept.copied += 1;
        } else {
            kept.already += 1;
        }
    }
    Ok(kept)
}

/// A record with this machine's `out` directory (a score's `source` checkpoint)
/// written as `OUT/...`, so that what is kept names no path of the machine.
fn without_out(bytes: Vec<u8>, out: &Path) -> Vec<u8> {
    let prefix = format!("{}/", out.display());
    match String::from_utf8(bytes) {
        Ok(text) if text.contains(&prefix) => text.replace(&prefix, "OUT/").into_bytes(),
        Ok(text) => text.into_bytes(),
        Err(e) => e.into_bytes(),
    }
}

pub fn command(args: &KeepArgs) -> anyhow::Result<()> {
    let (exp, out) = args.target.load()?;
    let k = keep(&exp, &out, &args.to)?;
    eprintln!(
        "experiment: kept {} finished run(s) in {} ({} there already, {} not finished); \
         to go on elsewhere: copy it, then descrl-learner experiment run {} --out COPY",
        k.copied,
        args.to.display(),
        k.already,
        k.unfinished,
        args.target.file.display()
    );
    Ok(())
}
