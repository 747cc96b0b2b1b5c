//! The teacher's stop does not wait on a slow backend: `Batcher::shutdown_within`
//! gives up after its grace while a batch is still being labelled (a VLM answer can
//! take minutes), and returns at once when the worker is idle.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::{Description, WindowMode};
use descrl_teacher::service::adgen::Backend;
use descrl_teacher::service::batcher::{Batcher, BatcherConfig};
use descrl_teacher::service::window::{Window, WindowSpec};

const SPEC: WindowSpec = WindowSpec {
    resolution: 4,
    max_frames: 2,
    num_actions: 4,
};

/// Takes `delay` for every batch, like a VLM far slower than the deadline.
struct Slow {
    delay: Duration,
    started: Arc<AtomicBool>,
}

impl Backend for Slow {
    fn spec(&self) -> WindowSpec {
        SPEC
    }
    fn name(&self) -> String {
        "slow".into()
    }
    fn label(
        &mut self,
        windows: &[&Window],
        _: &DecodeStrategy,
        _: usize,
    ) -> anyhow::Result<Vec<Result<Description, String>>> {
        self.started.store(true, Ordering::SeqCst);
        std::thread::sleep(self.delay);
        Ok(windows
            .iter()
            .map(|_| Err("slow backend: no words".to_string()))
            .collect())
    }
}

fn window() -> Window {
    let (f, r) = (1, SPEC.resolution);
    Window {
        frames: f,
        resolution: r,
        rgb: vec![7; f * r * r * 3],
        depth: vec![0.5; f * r * r],
        semantic: vec![0; f * r * r],
        actions: vec![1],
        mask: vec![true],
        mode: WindowMode::Past,
        frame_keys: Vec::new(),
        key: 0,
    }
    .keyed()
}

fn batcher(delay: Duration) -> (Batcher, Arc<AtomicBool>) {
    let started = Arc::new(AtomicBool::new(false));
    let s = started.clone();
    let b = Batcher::start(
        BatcherConfig {
            max_batch: 4,
            max_delay: Duration::from_millis(1),
            queue: 8,
            cache_entries: 0,
        },
        move || Ok(Slow { delay, started: s }),
    )
    .expect("the backend starts");
    (b, started)
}

#[tokio::test]
async fn a_stop_gives_up_on_a_batch_still_with_the_backend_after_its_grace() {
    let (b, started) = batcher(Duration::from_secs(30));
    let asking = b.clone();
    tokio::spawn(async move {
        let _ = asking
            .label(window(), DecodeStrategy::Greedy, 0, None)
            .await;
    });
    let t0 = Instant::now();
    while !started.load(Ordering::SeqCst) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the batch never reached the backend"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let t = Instant::now();
    assert!(
        !b.shutdown_within(Duration::from_millis(200)),
        "the backend is busy for 30 s"
    );
    let took = t.elapsed();
    assert!(took < Duration::from_secs(5), "waited {took:?}");
}

#[test]
fn a_stop_of_an_idle_worker_waits_for_it_and_says_so() {
    let (b, _) = batcher(Duration::from_millis(1));
    assert!(b.shutdown_within(Duration::from_secs(5)));
    // A second stop finds no worker: done at once.
    assert!(b.shutdown_within(Duration::ZERO));
}
