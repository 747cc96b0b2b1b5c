//! Across hosts, on this machine: network namespaces joined by veth links to one
//! bridge stand in for separate hosts (learner, teacher, two actors, a stranger),
//! with TLS and the run's token on. P-DescRL trains with the teacher on its own host;
//! an actor without the token is refused and counted; an actor whose link is cut for
//! 10 s registers again when it comes back, and every segment is accounted for at both
//! ends; a learner killed and resumed on its host is found again by both actors.
//!
//! Needs root and iproute2 (`ip netns`), which CI has; the namespaces, links and the
//! bridge are named after this process and removed at the end.

use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use descrl_e2e::{bin, checkpoints, metric_value, repo_root, scrape_at, wait_until, Service};

/// The hosts, in address order: 10.77.0.1 is the learner, .2 the teacher, ...
const HOSTS: [&str; 5] = ["learner", "teacher", "a0", "a1", "stranger"];

fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .expect("iproute2 (ip)");
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Namespaces `dl<tag>-<host>` on bridge `dlbr<tag>` (10.77.<net>.0/24; the root
/// namespace is .254). Removed on drop.
struct Net {
    tag: String,
    net: u32,
}

impl Net {
    fn new() -> Net {
        let pid = std::process::id();
        let net = Net {
            tag: format!("{}", pid % 100_000),
            net: 77 + pid % 100,
        };
        let br = net.bridge();
        ip(&["link", "add", &br, "type", "bridge"]);
        ip(&[
            "addr",
            "add",
            &format!("10.77.{}.254/24", net.net),
            "dev",
            &br,
        ]);
        ip(&["link", "set", &br, "up"]);
        for (i, h) in HOSTS.iter().enumerate() {
            let ns = net.ns(h);
            let (outer, inner) = (net.link(i), format!("dli{}-{i}", net.tag));
            ip(&["netns", "add", &ns]);
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ]);
            ip(&["link", "set", &inner, "netns", &ns]);
            ip(&["link", "set", &outer, "master", &br]);
            ip(&["link", "set", &outer, "up"]);
            let addr = format!("{}/24", net.addr(i));
            ip(&["-n", &ns, "addr", "add", &addr, "dev", &inner]);
            ip(&["-n", &ns, "link", "set", &inner, "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
        }
        net
    }

    fn bridge(&self) -> String {
        format!("dlbr{}", self.tag)
    }

    fn ns(&self, host: &str) -> String {
        format!("dl{}-{host}", self.tag)
    }

    /// The root-side end of host `i`'s link: down cuts the host off.
    fn link(&self, i: usize) -> String {
        format!("dlo{}-{i}", self.tag)
    }

    fn addr(&self, i: usize) -> String {
        format!("10.77.{}.{}", self.net, i + 1)
    }

    /// Starts `program` inside `host`'s namespace.
    fn start(
        &self,
        host: &str,
        name: &str,
        program: &Path,
        args: &[String],
        dir: &Path,
    ) -> Service {
        let mut all = vec![
            "netns".to_string(),
            "exec".into(),
            self.ns(host),
            program.display().to_string(),
        ];
        all.extend(args.iter().cloned());
        let log = dir.join(format!("{name}-{}.log", descrl_e2e::free_port()));
        Service::start(name, Path::new("ip"), &all, log)
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for h in HOSTS {
            let _ = Command::new("ip")
                .args(["netns", "del", &self.ns(h)])
                .status();
        }
        let _ = Command::new("ip")
            .args(["link", "del", &self.bridge()])
            .status();
    }
}

fn wait_listening(addr: SocketAddr, s: &mut Service) {
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(60) {
        if TcpStream::connect_timeout(&addr, Duration::from_millis(500)).is_ok() {
            return;
        }
        if let Ok(Some(_)) = s.child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("{} did not listen on {addr}:\n{}", s.name, s.log_text());
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// An actor's closing ledger line: (sent, accepted, refused, unacked).
fn ledger(log: &str) -> (u64, u64, u64, u64) {
    let line = log
        .lines()
        .find(|l| l.contains("segments sent"))
        .unwrap_or_else(|| panic!("no ledger line:\n{log}"));
    let num = |after: &str| -> u64 {
        let rest = &line[line.find(after).expect(after) + after.len()..];
        rest.trim_start()
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{after} in {line}"))
    };
    (
        num("segments sent"),
        num("accepted"),
        num("refused"),
        num("unacknowledged"),
    )
}

struct Run<'a> {
    net: &'a Net,
    dir: PathBuf,
    certs: descrl_security::SelfSigned,
    port: u16,
    mport: u16,
}

impl Run<'_> {
    fn learner(&self, run_dir: &Path, extra: &[&str]) -> Service {
        let mut args = strs(&[
            "train",
            "--config",
            &repo_root()
                .join("configs/pdescrl-tiny.toml")
                .display()
                .to_string(),
            "--run-dir",
            &run_dir.display().to_string(),
            "--grpc-addr",
            &format!("{}:{}", self.net.addr(0), self.port),
            "--metrics-addr",
            &format!("{}:{}", self.net.addr(0), self.mport),
            "--no-shm",
            "--progress-every-s",
            "5",
            "--total-env-steps",
            "100000000",
            "--tls-cert",
            &self.certs.server_cert.display().to_string(),
            "--tls-key",
            &self.certs.server_key.display().to_string(),
            "--token-file",
            &self.certs.token.display().to_string(),
        ]);
        for set in [
            "actor.num_envs=2",
            "actor.segment_steps=16",
            "learner.segments_per_update=2",
            "learner.checkpoint_every=3",
            "ppo.minibatches=1",
            "ppo.epochs=1",
            "eval.every=0",
            "env.num_scenes=4",
            "descrl.label_stride=4",
            "descrl.label_deadline_ms=3000",
        ] {
            args.extend(strs(&["--set", set]));
        }
        args.extend(strs(extra));
        let mut s = self.net.start(
            "learner",
            "learner",
            &bin("descrl-learner"),
            &args,
            &self.dir,
        );
        wait_listening(
            format!("{}:{}", self.net.addr(0), self.port)
                .parse()
                .unwrap(),
            &mut s,
        );
        s
    }

    fn actor(&self, host: &str, index: u64, token: &Path) -> Service {
        let args = strs(&[
            "--learner",
            &format!("https://{}:{}", self.net.addr(0), self.port),
            "--transport",
            "grpc",
            "--teacher",
            &format!("https://{}:{}", self.net.addr(1), self.port + 1),
            "--name",
            host,
            "--index",
            &index.to_string(),
            "--tls-ca",
            &self.certs.ca.display().to_string(),
            "--token-file",
            &token.display().to_string(),
        ]);
        self.net
            .start(host, host, &bin("descrl-actor"), &args, &self.dir)
    }

    fn metrics(&self) -> String {
        scrape_at(
            format!("{}:{}", self.net.addr(0), self.mport)
                .parse()
                .unwrap(),
        )
    }

    fn metric(&self, name: &str, label: &str) -> f64 {
        metric_value(&self.metrics(), name, label).unwrap_or(0.0)
    }
}

fn stop(s: &mut Service) -> String {
    s.signal("TERM");
    assert!(
        s.wait_timeout(Duration::from_secs(60)).is_some(),
        "{} did not stop:\n{}",
        s.name,
        s.log_text()
    );
    s.log_text()
}

#[test]
fn across_namespaces_with_tls_it_trains_refuses_a_stranger_survives_a_cut_link_and_a_learner_restart(
) {
    let net = Net::new();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let certs =
        descrl_security::self_signed(&dir.join("certs"), &[net.addr(0), net.addr(1)], 1).unwrap();
    let port = descrl_e2e::free_port();
    let run = Run {
        net: &net,
        dir: dir.clone(),
        certs,
        port,
        mport: descrl_e2e::free_port(),
    };
    let teacher_args = strs(&[
        "serve",
        "--addr",
        &format!("{}:{}", net.addr(1), port + 1),
        "--checkpoint",
        &repo_root().join("models/adgen-tiny").display().to_string(),
        "--tls-cert",
        &run.certs.server_cert.display().to_string(),
        "--tls-key",
        &run.certs.server_key.display().to_string(),
        "--token-file",
        &run.certs.token.display().to_string(),
    ]);
    let mut teacher = net.start(
        "teacher",
        "teacher",
        &bin("descrl-teacher"),
        &teacher_args,
        &dir,
    );
    wait_listening(
        format!("{}:{}", net.addr(1), port + 1).parse().unwrap(),
        &mut teacher,
    );

    // Run A: train, refuse a stranger, cut a0's link for 10 s, account for everything.
    let run_a = dir.join("run-a");
    let mut learner = run.learner(&run_a, &[]);
    let mut a0 = run.actor("a0", 0, &run.certs.token);
    let mut a1 = run.actor("a1", 1, &run.certs.token);
    assert!(
        wait_until(Duration::from_secs(300), || run
            .metric("descrl_updates_total", "")
            >= 4.0
            && run.metric("descrl_labelled_steps_total", "") > 0.0),
        "no training with labels across hosts:\nlearner:\n{}\na0:\n{}\nteacher:\n{}",
        learner.log_text(),
        a0.log_text(),
        teacher.log_text()
    );
    let wrong = dir.join("wrong-token");
    std::fs::write(&wrong, "not-this-runs-token-0123456789\n").unwrap();
    let mut stranger = run.actor("stranger", 9, &wrong);
    assert_eq!(
        stranger.wait_timeout(Duration::from_secs(60)),
        Some(1),
        "{}",
        stranger.log_text()
    );
    assert!(
        stranger.log_text().contains("wrong bearer token"),
        "{}",
        stranger.log_text()
    );
    assert!(run.metric("descrl_auth_refused_total", "reason=\"wrong_token\"") >= 1.0);

    ip(&["link", "set", &net.link(2), "down"]);
    std::thread::sleep(Duration::from_secs(10));
    ip(&["link", "set", &net.link(2), "up"]);
    assert!(
        wait_until(Duration::from_secs(120), || a0
            .log_text()
            .contains("re-registered")),
        "a0 did not register again after its link came back:\n{}",
        a0.log_text()
    );
    let updates = run.metric("descrl_updates_total", "");
    assert!(
        wait_until(Duration::from_secs(120), || run
            .metric("descrl_updates_total", "")
            >= updates + 4.0),
        "training stopped after the cut:\n{}",
        learner.log_text()
    );
    stop(&mut learner);
    let logs = [stop(&mut a0), stop(&mut a1)];
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_a.join("summary.json")).unwrap())
            .unwrap();
    let x = &summary["extra"];
    let get = |k: &str| x[k].as_u64().unwrap_or_else(|| panic!("{k} in {summary}"));
    let (mut sent, mut acc, mut refused, mut unacked) = (0, 0, 0, 0);
    for log in &logs {
        let (s, a, r, u) = ledger(log);
        assert_eq!(s, a + r + u, "{log}");
        sent += s;
        acc += a;
        refused += r;
        unacked += u;
    }
    let accepted = get("segments_accepted");
    let trained = get("segments_trained");
    let dropped = get("segments_dropped_stale_in_queue")
        + get("segments_dropped_untrainable")
        + get("segments_dropped_at_shutdown");
    eprintln!(
        "multihost ledger: actors sent {sent} = accepted {acc} + refused {refused} + unacknowledged {unacked}; \
         learner accepted {accepted} = trained {trained} + dropped {dropped} (stale {}, untrainable {}, at shutdown {}); \
         refused at receipt: invalid {}, stale {}",
        get("segments_dropped_stale_in_queue"),
        get("segments_dropped_untrainable"),
        get("segments_dropped_at_shutdown"),
        get("segments_rejected_invalid"),
        get("segments_rejected_stale"),
    );
    // What the learner accepted is what the actors saw accepted, plus at most what
    // was in flight when a0's link went down (acks lost with it).
    assert!(acc <= accepted && accepted <= acc + unacked, "{summary}");
    assert!(unacked >= 1, "a0's cut left nothing in flight?");
    assert_eq!(
        trained,
        2 * summary["updates"].as_u64().unwrap(),
        "{summary}"
    );
    assert!(trained + dropped <= accepted, "{summary}");

    // Run B: the learner killed and resumed on its host; both actors find it again.
    let run_b = dir.join("run-b");
    let mut learner = run.learner(&run_b, &[]);
    let _b0 = run.actor("a0", 0, &run.certs.token);
    let _b1 = run.actor("a1", 1, &run.certs.token);
    assert!(
        wait_until(Duration::from_secs(300), || !checkpoints(
            &run_b.join("checkpoints")
        )
        .is_empty()),
        "no checkpoint:\n{}",
        learner.log_text()
    );
    learner.signal("KILL");
    let _ = learner.wait_timeout(Duration::from_secs(10));
    let mut learner = run.learner(&run_b, &["--resume"]);
    assert!(
        wait_until(Duration::from_secs(10), || learner
            .log_text()
            .contains("resumed from")),
        "{}",
        learner.log_text()
    );
    let resumed = run.metric("descrl_updates_total", "");
    assert!(
        wait_until(Duration::from_secs(180), || run
            .metric("descrl_registered_actors", "")
            >= 2.0
            && run.metric("descrl_updates_total", "") >= resumed + 4.0),
        "the actors did not find the resumed learner:\nlearner:\n{}",
        learner.log_text()
    );
    stop(&mut learner);
}
