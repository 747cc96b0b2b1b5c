//! The gRPC transport end to end: a real `Learner` server on port 0 and real clients.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use descrl_proto::v1::learner_client::LearnerClient;
use descrl_proto::v1::{AckCode, ConfigFormat, HealthRequest, RegisterRequest};
use descrl_proto::PROTOCOL_VERSION;
use descrl_transport::fixture::{segment_for, spec_of_size};
use descrl_transport::grpc::{
    self, GrpcLimits, GrpcSegmentSender, GrpcWeightSubscriber, LearnerService, WeightBroadcast,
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
        .block_on(grpc::spawn(svc, "127.0.0.1:0".parse().expect("addr")))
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

fn register(l: &Learner, version: u32) -> Result<u64, tonic::Status> {
    l.rt.block_on(async {
        let mut c: LearnerClient<_> = grpc::connect(&url(l.addr), GrpcLimits::default())
            .await
            .expect("connects");
        let r = c
            .register(RegisterRequest {
                protocol_version: version,
                actor_name: "test-actor".into(),
                host: "localhost".into(),
                num_envs: 2,
                ..Default::default()
            })
            .await?;
        Ok(r.into_inner().actor_id)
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
        let mut c = grpc::connect(&url(l.addr), GrpcLimits::default())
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
    let actor = register(&l, PROTOCOL_VERSION).expect("registers");
    let mut tx = GrpcSegmentSender::connect(l.rt.handle(), &url(l.addr), GrpcLimits::default(), 4)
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
    let actor = register(&l, PROTOCOL_VERSION).expect("registers");
    let mut tx = GrpcSegmentSender::connect(l.rt.handle(), &url(l.addr), limits, 4).expect("opens");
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
    let mut sub =
        GrpcWeightSubscriber::connect(l.rt.handle(), &url(l.addr), limits, 1, 0).expect("watch");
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
