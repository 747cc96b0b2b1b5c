//! Target `simulator`: both ends of the `descrl.v1.Simulator` service.
//!
//! The first byte picks what the rest is:
//! - 0, 1, 2: a `StepRequest`, `ResetRequest` or `LookAheadRequest` that a client sent
//!   to `descrl-sim serve` (the real `SimService`, over 2 SAVNav envs with a camera).
//!   A refusal must say why, with a client's code (INVALID_ARGUMENT /
//!   FAILED_PRECONDITION); an answer must pass the actor's own check of answers.
//! - 3, 4, 5: a `StepResponse`, `LookAheadResponse` or `SpecResponse` that a server
//!   sent to the actor's `RemoteEnv`: read by the same functions the actor reads
//!   them with. What they accept must be usable: finite rewards and observations of
//!   the spec's sizes, look-ahead frames of the sizes they claim.

use std::sync::OnceLock;

use descrl_proto::v1::simulator_server::Simulator;
use descrl_proto::v1::{
    LookAheadRequest, LookAheadResponse, ResetRequest, SpecResponse, StepRequest, StepResponse,
};
use descrl_sim::obs::{Buffer, ObsBatch, ObsSpec};
use descrl_sim::task::TaskKind;
use descrl_sim::vec_env::StepBatch;
use descrl_simserver::remote::{
    batch_bytes, read_look_ahead, read_spec, read_step_reply, same_layout, MAX_BATCH_BYTES,
};
use descrl_simserver::server::{EnvTable, ServeLimits, SimService, MAX_LOOK_AHEAD};
use prost::Message;
use tonic::{Code, Request};

/// Envs the fuzzed server holds.
pub const SIM_ENVS: usize = 2;

/// The env table of the fuzzed server: tiny SAVNav, depth at 8 px (so the look-ahead
/// renders), two scenes.
pub fn sim_table() -> EnvTable {
    let mut t = EnvTable::default();
    t.task = TaskKind::SavNav;
    t.num_scenes = 2;
    t.obs.sensors.depth = true;
    t.obs.sensors.camera.resolution = 8;
    t
}

struct Served {
    runtime: tokio::runtime::Runtime,
    service: SimService,
    spec: ObsSpec,
}

fn served() -> &'static Served {
    static SERVED: OnceLock<Served> = OnceLock::new();
    SERVED.get_or_init(|| {
        let env = sim_table()
            .vec_env(SIM_ENVS, 1, 7, descrl_sim::split::Split::Train, true)
            .expect("the fuzzed server's envs");
        let spec = env.spec().clone();
        Served {
            runtime: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("a runtime"),
            service: SimService::new(env, ServeLimits::default()),
            spec,
        }
    })
}

fn refused_well(status: &tonic::Status) {
    assert!(
        !status.message().is_empty(),
        "a refusal without a reason ({:?})",
        status.code()
    );
    assert!(
        matches!(
            status.code(),
            Code::InvalidArgument | Code::FailedPrecondition
        ),
        "a client's mistake answered {:?}: {}",
        status.code(),
        status.message()
    );
}

/// What the actor's reader makes of a Step answer; panics if it accepts something
/// unusable.
fn client_reads_step(spec: &ObsSpec, reply: &StepResponse) -> bool {
    let mut obs = ObsBatch::new(spec.clone(), SIM_ENVS);
    let mut batch = StepBatch::new(SIM_ENVS);
    let Ok(ended) = read_step_reply(
        &mut obs,
        &mut batch,
        reply,
        0,
        SIM_ENVS,
        "fuzz",
        TaskKind::SavNav,
    ) else {
        return false;
    };
    assert!(ended.iter().all(|&i| (i as usize) < SIM_ENVS));
    assert!(
        batch.rewards.iter().all(|r| r.is_finite()),
        "a non-finite reward accepted"
    );
    for (field, buf) in spec.fields.iter().zip(&obs.buffers) {
        let len = match buf {
            Buffer::U8(v) => v.len(),
            Buffer::F32(v) => {
                assert!(
                    v.iter().all(|x| x.is_finite()),
                    "a non-finite `{}` accepted",
                    field.name
                );
                v.len()
            }
            Buffer::I64(v) => v.len(),
        };
        assert_eq!(len, SIM_ENVS * field.numel(), "`{}`", field.name);
    }
    true
}

fn client_reads_look_ahead(reply: &LookAheadResponse, max_frames: usize) -> bool {
    let Ok(l) = read_look_ahead(reply, max_frames, "fuzz") else {
        return false;
    };
    let (w, px) = (l.frames(), l.resolution * l.resolution);
    assert!((1..=max_frames).contains(&w), "{w} frames accepted");
    assert_eq!(
        (l.rgb.len(), l.depth.len(), l.semantic.len()),
        (w * px * 3, w * px, w * px),
        "look-ahead frames of other sizes than they claim"
    );
    assert!(l.depth.iter().all(|d| d.is_finite()));
    true
}

/// One input: a selector byte, then the message's bytes.
pub fn simulator(data: &[u8]) {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    let s = served();
    match which % 6 {
        0 => {
            let Ok(req) = StepRequest::decode(bytes) else {
                return;
            };
            match s.runtime.block_on(s.service.step(Request::new(req))) {
                Ok(r) => assert!(
                    client_reads_step(&s.spec, r.get_ref()),
                    "the server's own Step answer fails the actor's check"
                ),
                Err(status) => refused_well(&status),
            }
        }
        1 => {
            let Ok(req) = ResetRequest::decode(bytes) else {
                return;
            };
            if let Err(status) = s.runtime.block_on(s.service.reset(Request::new(req))) {
                refused_well(&status)
            }
        }
        2 => {
            let Ok(req) = LookAheadRequest::decode(bytes) else {
                return;
            };
            let max = req.k as usize + 1;
            match s.runtime.block_on(s.service.look_ahead(Request::new(req))) {
                Ok(r) => assert!(
                    client_reads_look_ahead(r.get_ref(), max),
                    "the server's own LookAhead answer fails the actor's check"
                ),
                Err(status) => refused_well(&status),
            }
        }
        3 => {
            if let Ok(reply) = StepResponse::decode(bytes) {
                client_reads_step(&s.spec, &reply);
            }
        }
        4 => {
            if let Ok(reply) = LookAheadResponse::decode(bytes) {
                client_reads_look_ahead(&reply, 1 + MAX_LOOK_AHEAD as usize);
            }
        }
        _ => {
            if let Ok(spec) = SpecResponse::decode(bytes) {
                if let Ok(obs) = read_spec(&spec, "fuzz") {
                    let _ = same_layout(&obs, &s.spec);
                    // What the actor allocates for an accepted spec is bounded; build
                    // it where that is cheap enough for a fuzzer.
                    let n = spec.num_envs as usize;
                    assert!(batch_bytes(&obs, n) <= MAX_BATCH_BYTES as u128);
                    if batch_bytes(&obs, n) <= 1 << 20 {
                        let b = ObsBatch::new(obs, n);
                        assert_eq!(b.num_envs, n);
                    }
                }
            }
        }
    }
}

/// Seeds: real requests a client sends and the real server's answers to them.
pub fn seeds() -> Vec<Vec<u8>> {
    use descrl_proto::tensor::from_i64;
    let s = served();
    let tagged = |tag: u8, message: Vec<u8>| [vec![tag], message].concat();
    let step = StepRequest {
        actions: Some(from_i64(&[SIM_ENVS], &[1, 2]).expect("actions")),
    };
    let reset = ResetRequest {
        env_indices: vec![1],
        seed: Some(3),
    };
    let look = LookAheadRequest {
        env: 0,
        k: 4,
        after_now: false,
    };
    let step_reply = s
        .runtime
        .block_on(s.service.step(Request::new(step.clone())))
        .expect("a real step")
        .into_inner();
    let look_reply = s
        .runtime
        .block_on(s.service.look_ahead(Request::new(look)))
        .expect("a real look-ahead")
        .into_inner();
    vec![
        tagged(0, step.encode_to_vec()),
        tagged(1, reset.encode_to_vec()),
        tagged(2, look.encode_to_vec()),
        tagged(3, step_reply.encode_to_vec()),
        tagged(4, look_reply.encode_to_vec()),
        tagged(5, s.service.spec().encode_to_vec()),
    ]
}
