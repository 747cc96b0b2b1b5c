//! Envs over the `Simulator` service: CartPole served by two `descrl-sim serve`
//! processes, stepped by two actors with `env.backend = "remote"`, learns through the
//! learner as the embedded envs do; one server killed and started again mid-run is a
//! fault the actor rides out (it waits for the server, then its envs are reset and
//! counted); an actor pointed at a server
//! of another task exits at start with both tasks named.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use descrl_e2e::{actor, bin, free_port, repo_root, summary, wait_until, Learner};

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
