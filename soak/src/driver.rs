//! The chaos soak: a real run (learner, teacher, actors over shared memory and gRPC)
//! for a set time while faults come at moments drawn from a fixed seed.
//!
//! Faults, one at a time, each kind equally often (every round of five shuffled):
//! - `kill_actor`: SIGKILL one actor, start it again 1–4 s later;
//! - `stop_learner` / `stop_teacher`: SIGSTOP for 2–8 s, then SIGCONT;
//! - `kill_teacher`: SIGKILL the teacher, start it again 1–4 s later on its port;
//! - `kill_learner`: SIGKILL the learner, start it again 1–3 s later with `--resume`.
//!
//! A service that exits without the soak's doing is logged as such and started again
//! (a soak that needed that has failed). At the end the actors, then the learner, then
//! the teacher are stopped with SIGTERM, so the last lives book their ends.
//!
//! Not here: the ledger (`ledger`), the report (`main`).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::procs::{self, Proc};

/// What a soak runs and for how long.
pub struct Settings {
    pub config: PathBuf,
    pub overrides: Vec<String>,
    pub minutes: f64,
    pub seed: u64,
    pub out: PathBuf,
    pub bin_dir: PathBuf,
    pub shm_actors: usize,
    pub grpc_actors: usize,
    /// The ADGenerator the teacher serves; `None`: no teacher (and no teacher faults).
    pub teacher_checkpoint: Option<PathBuf>,
    pub faults_per_kind: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kind {
    KillActor,
    StopLearner,
    StopTeacher,
    KillTeacher,
    KillLearner,
}

impl Kind {
    pub const ALL: [Kind; 5] = [
        Kind::KillActor,
        Kind::StopLearner,
        Kind::StopTeacher,
        Kind::KillTeacher,
        Kind::KillLearner,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Kind::KillActor => "kill_actor",
            Kind::StopLearner => "stop_learner",
            Kind::StopTeacher => "stop_teacher",
            Kind::KillTeacher => "kill_teacher",
            Kind::KillLearner => "kill_learner",
        }
    }

    fn needs_teacher(self) -> bool {
        matches!(self, Kind::StopTeacher | Kind::KillTeacher)
    }
}

/// One fault as it happened.
#[derive(Debug, Clone)]
pub struct Fault {
    /// Seconds since the soak began.
    pub at_s: f64,
    pub kind: Kind,
    pub target: String,
    /// How long the target was stopped or dead.
    pub down_s: f64,
}

/// What a soak did: its faults, its services' lives, and the machine around them.
pub struct Outcome {
    pub faults: Vec<Fault>,
    pub procs: Vec<Proc>,
    /// Exits no fault caused: (service, when, how).
    pub unexpected: Vec<(String, f64, String)>,
    pub wall_s: f64,
    pub dev_shm_bytes: (u64, u64),
    pub run_dir: PathBuf,
    pub journals: PathBuf,
}

/// The soak's services by role.
struct Services {
    learner: Proc,
    teacher: Option<Proc>,
    actors: Vec<Proc>,
    learner_port: u16,
    teacher_port: u16,
}

impl Services {
    fn all(&mut self) -> impl Iterator<Item = &mut Proc> {
        std::iter::once(&mut self.learner)
            .chain(self.teacher.as_mut())
            .chain(self.actors.iter_mut())
    }

    fn start_learner(&mut self, resume: bool) -> anyhow::Result<()> {
        self.learner
            .start(if resume { &["--resume"] } else { &[] })?;
        if !procs::wait_port(self.learner_port, Duration::from_secs(120)) {
            bail!(
                "the learner did not listen on {} within 120 s; see {}",
                self.learner_port,
                self.learner
                    .lives
                    .last()
                    .map_or(PathBuf::new(), |l| l.log.clone())
                    .display()
            );
        }
        Ok(())
    }

    fn start_teacher(&mut self) -> anyhow::Result<()> {
        let port = self.teacher_port;
        if let Some(t) = self.teacher.as_mut() {
            t.start(&[])?;
            if !procs::wait_port(port, Duration::from_secs(60)) {
                bail!("the teacher did not listen on {port} within 60 s");
            }
        }
        Ok(())
    }
}

fn build(s: &Settings, epoch: Instant) -> anyhow::Result<Services> {
    let bin = |n: &str| {
        let p = s.bin_dir.join(n);
        if p.exists() {
            Ok(p)
        } else {
            Err(anyhow::anyhow!(
                "{} is missing (build it: cargo build --release -p {n})",
                p.display()
            ))
        }
    };
    let logs = s.out.join("logs");
    let journals = s.out.join("journals");
    std::fs::create_dir_all(&logs)?;
    std::fs::create_dir_all(&journals)?;
    let (learner_port, teacher_port, metrics_port) = (
        procs::free_port()?,
        procs::free_port()?,
        procs::free_port()?,
    );
    let mut largs: Vec<String> = [
        "train",
        "--config",
        &s.config.display().to_string(),
        "--run-dir",
        &s.out.join("run").display().to_string(),
        "--grpc-addr",
        &format!("127.0.0.1:{learner_port}"),
        "--metrics-addr",
        &format!("127.0.0.1:{metrics_port}"),
        "--shm-prefix",
        &format!("descrl-soak/{}", std::process::id()),
        "--journal",
        "--progress-every-s",
        "10",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    for o in &s.overrides {
        largs.push("--set".into());
        largs.push(o.clone());
    }
    let learner = Proc::new("learner", &bin("descrl-learner")?, largs, &logs, epoch);
    let teacher = match &s.teacher_checkpoint {
        Some(ckpt) => Some(Proc::new(
            "teacher",
            &bin("descrl-teacher")?,
            vec![
                "serve".into(),
                "--addr".into(),
                format!("127.0.0.1:{teacher_port}"),
                "--backend".into(),
                "adgen".into(),
                "--checkpoint".into(),
                ckpt.display().to_string(),
            ],
            &logs,
            epoch,
        )),
        None => None,
    };
    let actor_bin = bin("descrl-actor")?;
    let actors = (0..s.shm_actors + s.grpc_actors)
        .map(|i| {
            let transport = if i < s.shm_actors { "shm" } else { "grpc" };
            let name = format!("actor{i}");
            let mut args = vec![
                "--learner".to_string(),
                format!("http://127.0.0.1:{learner_port}"),
                "--transport".into(),
                transport.into(),
                "--name".into(),
                name.clone(),
                "--index".into(),
                i.to_string(),
                "--journal".into(),
                journals.join(format!("{name}.jsonl")).display().to_string(),
                "--give-up-after-s".into(),
                "900".into(),
            ];
            if s.teacher_checkpoint.is_some() {
                args.push("--teacher".into());
                args.push(format!("http://127.0.0.1:{teacher_port}"));
            }
            Proc::new(&name, &actor_bin, args, &logs, epoch)
        })
        .collect();
    Ok(Services {
        learner,
        teacher,
        actors,
        learner_port,
        teacher_port,
    })
}

/// The faults of a soak, in order: `per_kind` rounds of every kind, each round shuffled.
pub fn schedule(rng: &mut Pcg64, per_kind: usize, teacher: bool) -> Vec<Kind> {
    let kinds: Vec<Kind> = Kind::ALL
        .into_iter()
        .filter(|k| teacher || !k.needs_teacher())
        .collect();
    let mut out = Vec::new();
    for _ in 0..per_kind {
        let mut round = kinds.clone();
        round.shuffle(rng);
        out.extend(round);
    }
    out
}

/// Runs the soak of `s` and returns what happened (the ledger is read afterwards).
pub fn run(s: &Settings) -> anyhow::Result<Outcome> {
    let epoch = Instant::now();
    let mut rng = Pcg64::seed_from_u64(s.seed);
    let shm_start = procs::dev_shm_bytes();
    let mut sv = build(s, epoch)?;
    sv.start_teacher()?;
    sv.start_learner(false)?;
    for a in &mut sv.actors {
        a.start(&[])?;
    }
    let mut unexpected = Vec::new();
    let mut last_sample = None;
    let mut tick =
        |sv: &mut Services, unexpected: &mut Vec<(String, f64, String)>| -> anyhow::Result<()> {
            let now = epoch.elapsed().as_secs_f64();
            if last_sample.is_none_or(|t: f64| now - t >= 10.0) {
                last_sample = Some(now);
                for p in sv.all() {
                    p.sample_rss();
                }
            }
            let mut restart = Vec::new();
            for (i, p) in sv.all().enumerate() {
                if let Some(how) = p.exited() {
                    eprintln!(
                        "descrl-soak: {} {how} at {now:.0} s; starting it again",
                        p.name
                    );
                    unexpected.push((p.name.clone(), now, how));
                    restart.push(i);
                }
            }
            for i in restart {
                match (i, sv.teacher.is_some()) {
                    (0, _) => sv.start_learner(true)?,
                    (1, true) => sv.start_teacher()?,
                    _ => {
                        let a = i - 1 - usize::from(sv.teacher.is_some());
                        sv.actors[a].start(&[])?;
                    }
                }
            }
            Ok(())
        };
    // Let the run get going before the first fault.
    let warm = Instant::now();
    let metrics = s.out.join("run").join("metrics.jsonl");
    while warm.elapsed() < Duration::from_secs(180)
        && std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < 3
    {
        tick(&mut sv, &mut unexpected)?;
        std::thread::sleep(Duration::from_millis(500));
    }
    let plan = schedule(&mut rng, s.faults_per_kind, sv.teacher.is_some());
    let end_at = s.minutes * 60.0 - 20.0;
    let mut faults = Vec::new();
    for (n, &kind) in plan.iter().enumerate() {
        let now = epoch.elapsed().as_secs_f64();
        let slot = (end_at - now) / (plan.len() - n) as f64;
        // Each fault takes ~4 s of down time; the rest of its slot is the gap before it.
        let gap = ((slot - 4.0).max(0.5)) * rng.random_range(0.5..1.5);
        let t = Instant::now();
        while t.elapsed().as_secs_f64() < gap {
            tick(&mut sv, &mut unexpected)?;
            std::thread::sleep(Duration::from_millis(250));
        }
        let f = inject(&mut sv, kind, &mut rng, epoch)
            .with_context(|| format!("fault {n} ({})", kind.name()))?;
        eprintln!(
            "descrl-soak: [{:6.0} s] fault {:3} {:<12} {:<8} down {:.1} s",
            f.at_s,
            n + 1,
            kind.name(),
            f.target,
            f.down_s
        );
        faults.push(f);
    }
    while epoch.elapsed().as_secs_f64() < s.minutes * 60.0 {
        tick(&mut sv, &mut unexpected)?;
        std::thread::sleep(Duration::from_millis(250));
    }
    for p in sv.all() {
        p.sample_rss();
    }
    for a in &mut sv.actors {
        if !a.stop(Duration::from_secs(60)) {
            eprintln!(
                "descrl-soak: {} did not stop within 60 s of SIGTERM",
                a.name
            );
        }
    }
    if !sv.learner.stop(Duration::from_secs(600)) {
        eprintln!("descrl-soak: the learner did not stop within 600 s of SIGTERM");
    }
    if let Some(t) = sv.teacher.as_mut() {
        t.stop(Duration::from_secs(30));
    }
    let wall_s = epoch.elapsed().as_secs_f64();
    let mut procs = vec![sv.learner];
    procs.extend(sv.teacher);
    procs.extend(sv.actors);
    Ok(Outcome {
        faults,
        procs,
        unexpected,
        wall_s,
        dev_shm_bytes: (shm_start, procs::dev_shm_bytes()),
        run_dir: s.out.join("run"),
        journals: s.out.join("journals"),
    })
}

fn pause(range: std::ops::Range<f64>, rng: &mut Pcg64) -> f64 {
    let d = rng.random_range(range);
    std::thread::sleep(Duration::from_secs_f64(d));
    d
}

fn inject(sv: &mut Services, kind: Kind, rng: &mut Pcg64, epoch: Instant) -> anyhow::Result<Fault> {
    let at_s = epoch.elapsed().as_secs_f64();
    let t = Instant::now();
    let target = match kind {
        Kind::KillActor => {
            let i = rng.random_range(0..sv.actors.len());
            sv.actors[i].kill();
            pause(1.0..4.0, rng);
            sv.actors[i].start(&[])?;
            sv.actors[i].name.clone()
        }
        Kind::StopLearner | Kind::StopTeacher => {
            let p = if kind == Kind::StopLearner {
                &mut sv.learner
            } else {
                sv.teacher.as_mut().context("no teacher")?
            };
            p.signal(libc::SIGSTOP);
            pause(2.0..8.0, rng);
            p.signal(libc::SIGCONT);
            p.name.clone()
        }
        Kind::KillTeacher => {
            sv.teacher.as_mut().context("no teacher")?.kill();
            pause(1.0..4.0, rng);
            sv.start_teacher()?;
            "teacher".into()
        }
        Kind::KillLearner => {
            sv.learner.kill();
            pause(1.0..3.0, rng);
            sv.start_learner(true)?;
            "learner".into()
        }
    };
    Ok(Fault {
        at_s,
        kind,
        target,
        down_s: t.elapsed().as_secs_f64(),
    })
}

/// The journals of a soak's actors, by name (`actorN.jsonl` under `dir`).
pub fn actor_journals(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "jsonl"))
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schedule_has_every_kind_equally_often_and_is_the_same_for_a_seed() {
        let a = schedule(&mut Pcg64::seed_from_u64(7), 20, true);
        let b = schedule(&mut Pcg64::seed_from_u64(7), 20, true);
        assert_eq!(a, b);
        assert_eq!(a.len(), 100);
        for k in Kind::ALL {
            assert_eq!(a.iter().filter(|&&x| x == k).count(), 20, "{k:?}");
        }
        assert_ne!(a, schedule(&mut Pcg64::seed_from_u64(8), 20, true));
        let no_teacher = schedule(&mut Pcg64::seed_from_u64(7), 3, false);
        assert_eq!(no_teacher.len(), 9);
        assert!(no_teacher.iter().all(|k| !k.needs_teacher()));
    }
}
