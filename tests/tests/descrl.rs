//! The description path end to end: a learner on the P-DescRL config, an actor and
//! the teacher serving the shipped ADGenerator. Labels with top-5 soft targets reach
//! the learner and L_CE is trained; the teacher killed mid-run leaves actor and learner going (labels masked
//! and counted); labelling resumes when it comes back on the same port.

use std::path::Path;
use std::time::Duration;

use descrl_e2e::{
    actor, free_port, metric_value, repo_root, scrape, teacher, wait_until, Learner, Service,
};

fn labels(actor_metrics: u16, outcome: &str) -> f64 {
    metric_value(
        &scrape(actor_metrics),
        "descrl_actor_labels_total",
        &format!("outcome=\"{outcome}\""),
    )
    .unwrap_or(0.0)
}

fn labelled_steps(learner: &Learner) -> f64 {
    metric_value(&learner.metrics(), "descrl_labelled_steps_total", "").unwrap_or(0.0)
}

fn updates(learner: &Learner) -> f64 {
    metric_value(&learner.metrics(), "descrl_updates_total", "").unwrap_or(0.0)
}

/// A learner on the P-DescRL config, small and fast: 2 envs, segments of 16 steps,
/// a label every 2nd step, top-5 soft targets (knowledge distillation); `extra`
/// flags after these.
/// A gRPC actor of `learner` that asks `teacher` (a URL) for its labels, with its
/// metrics on `metrics_port`.
fn labelling_actor(learner: &Learner, dir: &Path, teacher: &str, metrics_port: u16) -> Service {
    let metrics = format!("127.0.0.1:{metrics_port}");
    actor(
        learner.port,
        "grpc",
        0,
        dir,
        &["--teacher", teacher, "--metrics-addr", &metrics],
    )
}

fn pdescrl_learner(dir: &Path) -> Learner {
    pdescrl_learner_with(dir, &[])
}

fn pdescrl_learner_with(dir: &Path, extra: &[&str]) -> Learner {
    let base = [
        "--no-shm",
        "--total-env-steps",
        "100000000",
        "--set",
        "actor.num_envs=2",
        "--set",
        "actor.segment_steps=16",
        "--set",
        "actor.max_segments_per_version=0",
        "--set",
        "learner.segments_per_update=1",
        "--set",
        "learner.checkpoint_every=0",
        "--set",
        "ppo.minibatches=1",
        "--set",
        "ppo.epochs=1",
        "--set",
        "eval.every=0",
        "--set",
        "env.num_scenes=4",
        "--set",
        "descrl.label_stride=2",
        "--set",
        "descrl.label_deadline_ms=3000",
        // Knowledge distillation: L_CE against the ADGenerator's top-5.
        "--set",
        "descrl.soft_top_k=5",
    ];
    let args: Vec<&str> = base.iter().chain(extra).copied().collect();
    Learner::start(
        &repo_root().join("configs/pdescrl-tiny.toml"),
        dir,
        &args,
        None,
    )
}

/// A segment that ships before its labels come (deadline 0: a segment never waits)
/// loses none of them: the answers that come after it go out as labels-only
/// segments, which the learner accepts and trains L_CE on.
#[test]
fn labels_that_come_after_their_segment_shipped_are_still_trained_on() {
    let dir = tempfile::tempdir().unwrap();
    let tport = free_port();
    let teacher_proc = teacher(tport, dir.path(), &[]);
    let learner = pdescrl_learner_with(dir.path(), &["--set", "descrl.label_deadline_ms=0"]);
    let ametrics = free_port();
    let a = labelling_actor(
        &learner,
        dir.path(),
        &format!("http://127.0.0.1:{tport}"),
        ametrics,
    );
    let late = |outcome: &str| {
        metric_value(
            &learner.metrics(),
            "descrl_late_labels_total",
            &format!("outcome=\"{outcome}\""),
        )
        .unwrap_or(0.0)
    };
    assert!(
        wait_until(Duration::from_secs(240), || late("trained") >= 20.0),
        "no late labels trained on:\nlearner:\n{}\nactor:\n{}\nteacher:\n{}",
        learner.service.log_text(),
        a.log_text(),
        teacher_proc.log_text()
    );
    let shipped = metric_value(
        &scrape(ametrics),
        "descrl_actor_late_labels_total",
        "outcome=\"shipped\"",
    )
    .unwrap_or(0.0);
    assert!(shipped >= 20.0, "{}", scrape(ametrics));
    // The ADGenerator's descriptions run past this config's max_len of 24 words more
    // often than not (issue 15: 75 %); the actor counts the labels it cut.
    let cut = metric_value(&scrape(ametrics), "descrl_actor_labels_cut_total", "");
    assert!(cut.is_some_and(|c| c >= 1.0), "{}", scrape(ametrics));
    // Nothing the actor sent was refused as malformed, late labels included (stale
    // ones may be: this actor has no credit limit).
    let m = learner.metrics();
    assert!(
        !m.lines()
            .any(|l| l.starts_with("descrl_segments_rejected_total")
                && !l.contains("reason=\"stale\"")
                && !l.ends_with(" 0")),
        "{m}"
    );
    let ce = metric_value(&m, "descrl_loss_ce", "").expect("an L_CE gauge");
    assert!(ce.is_finite() && ce > 0.0, "L_CE = {ce}");
}

#[test]
fn labels_train_the_ad_predictor_and_a_killed_teacher_only_masks_them() {
    let dir = tempfile::tempdir().unwrap();
    let tport = free_port();
    let mut teacher_proc = teacher(tport, dir.path(), &[]);
    let learner = pdescrl_learner(dir.path());
    let ametrics = free_port();
    let teacher_url = format!("http://127.0.0.1:{tport}");
    let a = labelling_actor(&learner, dir.path(), &teacher_url, ametrics);
    // Labels come back and the learner trains on them.
    assert!(
        wait_until(Duration::from_secs(240), || labelled_steps(&learner)
            >= 40.0),
        "no labelled steps reached the learner:\nlearner:\n{}\nactor:\n{}\nteacher:\n{}",
        learner.service.log_text(),
        a.log_text(),
        teacher_proc.log_text()
    );
    assert!(labels(ametrics, "ok") >= 40.0);
    let ce = metric_value(&learner.metrics(), "descrl_loss_ce", "").expect("an L_CE gauge");
    assert!(ce.is_finite() && ce > 0.0, "L_CE = {ce}");

    // The teacher dies: actor and learner go on; the actor counts what it cannot get.
    teacher_proc.signal("KILL");
    let _ = teacher_proc.wait_timeout(Duration::from_secs(10));
    let before = updates(&learner);
    assert!(
        wait_until(Duration::from_secs(240), || updates(&learner)
            >= before + 5.0
            && labels(ametrics, "unavailable") >= 10.0),
        "training or counting stopped without the teacher:\nlearner:\n{}\nactor:\n{}",
        learner.service.log_text(),
        a.log_text()
    );
    let ok_before = labels(ametrics, "ok");

    // It comes back on the same port: labelling resumes.
    let _teacher_again = teacher(tport, dir.path(), &[]);
    assert!(
        wait_until(Duration::from_secs(240), || labels(ametrics, "ok")
            >= ok_before + 20.0),
        "labelling did not resume:\nactor:\n{}",
        a.log_text()
    );
    assert!(
        metric_value(
            &scrape(ametrics),
            "descrl_actor_teacher_reconnects_total",
            ""
        )
        .is_some_and(|v| v >= 1.0),
        "{}",
        scrape(ametrics)
    );
}

/// The same labels over iceoryx2: a teacher serving `--shm-prefix P`, an actor with
/// `--teacher shm://P`; no gRPC between them (the segments still go to the learner
/// over gRPC).
#[test]
fn labels_over_shared_memory_reach_the_learner() {
    let dir = tempfile::tempdir().unwrap();
    let tport = free_port();
    let prefix = format!("descrl-test-teacher/{}-{tport}", std::process::id());
    let teacher_proc = teacher(tport, dir.path(), &["--shm-prefix", &prefix]);
    let learner = pdescrl_learner(dir.path());
    let ametrics = free_port();
    let a = labelling_actor(&learner, dir.path(), &format!("shm://{prefix}"), ametrics);
    assert!(
        wait_until(Duration::from_secs(240), || labelled_steps(&learner)
            >= 40.0),
        "no labelled steps over shared memory:\nlearner:\n{}\nactor:\n{}\nteacher:\n{}",
        learner.service.log_text(),
        a.log_text(),
        teacher_proc.log_text()
    );
    assert!(labels(ametrics, "ok") >= 40.0, "{}", scrape(ametrics));
    assert_eq!(labels(ametrics, "failed"), 0.0);
    assert!(teacher_proc.log_text().contains("iceoryx2"));
}
