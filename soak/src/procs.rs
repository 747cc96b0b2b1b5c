//! The soak's services as child processes: started, signalled, killed and started
//! again, each life with its own log, its pid, and its resident memory over time.
//!
//! Not here: which fault comes when (`driver`).

use std::fs::File;
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

/// One life of a service.
#[derive(Debug, Clone)]
pub struct Life {
    pub pid: u32,
    /// Seconds since the soak began.
    pub started_s: f64,
    /// (seconds since the soak began, resident bytes), every sample.
    pub rss: Vec<(f64, u64)>,
    /// When and how it ended: "killed", "stopped", or the exit status of an exit the
    /// soak did not cause.
    pub ended: Option<(f64, String)>,
    pub log: PathBuf,
}

/// A service the soak runs: its command line, and its lives.
pub struct Proc {
    pub name: String,
    program: PathBuf,
    args: Vec<String>,
    log_dir: PathBuf,
    child: Option<Child>,
    pub lives: Vec<Life>,
    epoch: Instant,
}

impl Proc {
    pub fn new(
        name: &str,
        program: &Path,
        args: Vec<String>,
        log_dir: &Path,
        epoch: Instant,
    ) -> Proc {
        Proc {
            name: name.to_string(),
            program: program.to_path_buf(),
            args,
            log_dir: log_dir.to_path_buf(),
            child: None,
            lives: Vec::new(),
            epoch,
        }
    }

    fn now(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }

    /// Starts a new life with the command line and `extra` flags; stdout and stderr
    /// go to `<name>-<life>.log`.
    pub fn start(&mut self, extra: &[&str]) -> anyhow::Result<()> {
        let log = self
            .log_dir
            .join(format!("{}-{}.log", self.name, self.lives.len()));
        let out = File::create(&log).with_context(|| format!("{}", log.display()))?;
        let err = out.try_clone()?;
        let child = Command::new(&self.program)
            .args(&self.args)
            .args(extra)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| format!("cannot start {}", self.program.display()))?;
        self.lives.push(Life {
            pid: child.id(),
            started_s: self.now(),
            rss: Vec::new(),
            ended: None,
            log,
        });
        self.child = Some(child);
        Ok(())
    }

    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Sends `sig` (SIGSTOP, SIGCONT, ...) to the running life.
    pub fn signal(&self, sig: i32) {
        if let Some(pid) = self.pid() {
            // SAFETY: kill(2) on our own child's pid; no memory is involved.
            unsafe {
                libc::kill(pid as i32, sig);
            }
        }
    }

    fn end(&mut self, how: String) {
        let now = self.now();
        if let Some(l) = self.lives.last_mut() {
            l.ended.get_or_insert((now, how));
        }
        self.child = None;
    }

    /// SIGKILL, and waits for it.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
            self.end("killed".into());
        }
    }

    /// SIGTERM, then waits up to `timeout` before SIGKILL. Returns whether it exited
    /// by itself in time.
    pub fn stop(&mut self, timeout: Duration) -> bool {
        let Some(mut c) = self.child.take() else {
            return true;
        };
        // SAFETY: as in `signal`.
        unsafe {
            libc::kill(c.id() as i32, libc::SIGCONT);
            libc::kill(c.id() as i32, libc::SIGTERM);
        }
        let t = Instant::now();
        while t.elapsed() < timeout {
            if let Ok(Some(status)) = c.try_wait() {
                self.end(format!("stopped ({status})"));
                return true;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = c.kill();
        let _ = c.wait();
        self.end("did not stop in time: killed".into());
        false
    }

    /// `Some(status)` when the running life exited without the soak's doing.
    pub fn exited(&mut self) -> Option<String> {
        let status = self.child.as_mut()?.try_wait().ok()??;
        let how = format!("exited by itself ({status})");
        self.end(how.clone());
        Some(how)
    }

    /// Records the running life's resident memory.
    pub fn sample_rss(&mut self) {
        let (Some(pid), now) = (self.pid(), self.now()) else {
            return;
        };
        if let Some(b) = rss_bytes(pid) {
            if let Some(l) = self.lives.last_mut() {
                l.rss.push((now, b));
            }
        }
    }
}

/// VmRSS of `pid`.
pub fn rss_bytes(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: u64 = s
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// Bytes used under /dev/shm (iceoryx2's segments: a leak across crashes shows here).
pub fn dev_shm_bytes() -> u64 {
    fn walk(p: &Path) -> u64 {
        std::fs::read_dir(p)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| match e.metadata() {
                Ok(m) if m.is_dir() => walk(&e.path()),
                Ok(m) => m.len(),
                Err(_) => 0,
            })
            .sum()
    }
    walk(Path::new("/dev/shm"))
}

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> anyhow::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Waits until something listens on `port`, or `timeout`.
pub fn wait_port(port: u16, timeout: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}
