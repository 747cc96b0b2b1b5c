//! Batches label requests from every client onto one backend: a worker thread owns
//! the model, takes the first waiting request, gathers more for at most `max_delay`
//! or until `max_batch`, groups them by decoding rule and soft-target count, labels
//! each group in one call, and answers each request on its own channel. The queue in
//! front is bounded (a full queue makes callers wait: back-pressure to the actors),
//! and answers are cached by window content, so the same window is labelled once.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::Description;
use tokio::sync::oneshot;

use super::adgen::Backend;
use super::fifo::FifoMap;
use super::window::{Window, WindowSpec};

#[derive(Debug, Clone)]
pub struct BatcherConfig {
    pub max_batch: usize,
    pub max_delay: Duration,
    /// Requests waiting for the worker, at most.
    pub queue: usize,
    /// Cached answers, at most (0: no cache).
    pub cache_entries: usize,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        BatcherConfig {
            max_batch: 64,
            max_delay: Duration::from_millis(5),
            queue: 1024,
            cache_entries: 4096,
        }
    }
}

struct Job {
    window: Window,
    strategy: DecodeStrategy,
    soft_top_k: usize,
    /// Torch seed set before a sampled batch (`Describe`'s `seed`, for reproducible
    /// descriptions).
    seed: Option<u64>,
    /// Only greedy answers are cached (sampled ones differ by design).
    cacheable: bool,
    enqueued: Instant,
    /// Not started by then: dropped unlabelled.
    deadline: Option<Instant>,
    reply: oneshot::Sender<Result<Description, String>>,
}

/// Greedy answers by (window key, soft-target k).
type Cache = FifoMap<(u128, usize), Description>;

/// The handle clients submit to; cheap to clone.
#[derive(Clone)]
pub struct Batcher {
    jobs: flume::Sender<Job>,
    cache: Arc<Mutex<Cache>>,
    spec: WindowSpec,
    backend: String,
    worker: Arc<Worker>,
}

/// The worker thread, stopped and joined by [`Batcher::shutdown`].
struct Worker {
    stop: Arc<AtomicBool>,
    handle: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Batcher {
    /// Starts the worker; `make` builds the backend on the worker's thread (tch models
    /// stay on the thread that made them).
    pub fn start<B: Backend + 'static>(
        config: BatcherConfig,
        make: impl FnOnce() -> anyhow::Result<B> + Send + 'static,
    ) -> anyhow::Result<Batcher> {
        let (tx, rx) = flume::bounded::<Job>(config.queue.max(1));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let cache = Arc::new(Mutex::new(Cache::new(config.cache_entries)));
        let worker_cache = cache.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let worker_stop = stop.clone();
        let handle = std::thread::Builder::new()
            .name("teacher-worker".into())
            .spawn(move || {
                let mut backend = match make() {
                    Ok(b) => {
                        let _ = ready_tx.send(Ok((b.spec(), b.name())));
                        b
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                work(&mut backend, &rx, &config, &worker_cache, &worker_stop);
            })?;
        let (spec, backend) = ready_rx
            .recv()
            .map_err(|_| anyhow::anyhow!("the teacher worker thread died while starting"))??;
        Ok(Batcher {
            jobs: tx,
            cache,
            spec,
            backend,
            worker: Arc::new(Worker {
                stop,
                handle: Mutex::new(Some(handle)),
            }),
        })
    }

    /// Stops the worker after its current batch and waits for it (so that the
    /// backend is not mid-batch when the process tears libtorch down). Requests still
    /// queued are answered with an error.
    pub fn shutdown(&self) {
        self.worker.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.worker.handle.lock().expect("worker lock").take() {
            let _ = h.join();
        }
    }

    /// [`Batcher::shutdown`], waiting at most `grace` for the batch the backend holds:
    /// false (and the worker left running, detached) when it is not done by then.
    pub fn shutdown_within(&self, grace: std::time::Duration) -> bool {
        self.worker.stop.store(true, Ordering::Relaxed);
        let mut slot = self.worker.handle.lock().expect("worker lock");
        let deadline = std::time::Instant::now() + grace;
        while slot.as_ref().is_some_and(|h| !h.is_finished()) {
            if std::time::Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        if let Some(h) = slot.take() {
            let _ = h.join();
        }
        true
    }

    pub fn spec(&self) -> WindowSpec {
        self.spec
    }

    pub fn backend(&self) -> &str {
        &self.backend
    }

    /// Labels one window (waits while the queue is full). `seed` makes a sampled
    /// description reproducible.
    pub async fn label(
        &self,
        window: Window,
        strategy: DecodeStrategy,
        soft_top_k: usize,
        seed: Option<u64>,
    ) -> Result<Description, String> {
        self.label_by(window, strategy, soft_top_k, seed, None)
            .await
    }

    /// [`Batcher::label`], dropped (an error, counted `reason="deadline"`) if the
    /// worker has not started on it by `deadline`.
    pub async fn label_by(
        &self,
        window: Window,
        strategy: DecodeStrategy,
        soft_top_k: usize,
        seed: Option<u64>,
        deadline: Option<Instant>,
    ) -> Result<Description, String> {
        let cacheable = strategy == DecodeStrategy::Greedy;
        let key = (window.key, soft_top_k);
        if cacheable {
            if let Some(d) = self.cache.lock().expect("cache lock").get(&key) {
                metrics::counter!("descrl_teacher_cache_hits_total").increment(1);
                return Ok(d.clone());
            }
        }
        let (reply, answer) = oneshot::channel();
        let job = Job {
            window,
            strategy,
            soft_top_k,
            seed: seed.filter(|_| !cacheable),
            cacheable,
            enqueued: Instant::now(),
            deadline,
            reply,
        };
        self.jobs
            .send_async(job)
            .await
            .map_err(|_| "the teacher's worker has stopped".to_string())?;
        metrics::gauge!("descrl_teacher_queue_depth").set(self.jobs.len() as f64);
        answer
            .await
            .map_err(|_| "the teacher's worker dropped the request".to_string())?
    }
}

fn work(
    backend: &mut dyn Backend,
    rx: &flume::Receiver<Job>,
    config: &BatcherConfig,
    cache: &Mutex<Cache>,
    stop: &AtomicBool,
) {
    while !stop.load(Ordering::Relaxed) {
        let first = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(j) => j,
            Err(flume::RecvTimeoutError::Timeout) => continue,
            Err(flume::RecvTimeoutError::Disconnected) => break,
        };
        let deadline = Instant::now() + config.max_delay;
        let mut jobs = vec![first];
        while jobs.len() < config.max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        // Requests whose caller has given up are not labelled.
        let now = Instant::now();
        let (jobs, expired): (Vec<Job>, Vec<Job>) = jobs
            .into_iter()
            .partition(|j| j.deadline.is_none_or(|d| d > now));
        for j in expired {
            metrics::counter!("descrl_teacher_label_errors_total", "reason" => "deadline")
                .increment(1);
            let waited = j.enqueued.elapsed().as_millis();
            let _ = j.reply.send(Err(format!(
                "dropped unlabelled: its deadline passed while it waited {waited} ms in the queue"
            )));
        }
        // One backend call per (decoding, soft-target count, seed).
        let mut groups: Vec<Vec<Job>> = Vec::new();
        for j in jobs {
            match groups.iter_mut().find(|g| {
                g[0].strategy == j.strategy
                    && g[0].soft_top_k == j.soft_top_k
                    && g[0].seed == j.seed
            }) {
                Some(g) => g.push(j),
                None => groups.push(vec![j]),
            }
        }
        for group in groups {
            if let Some(seed) = group[0].seed {
                tch::manual_seed(seed as i64);
            }
            let t = Instant::now();
            // Identical greedy windows in one batch are labelled once and get the one
            // answer (their rows would otherwise differ in the last bits).
            let mut first_of: HashMap<u128, usize> = HashMap::new();
            let mut windows: Vec<&Window> = Vec::with_capacity(group.len());
            let slot: Vec<usize> = group
                .iter()
                .map(|j| {
                    let fresh = windows.len();
                    let at = if j.cacheable {
                        *first_of.entry(j.window.key).or_insert(fresh)
                    } else {
                        fresh
                    };
                    if at == fresh {
                        windows.push(&j.window);
                    }
                    at
                })
                .collect();
            let out = backend
                .label(&windows, &group[0].strategy, group[0].soft_top_k)
                .map(|descs| {
                    slot.iter()
                        .map(|&i| {
                            descs.get(i).cloned().unwrap_or_else(|| {
                                Err("the backend gave fewer answers than windows".into())
                            })
                        })
                        .collect::<Vec<_>>()
                });
            metrics::histogram!("descrl_teacher_batch_size").record(windows.len() as f64);
            metrics::histogram!("descrl_teacher_backend_seconds").record(t.elapsed().as_secs_f64());
            match out {
                Ok(descs) => {
                    for (j, d) in group.into_iter().zip(descs) {
                        match d {
                            Ok(d) => {
                                if j.cacheable {
                                    cache
                                        .lock()
                                        .expect("cache lock")
                                        .put((j.window.key, j.soft_top_k), d.clone());
                                }
                                metrics::histogram!("descrl_teacher_label_seconds")
                                    .record(j.enqueued.elapsed().as_secs_f64());
                                metrics::counter!("descrl_teacher_labels_total").increment(1);
                                let _ = j.reply.send(Ok(d));
                            }
                            Err(e) => {
                                metrics::counter!("descrl_teacher_label_errors_total", "reason" => "backend_window")
                                    .increment(1);
                                let _ = j.reply.send(Err(e));
                            }
                        }
                    }
                }
                Err(e) => {
                    let msg = format!("the backend failed on a batch of {}: {e:#}", group.len());
                    tracing::error!("{msg}");
                    metrics::counter!("descrl_teacher_label_errors_total", "reason" => "backend")
                        .increment(group.len() as u64);
                    for j in group {
                        let _ = j.reply.send(Err(msg.clone()));
                    }
                }
            }
        }
    }
}
