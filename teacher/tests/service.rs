//! The `Teacher` gRPC service end to end on loopback, with a (briefly trained)
//! ADGenerator: labels come back matched by request id, identical windows are served
//! from the cache, a bad window is refused with the field named while the stream goes
//! on, soft targets are top-k distributions, and `Describe` checks its input and
//! samples reproducibly with a seed.

use std::time::Duration;

use descrl_model::vocab::EOS;
use descrl_proto::v1::teacher_client::TeacherClient;
use descrl_proto::v1::teacher_server::TeacherServer;
use descrl_proto::v1::{Decoding, DescribeRequest, LabelRequest, ObservationWindow, WindowMode};
use descrl_teacher::generator::train::{self, GeneratorSpec};
use descrl_teacher::service::adgen::AdgenBackend;
use descrl_teacher::service::batcher::{Batcher, BatcherConfig};
use descrl_teacher::service::grpc::TeacherService;
use descrl_teacher::service::window;
use tch::Device;
use tokio_stream::StreamExt;

fn trained_generator(dir: &std::path::Path) {
    let mut spec = GeneratorSpec::tiny();
    spec.train.samples = 8;
    spec.train.scenes = 2;
    spec.val.samples = 4;
    spec.val.scenes = 1;
    spec.steps = 2;
    spec.batch_size = 4;
    spec.eval_every = 2;
    train::train(&spec, Device::Cpu, dir, |_| {}).expect("trains");
}

fn random_window(seed: u64, frames: usize, res: usize) -> ObservationWindow {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let px = frames * res * res;
    let rgb: Vec<u8> = (0..px * 3).map(|_| next() as u8).collect();
    let depth: Vec<f32> = (0..px).map(|_| (next() % 1000) as f32 / 1000.0).collect();
    let semantic: Vec<u8> = (0..px).map(|_| (next() % 20) as u8).collect();
    let actions: Vec<i64> = (0..frames).map(|_| (next() % 4) as i64).collect();
    window::encode(res, &rgb, &depth, &semantic, &actions, WindowMode::Past).expect("encodes")
}

async fn serve(dir: std::path::PathBuf) -> (String, tokio::task::JoinHandle<()>) {
    let batcher = Batcher::start(
        BatcherConfig {
            max_batch: 8,
            max_delay: Duration::from_millis(20),
            queue: 16,
            cache_entries: 64,
        },
        move || AdgenBackend::load(&dir, Device::Cpu),
    )
    .expect("backend starts");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let server = tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(TeacherServer::new(TeacherService::new(batcher)))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
            .expect("serves");
    });
    (format!("http://{addr}"), server)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn labels_describe_and_refusals() {
    let dir = tempfile::tempdir().expect("tempdir");
    trained_generator(dir.path());
    let (endpoint, server) = serve(dir.path().to_path_buf()).await;
    let mut client = TeacherClient::connect(endpoint).await.expect("connects");
    let res = 32;

    // Five windows: 1 and 3 identical, 4 of the wrong size.
    let windows = vec![
        random_window(1, 6, res),
        random_window(2, 20, res),
        random_window(1, 6, res),
        random_window(3, 3, 16),
        random_window(4, 1, res),
    ];
    let requests: Vec<LabelRequest> = windows
        .into_iter()
        .enumerate()
        .map(|(i, w)| LabelRequest {
            request_id: 100 + i as u64,
            actor_id: 7,
            segment_id: 1,
            step: i as u32,
            env: 0,
            window: Some(w),
            soft_top_k: 5,
            deadline_unix_ms: 0,
        })
        .collect();
    let mut answers = client
        .label(tokio_stream::iter(requests))
        .await
        .expect("stream opens")
        .into_inner();
    let mut got = std::collections::BTreeMap::new();
    while let Some(a) = answers.next().await {
        let a = a.expect("answer");
        got.insert(a.request_id, a);
    }
    assert_eq!(
        got.keys().copied().collect::<Vec<_>>(),
        vec![100, 101, 102, 103, 104]
    );
    let bad = &got[&103];
    assert!(!bad.ok);
    assert!(
        bad.error.contains("window.frames.rgb") && bad.error.contains("u8 [3, 32, 32, 3]"),
        "{}",
        bad.error
    );
    for id in [100, 101, 102, 104] {
        let a = &got[&id];
        assert!(a.ok, "{}", a.error);
        let d = a.description.as_ref().expect("description");
        assert_eq!(d.backend, "adgenerator");
        assert_eq!(d.token_ids.last(), Some(&EOS));
        let soft = d.soft_targets.as_ref().expect("soft targets asked for");
        let ids = soft.ids.as_ref().expect("ids");
        let probs = soft.probs.as_ref().expect("probs");
        assert_eq!(ids.shape, vec![d.token_ids.len() as u64, 5]);
        assert_eq!(probs.shape, ids.shape);
        let p: Vec<f32> = probs
            .bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        for row in p.chunks(5) {
            assert!(
                row.windows(2).all(|w| w[0] >= w[1]),
                "top-k sorted: {row:?}"
            );
            let s: f32 = row.iter().sum();
            assert!(s > 0.0 && s <= 1.0 + 1e-5, "a distribution's top 5: {s}");
        }
    }
    assert_eq!(
        got[&100].description, got[&102].description,
        "identical windows give the identical label"
    );

    // A request whose deadline has passed is dropped unlabelled, saying so.
    let late = LabelRequest {
        request_id: 200,
        window: Some(random_window(9, 3, res)),
        deadline_unix_ms: 1,
        ..Default::default()
    };
    let mut answers = client
        .label(tokio_stream::iter(vec![late]))
        .await
        .expect("stream opens")
        .into_inner();
    let a = answers.next().await.expect("an answer").expect("ok status");
    assert!(!a.ok && a.error.contains("deadline"), "{a:?}");

    // Describe: a window that does not fit is INVALID_ARGUMENT naming the field: a bad
    // mode; an action outside the four (refused, not clamped into one of them).
    let mut bad_mode = random_window(5, 4, res);
    bad_mode.mode = 0;
    let mut bad_action = random_window(5, 4, res);
    let actions = bad_action.actions.as_mut().expect("actions");
    let mut bytes = actions.bytes.to_vec();
    bytes[8..16].copy_from_slice(&7i64.to_le_bytes());
    actions.bytes = bytes.into();
    for (w, want) in [
        (bad_mode, "window.mode"),
        (
            bad_action,
            "window.actions: element 1 is 7; allowed 0..4 (the action taken at each frame)",
        ),
    ] {
        let err = client
            .describe(DescribeRequest {
                window: Some(w),
                ..Default::default()
            })
            .await
            .expect_err("refused");
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.message().contains(want), "{}", err.message());
    }

    // Seeded sampling is reproducible.
    let sample = |seed| DescribeRequest {
        window: Some(random_window(6, 8, res)),
        decoding: Decoding::TopK as i32,
        top_k: 10,
        temperature: 2.0,
        seed,
        ..Default::default()
    };
    let a = client
        .describe(sample(11))
        .await
        .expect("describes")
        .into_inner();
    let b = client
        .describe(sample(11))
        .await
        .expect("describes")
        .into_inner();
    assert_eq!(a.description, b.description);
    server.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_host_holds_at_most_max_streams_per_host_label_streams() {
    use descrl_teacher::service::grpc::MAX_STREAMS_PER_HOST;
    let dir = tempfile::tempdir().expect("tempdir");
    trained_generator(dir.path());
    let (endpoint, server) = serve(dir.path().to_path_buf()).await;
    let mut client = TeacherClient::connect(endpoint).await.expect("connects");
    let mut open = Vec::new();
    for _ in 0..MAX_STREAMS_PER_HOST {
        let (tx, rx) = tokio::sync::mpsc::channel::<LabelRequest>(1);
        let resp = client
            .label(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .expect("a stream within the cap opens");
        open.push((tx, resp));
    }
    let (_tx, rx) = tokio::sync::mpsc::channel::<LabelRequest>(1);
    let e = client
        .label(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect_err("one past the cap");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
    // A stream that ends gives its place back.
    drop(open.pop());
    let mut reopened = false;
    for _ in 0..100 {
        let (tx, rx) = tokio::sync::mpsc::channel::<LabelRequest>(1);
        if let Ok(r) = client
            .label(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
        {
            open.push((tx, r));
            reopened = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(reopened, "the freed place was not given back");
    server.abort();
}
