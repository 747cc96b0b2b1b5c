//! Envs over the `Simulator` service: CartPole served by two `descrl-sim serve`
//! processes, stepped by two actors with `env.backend = "remote"`, learns through the
//! learner as the embedded envs do; one server killed and started again mid-run is a
//! fault the actor rides out (it waits for the server, then its envs are reset and
//! counted); an actor pointed at a server
//! of another task exits at start with both tasks named; F-DescRL trains through
//! remote envs, its future windows rendered by the server (`LookAhead`).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use descrl_e2e::{
    actor, bin, free_port, metric_value, repo_root, scrape, summary, teacher, wait_until, Learner,
};

/// `descrl-sim serve` on `port`, waited for until it prints its listening line.
fn serve(port: u16, args: &[&str]) -> Child {
    let mut child = Command::new(bin("descrl-sim"))
        .arg("serve")
        .args(args)
        .args(["--addr", &format!("127.0.0.1:{port}")])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.contains("listening on"), "{line}");
    child
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        self.0.kill().ok();
        self.0.wait().ok();
    }
}

#[test]
fn cartpole_served_over_the_simulator_service_learns_and_survives_a_server_restart() {
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/cartpole.toml");
    let (p0, p1) = (free_port(), free_port());
    let cartpole = ["--task", "cartpole", "--num-envs", "2"];
    let _s0 = Killed(serve(p0, &cartpole));
    let mut s1 = Killed(serve(p1, &cartpole));
    let steps = 61_440;
    let remote = format!("env.remote=[\"127.0.0.1:{p0}\", \"127.0.0.1:{p1}\"]");
    let mut learner = Learner::start(
        &config,
        dir.path(),
        &[
            "--total-env-steps",
            &steps.to_string(),
            "--set",
            "learner.checkpoint_every=0",
            "--set",
            "ppo.lr_schedule=\"constant\"",
            "--set",
            "env.backend=\"remote\"",
            "--set",
            &remote,
        ],
        None,
    );
    let a0 = actor(learner.port, "grpc", 0, dir.path(), &[]);
    let a1 = actor(learner.port, "grpc", 1, dir.path(), &[]);
    // Mid-run, actor 1's server dies and comes back a second later.
    assert!(
        wait_until(Duration::from_secs(120), || {
            let m = learner.metrics();
            descrl_e2e::metric_value(&m, "descrl_env_steps_total", "").unwrap_or(0.0) > 15_000.0
        }),
        "no progress:\n{}",
        learner.service.log_text()
    );
    s1.0.kill().unwrap();
    s1.0.wait().unwrap();
    // It stays down until actor 1 has noticed, so the test sees the wait-and-reconnect
    // path (a restart between two calls is noticed by the server's instance id:
    // simserver/tests/service.rs).
    assert!(
        wait_until(Duration::from_secs(60), || a1
            .log_text()
            .contains("simulator server went away")),
        "actor 1 did not notice its server die:\n{}",
        a1.log_text()
    );
    let _s1 = Killed(serve(p1, &cartpole));
    let code = learner.service.wait_timeout(Duration::from_secs(600));
    assert_eq!(
        code,
        Some(0),
        "learner log:\n{}",
        learner.service.log_text()
    );
    let s = summary(dir.path());
    assert!(s["env_steps"].as_u64().unwrap() >= steps, "{s}");
    let ret = s["mean_return_20"].as_f64().unwrap();
    assert!(
        ret > 100.0,
        "mean return over the last 20 episodes {ret}: {s}"
    );
    let log1 = a1.log_text();
    assert!(log1.contains("simulator server went away"), "{log1}");
    assert!(
        log1.contains("simulator server back; its envs were reset"),
        "{log1}"
    );
    assert!(
        !a0.log_text().contains("simulator server went away"),
        "{}",
        a0.log_text()
    );
}

#[test]
fn an_actor_pointed_at_a_server_of_another_task_exits_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/cartpole.toml");
    let port = free_port();
    let _nav = Killed(serve(port, &["--task", "savnav", "--num-envs", "2"]));
    let learner = Learner::start(
        &config,
        dir.path(),
        &["--set", "env.backend=\"remote\""],
        None,
    );
    let mut a = actor(
        learner.port,
        "grpc",
        0,
        dir.path(),
        &["--sim", &format!("127.0.0.1:{port}")],
    );
    let code = a.wait_timeout(Duration::from_secs(120));
    assert_eq!(code, Some(1), "{}", a.log_text());
    let log = a.log_text();
    assert!(
        log.contains("serves task `savnav`, the run trains `cartpole`"),
        "{log}"
    );
}

/// One actor on two servers (`env.servers_per_actor = 2`) overlaps their steps with
/// inference (`actor.overlap_steps`), and the run trains to the end; a list that would
/// give an actor one server twice is refused at start.
#[test]
fn an_actor_on_two_servers_overlaps_their_steps_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/cartpole.toml");
    let (p0, p1) = (free_port(), free_port());
    let cartpole = ["--task", "cartpole", "--num-envs", "2"];
    let _s0 = Killed(serve(p0, &cartpole));
    let _s1 = Killed(serve(p1, &cartpole));
    let remote = format!("env.remote=[\"127.0.0.1:{p0}\", \"127.0.0.1:{p1}\"]");
    let sets = [
        "--set",
        "env.backend=\"remote\"",
        "--set",
        &remote,
        "--set",
        "env.servers_per_actor=2",
        "--set",
        "actor.overlap_steps=true",
        "--set",
        "actor.num_envs=4",
        "--set",
        "learner.segments_per_update=1",
        "--set",
        "learner.checkpoint_every=0",
    ];
    let steps = 4 * 128 * 6;
    let mut args = vec!["--total-env-steps".to_string(), steps.to_string()];
    args.extend(sets.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut learner = Learner::start(&config, dir.path(), &args, None);
    let a0 = actor(learner.port, "grpc", 0, dir.path(), &[]);
    let code = learner.service.wait_timeout(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{}", learner.service.log_text());
    let s = summary(dir.path());
    assert!(s["env_steps"].as_u64().unwrap() >= steps as u64, "{s}");
    let log = a0.log_text();
    assert!(
        log.contains("overlapping the servers' steps with inference: on"),
        "{log}"
    );
    assert!(log.contains("envs=4"), "{log}");
    // Three servers for the actor out of a list of two: one twice, refused by name.
    let dir2 = tempfile::tempdir().unwrap();
    let mut args: Vec<&str> = sets.to_vec();
    args.extend(["--set", "env.servers_per_actor=3"]);
    let learner = Learner::start(&config, dir2.path(), &args, None);
    let mut a = actor(learner.port, "grpc", 0, dir2.path(), &[]);
    let code = a.wait_timeout(Duration::from_secs(120));
    assert_eq!(code, Some(1), "{}", a.log_text());
    assert!(
        a.log_text()
            .contains("would step the Simulator server 127.0.0.1:"),
        "{}",
        a.log_text()
    );
}

/// The teacher serving the shipped ADGenerator on `port`, waited for.
/// F-DescRL with `env.backend = "remote"`: the actor's future windows are the
/// server's look-ahead (`Simulator.LookAhead`), the teacher labels them, the learner
/// trains L_CE on them and finishes its steps.
#[test]
fn f_descrl_trains_through_remote_envs_with_the_servers_look_ahead() {
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let config = repo_root().join("configs/pdescrl-tiny.toml");
    let (sport, smetrics, tport, ametrics) = (free_port(), free_port(), free_port(), free_port());
    let _sim = Killed(serve(
        sport,
        &[
            "--config",
            &config.display().to_string(),
            "--num-envs",
            "2",
            "--metrics-addr",
            &format!("127.0.0.1:{smetrics}"),
        ],
    ));
    let teacher_proc = teacher(tport, dir.path(), &[]);
    let steps = 640;
    let remote = format!("env.remote=[\"127.0.0.1:{sport}\"]");
    let mut learner = Learner::start(
        &config,
        dir.path(),
        &[
            "--no-shm",
            "--total-env-steps",
            &steps.to_string(),
            "--set",
            "descrl.variant=\"future\"",
            "--set",
            "env.backend=\"remote\"",
            "--set",
            &remote,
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
            "descrl.label_stride=2",
            "--set",
            "descrl.label_deadline_ms=3000",
        ],
        None,
    );
    let a = actor(
        learner.port,
        "grpc",
        0,
        dir.path(),
        &[
            "--teacher",
            &format!("http://127.0.0.1:{tport}"),
            "--metrics-addr",
            &format!("127.0.0.1:{ametrics}"),
        ],
    );
    let code = learner.service.wait_timeout(Duration::from_secs(300));
    let logs = || {
        format!(
            "learner:\n{}\nactor:\n{}\nteacher:\n{}",
            learner.service.log_text(),
            a.log_text(),
            teacher_proc.log_text()
        )
    };
    assert_eq!(code, Some(0), "{}", logs());
    let s = summary(dir.path());
    assert!(s["env_steps"].as_u64().unwrap() >= steps, "{s}");
    let coverage = s["label_coverage"].as_f64().unwrap_or(0.0);
    assert!(
        coverage > 0.0,
        "no labelled steps reached the learner: {s}\n{}",
        logs()
    );
    // L_CE was trained on those labels.
    let ce: Vec<f64> = descrl_e2e::jsonl(dir.path())
        .iter()
        .filter_map(|l| l["stats"]["ce_loss"].as_f64())
        .collect();
    assert!(
        !ce.is_empty() && ce.iter().all(|c| c.is_finite() && *c > 0.0),
        "L_CE per update: {ce:?}"
    );
    // The actor's envs are the server's: it stepped them remotely, and each label's
    // window is a look-ahead the server rendered.
    let alog = a.log_text();
    assert!(alog.contains("stepping remote envs"), "{alog}");
    assert!(
        alog.contains("variant=\"future\"") || alog.contains("variant=future"),
        "{alog}"
    );
    let am = scrape(ametrics);
    let label = |outcome: &str| {
        metric_value(
            &am,
            "descrl_actor_labels_total",
            &format!("outcome=\"{outcome}\""),
        )
        .unwrap_or(0.0)
    };
    assert!(label("ok") > 0.0, "{am}\n{}", logs());
    // A look-ahead that failed would count as a failed label.
    assert_eq!(label("failed"), 0.0, "{am}\n{}", logs());
    let sm = scrape(smetrics);
    let look_aheads =
        metric_value(&sm, "descrl_sim_requests_total", "method=\"look_ahead\"").unwrap_or(0.0);
    assert!(look_aheads >= label("ok"), "{sm}\n{am}");
    eprintln!(
        "F-DescRL over remote envs: {} env steps, label coverage {coverage:.2}, labels ok {}, timed out {}, look-aheads served {look_aheads}; {:.1} s",
        s["env_steps"],
        label("ok"),
        label("timed_out"),
        started.elapsed().as_secs_f64()
    );
}
