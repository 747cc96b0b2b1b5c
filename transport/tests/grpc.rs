//! The gRPC transport end to end: a real `Learner` server on port 0 and real clients.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use descrl_proto::v1::learner_client::LearnerClient;
use descrl_proto::v1::{
    Ack, AckCode, ConfigFormat, HealthRequest, RegisterRequest, RegisterResponse, Segment,
    WatchRequest, WeightChunk,
};
use descrl_proto::PROTOCOL_VERSION;
use descrl_security::{Security, SecurityArgs};
use descrl_transport::fixture::{segment_for, spec_of_size};
use descrl_transport::grpc::{
    self, Credentials, GrpcLimits, GrpcSegmentSender, GrpcWeightSubscriber, LearnerService,
    WeightBroadcast,
};
use descrl_transport::spec::obs_spec_to_proto;
use descrl_transport::tensor::from_f32;
use descrl_transport::{
    Ingest, Registry, RunInfo, SegmentGate, SegmentReceiver, SegmentSender, SegmentSpec,
    TransportError, WeightPublisher, WeightSubscriber, Weights,
};
use tokio::runtime::Runtime;

struct Learner {
    rt: Runtime,
    addr: SocketAddr,
    rx: SegmentReceiver,
    weights: WeightBroadcast,
    spec: SegmentSpec,
    _stop: tokio::sync::oneshot::Sender<()>,
}

fn learner(limits: GrpcLimits) -> Learner {
    learner_with(limits, Security::none())
}

fn learner_with(limits: GrpcLimits, security: Security) -> Learner {
    let rt = Runtime::new().expect("runtime");
    let spec = spec_of_size(64 << 10, 4, 2);
    let registry = Arc::new(Registry::new(RunInfo {
        run_config: "[ppo]\nlr = 2.5e-4\n".into(),
        config_format: ConfigFormat::Toml,
        obs_spec: obs_spec_to_proto(&spec.observations),
        segment_steps: spec.steps,
        max_envs: spec.max_envs,
        default_envs: 0,
        shm_prefix: String::new(),
        max_policy_lag: None,
    }));
    let gate: Arc<dyn SegmentGate> = registry.clone();
    let (ingest, rx) = Ingest::new(spec.clone(), Some(gate), 16);
    let weights = WeightBroadcast::new();
    let svc = LearnerService::new(registry, ingest, weights.clone(), limits);
    let (addr, stop) = rt
        .block_on(grpc::spawn(
            svc,
            "127.0.0.1:0".parse().expect("addr"),
            security,
        ))
        .expect("server binds");
    Learner {
        rt,
        addr,
        rx,
        weights,
        spec,
        _stop: stop,
    }
}

fn url(addr: SocketAddr) -> String {
    format!("http://{addr}")
}

fn register(l: &Learner, version: u32) -> Result<RegisterResponse, tonic::Status> {
    register_as(l, version, &url(l.addr), &Credentials::default())
}

/// Registers with `creds` (no session yet) at `endpoint`.
fn register_as(
    l: &Learner,
    version: u32,
    endpoint: &str,
    creds: &Credentials,
) -> Result<RegisterResponse, tonic::Status> {
    l.rt.block_on(async {
        let mut c: LearnerClient<_> = grpc::connect(endpoint, GrpcLimits::default(), creds)
            .await
            .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
        let r = c
            .register(RegisterRequest {
                protocol_version: version,
                actor_name: "test-actor".into(),
                host: "localhost".into(),
                num_envs: 2,
                ..Default::default()
            })
            .await?;
        Ok(r.into_inner())
    })
}

#[test]
fn register_refuses_another_protocol_version() {
    let l = learner(GrpcLimits::default());
    let status = register(&l, PROTOCOL_VERSION + 7).expect_err("refused");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    let msg = status.message();
    assert!(
        msg.contains(&format!("version {}", PROTOCOL_VERSION + 7)),
        "{msg}"
    );
    assert!(
        msg.contains(&format!("version {PROTOCOL_VERSION}")),
        "{msg}"
    );
    let health = l.rt.block_on(async {
        let mut c = grpc::connect(&url(l.addr), GrpcLimits::default(), &Credentials::default())
            .await
            .expect("connects");
        c.health(HealthRequest {})
            .await
            .expect("health")
            .into_inner()
    });
    assert_eq!(health.protocol_version, PROTOCOL_VERSION);
}

#[test]
fn segments_stream_in_and_a_bad_one_is_refused_with_a_reason() {
    let l = learner(GrpcLimits::default());
    let reg = register(&l, PROTOCOL_VERSION).expect("registers");
    let actor = reg.actor_id;
    let creds = Credentials::default().for_actor(&reg);
    let mut tx = GrpcSegmentSender::connect(
        l.rt.handle(),
        &url(l.addr),
        GrpcLimits::default(),
        &creds,
        4,
    )
    .expect("stream opens");
    for id in 0..3 {
        tx.send(segment_for(&l.spec, actor, id).expect("fixture"))
            .expect("sent");
    }
    let mut bad = segment_for(&l.spec, actor, 3).expect("fixture");
    let mut v = vec![0.0f32; 8];
    v[3] = f32::NAN;
    bad.values = Some(from_f32(&[4, 2], &v).expect("tensor"));
    tx.send(bad).expect("sent");
    let mut stranger = segment_for(&l.spec, actor + 100, 4).expect("fixture");
    stranger.actor_id = actor + 100;
    tx.send(stranger).expect("sent");

    let mut acks = Vec::new();
    while acks.len() < 5 {
        let a = tx
            .recv_ack(Duration::from_secs(10))
            .expect("stream ok")
            .expect("ack in time");
        acks.push(a);
    }
    for a in &acks[..3] {
        assert!(a.accepted, "{a:?}");
    }
    assert_eq!(acks[3].code(), AckCode::InvalidArgument);
    assert_eq!(
        acks[3].reason,
        format!("segment 3 from actor {actor}: values: element 3 is NaN, expected a finite number")
    );
    assert!(
        acks[4].reason.contains("is not registered"),
        "{}",
        acks[4].reason
    );
    for id in 0..3 {
        let r = l.rx.recv_timeout(Duration::from_secs(5)).expect("queued");
        assert_eq!(r.segment.segment_id, id);
    }
    assert!(
        l.rx.recv_timeout(Duration::from_millis(50)).is_none(),
        "bad ones are not queued"
    );
}

#[test]
fn a_segment_over_the_limit_is_refused_not_cut() {
    let limits = GrpcLimits {
        max_message_bytes: 32 << 10,
        ..GrpcLimits::default()
    };
    let l = learner(limits);
    let reg = register(&l, PROTOCOL_VERSION).expect("registers");
    let actor = reg.actor_id;
    let creds = Credentials::default().for_actor(&reg);
    let mut tx =
        GrpcSegmentSender::connect(l.rt.handle(), &url(l.addr), limits, &creds, 4).expect("opens");
    let err = tx
        .send(segment_for(&l.spec, actor, 0).expect("fixture"))
        .expect_err("too large");
    assert!(matches!(err, TransportError::TooLarge { .. }), "{err}");
    assert!(err.to_string().contains("raise it on purpose"), "{err}");
}

#[test]
fn weights_arrive_chunked_and_whole_even_for_a_late_subscriber() {
    let limits = GrpcLimits {
        weight_chunk_bytes: 256 << 10,
        ..GrpcLimits::default()
    };
    let mut l = learner(limits);
    let blob: Vec<u8> = (0..(3 << 20) + 17).map(|i| (i * 31 % 256) as u8).collect();
    let v1 = Weights {
        version: 1,
        format: "raw".into(),
        bytes: Bytes::from(blob),
    };
    l.weights.publish(&v1).expect("published");
    // Subscribes after the publish: starts from the newest version.
    let reg = register(&l, PROTOCOL_VERSION).expect("registers");
    let creds = Credentials::default().for_actor(&reg);
    let mut sub =
        GrpcWeightSubscriber::connect(l.rt.handle(), &url(l.addr), limits, &creds, reg.actor_id, 0)
            .expect("watch");
    let got = sub
        .latest(Duration::from_secs(10))
        .expect("ok")
        .expect("v1 in time");
    assert_eq!(got, v1);
    let v2 = Weights {
        version: 2,
        format: "raw".into(),
        bytes: Bytes::from_static(b"tiny"),
    };
    l.weights.publish(&v2).expect("published");
    let got = sub
        .latest(Duration::from_secs(10))
        .expect("ok")
        .expect("v2 in time");
    assert_eq!(got, v2);
    assert!(sub
        .latest(Duration::from_millis(100))
        .expect("ok")
        .is_none());
    drop(l.rx);
}

/// A self-signed set in a temporary directory, and the server's and a client's
/// security from it (`mutual`: the server asks for client certificates).
fn secure_pair(mutual: bool) -> (tempfile::TempDir, Security, SecurityArgs) {
    let dir = tempfile::tempdir().expect("tempdir");
    let set = descrl_security::self_signed(dir.path(), &[], 1).expect("certificates");
    let server = Security::from_args(&SecurityArgs {
        token_file: Some(set.token.clone()),
        tls_cert: Some(set.server_cert.clone()),
        tls_key: Some(set.server_key.clone()),
        tls_ca: None,
        tls_client_ca: mutual.then(|| set.ca.clone()),
        allow_plaintext: false,
    })
    .expect("server security");
    let client = SecurityArgs {
        token_file: Some(set.token.clone()),
        tls_cert: mutual.then(|| set.client_cert.clone()),
        tls_key: mutual.then(|| set.client_key.clone()),
        tls_ca: Some(set.ca.clone()),
        tls_client_ca: None,
        allow_plaintext: false,
    };
    (dir, server, client)
}

fn https(addr: SocketAddr) -> String {
    format!("https://127.0.0.1:{}", addr.port())
}

fn creds(args: &SecurityArgs) -> Credentials {
    Credentials::new(Security::from_args(args).expect("client security"))
}

/// Sends `seg` on a new `PushSegments` stream with `creds`; its ack.
fn push_one(l: &Learner, endpoint: &str, creds: &Credentials, seg: Segment) -> Ack {
    let mut tx =
        GrpcSegmentSender::connect(l.rt.handle(), endpoint, GrpcLimits::default(), creds, 4)
            .expect("stream opens");
    tx.send(seg).expect("sent");
    tx.recv_ack(Duration::from_secs(10))
        .expect("ok")
        .expect("ack")
}

/// `WatchWeights` for `actor_id` with `creds`: the stream, or why not.
fn watch(
    l: &Learner,
    endpoint: &str,
    creds: &Credentials,
    actor_id: u64,
) -> Result<tonic::Streaming<WeightChunk>, tonic::Status> {
    l.rt.block_on(async {
        let mut c = grpc::connect(endpoint, GrpcLimits::default(), creds)
            .await
            .expect("connects");
        c.watch_weights(WatchRequest {
            actor_id,
            have_version: 0,
        })
        .await
        .map(|r| r.into_inner())
    })
}

#[test]
fn over_tls_with_a_token_a_registered_actor_trains_and_everyone_else_is_refused() {
    let (dir, server, client) = secure_pair(false);
    let mut l = learner_with(GrpcLimits::default(), server);
    let good = creds(&client);
    let reg = register_as(&l, PROTOCOL_VERSION, &https(l.addr), &good).expect("registers");
    // The actor's session pushes and watches.
    let session = good.for_actor(&reg);
    let seg = segment_for(&l.spec, reg.actor_id, 0).expect("fixture");
    let ack = push_one(&l, &https(l.addr), &session, seg);
    assert!(ack.accepted, "{ack:?}");
    assert_eq!(
        l.rx.recv_timeout(Duration::from_secs(5))
            .expect("queued")
            .segment
            .segment_id,
        0
    );
    l.weights
        .publish(&Weights {
            version: 1,
            format: "raw".into(),
            bytes: Bytes::from_static(b"w1"),
        })
        .expect("published");
    let mut sub = GrpcWeightSubscriber::connect(
        l.rt.handle(),
        &https(l.addr),
        GrpcLimits::default(),
        &session,
        reg.actor_id,
        0,
    )
    .expect("watch");
    assert_eq!(
        sub.latest(Duration::from_secs(10))
            .unwrap()
            .unwrap()
            .version,
        1
    );

    // No token, a wrong token: UNAUTHENTICATED at Register, the reason said.
    let no_token = creds(&SecurityArgs {
        token_file: None,
        ..client.clone()
    });
    let e = register_as(&l, PROTOCOL_VERSION, &https(l.addr), &no_token).unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    assert!(e.message().contains("no bearer token"), "{e}");
    let wrong_file = dir.path().join("wrong-token");
    std::fs::write(&wrong_file, "not-this-runs-token-0123\n").unwrap();
    let wrong = creds(&SecurityArgs {
        token_file: Some(wrong_file),
        ..client.clone()
    });
    let e = register_as(&l, PROTOCOL_VERSION, &https(l.addr), &wrong).unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    assert!(e.message().contains("wrong bearer token"), "{e}");
    // Plaintext to a TLS server gets nowhere.
    assert!(register_as(&l, PROTOCOL_VERSION, &url(l.addr), &good).is_err());

    // The token alone does not make another actor: a second registration cannot
    // speak for the first (its weights, its segments), and no session is no stream.
    let other = register_as(&l, PROTOCOL_VERSION, &https(l.addr), &good).expect("registers");
    let thief = good.for_actor(&other);
    let status = watch(&l, &https(l.addr), &thief, reg.actor_id).unwrap_err();
    assert_eq!(status.code(), tonic::Code::PermissionDenied, "{status}");
    let forged = Credentials {
        session: Some((reg.actor_id, other.session_key.clone())),
        ..good.clone()
    };
    for (who, c) in [("forged", forged), ("sessionless", good.clone())] {
        let status = watch(&l, &https(l.addr), &c, reg.actor_id).unwrap_err();
        assert_eq!(
            status.code(),
            tonic::Code::Unauthenticated,
            "{who}: {status}"
        );
    }
    // A segment of the first actor on the second's stream is refused and not queued.
    let seg = segment_for(&l.spec, reg.actor_id, 9).expect("fixture");
    let ack = push_one(&l, &https(l.addr), &thief, seg);
    assert!(
        !ack.accepted && ack.reason.contains("another actor's"),
        "{ack:?}"
    );
    assert!(l.rx.recv_timeout(Duration::from_millis(100)).is_none());
}

#[test]
fn with_mutual_tls_a_client_without_a_certificate_is_refused() {
    let (_dir, server, client) = secure_pair(true);
    let l = learner_with(GrpcLimits::default(), server);
    register_as(&l, PROTOCOL_VERSION, &https(l.addr), &creds(&client)).expect("registers");
    let no_cert = creds(&SecurityArgs {
        tls_cert: None,
        tls_key: None,
        ..client
    });
    assert!(register_as(&l, PROTOCOL_VERSION, &https(l.addr), &no_cert).is_err());
}

#[test]
fn plaintext_off_loopback_is_refused_at_bind() {
    let rt = Runtime::new().expect("runtime");
    let spec = spec_of_size(1 << 10, 4, 2);
    let registry = Arc::new(Registry::new(RunInfo {
        run_config: String::new(),
        config_format: ConfigFormat::Toml,
        obs_spec: obs_spec_to_proto(&spec.observations),
        segment_steps: spec.steps,
        max_envs: spec.max_envs,
        default_envs: 0,
        shm_prefix: String::new(),
        max_policy_lag: None,
    }));
    let (ingest, _rx) = Ingest::new(spec, None, 4);
    let svc = LearnerService::new(
        registry,
        ingest,
        WeightBroadcast::new(),
        GrpcLimits::default(),
    );
    let e = rt
        .block_on(grpc::spawn(
            svc,
            "0.0.0.0:0".parse().unwrap(),
            Security::none(),
        ))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("refusing to serve plaintext") && e.contains("--allow-plaintext"),
        "{e}"
    );
}

#[test]
fn registrations_past_the_cap_and_streams_past_the_per_actor_cap_are_refused() {
    let l = learner(GrpcLimits::default());
    let first = register(&l, PROTOCOL_VERSION).expect("registers");
    // 10,000 registrations on one connection: 64 in all fit (the default cap), the
    // rest are RESOURCE_EXHAUSTED, and the first actor still works.
    let codes = l.rt.block_on(async {
        let mut c = grpc::connect(&url(l.addr), GrpcLimits::default(), &Credentials::default())
            .await
            .expect("connects");
        let mut codes = Vec::new();
        for _ in 0..10_000 {
            let r = c
                .register(RegisterRequest {
                    protocol_version: PROTOCOL_VERSION,
                    num_envs: 2,
                    ..Default::default()
                })
                .await;
            codes.push(r.map(|_| tonic::Code::Ok).unwrap_or_else(|s| s.code()));
        }
        codes
    });
    let ok = codes.iter().filter(|c| **c == tonic::Code::Ok).count();
    assert_eq!(ok, 63, "64 actors in all");
    assert!(codes[63..]
        .iter()
        .all(|c| *c == tonic::Code::ResourceExhausted));
    let creds = Credentials::default().for_actor(&first);
    // Streams per actor: 4 by default; the 5th is refused, and one that ends frees
    // its place.
    let open = |c: &Credentials| watch(&l, &url(l.addr), c, first.actor_id);
    // 1,000 streams asked for: 4 open, 996 refused, each RESOURCE_EXHAUSTED.
    let mut held = Vec::new();
    let mut refused = 0;
    for _ in 0..1000 {
        match open(&creds) {
            Ok(s) => held.push(s),
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
                refused += 1;
            }
        }
    }
    assert_eq!((held.len(), refused), (4, 996));
    drop(held.pop());
    assert!(
        wait_for(|| open(&creds).is_ok()),
        "a freed stream is usable again"
    );
}

fn wait_for(mut f: impl FnMut() -> bool) -> bool {
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[test]
fn a_big_message_where_a_small_one_belongs_is_refused_and_the_learner_serves_on() {
    let l = learner(GrpcLimits::default());
    let (big, after) = l.rt.block_on(async {
        let mut c = grpc::connect(&url(l.addr), GrpcLimits::default(), &Credentials::default())
            .await
            .expect("connects");
        // A 100 MB name in Register (its body limit is 64 KiB; segments may be
        // 256 MiB).
        let big = c
            .register(RegisterRequest {
                protocol_version: PROTOCOL_VERSION,
                actor_name: "x".repeat(100_000_000),
                num_envs: 2,
                ..Default::default()
            })
            .await;
        let mut c = grpc::connect(&url(l.addr), GrpcLimits::default(), &Credentials::default())
            .await
            .expect("connects again");
        let after = c
            .register(RegisterRequest {
                protocol_version: PROTOCOL_VERSION,
                num_envs: 2,
                ..Default::default()
            })
            .await;
        (big, after)
    });
    let e = big.expect_err("refused");
    // Refused by the body limit, before the registry's name check could run.
    assert_ne!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("length limit"), "{e}");
    assert!(after.is_ok(), "{after:?}");
}

#[test]
fn a_register_whose_request_never_completes_times_out_and_the_learner_serves_on() {
    let l = learner(GrpcLimits::default());
    let (slow, took) = l.rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(url(l.addr))
            .unwrap()
            .connect()
            .await
            .expect("connects");
        let mut grpc = tonic::client::Grpc::new(channel);
        grpc.ready().await.expect("ready");
        // The request's body stays open and never carries a message.
        let (_keep, rx) = tokio::sync::mpsc::channel::<RegisterRequest>(1);
        let t = std::time::Instant::now();
        let slow = grpc
            .client_streaming::<_, RegisterRequest, RegisterResponse, _>(
                tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx)),
                "/descrl.v1.Learner/Register".parse().unwrap(),
                tonic_prost::ProstCodec::default(),
            )
            .await
            .map(|_| ());
        (slow, t.elapsed())
    });
    let after = register(&l, PROTOCOL_VERSION).map(|_| ());
    let e = slow.expect_err("timed out");
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e}");
    assert!(took >= grpc::UNARY_TIMEOUT, "{took:?}");
    assert!(after.is_ok(), "{after:?}");
}
