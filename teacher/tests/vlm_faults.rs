//! The VLM client against a scripted local server that misbehaves: 5xx, 4xx, 429,
//! timeouts, dropped connections, non-JSON, JSON that is no chat completion, text with
//! no known words, a dead endpoint. Each is counted by reason, retried or dropped as it
//! should be, and never panics; the circuit breaker opens, fails fast and recovers.

mod common;

use std::time::{Duration, Instant};

use common::mock::{MockServer, Reply};
use descrl_sim::speaker::{word_id, BOS, EOS};
use descrl_teacher::vlm::{
    BreakerState, FailureReason, Frame, InputMode, VlmClient, VlmConfig, VlmError, Window,
};

const GOOD: &str = "Walk out of the bedroom, turn left and stop next to the sink.";

fn good() -> Reply {
    Reply::Json(common::chat_completion(GOOD, None))
}

fn client(server: &MockServer, tweak: impl FnOnce(&mut VlmConfig)) -> VlmClient {
    let mut config = VlmConfig {
        input_mode: InputMode::SceneText,
        frame_height: common::H,
        frame_width: common::W,
        timeout_s: 2.0,
        max_retries: 2,
        backoff_base_ms: 5,
        backoff_max_ms: 20,
        ..VlmConfig::new(server.url(), "test-model")
    };
    tweak(&mut config);
    VlmClient::new(config).expect("a valid config")
}

fn window() -> Window {
    Window::past(common::past_frames())
}

#[tokio::test]
async fn server_errors_are_retried_until_an_answer_comes() {
    let server = MockServer::start(
        vec![Reply::status(500, "{}"), Reply::status(503, "busy")],
        good(),
    )
    .await;
    let c = client(&server, |_| {});
    let label = c
        .label(&window())
        .await
        .expect("the third attempt succeeds");
    assert_eq!(label.ids[0], BOS);
    assert_eq!(label.ids[1], word_id("walk"));
    assert_eq!(*label.ids.last().unwrap(), EOS);
    assert!(label.soft.is_none(), "no logprobs in the answer");
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::Http5xx), 2);
    assert_eq!((s.attempts, s.retries, s.labels, s.dropped), (3, 2, 1, 0));
    assert_eq!(server.hits(), 3);
    // The request was one user message with the scene-text account.
    let body: serde_json::Value =
        serde_json::from_str(&server.seen.lock().unwrap()[0].body).unwrap();
    assert_eq!(body["temperature"], 0.0);
    assert!(body["messages"][0]["content"]
        .as_str()
        .unwrap()
        .contains("Frame 3 (past): in the kitchen; in view: a sink 2.0 m ahead"));
}

#[tokio::test]
async fn persistent_server_errors_drop_the_window_after_the_retries() {
    let server = MockServer::start(vec![], Reply::status(500, "internal")).await;
    let c = client(&server, |c| c.breaker_failure_threshold = 10);
    let err = c.label(&window()).await.unwrap_err();
    assert!(matches!(err, VlmError::Http { status: 500, .. }), "{err}");
    assert!(err.to_string().contains("HTTP 500: internal"), "{err}");
    let s = c.stats();
    assert_eq!(
        s.failures_of(FailureReason::Http5xx),
        3,
        "first try + 2 retries"
    );
    assert_eq!((s.labels, s.dropped), (0, 1));
}

#[tokio::test]
async fn timeouts_are_counted_and_retried() {
    let slow = Reply::Delay(Duration::from_secs(3), Box::new(good()));
    let server = MockServer::start(vec![slow], good()).await;
    let c = client(&server, |c| c.timeout_s = 0.3);
    let started = Instant::now();
    c.label(&window())
        .await
        .expect("the retry is answered in time");
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "the slow answer was not awaited"
    );
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::Timeout), 1);
    assert_eq!(s.labels, 1);
}

#[tokio::test]
async fn non_json_and_dropped_connections_are_counted_and_retried() {
    let html = Reply::Raw {
        status: 200,
        content_type: "text/html",
        body: "<html>gateway says hi</html>".into(),
        retry_after: None,
    };
    let server = MockServer::start(vec![html, Reply::Close], good()).await;
    let c = client(&server, |_| {});
    c.label(&window())
        .await
        .expect("the third attempt succeeds");
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::NonJson), 1);
    assert_eq!(s.failures_of(FailureReason::Connect), 1);
    assert_eq!(s.labels, 1);
}

#[tokio::test]
async fn text_with_no_known_words_is_dropped_without_retry() {
    let nonsense = Reply::Json(common::chat_completion("Xylophone quux zzyzx!!", None));
    let server = MockServer::start(vec![], nonsense).await;
    let c = client(&server, |_| {});
    let err = c.label(&window()).await.unwrap_err();
    assert!(matches!(err, VlmError::NoKnownWords { .. }), "{err}");
    assert!(err.to_string().contains("Xylophone"), "{err}");
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::NoKnownWords), 1);
    assert_eq!(
        (server.hits(), s.dropped),
        (1, 1),
        "temperature 0: a retry would say the same"
    );
    assert_eq!(c.breaker_state(), BreakerState::Closed);
}

#[tokio::test]
async fn refused_requests_and_answers_without_text_are_not_retried() {
    let server = MockServer::start(
        vec![
            Reply::status(400, r#"{"error":{"message":"bad"}}"#),
            Reply::Json(r#"{"object":"chat.completion","choices":[]}"#.into()),
            Reply::Json(r#"[1, 2, 3]"#.into()),
        ],
        good(),
    )
    .await;
    let c = client(&server, |_| {});
    let first = c.label(&window()).await.unwrap_err();
    assert!(
        matches!(first, VlmError::Http { status: 400, .. }),
        "{first}"
    );
    let second = c.label(&window()).await.unwrap_err();
    assert!(second.to_string().contains("no `choices`"), "{second}");
    let third = c.label(&window()).await.unwrap_err();
    assert!(matches!(third, VlmError::BadResponse { .. }), "{third}");
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::Http4xx), 1);
    assert_eq!(s.failures_of(FailureReason::BadResponse), 2);
    assert_eq!((server.hits(), s.retries, s.dropped), (3, 0, 3));
}

#[tokio::test]
async fn too_many_requests_waits_for_retry_after() {
    let limited = Reply::Raw {
        status: 429,
        content_type: "application/json",
        body: "{}".into(),
        retry_after: Some(1),
    };
    let server = MockServer::start(vec![limited], good()).await;
    let c = client(&server, |c| c.backoff_max_ms = 2000);
    let started = Instant::now();
    c.label(&window()).await.expect("answered after the wait");
    assert!(
        started.elapsed() >= Duration::from_millis(950),
        "Retry-After: 1 was honoured"
    );
    assert_eq!(c.stats().failures_of(FailureReason::Http429), 1);
}

#[tokio::test]
async fn a_dead_endpoint_counts_connect_failures() {
    // A port that was free a moment ago: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let c = VlmClient::new(VlmConfig {
        input_mode: InputMode::SceneText,
        frame_height: common::H,
        frame_width: common::W,
        max_retries: 1,
        backoff_base_ms: 5,
        backoff_max_ms: 10,
        ..VlmConfig::new(format!("http://127.0.0.1:{port}/v1"), "m")
    })
    .unwrap();
    let err = c.label(&window()).await.unwrap_err();
    assert!(matches!(err, VlmError::Connect { .. }), "{err}");
    assert_eq!(c.stats().failures_of(FailureReason::Connect), 2);
}

#[tokio::test]
async fn the_breaker_opens_fails_fast_and_closes_after_a_good_probe() {
    let server =
        MockServer::start(vec![Reply::status(502, ""), Reply::status(502, "")], good()).await;
    let c = client(&server, |c| {
        c.max_retries = 0;
        c.breaker_failure_threshold = 2;
        c.breaker_open_s = 0.3;
    });
    assert!(c.label(&window()).await.is_err());
    assert_eq!(c.breaker_state(), BreakerState::Closed);
    assert!(c.label(&window()).await.is_err());
    assert_eq!(c.breaker_state(), BreakerState::Open);

    // Open: refused at once, nothing sent.
    let err = c.label(&window()).await.unwrap_err();
    assert!(matches!(err, VlmError::BreakerOpen { .. }), "{err}");
    assert_eq!(server.hits(), 2);

    tokio::time::sleep(Duration::from_millis(350)).await;
    c.label(&window()).await.expect("the probe is answered");
    assert_eq!(c.breaker_state(), BreakerState::Closed);
    let s = c.stats();
    assert_eq!(s.failures_of(FailureReason::BreakerOpen), 1);
    assert_eq!(s.failures_of(FailureReason::Http5xx), 2);
    assert_eq!((s.breaker_opened, s.labels, s.dropped), (1, 1, 3));
}

#[tokio::test]
async fn requests_in_flight_stay_within_the_limit() {
    let slow = Reply::Delay(Duration::from_millis(150), Box::new(good()));
    let server = MockServer::start(vec![], slow).await;
    let c = client(&server, |c| c.max_concurrency = 2);
    let w = window();
    let labels = futures_join(&c, &w, 6).await;
    assert!(labels.iter().all(|l| l.is_ok()));
    assert_eq!(server.hits(), 6);
    let most = server
        .max_concurrent
        .load(std::sync::atomic::Ordering::SeqCst);
    assert!(
        (1..=2).contains(&most),
        "{most} requests were in flight at once"
    );
}

async fn futures_join(
    c: &VlmClient,
    w: &Window,
    n: usize,
) -> Vec<Result<descrl_teacher::vlm::Label, VlmError>> {
    let mut tasks = Vec::new();
    for _ in 0..n {
        let (c, w) = (c.clone(), w.clone());
        tasks.push(tokio::spawn(async move { c.label(&w).await }));
    }
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.expect("no panic"));
    }
    out
}

#[tokio::test]
async fn a_window_with_the_wrong_frame_shape_is_rejected_before_any_request() {
    let server = MockServer::start(vec![], good()).await;
    let c = client(&server, |_| {});
    let mut frames = common::past_frames();
    frames[2] = Frame {
        shape: [common::H, common::W, 4],
        rgb: vec![0; common::H * common::W * 4],
        ..frames[2].clone()
    };
    let err = c.label(&Window::past(frames)).await.unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("past[2] has shape 8x8x4")
            && message.contains("expected RGB frames of 8x8x3"),
        "{message}"
    );
    assert_eq!(server.hits(), 0);
    assert_eq!(c.stats().failures_of(FailureReason::InvalidWindow), 1);
}

#[tokio::test]
async fn logprobs_become_soft_targets_and_the_api_key_is_sent() {
    let ln = f64::ln;
    let tokens: &[common::Token] = &[
        ("Turn", ln(0.7), &[("Walk", ln(0.2))]),
        (" left", ln(0.5), &[(" right", ln(0.5))]),
        (".", ln(0.9), &[]),
    ];
    let answer = Reply::Json(common::chat_completion("Turn left.", Some(tokens)));
    let server = MockServer::start(vec![], answer).await;
    let var = "DESCRL_TEACHER_TEST_VLM_KEY";
    std::env::set_var(var, "sekret");
    let c = client(&server, |c| c.api_key_env = Some(var.to_string()));
    let label = c.label(&window()).await.unwrap();
    let soft = label.soft.expect("soft targets");
    assert_eq!(soft.len(), 3);
    assert_eq!(soft[0].ids, vec![word_id("turn"), word_id("walk")]);
    assert!((soft[0].probs[0] - 0.7 / 0.9).abs() < 1e-5);
    assert_eq!(soft[1].ids.len(), 2);
    assert!((soft[1].probs[0] - 0.5).abs() < 1e-5);
    assert_eq!(c.stats().soft_labels, 1);
    let seen = server.seen.lock().unwrap();
    let head = seen[0].head.to_lowercase();
    assert!(head.contains("authorization: bearer sekret"), "{head}");
    assert!(head.starts_with("post /v1/chat/completions "), "{head}");
    let body: serde_json::Value = serde_json::from_str(&seen[0].body).unwrap();
    assert_eq!(
        (body["logprobs"].as_bool(), body["top_logprobs"].as_u64()),
        (Some(true), Some(10))
    );
}
