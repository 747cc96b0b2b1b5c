//! A service's segment journal: one JSON line per thing that happens to a segment
//! (made, sent, acked; received, trained, dropped) or to a label request, appended as
//! it happens.
//!
//! Counters live and die with a process; a journal outlives a SIGKILL. Each event is
//! one `write` of one whole line to a file opened for appending, so whatever a process
//! had done before it was killed is in its journal (the kernel has it; no fsync is
//! needed against a process kill, only against a machine's crash). `descrl-soak` reads
//! the journals of every actor and the learner and balances them segment by segment
//! (`docs/ARCHITECTURE.md` §6, "Journals").
//!
//! Not here: what the events mean for the ledger (the soak's reader), metrics (the
//! services' counters stay what Prometheus sees).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde_json::Value;

/// An append-only JSON-lines file shared by a service's threads. Cheap to clone.
#[derive(Clone)]
pub struct Journal {
    inner: Arc<Inner>,
}

struct Inner {
    path: PathBuf,
    file: Mutex<File>,
    /// Set after the first failed write (logged once; the service goes on).
    failed: AtomicBool,
}

impl Journal {
    /// Opens (or creates) `path` for appending: a restarted service adds to its
    /// predecessor's journal.
    pub fn open(path: &Path) -> std::io::Result<Journal> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Journal {
            inner: Arc::new(Inner {
                path: path.to_path_buf(),
                file: Mutex::new(file),
                failed: AtomicBool::new(false),
            }),
        })
    }

    pub fn path(&self) -> &Path {
        &self.inner.path
    }

    /// Appends `event` as one line, in one write. A failed write is logged once and
    /// otherwise ignored: a full disk must not stop training.
    pub fn write(&self, event: Value) {
        let mut line = event.to_string();
        line.push('\n');
        let mut file = self.inner.file.lock().unwrap_or_else(|p| p.into_inner());
        if let Err(e) = file.write_all(line.as_bytes()) {
            if !self.inner.failed.swap(true, Ordering::Relaxed) {
                tracing::error!(path = %self.inner.path.display(), error = %e, "cannot write the journal; its ledger will not balance");
            }
        }
    }
}

/// Reads a journal back: every line that parses, in order, and how many did not (a
/// line cut by a full disk).
pub fn read(path: &Path) -> std::io::Result<(Vec<Value>, usize)> {
    let text = std::fs::read_to_string(path)?;
    let mut events = Vec::new();
    let mut broken = 0;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match serde_json::from_str(line) {
            Ok(v) => events.push(v),
            Err(_) => broken += 1,
        }
    }
    Ok((events, broken))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn lines_from_threads_and_a_reopened_journal_all_read_back_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j").join("journal.jsonl");
        let j = Journal::open(&path).unwrap();
        let handles: Vec<_> = (0..4)
            .map(|t| {
                let j = j.clone();
                std::thread::spawn(move || {
                    for i in 0..500 {
                        j.write(
                            json!({"ev": "sent", "thread": t, "seg": i, "pad": "x".repeat(i % 97)}),
                        );
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
        drop(j);
        Journal::open(&path).unwrap().write(json!({"ev": "start"}));
        let (events, broken) = read(&path).unwrap();
        assert_eq!(broken, 0);
        assert_eq!(events.len(), 2001);
        assert_eq!(events[2000]["ev"], "start");
        for t in 0..4 {
            let segs: Vec<u64> = events
                .iter()
                .filter(|e| e["thread"] == t)
                .map(|e| e["seg"].as_u64().unwrap())
                .collect();
            assert_eq!(segs, (0..500).collect::<Vec<_>>(), "thread {t} in order");
        }
    }
}
