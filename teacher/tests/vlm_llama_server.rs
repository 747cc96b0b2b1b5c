//! The VLM backend against a real OpenAI-compatible server: llama.cpp's
//! `llama-server` with a small text model (Gemma 3 270M), in scene-text mode with
//! logprobs. `scripts/setup-llama.sh` builds the server and assembles the model once
//! per machine into a cache outside the work tree (~8 minutes on 2 cores the first
//! time, a few ms after); this test runs it, starts the server on a free loopback
//! port, waits for its health check, labels windows, and stops it.
//!
//! Set `DESCRL_LLAMA_SERVER` and `DESCRL_LLAMA_MODEL` to use another build. The test
//! skips (saying why) only when the machine cannot build the server (the script exits
//! with status 3: no Python or no C/C++ toolchain); any other set-up failure fails it.

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use descrl_sim::speaker::{detokenize, BOS, EOS, FIRST_WORD_ID};
use descrl_teacher::vlm::{
    FailureReason, InputMode, UnknownWords, VlmClient, VlmConfig, VlmError, Window,
};
use tokio::process::{Child, Command};

/// Exit status of the set-up script when this machine cannot build the server.
const CANNOT_BUILD: i32 = 3;
/// Longest wait for the server to load the model.
const HEALTH_TIMEOUT: Duration = Duration::from_secs(120);

struct Paths {
    server: PathBuf,
    model: PathBuf,
}

/// The server and model paths, from the environment or the set-up script; `None` when
/// the server cannot be built here.
fn setup() -> Option<Paths> {
    if let (Some(server), Some(model)) = (
        std::env::var_os("DESCRL_LLAMA_SERVER"),
        std::env::var_os("DESCRL_LLAMA_MODEL"),
    ) {
        return Some(Paths {
            server: server.into(),
            model: model.into(),
        });
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/setup-llama.sh");
    let started = Instant::now();
    let out = std::process::Command::new("bash")
        .arg(&script)
        .stderr(Stdio::inherit())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", script.display()));
    if out.status.code() == Some(CANNOT_BUILD) {
        eprintln!(
            "SKIPPED: llama-server cannot be built on this machine (see the message of {} \
             above); the real-server test did not run",
            script.display()
        );
        return None;
    }
    assert!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        out.status
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let find = |key: &str| {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .map(PathBuf::from)
            .unwrap_or_else(|| panic!("{} printed no {key} line: {stdout}", script.display()))
    };
    eprintln!(
        "setup-llama.sh took {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Some(Paths {
        server: find("LLAMA_SERVER="),
        model: find("LLAMA_MODEL="),
    })
}

/// A running `llama-server`, killed when dropped.
struct LlamaServer {
    child: Child,
    port: u16,
}

impl LlamaServer {
    async fn start(paths: &Paths) -> LlamaServer {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free loopback port")
            .port();
        let threads = std::thread::available_parallelism().map_or(2, |n| n.get().min(4));
        let child = Command::new(&paths.server)
            .arg("--model")
            .arg(&paths.model)
            .args(["--host", "127.0.0.1", "--port", &port.to_string()])
            .args(["--ctx-size", "2048", "--threads", &threads.to_string()])
            .args(["--parallel", "1"])
            // Weight repacking takes the AMX path on CPUs that advertise AMX; VMs that
            // advertise it without allowing it kill the server there (SIGILL). Repacking
            // is only a speed-up.
            .arg("--no-repack")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", paths.server.display()));
        let mut server = LlamaServer { child, port };
        server.wait_healthy().await;
        server
    }

    async fn wait_healthy(&mut self) {
        let http = reqwest::Client::new();
        let url = format!("http://127.0.0.1:{}/health", self.port);
        let started = Instant::now();
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!("llama-server exited before it was healthy: {status}");
            }
            if let Ok(r) = http.get(&url).timeout(Duration::from_secs(2)).send().await {
                if r.status().is_success() {
                    eprintln!(
                        "llama-server healthy after {:.1} s",
                        started.elapsed().as_secs_f64()
                    );
                    return;
                }
            }
            assert!(
                started.elapsed() < HEALTH_TIMEOUT,
                "llama-server not healthy after {HEALTH_TIMEOUT:?}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    fn url(&self) -> String {
        format!("http://127.0.0.1:{}/v1", self.port)
    }

    async fn stop(mut self) {
        let _ = self.child.kill().await;
    }
}

fn config(url: String, mode: InputMode) -> VlmConfig {
    VlmConfig {
        input_mode: mode,
        logprobs: true,
        top_logprobs: 10,
        soft_top_k: 5,
        max_tokens: 40,
        unknown_words: UnknownWords::Drop,
        frame_height: common::H,
        frame_width: common::W,
        timeout_s: 120.0,
        max_retries: 1,
        backoff_base_ms: 50,
        backoff_max_ms: 100,
        ..VlmConfig::new(url, "gemma3-270m")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn llama_server_labels_scene_text_windows_with_soft_targets() {
    let Some(paths) = setup() else { return };
    let server = LlamaServer::start(&paths).await;

    let client = VlmClient::new(config(server.url(), InputMode::SceneText)).unwrap();
    let mut labelled = 0;
    for window in common::windows() {
        let started = Instant::now();
        let label = match client.label(&window).await {
            Ok(label) => label,
            // A small base model may ramble outside the vocabulary: counted, not fatal.
            Err(VlmError::NoKnownWords { text }) => {
                eprintln!("{:?}: no known words in {text:?}", window.variant);
                continue;
            }
            Err(e) => panic!("{:?} window: {e}", window.variant),
        };
        labelled += 1;
        eprintln!(
            "{:?} window in {:.2} s: {:?} (finish {:?})\n  ids {:?}\n  as words: {:?}",
            window.variant,
            started.elapsed().as_secs_f64(),
            label.text,
            label.finish_reason,
            label.ids,
            detokenize(&label.ids),
        );
        assert_eq!(label.ids[0], BOS);
        assert_eq!(*label.ids.last().unwrap(), EOS);
        assert!(label.ids[1..label.ids.len() - 1]
            .iter()
            .all(|&id| id >= FIRST_WORD_ID));
        let soft = label
            .soft
            .expect("llama-server gives logprobs, so soft targets");
        assert_eq!(soft.len(), label.ids.len() - 2, "one soft target per word");
        for (i, s) in soft.iter().enumerate() {
            let sum: f32 = s.probs.iter().sum();
            assert!((sum - 1.0).abs() < 1e-4, "soft target {i} sums to {sum}");
            assert!(s.ids.len() <= 5 && s.ids.iter().all(|&id| id >= FIRST_WORD_ID - 1));
            assert!(
                s.ids.contains(&label.ids[i + 1]),
                "the generated word is a candidate"
            );
            let words: Vec<String> = s
                .ids
                .iter()
                .zip(&s.probs)
                .map(|(id, p)| format!("{}:{p:.3}", detokenize(&[*id])))
                .collect();
            eprintln!(
                "  soft[{i}] {}{}",
                words.join(" "),
                if s.from_logprobs { "" } else { " (one-hot)" }
            );
        }
        assert!(
            soft.iter().any(|s| s.from_logprobs),
            "some word starts a token"
        );
    }
    let stats = client.stats();
    eprintln!("stats: {stats:?}");
    assert!(labelled >= 1, "at least one window got a label: {stats:?}");
    assert_eq!(stats.labels, labelled);
    assert_eq!(stats.soft_labels, labelled);
    assert_eq!(stats.failures_of(FailureReason::Http5xx), 0);

    // Image mode: this text model has no projector, so the server answers 500 — a
    // counted, retried, dropped failure, not a crash.
    let images = VlmClient::new(config(server.url(), InputMode::Images)).unwrap();
    let err = images
        .label(&Window::past(common::past_frames()))
        .await
        .unwrap_err();
    eprintln!("image mode against a text model: {err}");
    let s = images.stats();
    assert!(s.failures_of(FailureReason::Http5xx) + s.failures_of(FailureReason::Http4xx) >= 1);
    assert_eq!((s.labels, s.dropped), (0, 1));

    service_backend_labels_actor_windows(&server).await;
    server.stop().await;
}

/// The same server behind the Teacher service (what `descrl-teacher serve --backend
/// vlm --vlm-input scene-text` runs): actor-style windows of RGB, depth and semantic
/// frames become scene-text accounts; answers come back as `w_1 .. EOS` in the
/// project vocabulary with soft targets.
async fn service_backend_labels_actor_windows(server: &LlamaServer) {
    use descrl_model::decoding::DecodeStrategy;
    use descrl_proto::v1::WindowMode;
    use descrl_sim::category::Category;
    use descrl_teacher::service::batcher::{Batcher, BatcherConfig};
    use descrl_teacher::service::vlm_backend::VlmBackend;
    use descrl_teacher::service::window;

    let r = 32;
    let vc = VlmConfig {
        frame_height: r,
        frame_width: r,
        ..config(server.url(), InputMode::SceneText)
    };
    let batcher = Batcher::start(
        BatcherConfig {
            max_batch: 4,
            max_delay: Duration::from_millis(5),
            queue: 16,
            cache_entries: 16,
        },
        move || VlmBackend::new(vc),
    )
    .expect("the vlm backend starts");
    assert_eq!(batcher.backend(), "vlm:gemma3-270m");
    // Three frames: a chair on the left, coming closer; a bed on the right.
    let (n, px) = (3, r * r);
    let mut semantic = vec![0u8; n * px];
    let mut depth = vec![0.8f32; n * px];
    let chair = Category::from_name("chair").unwrap().semantic_id();
    let bed = Category::from_name("bed").unwrap().semantic_id();
    for f in 0..n {
        for y in 8..24 {
            for x in 0..8 {
                semantic[f * px + y * r + x] = chair;
                depth[f * px + y * r + x] = 0.3 - 0.1 * f as f32;
            }
            for x in 26..32 {
                semantic[f * px + y * r + x] = bed;
                depth[f * px + y * r + x] = 0.4;
            }
        }
    }
    let rgb = vec![90u8; n * px * 3];
    let mut ok = 0;
    for (mode, actions) in [
        (WindowMode::Past, [1i64, 1, 2]),
        (WindowMode::Future, [1, 3, 0]),
    ] {
        let wire = window::encode(r, &rgb, &depth, &semantic, &actions, mode).unwrap();
        let w = window::decode(&wire, batcher.spec()).expect("a well-formed window");
        match batcher.label(w, DecodeStrategy::Greedy, 5, None).await {
            Ok(d) => {
                ok += 1;
                eprintln!(
                    "service, {mode:?}: {:?} -> {:?}",
                    d.text,
                    detokenize(&d.token_ids)
                );
                assert_eq!(d.backend, "vlm:gemma3-270m");
                assert_ne!(d.token_ids[0], BOS, "targets start at w_1");
                assert_eq!(d.token_ids.last(), Some(&EOS));
                let soft = d.soft_targets.expect("soft targets from logprobs");
                let ids = soft.ids.unwrap();
                assert_eq!(ids.shape, vec![d.token_ids.len() as u64, 5]);
            }
            // A small base model may answer with no known word: refused, not a crash.
            Err(e) => {
                assert!(e.contains("known"), "{e}");
                eprintln!("service, {mode:?}: {e}");
            }
        }
    }
    assert!(ok >= 1, "the service labelled at least one window");
    // A window of the wrong frame size is refused with the sizes named.
    let wire = window::encode(
        16,
        &rgb[..n * 256 * 3],
        &depth[..n * 256],
        &semantic[..n * 256],
        &[1, 1, 1],
        WindowMode::Past,
    )
    .unwrap();
    let err = window::decode(&wire, batcher.spec()).unwrap_err();
    assert!(err.contains("32"), "{err}");
    batcher.shutdown();
}
