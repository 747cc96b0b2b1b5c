//! The `Simulator` service end to end on loopback: served envs step exactly as the
//! embedded ones, a seeded Reset replays a fresh env, bad requests are refused with
//! the field named and change nothing, and a client over several servers survives
//! one of them dying.

use std::net::SocketAddr;
use std::time::Duration;

use descrl_proto::tensor::{from_f32, from_i64};
use descrl_proto::v1::simulator_client::SimulatorClient;
use descrl_proto::v1::simulator_server::Simulator;
use descrl_proto::v1::{ResetRequest, SpecRequest, StepRequest};
use descrl_sim::split::Split;
use descrl_sim::task::TaskKind;
use descrl_sim::vec_env::{BatchEnv, VecEnv};
use descrl_simserver::remote::{RemoteEnv, RemoteOptions};
use descrl_simserver::server::{self, EnvTable, ServeLimits, SimService};
use rand::{Rng, SeedableRng};

fn table(task: TaskKind) -> EnvTable {
    let mut t = EnvTable::default();
    t.task = task;
    t.num_scenes = 4;
    t
}

fn env(task: TaskKind, n: usize, seed: u64, auto_reset: bool) -> VecEnv {
    table(task)
        .vec_env(n, 1, seed, Split::Train, auto_reset)
        .unwrap()
}

/// What a client sees of a server of [`env`]: it resets every env when it connects.
fn as_connected(mut env: VecEnv) -> VecEnv {
    env.reset_envs(&[], None).unwrap();
    env
}

/// A server on its own runtime (dropping it kills the server as a process death
/// would), on `addr` (port 0: any).
struct Served {
    addr: SocketAddr,
    runtime: Option<tokio::runtime::Runtime>,
}

impl Served {
    fn start(env: VecEnv, addr: SocketAddr) -> Served {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let service = SimService::new(env, ServeLimits::default());
        // The port of a server just killed may take a moment to be free again.
        let mut tries = 0;
        let (addr, stop) = loop {
            match runtime.block_on(server::spawn(service.clone(), addr)) {
                Ok(ok) => break ok,
                Err(e) if tries < 50 => {
                    tries += 1;
                    eprintln!("bind {addr}: {e}; retrying");
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(e) => panic!("bind {addr}: {e}"),
            }
        };
        std::mem::forget(stop);
        Served {
            addr,
            runtime: Some(runtime),
        }
    }

    fn any(env: VecEnv) -> Served {
        Served::start(env, "127.0.0.1:0".parse().unwrap())
    }

    fn kill(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        self.kill();
    }
}

fn options(task: TaskKind) -> RemoteOptions {
    let mut o = RemoteOptions::new(task);
    o.connect_timeout = Duration::from_secs(10);
    o.reconnect_timeout = Duration::from_secs(10);
    o
}

fn random_actions(rng: &mut rand_pcg::Pcg64, n: usize, num_actions: usize) -> Vec<i64> {
    (0..n)
        .map(|_| rng.random_range(0..num_actions as i64))
        .collect()
}

/// Steps both for `steps` steps with the same random actions and asserts every
/// observation, reward, end flag and ended episode's metrics agree.
fn assert_same_steps(remote: &mut dyn BatchEnv, local: &mut dyn BatchEnv, steps: usize) -> usize {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
    assert_eq!(remote.obs(), local.obs(), "after reset");
    let mut ended = 0;
    for t in 0..steps {
        let a = random_actions(&mut rng, local.num_envs(), local.num_actions());
        let r = remote.step(&a).unwrap().clone();
        let l = local.step(&a).unwrap().clone();
        assert_eq!(r.rewards, l.rewards, "step {t}");
        assert_eq!(r.terminated, l.terminated, "step {t}");
        assert_eq!(r.truncated, l.truncated, "step {t}");
        for (i, (rr, lr)) in r.reports.iter().zip(&l.reports).enumerate() {
            assert_eq!(rr.is_some(), lr.is_some(), "step {t} env {i}");
            if let (Some(rr), Some(lr)) = (rr, lr) {
                assert_eq!(rr.metrics, lr.metrics, "step {t} env {i}");
                ended += 1;
            }
        }
        assert_eq!(remote.obs(), local.obs(), "step {t}");
    }
    ended
}

#[test]
fn served_envs_step_exactly_like_the_embedded_ones() {
    for (task, steps) in [(TaskKind::SavNav, 120), (TaskKind::CartPole, 200)] {
        let served = Served::any(env(task, 3, 5, true));
        let mut remote = RemoteEnv::connect(&[served.addr.to_string()], options(task)).unwrap();
        let mut local = as_connected(env(task, 3, 5, true));
        assert_eq!(remote.spec(), local.spec());
        assert_eq!(remote.num_actions(), local.num_actions());
        let ended = assert_same_steps(&mut remote, &mut local, steps);
        assert!(ended > 0, "{task:?}: no episode ended in {steps} steps");
    }
}

#[test]
fn two_servers_are_one_batch_and_a_server_without_auto_reset_is_reset_by_the_client() {
    // Server 0 auto-resets, server 1 does not: the client resets its ended envs, and
    // its random stream is then the one auto-reset would have used.
    let a = Served::any(env(TaskKind::SavNav, 2, 1, true));
    let b = Served::any(env(TaskKind::SavNav, 3, 2, false));
    let mut remote = RemoteEnv::connect(
        &[a.addr.to_string(), b.addr.to_string()],
        options(TaskKind::SavNav),
    )
    .unwrap();
    assert_eq!(remote.num_envs(), 5);

    struct Pair(
        VecEnv,
        VecEnv,
        descrl_sim::vec_env::StepBatch,
        descrl_sim::obs::ObsBatch,
    );
    impl BatchEnv for Pair {
        fn num_envs(&self) -> usize {
            self.0.num_envs() + self.1.num_envs()
        }
        fn num_actions(&self) -> usize {
            self.0.num_actions()
        }
        fn spec(&self) -> &descrl_sim::obs::ObsSpec {
            self.0.spec()
        }
        fn obs(&self) -> &descrl_sim::obs::ObsBatch {
            &self.3
        }
        fn step(&mut self, actions: &[i64]) -> descrl_sim::Result<&descrl_sim::vec_env::StepBatch> {
            let n0 = self.0.num_envs();
            let x = self.0.step(&actions[..n0])?.clone();
            let y = self.1.step(&actions[n0..])?.clone();
            self.2 = descrl_sim::vec_env::StepBatch {
                rewards: [x.rewards, y.rewards].concat(),
                terminated: [x.terminated, y.terminated].concat(),
                truncated: [x.truncated, y.truncated].concat(),
                reports: [x.reports, y.reports].concat(),
            };
            self.3 = joined(&self.0, &self.1);
            Ok(&self.2)
        }
    }
    fn joined(a: &VecEnv, b: &VecEnv) -> descrl_sim::obs::ObsBatch {
        let mut out = descrl_sim::obs::ObsBatch::new(a.spec().clone(), a.num_envs() + b.num_envs());
        for (o, (x, y)) in out
            .buffers
            .iter_mut()
            .zip(a.obs().buffers.iter().zip(&b.obs().buffers))
        {
            use descrl_sim::obs::Buffer::*;
            *o = match (x, y) {
                (U8(x), U8(y)) => U8([x.clone(), y.clone()].concat()),
                (F32(x), F32(y)) => F32([x.clone(), y.clone()].concat()),
                (I64(x), I64(y)) => I64([x.clone(), y.clone()].concat()),
                _ => unreachable!(),
            };
        }
        out
    }
    let (x, y) = (
        as_connected(env(TaskKind::SavNav, 2, 1, true)),
        as_connected(env(TaskKind::SavNav, 3, 2, true)),
    );
    let obs = joined(&x, &y);
    let mut local = Pair(x, y, Default::default(), obs);
    let ended = assert_same_steps(&mut remote, &mut local, 150);
    assert!(ended > 0);
}

#[test]
fn a_seeded_reset_replays_a_fresh_env_of_that_seed() {
    let served = Served::any(env(TaskKind::SavNav, 4, 0, true));
    let mut o = options(TaskKind::SavNav);
    o.seed = Some(42);
    // The client seeds server 0 with mix_seed(42, 0).
    let mut remote = RemoteEnv::connect(&[served.addr.to_string()], o).unwrap();
    let seed = descrl_sim::rng::mix_seed(42, 0);
    let mut local = env(TaskKind::SavNav, 4, seed, true);
    assert!(assert_same_steps(&mut remote, &mut local, 100) > 0);
}

#[test]
fn bad_requests_are_refused_with_the_field_named_and_change_nothing() {
    let served = Served::any(env(TaskKind::SavNav, 4, 9, true));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let url = format!("http://{}", served.addr);
    let mut client = rt.block_on(SimulatorClient::connect(url)).unwrap();
    let spec = rt
        .block_on(client.get_spec(SpecRequest {}))
        .unwrap()
        .into_inner();
    assert_eq!(
        (spec.num_envs, spec.num_actions, spec.task.as_str()),
        (4, 4, "savnav")
    );
    assert!(spec.auto_reset);
    assert_ne!(spec.instance, 0, "a server says which instance it is");

    let step = |client: &mut SimulatorClient<_>, actions| {
        rt.block_on(client.step(StepRequest { actions }))
    };
    let refused = [
        (
            Some(from_i64(&[4], &[1, 2, 9, 0]).unwrap()),
            tonic::Code::InvalidArgument,
            "action 9 is out of range",
        ),
        (
            Some(from_i64(&[3], &[1, 2, 3]).unwrap()),
            tonic::Code::InvalidArgument,
            "shape [3]: send shape [4]",
        ),
        (
            Some(from_i64(&[2, 2], &[1, 2, 3, 0]).unwrap()),
            tonic::Code::InvalidArgument,
            "shape [2, 2]",
        ),
        (
            Some(from_f32(&[4], &[1.0; 4]).unwrap()),
            tonic::Code::InvalidArgument,
            "expected dtype i64",
        ),
        (
            None,
            tonic::Code::InvalidArgument,
            "StepRequest.actions is missing",
        ),
    ];
    for (actions, code, says) in refused {
        let e = step(&mut client, actions).unwrap_err();
        assert_eq!(e.code(), code, "{}", e.message());
        assert!(e.message().contains(says), "{}", e.message());
    }
    let e = rt
        .block_on(client.reset(ResetRequest {
            env_indices: vec![1, 7],
            seed: None,
        }))
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message()
            .contains("env_indices: env 7 does not exist: this server has envs 0..4"),
        "{}",
        e.message()
    );

    // Nothing changed: the server still steps as a fresh env of the same seed.
    let mut remote =
        RemoteEnv::connect(&[served.addr.to_string()], options(TaskKind::SavNav)).unwrap();
    let mut local = as_connected(env(TaskKind::SavNav, 4, 9, true));
    assert_same_steps(&mut remote, &mut local, 30);
}

#[test]
fn a_server_of_another_task_or_spec_is_refused_at_connect() {
    let served = Served::any(env(TaskKind::CartPole, 2, 0, true));
    let e = RemoteEnv::connect(&[served.addr.to_string()], options(TaskKind::SavNav))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("serves task `cartpole`, the run trains `savnav`"),
        "{e}"
    );
    let nav = Served::any(env(TaskKind::SavNav, 2, 0, true));
    let mut t = table(TaskKind::SavNav);
    t.obs.privileged = false;
    let other = Served::any(t.vec_env(2, 1, 0, Split::Train, true).unwrap());
    let e = RemoteEnv::connect(
        &[nav.addr.to_string(), other.addr.to_string()],
        options(TaskKind::SavNav),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("observation spec or action count differs"),
        "{e}"
    );
    let mut o = options(TaskKind::SavNav);
    o.connect_timeout = Duration::from_millis(300);
    let e = RemoteEnv::connect(&["127.0.0.1:1".to_string()], o)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("remote simulator 127.0.0.1:1: not reachable"),
        "{e}"
    );
}

#[test]
fn a_server_that_dies_and_comes_back_has_its_envs_reset_and_the_batch_goes_on() {
    let a = Served::any(env(TaskKind::SavNav, 2, 1, true));
    let mut b = Served::any(env(TaskKind::SavNav, 3, 2, true));
    let b_addr = b.addr;
    let mut remote = RemoteEnv::connect(
        &[a.addr.to_string(), b_addr.to_string()],
        options(TaskKind::SavNav),
    )
    .unwrap();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    for _ in 0..5 {
        let acts = random_actions(&mut rng, 5, 4);
        remote.step(&acts).unwrap();
    }
    b.kill();
    // It comes back on the same port a little later.
    let back = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(500));
        Served::start(env(TaskKind::SavNav, 3, 7, true), b_addr)
    });
    let acts = random_actions(&mut rng, 5, 4);
    let out = remote.step(&acts).unwrap().clone();
    let _b2 = back.join().unwrap();
    assert_eq!(out.truncated[2..], [true, true, true], "{out:?}");
    assert_eq!(out.rewards[2..], [0.0, 0.0, 0.0]);
    assert!(out.reports[2..].iter().all(Option::is_none));
    assert_eq!(remote.env_resets(), 3);
    for _ in 0..20 {
        let acts = random_actions(&mut rng, 5, 4);
        remote.step(&acts).unwrap();
    }
    assert_eq!(remote.env_resets(), 3);
}

/// A `Simulator` that forwards to one `SimService` and can be switched to another
/// on the same connection: a server restarted behind a proxy, which the client cannot
/// see from its connection, only from the instance id of the answers.
#[derive(Clone)]
struct Switch(std::sync::Arc<std::sync::Mutex<SimService>>);

impl Switch {
    fn now(&self) -> SimService {
        self.0.lock().unwrap().clone()
    }
}

#[tonic::async_trait]
impl Simulator for Switch {
    async fn get_spec(
        &self,
        r: tonic::Request<SpecRequest>,
    ) -> Result<tonic::Response<descrl_proto::v1::SpecResponse>, tonic::Status> {
        self.now().get_spec(r).await
    }
    async fn reset(
        &self,
        r: tonic::Request<ResetRequest>,
    ) -> Result<tonic::Response<descrl_proto::v1::ResetResponse>, tonic::Status> {
        self.now().reset(r).await
    }
    async fn step(
        &self,
        r: tonic::Request<StepRequest>,
    ) -> Result<tonic::Response<descrl_proto::v1::StepResponse>, tonic::Status> {
        self.now().step(r).await
    }
    async fn look_ahead(
        &self,
        r: tonic::Request<descrl_proto::v1::LookAheadRequest>,
    ) -> Result<tonic::Response<descrl_proto::v1::LookAheadResponse>, tonic::Status> {
        self.now().look_ahead(r).await
    }
}

#[test]
fn a_server_restarted_between_two_calls_is_noticed_by_its_instance_id() {
    use descrl_proto::v1::simulator_server::SimulatorServer;
    let service = || SimService::new(env(TaskKind::SavNav, 3, 1, true), ServeLimits::default());
    let switch = Switch(std::sync::Arc::new(std::sync::Mutex::new(service())));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let served = switch.clone();
    rt.spawn(async move {
        tonic::transport::Server::builder()
            .add_service(SimulatorServer::new(served))
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener))
            .await
    });
    let mut remote = RemoteEnv::connect(&[addr.to_string()], options(TaskKind::SavNav)).unwrap();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    for _ in 0..5 {
        let out = remote.step(&random_actions(&mut rng, 3, 4)).unwrap();
        assert!(out.truncated.iter().all(|t| !t), "{out:?}");
    }
    // "Restarted": the same connection, another instance with fresh episodes.
    *switch.0.lock().unwrap() = service();
    let out = remote
        .step(&random_actions(&mut rng, 3, 4))
        .unwrap()
        .clone();
    assert_eq!(out.truncated, [true, true, true], "{out:?}");
    assert_eq!(out.rewards, [0.0, 0.0, 0.0]);
    assert_eq!(remote.env_resets(), 3);
    for _ in 0..10 {
        remote.step(&random_actions(&mut rng, 3, 4)).unwrap();
    }
    assert_eq!(
        remote.env_resets(),
        3,
        "the new instance is the one now known"
    );
}

#[test]
fn the_look_ahead_over_the_service_is_the_embedded_one_and_bad_asks_are_refused() {
    use descrl_proto::v1::LookAheadRequest;
    let camera = || {
        let mut t = table(TaskKind::SavNav);
        t.obs.sensors.depth = true;
        t.obs.sensors.camera.resolution = 16;
        t.vec_env(3, 1, 4, Split::Train, true).unwrap()
    };
    // Without a camera there is nothing to render: not offered.
    let blind = Served::any(env(TaskKind::SavNav, 3, 4, true));
    let remote = RemoteEnv::connect(&[blind.addr.to_string()], options(TaskKind::SavNav)).unwrap();
    assert!(!remote.offers_look_ahead());
    let served = Served::any(camera());
    let mut remote =
        RemoteEnv::connect(&[served.addr.to_string()], options(TaskKind::SavNav)).unwrap();
    let mut local = as_connected(camera());
    assert!(remote.offers_look_ahead() && local.offers_look_ahead());
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let mut ended_early = 0;
    for t in 0..40 {
        for i in 0..3 {
            for (k, after_now) in [(5, false), (4, true)] {
                let r = remote.look_ahead(i, k, after_now).unwrap();
                let l = local.look_ahead(i, k, after_now).unwrap();
                assert_eq!(r, l, "step {t} env {i} k {k}");
                let (w, px) = (r.frames(), r.resolution * r.resolution);
                assert!(
                    (1..=k + 1 - usize::from(after_now)).contains(&w),
                    "{w} frames"
                );
                assert_eq!(
                    (r.rgb.len(), r.depth.len(), r.semantic.len()),
                    (w * px * 3, w * px, w * px)
                );
                if w < k + 1 - usize::from(after_now) {
                    // The path reached the goal inside the window: it ends with STOP.
                    assert_eq!(r.actions.last(), Some(&0), "{:?}", r.actions);
                    ended_early += 1;
                }
            }
        }
        // Without after_now the first frame is the view the env observes now.
        let first = local.look_ahead(0, 2, false).unwrap();
        let px = first.resolution * first.resolution;
        let depth_now = match &local.obs().buffers[local.spec().index("depth").unwrap()] {
            descrl_sim::obs::Buffer::F32(d) => d[..px].to_vec(),
            _ => unreachable!(),
        };
        assert_eq!(first.depth[..px], depth_now[..], "step {t}");
        let a = random_actions(&mut rng, 3, 4);
        remote.step(&a).unwrap();
        local.step(&a).unwrap();
    }
    assert!(ended_early > 0, "no look-ahead reached a goal in 40 steps");

    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut client = rt
        .block_on(SimulatorClient::connect(format!("http://{}", served.addr)))
        .unwrap();
    let ask = |client: &mut SimulatorClient<_>, env, k| {
        rt.block_on(client.look_ahead(LookAheadRequest {
            env,
            k,
            after_now: false,
        }))
    };
    for (env, k, says) in [
        (3, 4, "env 3 does not exist: this server has envs 0..3"),
        (0, 0, "k = 0: allowed are 1..=64"),
        (0, 65, "k = 65: allowed are 1..=64"),
    ] {
        let e = ask(&mut client, env, k).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{}", e.message());
        assert!(e.message().contains(says), "{}", e.message());
    }
    // Nothing changed: the envs still step as the embedded ones.
    assert_same_steps(&mut remote, &mut local, 20);

    // A server without a path to look along says so, and refuses the call.
    let cartpole = Served::any(env(TaskKind::CartPole, 2, 1, true));
    let remote =
        RemoteEnv::connect(&[cartpole.addr.to_string()], options(TaskKind::CartPole)).unwrap();
    assert!(!remote.offers_look_ahead());
    let e = remote.look_ahead(0, 4, false).unwrap_err().to_string();
    assert!(
        e.contains("FailedPrecondition") && e.contains("no oracle path"),
        "{e}"
    );
}

#[test]
fn a_server_answering_non_finite_rewards_or_observations_is_refused_by_name() {
    use descrl_proto::v1::StepResponse;
    use descrl_sim::obs::ObsBatch;
    use descrl_sim::vec_env::StepBatch;
    use descrl_simserver::remote::read_step_reply;
    // A real answer of a real server, then spoiled.
    let service = SimService::new(env(TaskKind::SavNav, 2, 3, true), ServeLimits::default());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let real: StepResponse = rt
        .block_on(service.step(tonic::Request::new(StepRequest {
            actions: Some(from_i64(&[2], &[1, 2]).unwrap()),
        })))
        .unwrap()
        .into_inner();
    let spec = env(TaskKind::SavNav, 2, 3, true).spec().clone();
    let read = |reply: &StepResponse| {
        let (mut obs, mut batch) = (ObsBatch::new(spec.clone(), 2), StepBatch::new(2));
        read_step_reply(&mut obs, &mut batch, reply, 0, 2, "sim-1", TaskKind::SavNav)
    };
    read(&real).unwrap();
    let mut nan_reward = real.clone();
    nan_reward.rewards = Some(from_f32(&[2], &[0.0, f32::NAN]).unwrap());
    let e = read(&nan_reward).unwrap_err().to_string();
    assert!(
        e.contains("sim-1") && e.contains("reward of env 1 is NaN"),
        "{e}"
    );
    let mut inf_obs = real.clone();
    let f = inf_obs
        .observations
        .iter_mut()
        .find(|t| t.tensor.as_ref().unwrap().dtype == descrl_proto::v1::Dtype::F32 as i32)
        .unwrap();
    let name = f.name.clone();
    let t = f.tensor.as_mut().unwrap();
    let mut bytes = t.bytes.to_vec();
    let last = bytes.len() - 4;
    bytes[last..].copy_from_slice(&f32::INFINITY.to_le_bytes());
    t.bytes = bytes.into();
    let e = read(&inf_obs).unwrap_err().to_string();
    assert!(
        e.contains(&format!("observation `{name}` of env 1 holds inf")),
        "{e}"
    );
}
