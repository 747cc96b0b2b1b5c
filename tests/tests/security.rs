//! TLS and the run's token with real processes: a learner serving TLS with a token
//! trains two actors that have both, and refuses (and counts) an actor with another
//! token, which stops at once with a message that says why.

use std::time::Duration;

use descrl_e2e::{bin, metric_value, repo_root, summary, wait_until, Learner, Service};

fn actor(
    port: u16,
    name: &str,
    certs: &descrl_security::SelfSigned,
    token: &std::path::Path,
    dir: &std::path::Path,
) -> Service {
    let args: Vec<String> = [
        "--learner",
        &format!("https://127.0.0.1:{port}"),
        "--transport",
        "grpc",
        "--name",
        name,
        "--index",
        if name == "actor1" { "1" } else { "0" },
        "--tls-ca",
        &certs.ca.display().to_string(),
        "--token-file",
        &token.display().to_string(),
        "--give-up-after-s",
        "20",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    Service::start(
        name,
        &bin("descrl-actor"),
        &args,
        dir.join(format!("{name}.log")),
    )
}

#[test]
fn a_learner_on_tls_with_a_token_trains_its_actors_and_refuses_a_stranger() {
    let dir = tempfile::tempdir().unwrap();
    let certs = descrl_security::self_signed(&dir.path().join("certs"), &[], 1).unwrap();
    let run_dir = dir.path().join("run");
    let steps = 4096;
    let mut learner = Learner::start(
        &repo_root().join("configs/cartpole.toml"),
        &run_dir,
        &[
            "--total-env-steps",
            &steps.to_string(),
            "--set",
            "learner.checkpoint_every=0",
            "--no-shm",
            "--tls-cert",
            &certs.server_cert.display().to_string(),
            "--tls-key",
            &certs.server_key.display().to_string(),
            "--token-file",
            &certs.token.display().to_string(),
        ],
        None,
    );
    // Another run's token: refused at Register, and the actor stops (retrying with
    // the same token cannot help).
    let wrong = dir.path().join("wrong-token");
    std::fs::write(&wrong, "another-runs-token-0123456789\n").unwrap();
    let mut stranger = actor(learner.port, "stranger", &certs, &wrong, dir.path());
    let code = stranger.wait_timeout(Duration::from_secs(60));
    let log = stranger.log_text();
    assert_eq!(code, Some(1), "{log}");
    assert!(
        log.contains("refused this actor") && log.contains("wrong bearer token"),
        "{log}"
    );
    assert!(
        wait_until(Duration::from_secs(10), || metric_value(
            &learner.metrics(),
            "descrl_auth_refused_total",
            "reason=\"wrong_token\""
        )
        .is_some_and(|v| v >= 1.0)),
        "{}",
        learner.metrics()
    );

    let _a0 = actor(learner.port, "actor0", &certs, &certs.token, dir.path());
    let _a1 = actor(learner.port, "actor1", &certs, &certs.token, dir.path());
    let code = learner.service.wait_timeout(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{}", learner.service.log_text());
    let s = summary(&run_dir);
    assert!(s["env_steps"].as_u64().unwrap() >= steps, "{s}");
    assert!(
        s["extra"]["segments_accepted"].as_u64().unwrap() >= 8,
        "{s}"
    );
}

/// The teacher and `descrl-sim serve` behind TLS and the token: a call with the token
/// reaches the service, one without is UNAUTHENTICATED; plaintext on a non-loopback
/// address is refused at start, naming the flags.
#[test]
fn the_teacher_and_the_simulator_want_the_token_and_refuse_plaintext_off_loopback() {
    use descrl_e2e::free_port;
    use descrl_proto::v1::simulator_client::SimulatorClient;
    use descrl_proto::v1::teacher_client::TeacherClient;
    use descrl_proto::v1::{DescribeRequest, SpecRequest};
    use descrl_security::{Security, SecurityArgs};

    let dir = tempfile::tempdir().unwrap();
    let certs = descrl_security::self_signed(&dir.path().join("certs"), &[], 1).unwrap();
    let secure: Vec<String> = [
        "--tls-cert",
        &certs.server_cert.display().to_string(),
        "--tls-key",
        &certs.server_key.display().to_string(),
        "--token-file",
        &certs.token.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (tp, sp) = (free_port(), free_port());
    let mut targs: Vec<String> = vec![
        "serve".into(),
        "--addr".into(),
        format!("127.0.0.1:{tp}"),
        "--checkpoint".into(),
        repo_root().join("models/adgen-tiny").display().to_string(),
    ];
    targs.extend(secure.iter().cloned());
    let teacher = Service::start(
        "teacher",
        &bin("descrl-teacher"),
        &targs,
        dir.path().join("teacher.log"),
    );
    let mut sargs: Vec<String> = vec![
        "serve".into(),
        "--task".into(),
        "cartpole".into(),
        "--num-envs".into(),
        "2".into(),
        "--addr".into(),
        format!("127.0.0.1:{sp}"),
    ];
    sargs.extend(secure.iter().cloned());
    let sim = Service::start(
        "sim",
        &bin("descrl-sim"),
        &sargs,
        dir.path().join("sim.log"),
    );
    for (port, s) in [(tp, &teacher), (sp, &sim)] {
        assert!(
            descrl_e2e::wait_port(port, Duration::from_secs(60)),
            "{}",
            s.log_text()
        );
    }
    let with_token = Security::from_args(&SecurityArgs {
        token_file: Some(certs.token.clone()),
        tls_ca: Some(certs.ca.clone()),
        ..Default::default()
    })
    .unwrap();
    let without = Security::from_args(&SecurityArgs {
        tls_ca: Some(certs.ca.clone()),
        ..Default::default()
    })
    .unwrap();
    async fn channel(sec: &Security, port: u16) -> tonic::transport::Channel {
        let endpoint = sec.endpoint(&format!("https://127.0.0.1:{port}")).unwrap();
        endpoint.connect().await.unwrap()
    }
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        for (sec, authed) in [(&with_token, true), (&without, false)] {
            let got = SimulatorClient::with_interceptor(channel(sec, sp).await, sec.client_auth())
                .get_spec(SpecRequest::default())
                .await;
            match (authed, got) {
                (true, Ok(spec)) => assert_eq!(spec.into_inner().num_envs, 2),
                (false, Err(s)) => assert_eq!(s.code(), tonic::Code::Unauthenticated, "{s}"),
                (a, r) => panic!("simulator, token {a}: {r:?}"),
            }
            let got = TeacherClient::with_interceptor(channel(sec, tp).await, sec.client_auth())
                .describe(DescribeRequest::default())
                .await;
            // An empty request is refused by the service itself once let in.
            let code = got.map(|_| tonic::Code::Ok).unwrap_or_else(|s| s.code());
            if authed {
                assert_ne!(code, tonic::Code::Unauthenticated);
            } else {
                assert_eq!(code, tonic::Code::Unauthenticated);
            }
        }
    });
    // Plaintext on every address: refused at start, both services.
    for (name, program, args) in [
        (
            "teacher-open",
            "descrl-teacher",
            vec![
                "serve".to_string(),
                "--addr".into(),
                format!("0.0.0.0:{}", free_port()),
                "--checkpoint".into(),
                repo_root().join("models/adgen-tiny").display().to_string(),
            ],
        ),
        (
            "sim-open",
            "descrl-sim",
            vec![
                "serve".to_string(),
                "--task".into(),
                "cartpole".into(),
                "--addr".into(),
                format!("0.0.0.0:{}", free_port()),
            ],
        ),
    ] {
        let mut s = Service::start(
            name,
            &bin(program),
            &args,
            dir.path().join(format!("{name}.log")),
        );
        let code = s.wait_timeout(Duration::from_secs(60));
        let log = s.log_text();
        assert_ne!(code, Some(0), "{name}: {log}");
        assert!(
            log.contains("refusing to serve plaintext") && log.contains("--allow-plaintext"),
            "{name}: {log}"
        );
    }
}
