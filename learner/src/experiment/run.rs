//! `descrl-learner experiment run`: every row × seed trained with the real services
//! and scored, skipping what has finished, resuming what was interrupted.

use std::collections::VecDeque;
use std::fs::OpenOptions;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde_json::{json, Value};

use super::{eval_dir, slug, EvalSpec, Experiment, Job, Target};

/// `descrl-learner experiment run`.
#[derive(clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub target: Target,
    /// Runs at once, each with its own ports (on 2 cores: 1).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=8))]
    pub parallel: u16,
    /// List the runs, what each needs and the time it should take; start nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Move failed runs aside (to <dir>.failed-N) and run them again.
    #[arg(long)]
    pub retry_failed: bool,
    /// Learner port of the first run slot; slot i uses PORT + 20·i and PORT + 20·i + 1.
    #[arg(long, default_value_t = 50601)]
    pub port: u16,
    /// Metrics port of the first slot; slot i uses this + 20·i (+1, +2: the actors,
    /// +90: the teacher).
    #[arg(long, default_value_t = 9700)]
    pub metrics_port: u16,
    /// The descrl-* binaries (default: the directory of this program).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// What starts a run's services, with deploy/local.sh's flags.
    #[arg(long, default_value = "deploy/local.sh")]
    pub launcher: PathBuf,
    /// Env steps per second assumed by the estimate until a run has finished here.
    #[arg(long, default_value_t = 400.0)]
    pub steps_per_s: f64,
}

/// Seconds per evaluation episode assumed until an evaluation has finished here.
const EVAL_S_PER_EPISODE: f64 = 0.3;
/// Seconds per dataset sample and per pretraining step of step 1 (PT), for the
/// estimate (scripts/pretrain-tiny.sh on the 2-core VM: 20k samples in ~430 s, 3,000
/// steps in ~255 s).
const PT_S_PER_SAMPLE: f64 = 0.022;
const PT_S_PER_STEP: f64 = 0.085;
/// Seconds per step of the goal pre-training (one segment of the config's envs played
/// and trained on, and its share of the held-out evaluations), for the estimate: a
/// smoke run on the 2-core VM, 4 envs, beside a training, took ~12 s a step with its
/// evaluations; alone and with 8 envs it should be a few seconds.
const GOAL_PT_S_PER_STEP: f64 = 5.0;

/// Step 1's time for `rows` rows: the dataset (unless it is built) and each row's
/// pretraining.
fn pt_guess_s(exp: &Experiment, out: &Path, rows: usize) -> f64 {
    if rows == 0 {
        return 0.0;
    }
    let p = &exp.pretrain;
    let built = out.join("pt-data/spec.json").exists();
    let data = if built {
        0.0
    } else {
        (p.samples + p.val_samples) as f64 * PT_S_PER_SAMPLE
    };
    data + rows as f64 * p.steps as f64 * PT_S_PER_STEP
}

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
pub enum State {
    New,
    /// Trained part of the way: resumes from its newest checkpoint.
    Interrupted,
    /// Trained to its budget, not yet scored.
    Trained,
    Finished,
    Failed(String),
}

/// What made a run, stored in its `harness.json`: a run made by another spec is not
/// this experiment's to touch.
pub fn spec(exp: &Experiment, job: &Job) -> Value {
    let row = &exp.rows[job.row];
    let mut spec = json!({
        "row": row.name, "config": row.config, "set": row.set, "random": row.random,
        "seed": job.seed, "steps": job.steps, "eval": exp.eval,
    });
    if row.pt {
        spec["pt"] = pt_spec(exp, job.row);
    }
    if row.goal_pt {
        spec["goal_pt"] = goal_pt_spec(exp, job.row);
    }
    if let Some(t) = &row.teacher {
        spec["teacher"] = json!(t);
    }
    spec
}

/// What makes a row's goal pre-training: the row's network, the steps and seed, and
/// the PT weights it starts from.
fn goal_pt_spec(exp: &Experiment, row: usize) -> Value {
    let r = &exp.rows[row];
    let from_pt = if r.pt { pt_spec(exp, row) } else { Value::Null };
    json!({"config": r.config, "set": r.set, "steps": exp.goal_pretrain.steps,
           "seed": exp.goal_pretrain.seed, "pt": from_pt})
}

/// What makes a row's step-1 weights: the dataset's spec and the row's network.
fn pt_spec(exp: &Experiment, row: usize) -> Value {
    let r = &exp.rows[row];
    json!({"data": data_spec(exp), "config": r.config, "set": r.set,
           "steps": exp.pretrain.steps, "seed": exp.pretrain.seed})
}

/// What makes the experiment's PT dataset.
fn data_spec(exp: &Experiment) -> Value {
    let (config, set) = exp.pretrain_config().unwrap_or_default();
    let p = &exp.pretrain;
    json!({"config": config, "set": set, "samples": p.samples,
           "val_samples": p.val_samples, "seed": p.seed})
}

/// Where a row's step-1 weights live: `OUT/<row>/pt`.
fn pt_dir(out: &Path, exp: &Experiment, row: usize) -> PathBuf {
    out.join(slug(&exp.rows[row].name)).join("pt")
}

/// Where a row's goal-pretrained weights live: `OUT/<row>/goal-pt`.
fn goal_pt_dir(out: &Path, exp: &Experiment, row: usize) -> PathBuf {
    out.join(slug(&exp.rows[row].name)).join("goal-pt")
}

/// Whether a row's step-1 weights are made (by this spec; another spec's are an
/// error, and nothing is touched).
fn pt_done(exp: &Experiment, out: &Path, row: usize) -> anyhow::Result<bool> {
    weights_done(&pt_dir(out, exp, row), &pt_spec(exp, row), "step-1 weights")
}

/// Whether a row's goal pre-training is done (by this spec, as [`pt_done`]).
fn goal_pt_done(exp: &Experiment, out: &Path, row: usize) -> anyhow::Result<bool> {
    weights_done(
        &goal_pt_dir(out, exp, row),
        &goal_pt_spec(exp, row),
        "goal-pretrained weights",
    )
}

/// Whether `dir` holds finished weights of spec `want`; another spec's are an error.
fn weights_done(dir: &Path, want: &Value, what: &str) -> anyhow::Result<bool> {
    let Some(record) = read_json(&dir.join("harness.json"))? else {
        return Ok(false);
    };
    if &record["spec"] != want {
        bail!(
            "{} holds {what} of a different spec:\n  there: {}\n  here:  {want}\n\
             nothing was touched; use another --out for the changed experiment",
            dir.display(),
            record["spec"]
        );
    }
    Ok(dir.join("model.safetensors").is_file())
}

fn read_json(path: &Path) -> anyhow::Result<Option<Value>> {
    match std::fs::read(path) {
        Ok(b) => {
            Ok(Some(serde_json::from_slice(&b).with_context(|| {
                format!("{}: not JSON", path.display())
            })?))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

fn write_record(dir: &Path, record: &Value) -> anyhow::Result<()> {
    let tmp = dir.join("harness.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(record)?)?;
    std::fs::rename(&tmp, dir.join("harness.json"))?;
    Ok(())
}

/// Evaluation `i`'s line (of `Experiment::evals`), once the run is scored by it.
pub fn score(exp: &Experiment, dir: &Path, i: usize) -> Option<Value> {
    let split = &exp.evals().nth(i)?.split;
    let text = std::fs::read_to_string(dir.join(eval_dir(exp, i)).join("eval.jsonl")).ok()?;
    text.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v["split"].as_str() == Some(split))
}

/// The extra evaluations (indices of `Experiment::evals`) a run has yet to be scored
/// by. An extra evaluation's directory keeps its spec (`spec.json`): one made by a
/// changed evaluation of the same name is refused, and nothing is touched.
pub fn missing_evals(exp: &Experiment, job: &Job) -> anyhow::Result<Vec<usize>> {
    let mut missing = Vec::new();
    for (i, ev) in exp.evals().enumerate().skip(1) {
        let dir = job.dir.join(eval_dir(exp, i));
        if let Some(there) = read_json(&dir.join("spec.json"))? {
            let here = serde_json::to_value(ev)?;
            if there != here {
                bail!(
                    "{} was scored by a different evaluation {:?}:\n  there: {there}\n  here:  \
                     {here}\nnothing was touched; rename the changed [[extra_eval]]",
                    dir.display(),
                    ev.name
                );
            }
        }
        if score(exp, &job.dir, i).is_none() {
            missing.push(i);
        }
    }
    Ok(missing)
}

/// Whether the learner reached the budget and was not stopped early.
fn trained(job: &Job) -> anyhow::Result<bool> {
    Ok(read_json(&job.dir.join("summary.json"))?.is_some_and(|s| {
        s["env_steps"].as_u64().unwrap_or(0) >= job.steps
            && !s["extra"]["interrupted"].as_bool().unwrap_or(false)
    }))
}

pub fn state(exp: &Experiment, job: &Job) -> anyhow::Result<State> {
    if !job.dir.exists() {
        return Ok(State::New);
    }
    let Some(record) = read_json(&job.dir.join("harness.json"))? else {
        bail!(
            "{} exists but was not made by this harness (no harness.json): nothing was \
             touched; move it away or choose another --out",
            job.dir.display()
        );
    };
    let want = spec(exp, job);
    if record["spec"] != want {
        bail!(
            "{} was made by a different spec:\n  there: {}\n  here:  {}\nnothing was \
             touched; use another --out for the changed experiment",
            job.dir.display(),
            record["spec"],
            want
        );
    }
    if record["status"] == "failed" {
        let reason = record["reason"].as_str().unwrap_or("unknown");
        return Ok(State::Failed(reason.to_string()));
    }
    if score(exp, &job.dir, 0).is_some() && record["status"] == "finished" {
        return Ok(State::Finished);
    }
    if job.seed.is_none() {
        return Ok(State::New);
    }
    Ok(if trained(job)? {
        State::Trained
    } else if job.dir.join("checkpoints").is_dir() {
        State::Interrupted
    } else {
        State::New
    })
}

/// How a run ended this time.
enum Outcome {
    Finished { train_s: f64, eval_s: f64 },
    Failed(String),
    Interrupted,
}

/// What every run needs from the command line.
struct Ctx<'a> {
    exp: &'a Experiment,
    args: &'a RunArgs,
    out: PathBuf,
    bin_dir: PathBuf,
    stop: Arc<AtomicBool>,
    /// One step-1 job at a time: parallel runs of a PT row wait for its weights, and
    /// the dataset is built once.
    pt_lock: Mutex<()>,
}

/// Waits for the child, sending it SIGTERM once a stop is asked for (it then writes
/// its final checkpoint and exits).
fn wait_child(mut cmd: Command, stop: &AtomicBool) -> anyhow::Result<ExitStatus> {
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {:?}", cmd.get_program()))?;
    let mut signalled = false;
    loop {
        if let Some(status) = child.try_wait()? {
            return Ok(status);
        }
        if stop.load(Ordering::Relaxed) && !signalled {
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
            signalled = true;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn log_file(dir: &Path) -> anyhow::Result<std::fs::File> {
    Ok(OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("harness.log"))?)
}

/// How a failure of step 1 and of the goal pre-training begins.
const PT_STAGE: &str = "step 1 (PT)";
const GOAL_STAGE: &str = "SAVi's goal pre-training";

/// Runs one step of PT (or of the goal pre-training: `stage`), its output in the log
/// `log`; a failure names the step.
fn pt_step(ctx: &Ctx, mut cmd: Command, stage: &str, what: &str, log: &Path) -> anyhow::Result<()> {
    let file = OpenOptions::new().create(true).append(true).open(log)?;
    cmd.stdout(file.try_clone()?)
        .stderr(file)
        .stdin(Stdio::null());
    let status = wait_child(cmd, &ctx.stop)?;
    if ctx.stop.load(Ordering::Relaxed) {
        bail!("interrupted during {what}");
    }
    if !status.success() {
        bail!(
            "{stage}: {what} ended with {}; see {}",
            exit(status),
            log.display()
        );
    }
    Ok(())
}

/// Makes a PT row's step-1 weights unless they are made: the experiment's dataset
/// (built once; an interrupted build resumes), then `descrl-learner pretrain` for
/// the row's network into a temporary directory renamed when done. Returns the
/// weights' directory, absolute (the launcher changes directory).
fn ensure_pt(ctx: &Ctx, row: usize) -> anyhow::Result<PathBuf> {
    let _one = ctx.pt_lock.lock().expect("pt lock");
    let dir = pt_dir(&ctx.out, ctx.exp, row);
    if !pt_done(ctx.exp, &ctx.out, row)? {
        let (config, set) = ctx.exp.pretrain_config().expect("a PT row");
        let p = &ctx.exp.pretrain;
        let data = ctx.out.join("pt-data");
        std::fs::create_dir_all(&data)?;
        let spec_path = data.join("spec.json");
        match read_json(&spec_path)? {
            Some(there) if there != data_spec(ctx.exp) => bail!(
                "{} holds a PT dataset of a different spec:\n  there: {there}\n  here:  {}\n\
                 nothing was touched; use another --out for the changed experiment",
                data.display(),
                data_spec(ctx.exp)
            ),
            Some(_) => {}
            None => std::fs::write(&spec_path, serde_json::to_vec_pretty(&data_spec(ctx.exp))?)?,
        }
        let log = data.join("build.log");
        for (split, samples) in [("train", p.samples), ("val", p.val_samples)] {
            let mut cmd = Command::new(ctx.bin_dir.join("descrl-teacher"));
            cmd.arg("build-dataset").arg("--config").arg(&config);
            for s in &set {
                cmd.args(["--set", s]);
            }
            cmd.arg("--out")
                .arg(data.join(split))
                .args(["--split", split]);
            cmd.args(["--samples", &samples.to_string(), "--shard-samples", "2000"]);
            cmd.args(["--seed", &p.seed.to_string()]);
            pt_step(ctx, cmd, PT_STAGE, &format!("the {split} dataset"), &log)?;
        }
        let r = &ctx.exp.rows[row];
        let tmp = fresh_tmp(&dir)?;
        let mut cmd = Command::new(ctx.bin_dir.join("descrl-learner"));
        cmd.arg("pretrain").arg("--config").arg(&r.config);
        for s in &r.set {
            cmd.args(["--set", s]);
        }
        cmd.arg("--train").arg(data.join("train"));
        cmd.arg("--val").arg(data.join("val"));
        cmd.arg("--out").arg(&tmp);
        cmd.args([
            "--steps",
            &p.steps.to_string(),
            "--seed",
            &p.seed.to_string(),
        ]);
        cmd.args(["--eval-every", "500"]);
        let log = dir.with_extension("log");
        pt_step(
            ctx,
            cmd,
            PT_STAGE,
            &format!("pretraining row {:?}", r.name),
            &log,
        )?;
        publish(&tmp, &dir, &pt_spec(ctx.exp, row), &log)?;
    }
    Ok(std::fs::canonicalize(&dir)?)
}

/// The empty temporary directory beside `dir` that weights are made in (what an
/// interrupted attempt left there is removed).
fn fresh_tmp(dir: &Path) -> anyhow::Result<PathBuf> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    Ok(tmp)
}

/// What a row's seeds start from: its goal pre-training (made from its PT weights
/// when it has both), else its PT weights, else nothing (made first when missing).
fn start_weights(ctx: &Ctx, row: usize) -> anyhow::Result<Option<PathBuf>> {
    let r = &ctx.exp.rows[row];
    let pt = if r.pt {
        Some(ensure_pt(ctx, row)?)
    } else {
        None
    };
    if r.goal_pt {
        return Ok(Some(ensure_goal_pt(ctx, row, pt.as_deref())?));
    }
    Ok(pt)
}

/// Gives finished weights in `tmp` their record and their name `dir` (what a later
/// run finds done), and says so in the log.
fn publish(tmp: &Path, dir: &Path, spec: &Value, log: &Path) -> anyhow::Result<()> {
    write_record(tmp, &json!({"spec": spec, "status": "finished"}))?;
    if dir.exists() {
        std::fs::remove_dir_all(dir)?;
    }
    std::fs::rename(tmp, dir)?;
    let mut file = OpenOptions::new().append(true).open(log)?;
    writeln!(
        file,
        "\nexperiment: the weights are in {} (renamed from {} when done)",
        dir.display(),
        tmp.display()
    )?;
    Ok(())
}

/// A goal row's start weights unless they are made: `descrl-learner pretrain-goal`
/// on the row's network (from its PT weights `pt` when it has them) into a temporary
/// directory renamed when done. Returns the directory, absolute.
fn ensure_goal_pt(ctx: &Ctx, row: usize, pt: Option<&Path>) -> anyhow::Result<PathBuf> {
    let _one = ctx.pt_lock.lock().expect("pt lock");
    let dir = goal_pt_dir(&ctx.out, ctx.exp, row);
    if !goal_pt_done(ctx.exp, &ctx.out, row)? {
        let r = &ctx.exp.rows[row];
        let g = &ctx.exp.goal_pretrain;
        let tmp = fresh_tmp(&dir)?;
        let mut cmd = Command::new(ctx.bin_dir.join("descrl-learner"));
        cmd.arg("pretrain-goal").arg("--config").arg(&r.config);
        for s in &r.set {
            cmd.args(["--set", s]);
        }
        if let Some(pt) = pt {
            cmd.arg("--init").arg(pt);
        }
        cmd.arg("--out").arg(&tmp);
        cmd.args([
            "--steps",
            &g.steps.to_string(),
            "--seed",
            &g.seed.to_string(),
        ]);
        let log = dir.with_extension("log");
        pt_step(
            ctx,
            cmd,
            GOAL_STAGE,
            &format!("the goal pre-training of row {:?}", r.name),
            &log,
        )?;
        publish(&tmp, &dir, &goal_pt_spec(ctx.exp, row), &log)?;
    }
    Ok(std::fs::canonicalize(&dir)?)
}

fn train(
    ctx: &Ctx,
    job: &Job,
    slot: u16,
    resume: bool,
    init: Option<&Path>,
) -> anyhow::Result<ExitStatus> {
    let row = &ctx.exp.rows[job.row];
    let (port, mport) = (ctx.args.port + 20 * slot, ctx.args.metrics_port + 20 * slot);
    let mut cmd = Command::new(&ctx.args.launcher);
    cmd.arg("--config").arg(&row.config);
    cmd.args(["--actors", "2"]).arg("--run-dir").arg(&job.dir);
    cmd.args([
        "--port",
        &port.to_string(),
        "--teacher-port",
        &(port + 1).to_string(),
    ]);
    cmd.args(["--metrics-port", &mport.to_string()]);
    cmd.arg("--bin-dir").arg(&ctx.bin_dir);
    if row.needs_teacher()? {
        match &row.teacher {
            Some(t) => cmd.args(t.launcher_args()),
            None => cmd.args(["--teacher", "adgen"]),
        };
    }
    if resume {
        cmd.arg("--resume");
    }
    cmd.args(["--", "--total-env-steps", &job.steps.to_string()]);
    cmd.args(["--progress-every-s", "60"]);
    cmd.args(["--seed", &job.seed.expect("a trained row").to_string()]);
    for s in &row.set {
        cmd.args(["--set", s]);
    }
    if let Some(init) = init {
        cmd.args([
            "--set",
            &format!("run.init_from={:?}", init.display().to_string()),
        ]);
    }
    let log = log_file(&job.dir)?;
    cmd.stdout(log.try_clone()?)
        .stderr(log)
        .stdin(Stdio::null());
    wait_child(cmd, &ctx.stop)
}

/// Scores the final checkpoint (or the Random policy) by evaluation `i` into
/// `<eval_dir>/eval.jsonl` (an extra evaluation's spec beside it first).
fn evaluate(ctx: &Ctx, job: &Job, i: usize) -> anyhow::Result<ExitStatus> {
    let row = &ctx.exp.rows[job.row];
    let ev: &EvalSpec = ctx
        .exp
        .evals()
        .nth(i)
        .expect("an evaluation of the experiment");
    let out = job.dir.join(eval_dir(ctx.exp, i));
    std::fs::create_dir_all(&out)?;
    if i > 0 {
        std::fs::write(out.join("spec.json"), serde_json::to_vec_pretty(ev)?)?;
    }
    let mut cmd = Command::new(ctx.bin_dir.join("descrl-learner"));
    cmd.arg("eval");
    if row.random {
        cmd.arg("--config").arg(&row.config).arg("--random");
        for s in &row.set {
            cmd.args(["--set", s]);
        }
    } else {
        cmd.arg("--checkpoint").arg(&job.dir);
    }
    cmd.arg("--out").arg(&out);
    cmd.args(["--set", &format!("eval.episodes={}", ev.episodes)]);
    cmd.args(["--set", &format!("run.seed={}", ev.seed)]);
    cmd.args(["--set", &format!("eval.splits=[\"{}\"]", ev.split)]);
    for s in &ev.set {
        cmd.args(["--set", s]);
    }
    let tmp = out.join("eval.jsonl.tmp");
    cmd.stdout(std::fs::File::create(&tmp)?)
        .stderr(log_file(&job.dir)?)
        .stdin(Stdio::null());
    let status = wait_child(cmd, &ctx.stop)?;
    if status.success() {
        std::fs::rename(&tmp, out.join("eval.jsonl"))?;
    }
    Ok(status)
}

/// "status 3", "signal 9".
fn exit(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("status {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => status.to_string(),
    }
}

/// Scores a run by the extra evaluations it lacks. A failed one is an error of this
/// command, not of the run: the run stays finished, and the next `run` tries again.
fn extra_evals(ctx: &Ctx, job: &Job, missing: &[usize]) -> anyhow::Result<bool> {
    for &i in missing {
        let status = evaluate(ctx, job, i)?;
        if ctx.stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        if !status.success() || score(ctx.exp, &job.dir, i).is_none() {
            bail!(
                "the evaluation {:?} ended with {}; see {} (the next run tries it again)",
                ctx.exp.extra_evals[i - 1].title(),
                exit(status),
                job.dir.join("harness.log").display()
            );
        }
    }
    Ok(true)
}

/// Trains (or resumes) and scores one run in the `state` the plan found, keeping its
/// `harness.json` current; then the extra evaluations it lacks (all that a finished
/// run needs).
fn execute(
    ctx: &Ctx,
    job: &Job,
    state: &State,
    missing: &[usize],
    slot: u16,
) -> anyhow::Result<Outcome> {
    let t0 = Instant::now();
    if *state == State::Finished {
        if !extra_evals(ctx, job, missing)? {
            return Ok(Outcome::Interrupted);
        }
        return Ok(Outcome::Finished {
            train_s: 0.0,
            eval_s: t0.elapsed().as_secs_f64(),
        });
    }
    std::fs::create_dir_all(&job.dir)?;
    let mut record = json!({"spec": spec(ctx.exp, job), "status": "running"});
    write_record(&job.dir, &record)?;
    let fail = |record: &mut Value, reason: String| -> anyhow::Result<Outcome> {
        record["status"] = json!("failed");
        record["reason"] = json!(reason);
        write_record(&job.dir, record)?;
        Ok(Outcome::Failed(reason))
    };
    if job.seed.is_some() && matches!(state, State::New | State::Interrupted) {
        let init = match start_weights(ctx, job.row) {
            Ok(init) => init,
            Err(_) if ctx.stop.load(Ordering::Relaxed) => return Ok(Outcome::Interrupted),
            Err(e) => return fail(&mut record, format!("{e:#}")),
        };
        let status = train(
            ctx,
            job,
            slot,
            *state == State::Interrupted,
            init.as_deref(),
        )?;
        if ctx.stop.load(Ordering::Relaxed) || status.code() == Some(130) {
            return Ok(Outcome::Interrupted);
        }
        if !status.success() {
            let see = job.dir.join("harness.log");
            let why = format!("the run ended with {}; see {}", exit(status), see.display());
            return fail(&mut record, why);
        }
        if !trained(job)? {
            return fail(
                &mut record,
                format!("the learner stopped before {} env steps", job.steps),
            );
        }
    }
    let train_s = t0.elapsed().as_secs_f64();
    let status = evaluate(ctx, job, 0)?;
    if ctx.stop.load(Ordering::Relaxed) {
        return Ok(Outcome::Interrupted);
    }
    if !status.success() || score(ctx.exp, &job.dir, 0).is_none() {
        let see = job.dir.join("harness.log");
        let why = format!(
            "the evaluation ended with {}; see {}",
            exit(status),
            see.display()
        );
        return fail(&mut record, why);
    }
    record["status"] = json!("finished");
    record["train_s"] = json!(train_s);
    record["eval_s"] = json!(t0.elapsed().as_secs_f64() - train_s);
    write_record(&job.dir, &record)?;
    if !extra_evals(ctx, job, &all_extra(ctx.exp))? {
        return Ok(Outcome::Interrupted);
    }
    let eval_s = t0.elapsed().as_secs_f64() - train_s;
    Ok(Outcome::Finished { train_s, eval_s })
}

/// Every extra evaluation's index (what a run that was not finished needs: its
/// earlier scores, if any, were of a checkpoint that has since trained on).
fn all_extra(exp: &Experiment) -> Vec<usize> {
    (1..=exp.extra_evals.len()).collect()
}

/// One run of the plan: its state and the extra evaluations it lacks.
type Planned = (Job, State, Vec<usize>);

/// Counts and rates for the progress lines and the estimate of the time left.
struct Progress {
    /// Seconds of step 1 (PT) still to do (a guess; counted down as the rows' PT is
    /// done only when the whole run finishes).
    pt_s: f64,
    total: usize,
    done: usize,
    failed: usize,
    steps_left: u64,
    evals_left: usize,
    trained: (u64, f64),
    evals: (usize, f64),
    parallel: f64,
    default_rate: f64,
    eval_guess_s: f64,
}

impl Progress {
    fn seconds_left(&self) -> f64 {
        let rate = if self.trained.1 > 0.0 {
            self.trained.0 as f64 / self.trained.1
        } else {
            self.default_rate
        };
        let per_eval = if self.evals.0 > 0 {
            self.evals.1 / self.evals.0 as f64
        } else {
            self.eval_guess_s
        };
        self.pt_s
            + (self.steps_left as f64 / rate + self.evals_left as f64 * per_eval) / self.parallel
    }

    fn line(&self, what: &str) -> String {
        format!(
            "experiment: [{}/{}] {what} ({} failed; about {} left)",
            self.done,
            self.total,
            self.failed,
            duration(self.seconds_left())
        )
    }
}

/// "1 h 05 min", "12 min", "40 s".
pub fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    let m = (s + 30) / 60;
    match (s, m) {
        (0..60, _) => format!("{s} s"),
        (_, 0..60) => format!("{m} min"),
        _ => format!("{} h {:02} min", m / 60, m % 60),
    }
}

fn job_name(exp: &Experiment, job: &Job) -> String {
    match job.seed {
        Some(s) => format!("{} seed {s}", exp.rows[job.row].name),
        None => exp.rows[job.row].name.clone(),
    }
}

/// What is to be done, run by run, with each run's state.
fn plan(exp: &Experiment, out: &Path, retry: bool) -> anyhow::Result<Vec<Planned>> {
    let mut plan = Vec::new();
    for job in exp.jobs(out) {
        let mut state = state(exp, &job)?;
        if retry && matches!(state, State::Failed(_)) {
            let aside = (1..)
                .map(|n| job.dir.with_extension(format!("failed-{n}")))
                .find(|p| !p.exists())
                .expect("a free name");
            std::fs::rename(&job.dir, &aside)?;
            eprintln!(
                "experiment: moved the failed {} to {}",
                job.dir.display(),
                aside.display()
            );
            state = State::New;
        }
        let missing = match state {
            State::Finished => missing_evals(exp, &job)?,
            State::Failed(_) => Vec::new(),
            _ => {
                missing_evals(exp, &job)?;
                all_extra(exp)
            }
        };
        plan.push((job, state, missing));
    }
    Ok(plan)
}

/// The rows with a run to train whose start weights of one kind (`wants`: PT or the
/// goal pre-training) are not made yet (`done`).
fn weights_todo(
    exp: &Experiment,
    plan: &[Planned],
    wants: impl Fn(&super::Row) -> bool,
    done: impl Fn(usize) -> anyhow::Result<bool>,
) -> anyhow::Result<Vec<usize>> {
    let mut rows = Vec::new();
    for i in rows_to_train(exp, plan) {
        if wants(&exp.rows[i]) && !done(i)? {
            rows.push(i);
        }
    }
    Ok(rows)
}

/// The rows with a run still to train (or resume).
fn rows_to_train(exp: &Experiment, plan: &[Planned]) -> Vec<usize> {
    (0..exp.rows.len())
        .filter(|&i| {
            plan.iter()
                .any(|(j, s, _)| j.row == i && matches!(s, State::New | State::Interrupted))
        })
        .collect()
}

fn dry_run(
    exp: &Experiment,
    plan: &[Planned],
    (pt, goal): (&[usize], &[usize]),
    progress: &Progress,
) {
    for &row in pt {
        println!(
            "step 1 (PT) first for {:?}: {} optimiser steps",
            exp.rows[row].name, exp.pretrain.steps
        );
    }
    for &row in goal {
        println!(
            "SAVi's goal pre-training first for {:?}: {} optimiser steps",
            exp.rows[row].name, exp.goal_pretrain.steps
        );
    }
    println!("| run | directory | env steps | state | to do |");
    println!("|---|---|---|---|---|");
    for (job, state, missing) in plan {
        let mut todo = match state {
            State::New if job.seed.is_none() => "score",
            State::New => "train, score",
            State::Interrupted => "resume, score",
            State::Trained => "score",
            State::Finished if !missing.is_empty() => "score",
            State::Finished => "nothing",
            State::Failed(_) => "nothing (failed; --retry-failed runs it again)",
        }
        .to_string();
        if !missing.is_empty() {
            let names: Vec<String> = missing
                .iter()
                .map(|&i| exp.extra_evals[i - 1].title())
                .collect();
            if *state == State::Finished {
                todo.push_str(&format!(" by {}", names.join(", ")));
            } else {
                todo.push_str(&format!(" (and by {})", names.join(", ")));
            }
        }
        let st = match state {
            State::Failed(r) => format!("failed: {r}"),
            s => format!("{s:?}").to_lowercase(),
        };
        println!(
            "| {} | {} | {} | {st} | {todo} |",
            job_name(exp, job),
            job.dir.display(),
            job.steps
        );
    }
    println!(
        "{} runs, {} to train or score: about {} at {:.0} env steps/s, {} parallel",
        plan.len(),
        progress.evals_left,
        duration(progress.seconds_left()),
        progress.default_rate,
        progress.parallel
    );
}

pub fn command(args: &RunArgs) -> anyhow::Result<()> {
    let (exp, out) = args.target.load()?;
    let plan = plan(&exp, &out, args.retry_failed && !args.dry_run)?;
    let todo: Vec<&Planned> = plan
        .iter()
        .filter(|(_, s, missing)| match s {
            State::Finished => !missing.is_empty(),
            State::Failed(_) => false,
            _ => true,
        })
        .collect();
    let pt = weights_todo(&exp, &plan, |r| r.pt, |i| pt_done(&exp, &out, i))?;
    let goal = weights_todo(&exp, &plan, |r| r.goal_pt, |i| goal_pt_done(&exp, &out, i))?;
    let progress = Progress {
        pt_s: pt_guess_s(&exp, &out, pt.len())
            + (goal.len() as u64 * exp.goal_pretrain.steps) as f64 * GOAL_PT_S_PER_STEP,
        total: plan.len(),
        done: plan
            .iter()
            .filter(|(_, s, missing)| *s == State::Finished && missing.is_empty())
            .count(),
        failed: plan
            .iter()
            .filter(|(_, s, _)| matches!(s, State::Failed(_)))
            .count(),
        steps_left: todo.iter().map(|(j, s, _)| to_train(j, s)).sum(),
        evals_left: todo.len(),
        trained: (0, 0.0),
        evals: (0, 0.0),
        parallel: f64::from(args.parallel),
        default_rate: args.steps_per_s,
        eval_guess_s: exp.evals().map(|e| e.episodes as f64).sum::<f64>() * EVAL_S_PER_EPISODE,
    };
    if args.dry_run {
        dry_run(&exp, &plan, (&pt, &goal), &progress);
        return Ok(());
    }
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("this program's directory")?
            .to_path_buf(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    let ctx = Ctx {
        exp: &exp,
        args,
        out: out.clone(),
        bin_dir,
        stop,
        pt_lock: Mutex::new(()),
    };
    let queue = Mutex::new(todo.into_iter().cloned().collect::<VecDeque<_>>());
    let progress = Mutex::new(progress);
    let errors = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for slot in 0..args.parallel {
            let (ctx, queue, progress, errors) = (&ctx, &queue, &progress, &errors);
            s.spawn(move || worker(ctx, slot, queue, progress, errors));
        }
    });
    finish(
        &ctx,
        &out,
        &progress.into_inner().expect("progress"),
        errors.into_inner().expect("errors"),
    )
}

/// Env steps a run in `state` has yet to train (its whole budget when resumed: the
/// estimate errs long).
fn to_train(job: &Job, state: &State) -> u64 {
    match state {
        State::New | State::Interrupted if job.seed.is_some() => job.steps,
        _ => 0,
    }
}

/// Takes runs off the queue until it is empty or a stop is asked for.
fn worker(
    ctx: &Ctx,
    slot: u16,
    queue: &Mutex<VecDeque<Planned>>,
    progress: &Mutex<Progress>,
    errors: &Mutex<Vec<String>>,
) {
    while !ctx.stop.load(Ordering::Relaxed) {
        let Some((job, state, missing)) = queue.lock().expect("queue").pop_front() else {
            return;
        };
        let planned = to_train(&job, &state);
        let name = job_name(ctx.exp, &job);
        eprintln!(
            "{}",
            progress
                .lock()
                .expect("progress")
                .line(&format!("{name}: started"))
        );
        let outcome = execute(ctx, &job, &state, &missing, slot);
        let mut p = progress.lock().expect("progress");
        match outcome {
            Ok(Outcome::Finished { train_s, eval_s }) => {
                p.done += 1;
                p.evals_left -= 1;
                p.steps_left = p.steps_left.saturating_sub(planned);
                if planned > 0 {
                    p.trained = (p.trained.0 + planned, p.trained.1 + train_s);
                }
                p.evals = (p.evals.0 + 1, p.evals.1 + eval_s);
                eprintln!("{}", p.line(&format!("{name}: finished")));
            }
            Ok(Outcome::Failed(reason)) => {
                p.failed += 1;
                p.evals_left -= 1;
                p.steps_left = p.steps_left.saturating_sub(planned);
                eprintln!("{}", p.line(&format!("{name}: FAILED: {reason}")));
                errors
                    .lock()
                    .expect("errors")
                    .push(format!("{name}: {reason}"));
            }
            Ok(Outcome::Interrupted) => eprintln!("experiment: {name}: interrupted"),
            Err(e) => {
                eprintln!("experiment: {name}: {e:#}");
                errors
                    .lock()
                    .expect("errors")
                    .push(format!("{name}: {e:#}"));
            }
        }
    }
}

fn finish(ctx: &Ctx, out: &Path, p: &Progress, errors: Vec<String>) -> anyhow::Result<()> {
    if ctx.stop.load(Ordering::Relaxed) {
        bail!(
            "interrupted: {} of {} runs finished; the same command resumes the rest",
            p.done,
            p.total
        );
    }
    if !errors.is_empty() {
        bail!("{} run(s) failed:\n  {}", errors.len(), errors.join("\n  "));
    }
    if p.failed > 0 {
        bail!(
            "{} of {} runs finished; {} failed in an earlier run of this command (the \
             report lists why; --retry-failed runs them again)",
            p.done,
            p.total,
            p.failed
        );
    }
    eprintln!(
        "experiment: all {} runs finished; the table: descrl-learner experiment report {} --out {}",
        p.total,
        ctx.args.target.file.display(),
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::report;

    /// Stands in for deploy/local.sh: writes what a finished run leaves (metrics,
    /// summary, a checkpoint directory), remembers whether it was asked to resume, and
    /// fails where a `fail-s<seed>` file sits beside the run.
    const FAKE_LAUNCHER: &str = r#"#!/usr/bin/env bash
set -e
resume=0 steps=0 seed=0 teacher=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --run-dir) dir="$2"; shift 2 ;;
    --teacher|--teacher-checkpoint|--vlm-url|--vlm-model|--vlm-input|--teacher-arg) teacher+=("$1" "$2"); shift 2 ;;
    --resume) resume=1; shift ;;
    --total-env-steps) steps="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --set) [[ "$2" == run.init_from=* ]] && echo "$2" >> "$dir/init_from"; shift 2 ;;
    *) shift ;;
  esac
done
mkdir -p "$dir/checkpoints"
echo "$resume" >> "$dir/launches"
echo "${teacher[*]}" > "$dir/teacher"
[[ -e "$(dirname "$dir")/fail-$(basename "$dir")" ]] && { echo "learner: boom" >&2; exit 3; }
off=0; [[ "$(basename "$(dirname "$dir")")" == b ]] && off=5
for s in 1000 2000; do
  echo "{\"env_steps\":$s,\"eval\":{\"val\":{\"sr\":0.$seed$off,\"spl\":0.$seed}}}" >> "$dir/metrics.jsonl"
done
echo "{\"env_steps\": $steps, \"extra\": {\"interrupted\": false}}" > "$dir/summary.json"
echo "0.$seed$off" > "$dir/fake_sr"
"#;

    /// Stands in for `descrl-learner eval`: the run's value, or Random's 0.3; with heard
    /// sounds, 0.9 for every run.
    const FAKE_EVAL: &str = r#"#!/usr/bin/env bash
if [[ "$1" == pretrain ]]; then
  while [[ $# -gt 0 ]]; do case "$1" in --out) out="$2"; shift 2 ;; *) shift ;; esac; done
  row="$(dirname "$out")"
  echo pretrain >> "$row/pretrains"
  [[ -e "$row/fail-pt" ]] && { echo "pretrain: boom" >&2; exit 4; }
  echo weights > "$out/model.safetensors"
  exit 0
fi
if [[ "$1" == pretrain-goal ]]; then
  init=none
  while [[ $# -gt 0 ]]; do case "$1" in --out) out="$2"; shift 2 ;; --init) init="$2"; shift 2 ;; *) shift ;; esac; done
  row="$(dirname "$out")"
  echo "$init" >> "$row/goal-pretrains"
  [[ -e "$row/fail-goal" ]] && { echo "pretrain-goal: boom" >&2; exit 5; }
  echo weights > "$out/model.safetensors"
  exit 0
fi
ck="" random=0 heard=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --checkpoint) ck="$2"; shift 2 ;;
    --random) random=1; shift ;;
    --set) [[ "$2" == 'eval.sounds="heard"' ]] && heard=1; shift 2 ;;
    *) shift ;;
  esac
done
sr=0.3; [[ $random == 0 ]] && sr=$(cat "$ck/fake_sr")
[[ $heard == 1 ]] && sr=0.9
echo "{\"split\":\"val\",\"sr\":$sr,\"spl\":$sr,\"sna\":$sr,\"dtg\":1.0,\"sws\":0.1}"
"#;

    /// Stands in for `descrl-teacher build-dataset`.
    const FAKE_TEACHER: &str = r#"#!/usr/bin/env bash
while [[ $# -gt 0 ]]; do case "$1" in --out) out="$2"; shift 2 ;; *) shift ;; esac; done
mkdir -p "$out"
echo "$(basename "$out")" >> "$(dirname "$out")/builds"
"#;

    fn script(path: &Path, body: &str) {
        use std::os::unix::fs::PermissionsExt;
        std::fs::write(path, body).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
    }

    struct Fixture {
        root: PathBuf,
        args: RunArgs,
    }

    fn fixture(name: &str) -> Fixture {
        let root = std::env::temp_dir().join(format!("descrl-exp-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join("bin")).unwrap();
        script(&root.join("launch.sh"), FAKE_LAUNCHER);
        script(&root.join("bin/descrl-learner"), FAKE_EVAL);
        script(&root.join("bin/descrl-teacher"), FAKE_TEACHER);
        let cfg = format!("{}/../configs/cartpole.toml", env!("CARGO_MANIFEST_DIR"));
        let file = crate::experiment::tests::write_experiment(
            &root,
            &format!(
                "name = \"t\"\nseeds = [1, 2]\nsteps = 2000\nbaseline = \"A\"\n[eval]\nepisodes = 10\n\
                 [[row]]\nname = \"Random\"\nconfig = \"{cfg}\"\nrandom = true\n\
                 [[row]]\nname = \"A\"\nconfig = \"{cfg}\"\n[[row]]\nname = \"B\"\nconfig = \"{cfg}\"\n"
            ),
        );
        let args = RunArgs {
            target: Target {
                file,
                out: Some(root.join("out")),
            },
            parallel: 1,
            dry_run: false,
            retry_failed: false,
            port: 50601,
            metrics_port: 9700,
            bin_dir: Some(root.join("bin")),
            launcher: root.join("launch.sh"),
            steps_per_s: 400.0,
        };
        Fixture { root, args }
    }

    fn report(f: &Fixture) -> String {
        let (exp, out) = f.args.target.load().unwrap();
        report::markdown(&exp, &report::collect(&exp, &out).unwrap(), true)
    }

    /// Every file under `dir` with its bytes and modification time.
    fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>, std::time::SystemTime)> {
        let mut all = Vec::new();
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                all.extend(snapshot(&p));
            } else {
                let m = std::fs::metadata(&p).unwrap().modified().unwrap();
                all.push((p.clone(), std::fs::read(&p).unwrap(), m));
            }
        }
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    #[test]
    fn a_broken_run_is_reported_as_failed_and_not_averaged_in() {
        let f = fixture("failed");
        let out = f.root.join("out");
        std::fs::create_dir_all(out.join("b")).unwrap();
        std::fs::write(out.join("b/fail-s2"), "").unwrap();
        let err = format!("{:#}", command(&f.args).unwrap_err());
        assert!(
            err.contains("1 run(s) failed") && err.contains("B seed 2"),
            "{err}"
        );
        let md = report(&f);
        // B's SR is seed 1's alone (0.15), not a mean with the failed seed.
        assert!(md.contains("| B | 1 of 2 (1 failed) | 0.150 |"), "{md}");
        // Two seeds: resample means 0.10, 0.15, 0.15, 0.20.
        assert!(md.contains("| A | 2 of 2 | 0.150 [0.104, 0.196] |"), "{md}");
        assert!(
            md.contains("- B seed 2: the run ended with status 3"),
            "{md}"
        );
        // A failed run stays failed until asked: a second run does not start it.
        let launches = || std::fs::read_to_string(out.join("b/s2/launches")).unwrap();
        assert_eq!(launches().lines().count(), 1);
        assert!(command(&f.args).is_err());
        assert_eq!(launches().lines().count(), 1);
        // --retry-failed moves it aside and runs it again.
        std::fs::remove_file(out.join("b/fail-s2")).unwrap();
        let retry = RunArgs {
            retry_failed: true,
            ..f.args
        };
        command(&retry).unwrap();
        assert!(out.join("b/s2.failed-1/launches").exists());
        let f = Fixture {
            args: retry,
            root: f.root,
        };
        assert!(report(&f).contains("| B | 2 of 2 | 0.200 [0.154, 0.246] |"));
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn an_interrupted_run_resumes_and_the_finished_ones_are_untouched() {
        let f = fixture("resume");
        command(&f.args).unwrap();
        let before = report(&f);
        assert!(before.contains("| Random | 1 of 1 | 0.300 |"), "{before}");
        assert!(before.contains("| B | +0.050 [+0.050, +0.050]"), "{before}");
        // A's seed 2 is cut short: its score gone, its learner stopped mid-way.
        let out = f.root.join("out");
        let s2 = out.join("a/s2");
        std::fs::remove_file(s2.join("final/eval.jsonl")).unwrap();
        std::fs::write(
            s2.join("summary.json"),
            r#"{"env_steps": 700, "extra": {"interrupted": true}}"#,
        )
        .unwrap();
        let mut record = read_json(&s2.join("harness.json")).unwrap().unwrap();
        record["status"] = json!("running");
        write_record(&s2, &record).unwrap();
        let untouched = [out.join("a/s1"), out.join("b"), out.join("random")].map(|d| snapshot(&d));
        let (exp, _) = f.args.target.load().unwrap();
        let job = exp.jobs(&out).into_iter().find(|j| j.dir == s2).unwrap();
        assert_eq!(state(&exp, &job).unwrap(), State::Interrupted);
        command(&f.args).unwrap();
        assert_eq!(
            std::fs::read_to_string(s2.join("launches")).unwrap(),
            "0\n1\n",
            "resumed"
        );
        let after = [out.join("a/s1"), out.join("b"), out.join("random")].map(|d| snapshot(&d));
        assert!(untouched == after, "finished runs were touched");
        assert_eq!(report(&f), before);
        std::fs::remove_dir_all(&f.root).ok();
    }

    /// Kept records (no checkpoints, no logs) are enough for a later `run` on a copy
    /// of them to train nothing of what finished, and for the same report; keeping
    /// again changes nothing, and a kept file that differs is refused.
    #[test]
    fn kept_runs_are_finished_for_a_later_run_and_report_the_same_table() {
        use crate::experiment::keep::{keep, Kept};
        let f = fixture("keep");
        command(&f.args).unwrap();
        let before = report(&f);
        let (exp, out) = f.args.target.load().unwrap();
        let kept = f.root.join("kept");
        // A score naming its checkpoint under --out is kept without the machine's path.
        let score = out.join("a/s1/final/eval.jsonl");
        let line = std::fs::read_to_string(&score).unwrap();
        let sourced = line.replacen(
            '{',
            &format!("{{\"source\":\"{}/a/s1/checkpoints\",", out.display()),
            1,
        );
        std::fs::write(&score, &sourced).unwrap();
        let k = keep(&exp, &out, &kept).unwrap();
        let kept_line = std::fs::read_to_string(kept.join("a/s1/final/eval.jsonl")).unwrap();
        assert!(
            kept_line.contains("\"source\":\"OUT/a/s1/checkpoints\"")
                && !kept_line.contains(&*out.to_string_lossy()),
            "{kept_line}"
        );
        assert_eq!(
            k,
            Kept {
                copied: 5,
                already: 0,
                unfinished: 0
            }
        );
        assert!(!kept.join("a/s1/checkpoints").exists() && !kept.join("a/s1/launches").exists());
        assert!(kept.join("a/s1/metrics.jsonl").is_file());
        let snap = snapshot(&kept);
        assert_eq!(keep(&exp, &out, &kept).unwrap().already, 5);
        assert!(
            snap == snapshot(&kept),
            "keeping again touched the kept files"
        );
        // Elsewhere: a copy of the kept records, and the same experiment run on it.
        let elsewhere = f.root.join("elsewhere");
        std::fs::create_dir_all(&elsewhere).unwrap();
        assert!(std::process::Command::new("cp")
            .arg("-r")
            .arg(&kept)
            .arg(elsewhere.join("out"))
            .status()
            .unwrap()
            .success());
        let there = Fixture {
            args: RunArgs {
                target: Target {
                    file: f.args.target.file.clone(),
                    out: Some(elsewhere.join("out")),
                },
                ..f.args
            },
            root: elsewhere.clone(),
        };
        command(&there.args).unwrap();
        assert!(
            !elsewhere.join("out/a/s1/launches").exists(),
            "a kept run was trained again"
        );
        assert_eq!(report(&there), before);
        // A kept record that differs from the run's is never overwritten.
        std::fs::write(kept.join("b/s2/summary.json"), "{}").unwrap();
        let err = format!("{:#}", keep(&exp, &out, &kept).unwrap_err());
        assert!(err.contains("never overwritten"), "{err}");
        assert_eq!(
            std::fs::read(kept.join("b/s2/summary.json")).unwrap(),
            b"{}"
        );
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn a_run_made_by_another_spec_is_refused_and_left_alone() {
        let f = fixture("spec");
        command(&f.args).unwrap();
        // Naming the table's evaluation is not another spec, and titles its table.
        let text = std::fs::read_to_string(&f.args.target.file).unwrap();
        let named = text.replace("[eval]\n", "[eval]\nname = \"Unheard\"\n");
        std::fs::write(&f.args.target.file, &named).unwrap();
        command(&f.args).unwrap();
        assert!(report(&f).contains("### Unheard\n"), "{}", report(&f));
        let text = std::fs::read_to_string(&f.args.target.file).unwrap();
        std::fs::write(
            &f.args.target.file,
            text.replace("steps = 2000", "steps = 3000"),
        )
        .unwrap();
        let before = snapshot(&f.root.join("out"));
        let err = format!("{:#}", command(&f.args).unwrap_err());
        assert!(
            err.contains("made by a different spec") && err.contains("another --out"),
            "{err}"
        );
        assert!(before == snapshot(&f.root.join("out")));
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn an_evaluation_added_later_scores_the_finished_runs_and_touches_nothing() {
        let f = fixture("extra");
        command(&f.args).unwrap();
        let out = f.root.join("out");
        let before = snapshot(&out);
        let unheard = report(&f);
        let file = &f.args.target.file;
        let text = std::fs::read_to_string(file).unwrap();
        let heard =
            "[[extra_eval]]\nname = \"Heard\"\nepisodes = 10\nset = ['eval.sounds=\"heard\"']\n";
        std::fs::write(
            file,
            text.replacen("[[row]]", &format!("{heard}[[row]]"), 1),
        )
        .unwrap();
        command(&f.args).unwrap();
        // Nothing trained again and no file of the finished runs changed: only the new
        // evaluation's directories were added.
        let after = snapshot(&out);
        for (path, bytes, modified) in &before {
            let now = after
                .iter()
                .find(|(p, _, _)| p == path)
                .expect("a file kept");
            assert!(
                &now.1 == bytes && &now.2 == modified,
                "{} touched",
                path.display()
            );
        }
        let added: Vec<String> = after
            .iter()
            .filter(|(p, _, _)| !before.iter().any(|(b, _, _)| b == p))
            .map(|(p, _, _)| p.strip_prefix(&out).unwrap().display().to_string())
            .collect();
        assert!(
            added.iter().all(|p| p.contains("/final-heard/")),
            "{added:?}"
        );
        for want in [
            "a/s1/final-heard/eval.jsonl",
            "random/random/final-heard/spec.json",
        ] {
            assert!(added.contains(&want.to_string()), "{want} not in {added:?}");
        }
        let md = report(&f);
        let (table, heard_table) = md.split_once("### Heard").expect("a Heard table");
        assert!(table.contains("### val split"), "{md}");
        assert!(heard_table.contains("with `eval.sounds=\"heard\"`"), "{md}");
        assert!(
            heard_table.contains("| A | 2 of 2 | 0.900 [0.900, 0.900] |"),
            "{md}"
        );
        assert!(heard_table.contains("| Random | 1 of 1 | 0.900 |"), "{md}");
        // The table's own evaluation reads as before.
        let row_a = |m: &str| {
            m.lines()
                .find(|l| l.starts_with("| A | 2 of 2"))
                .map(String::from)
        };
        assert_eq!(row_a(table), row_a(&unheard));
        // A changed evaluation under the same name is refused; nothing is touched.
        let text = std::fs::read_to_string(file).unwrap();
        let changed = text.replace("episodes = 10\nset", "episodes = 20\nset");
        assert_ne!(changed, text);
        std::fs::write(file, changed).unwrap();
        let kept = snapshot(&out);
        let err = format!("{:#}", command(&f.args).unwrap_err());
        assert!(
            err.contains("scored by a different evaluation \"Heard\""),
            "{err}"
        );
        assert!(kept == snapshot(&out));
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn a_pt_row_pretrains_once_and_every_seed_starts_from_its_weights() {
        let f = fixture("pt");
        let pd = format!(
            "{}/../configs/pdescrl-tiny.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        let file = &f.args.target.file.clone();
        let text = std::fs::read_to_string(file).unwrap();
        let pt_row = format!(
            "[[row]]\nname = \"C\"\nconfig = \"{pd}\"\npt = true\n\
             [pretrain]\nsteps = 7\nsamples = 10\nval_samples = 5\n"
        );
        std::fs::write(file, format!("{text}{pt_row}")).unwrap();
        let out = f.root.join("out");
        let read = |p: &str| std::fs::read_to_string(out.join(p)).unwrap_or_default();
        // A broken step 1 fails the row's runs, named, and nothing else.
        std::fs::create_dir_all(out.join("c")).unwrap();
        std::fs::write(out.join("c/fail-pt"), "").unwrap();
        let err = format!("{:#}", command(&f.args).unwrap_err());
        assert!(err.contains("2 run(s) failed"), "{err}");
        let md = report(&f);
        assert!(
            md.contains("- C seed 1: step 1 (PT): pretraining row \"C\" ended with status 4"),
            "{md}"
        );
        assert!(md.contains("| A | 2 of 2 |"), "{md}");
        assert!(!out.join("c/pt").exists() && !out.join("c/s1/launches").exists());
        // Once it works: the dataset built once (train and val), the row pretrained
        // once, and both seeds start from its weights.
        std::fs::remove_file(out.join("c/fail-pt")).unwrap();
        std::fs::remove_file(out.join("c/pretrains")).unwrap();
        let retry = RunArgs {
            retry_failed: true,
            ..f.args
        };
        command(&retry).unwrap();
        assert_eq!(
            read("pt-data/builds"),
            "train\nval\ntrain\nval\ntrain\nval\n"
        );
        assert_eq!(read("c/pretrains"), "pretrain\n");
        let pt = std::fs::canonicalize(out.join("c/pt")).unwrap();
        for seed in ["s1", "s2"] {
            assert_eq!(
                read(&format!("c/{seed}/init_from")),
                format!("run.init_from={:?}\n", pt.display().to_string())
            );
        }
        assert!(read("a/s1/init_from").is_empty(), "only the PT row");
        // A third seed later: the same weights, nothing pretrained or built again.
        let text = std::fs::read_to_string(file).unwrap();
        std::fs::write(
            file,
            text.replace("pt = true\n", "pt = true\nseeds = [1, 2, 3]\n"),
        )
        .unwrap();
        command(&retry).unwrap();
        assert_eq!(read("c/pretrains"), "pretrain\n");
        assert_eq!(read("pt-data/builds").lines().count(), 6);
        assert!(read("c/s3/init_from").contains(&pt.display().to_string()));
        // Step 1 of another spec (more steps) is refused before anything runs.
        let text = std::fs::read_to_string(file).unwrap();
        std::fs::write(file, text.replace("steps = 7", "steps = 8")).unwrap();
        let kept = snapshot(&out);
        let err = format!("{:#}", command(&retry).unwrap_err());
        assert!(err.contains("different spec"), "{err}");
        assert!(kept == snapshot(&out));
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn a_goal_row_pretrains_its_classifier_once_from_its_pt_weights_and_its_teacher_is_the_rows() {
        let f = fixture("goal");
        let pd = format!(
            "{}/../configs/pdescrl-tiny.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        let file = &f.args.target.file.clone();
        let text = std::fs::read_to_string(file).unwrap();
        let gd = "model.preset_overrides.goal_descriptor.enabled=true";
        let rows = format!(
            "[[row]]\nname = \"G\"\nconfig = \"{pd}\"\nset = ['descrl.variant=\"none\"', \"{gd}\"]\ngoal_pt = true\n\
             [[row]]\nname = \"H\"\nconfig = \"{pd}\"\nset = [\"{gd}\"]\npt = true\ngoal_pt = true\nseeds = [1]\n\
             [[row]]\nname = \"V\"\nconfig = \"{pd}\"\nseeds = [1]\n\
             teacher = {{ backend = \"vlm\", url = \"http://127.0.0.1:8080/v1\", model = \"m\", args = [\"--vlm-concurrency\", \"2\"] }}\n\
             [pretrain]\nsteps = 7\nsamples = 10\nval_samples = 5\n[goal_pretrain]\nsteps = 3\n"
        );
        std::fs::write(file, format!("{text}{rows}")).unwrap();
        let out = f.root.join("out");
        let read = |p: &str| std::fs::read_to_string(out.join(p)).unwrap_or_default();
        // A broken goal pre-training fails the row's runs, named; the others run.
        std::fs::create_dir_all(out.join("g")).unwrap();
        std::fs::write(out.join("g/fail-goal"), "").unwrap();
        let err = format!("{:#}", command(&f.args).unwrap_err());
        assert!(err.contains("2 run(s) failed"), "{err}");
        let md = report(&f);
        assert!(
            md.contains("- G seed 1: SAVi's goal pre-training: the goal pre-training of row \"G\" ended with status 5"),
            "{md}"
        );
        assert!(!out.join("g/goal-pt").exists() && !out.join("g/s1/launches").exists());
        // H: PT first, then the goal pre-training from the PT weights; its seed
        // starts from the goal pre-training's output.
        let pt = std::fs::canonicalize(out.join("h/pt")).unwrap();
        let goal = std::fs::canonicalize(out.join("h/goal-pt")).unwrap();
        assert_eq!(read("h/goal-pretrains"), format!("{}\n", pt.display()));
        assert_eq!(
            read("h/s1/init_from"),
            format!("run.init_from={:?}\n", goal.display().to_string())
        );
        // V is labelled by the VLM it names, with its extra arguments.
        assert_eq!(
            read("v/s1/teacher").trim(),
            "--teacher vlm --vlm-url http://127.0.0.1:8080/v1 --vlm-model m \
             --teacher-arg --vlm-concurrency --teacher-arg 2"
        );
        assert_eq!(read("h/s1/teacher").trim(), "--teacher adgen");
        assert_eq!(
            read("a/s1/teacher").trim(),
            "",
            "a row without descriptions"
        );
        // Once it works: G's classifier is trained once (no PT to start from) and
        // both seeds start from it.
        std::fs::remove_file(out.join("g/fail-goal")).unwrap();
        std::fs::remove_file(out.join("g/goal-pretrains")).unwrap();
        let retry = RunArgs {
            retry_failed: true,
            ..f.args
        };
        command(&retry).unwrap();
        assert_eq!(read("g/goal-pretrains"), "none\n");
        let g = std::fs::canonicalize(out.join("g/goal-pt")).unwrap();
        for seed in ["s1", "s2"] {
            assert!(read(&format!("g/{seed}/init_from")).contains(&g.display().to_string()));
        }
        // The server's address is not part of a run's spec; its model is.
        let text = std::fs::read_to_string(file).unwrap();
        std::fs::write(file, text.replace("127.0.0.1:8080", "127.0.0.1:8081")).unwrap();
        command(&retry).unwrap();
        assert_eq!(read("v/s1/launches"), "0\n", "not trained again");
        let text = std::fs::read_to_string(file).unwrap();
        std::fs::write(file, text.replace("model = \"m\"", "model = \"n\"")).unwrap();
        let err = format!("{:#}", command(&retry).unwrap_err());
        assert!(err.contains("different spec"), "{err}");
        // A goal pre-training of another spec is refused before anything runs.
        std::fs::write(
            file,
            text.replace("[goal_pretrain]\nsteps = 3", "[goal_pretrain]\nsteps = 4"),
        )
        .unwrap();
        let kept = snapshot(&out);
        let err = format!("{:#}", command(&retry).unwrap_err());
        assert!(err.contains("different spec"), "{err}");
        assert!(kept == snapshot(&out));
        std::fs::remove_dir_all(&f.root).ok();
    }

    #[test]
    fn durations_read_like_a_person_wrote_them() {
        assert_eq!(duration(40.0), "40 s");
        assert_eq!(duration(720.0), "12 min");
        assert_eq!(duration(3900.0), "1 h 05 min");
        // 1 h 59 min 30 s rounds up to the next hour, not down to 1 h 00 min.
        assert_eq!(duration(7170.0), "2 h 00 min");
        assert_eq!(duration(3590.0), "1 h 00 min");
    }
}
