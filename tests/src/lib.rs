//! Helpers for the end-to-end tests: start the real `descrl-learner` and
//! `descrl-actor` binaries on loopback, wait for them, read what they wrote.
//!
//! The binaries come from the same target directory as the test (`scripts/test`
//! builds them before running the tests).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// `target/<profile>/<name>`, next to the test executable's `deps/` directory.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| {
            if d.ends_with("deps") {
                d.parent()
            } else {
                Some(d)
            }
        })
        .expect("target directory");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build it first (`cargo build -p {name}`; scripts/test does)",
        path.display()
    );
    path
}

/// The repository root (for `configs/`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A child process, killed on drop; its stderr goes to `log`.
pub struct Service {
    pub child: Child,
    pub log: PathBuf,
    pub name: String,
}

impl Service {
    pub fn start(name: &str, program: &Path, args: &[String], log: PathBuf) -> Service {
        let err = std::fs::File::create(&log).expect("log file");
        let out = std::fs::File::create(log.with_extension("out")).expect("out file");
        let child = Command::new(program)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::from(out))
            .stderr(Stdio::from(err))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        Service {
            child,
            log,
            name: name.to_string(),
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends a signal (`TERM`, `KILL`, `INT`).
    pub fn signal(&self, sig: &str) {
        let _ = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.pid().to_string())
            .status();
    }

    /// Waits up to `timeout` for the process to exit; its exit code.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<i32> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status.code().unwrap_or(-1));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    pub fn out_text(&self) -> String {
        std::fs::read_to_string(self.log.with_extension("out")).unwrap_or_default()
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Waits until something accepts connections on `port`.
pub fn wait_port(port: u16, timeout: Duration) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// GET /metrics from a Prometheus endpoint on loopback.
pub fn scrape(port: u16) -> String {
    scrape_at(([127, 0, 0, 1], port).into())
}

/// GET /metrics from a Prometheus endpoint at `addr` (empty when unreachable).
pub fn scrape_at(addr: std::net::SocketAddr) -> String {
    let Ok(mut s) = TcpStream::connect_timeout(&addr, Duration::from_secs(2)) else {
        return String::new();
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
    let _ = write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    );
    let mut body = String::new();
    let _ = s.read_to_string(&mut body);
    body
}

/// The value of the first sample of `metric` whose labels contain `label` (e.g.
/// `reason="shape"`; empty: any).
pub fn metric_value(text: &str, metric: &str, label: &str) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter(|l| {
            l.starts_with(metric) && l[metric.len()..].starts_with(['{', ' ']) && l.contains(label)
        })
        .filter_map(|l| l.rsplit(' ').next()?.parse().ok())
        .next()
}

/// The lines of `<run_dir>/metrics.jsonl`.
pub fn jsonl(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// `<run_dir>/summary.json`.
pub fn summary(run_dir: &Path) -> serde_json::Value {
    let path = run_dir.join("summary.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).expect("summary.json parses")
}

/// Waits until `cond` holds, polling.
/// The finished checkpoint directories under `root`, oldest first (as the learner
/// names them: `ckpt-<updates>`; one being written is a hidden `.tmp-` directory until
/// it is renamed). None when `root` does not exist yet.
pub fn checkpoints(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("ckpt-"))
        })
        .collect();
    v.sort();
    v
}

pub fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

/// A teacher (the ADGenerator of `models/adgen-tiny`) on `port`, its log in `dir`,
/// with `extra` flags; waited for until it listens.
pub fn teacher(port: u16, dir: &Path, extra: &[&str]) -> Service {
    let mut args: Vec<String> = vec![
        "serve".into(),
        "--addr".into(),
        format!("127.0.0.1:{port}"),
        "--checkpoint".into(),
        repo_root().join("models/adgen-tiny").display().to_string(),
        "--max-delay-ms".into(),
        "2".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let log = dir.join(format!("teacher-{}.log", free_port()));
    let t = Service::start("teacher", &bin("descrl-teacher"), &args, log);
    assert!(
        wait_port(port, Duration::from_secs(60)),
        "the teacher did not listen on {port}:\n{}",
        t.log_text()
    );
    t
}

/// A learner on free ports with the given config and overrides.
pub struct Learner {
    pub service: Service,
    pub port: u16,
    pub metrics_port: u16,
    pub run_dir: PathBuf,
}

impl Learner {
    pub fn start(config: &Path, run_dir: &Path, extra: &[&str], port: Option<u16>) -> Learner {
        let port = port.unwrap_or_else(free_port);
        let metrics_port = free_port();
        std::fs::create_dir_all(run_dir).expect("run dir");
        let mut args: Vec<String> = vec![
            "train".into(),
            "--config".into(),
            config.display().to_string(),
            "--run-dir".into(),
            run_dir.display().to_string(),
            "--grpc-addr".into(),
            format!("127.0.0.1:{port}"),
            "--metrics-addr".into(),
            format!("127.0.0.1:{metrics_port}"),
            "--shm-prefix".into(),
            format!("descrl-test/{}-{port}", std::process::id()),
            "--progress-every-s".into(),
            "2".into(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let log = run_dir.join(format!("learner-{port}-{}.log", free_port()));
        let service = Service::start("learner", &bin("descrl-learner"), &args, log);
        let mut l = Learner {
            service,
            port,
            metrics_port,
            run_dir: run_dir.to_path_buf(),
        };
        if !wait_port(port, Duration::from_secs(60)) {
            let _ = l.service.wait_timeout(Duration::from_millis(100));
            panic!(
                "the learner did not listen on {port}:\n{}",
                l.service.log_text()
            );
        }
        l
    }

    pub fn metrics(&self) -> String {
        scrape(self.metrics_port)
    }
}

/// An actor connected to `port`.
pub fn actor(port: u16, transport: &str, index: u64, log_dir: &Path, extra: &[&str]) -> Service {
    let mut args: Vec<String> = vec![
        "--learner".into(),
        format!("http://127.0.0.1:{port}"),
        "--transport".into(),
        transport.into(),
        "--name".into(),
        format!("actor{index}"),
        "--index".into(),
        index.to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let log = log_dir.join(format!("actor{index}-{transport}-{}.log", free_port()));
    Service::start(&format!("actor{index}"), &bin("descrl-actor"), &args, log)
}
