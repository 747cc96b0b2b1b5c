//! Step 1 (PT) end to end with the real binaries: `descrl-teacher build-dataset`
//! makes train and held-out sets with the shipped ADGenerator (a corrupt shard is
//! found and rebuilt byte for byte; other settings on the same directory are refused
//! and change nothing), `descrl-learner pretrain` raises the ADPredictor's held-out
//! token accuracy, and a learner started with `run.init_from` loads the weights.

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use descrl_e2e::{bin, repo_root, wait_until, Learner};

fn config() -> String {
    repo_root()
        .join("configs/pdescrl-tiny.toml")
        .display()
        .to_string()
}

fn run<S: AsRef<std::ffi::OsStr>>(program: &str, args: &[S]) -> Output {
    Command::new(bin(program))
        .args(args)
        .current_dir(repo_root())
        .output()
        .expect("start")
}

fn build(out: &Path, extra: &[&str]) -> Output {
    let mut args: Vec<String> = vec![
        "build-dataset".into(),
        "--config".into(),
        config(),
        "--out".into(),
        out.display().to_string(),
        "--num-envs".into(),
        "4".into(),
        "--threads".into(),
        "1".into(),
        "--json".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    run("descrl-teacher", &args)
}

fn json(o: &Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "failed: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(text.lines().last().expect("a JSON line")).expect("JSON")
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn build_dataset_then_pretrain_then_init_from() {
    let dir = tempfile::tempdir().unwrap();
    let train = dir.path().join("train");
    let val = dir.path().join("val");
    let r = json(&build(
        &train,
        &["--samples", "150", "--shard-samples", "50"],
    ));
    assert_eq!(r["samples"], 150);
    assert_eq!(r["shards"], 3);
    assert_eq!(r["built"], 3);
    let m = manifest(&train);
    assert_eq!(m["spec"]["variant"], "past");
    assert_eq!(m["spec"]["max_len"], 24);
    let fields: Vec<&str> = m["spec"]["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    assert!(fields.contains(&"spectrogram"), "{fields:?}");
    assert!(
        !fields.contains(&"semantic"),
        "semantic is training-only: {fields:?}"
    );
    let crc = |m: &serde_json::Value, i: usize| m["shards"][i]["crc32"].as_u64().unwrap();
    let before: Vec<u64> = (0..3).map(|i| crc(&m, i)).collect();

    // A flipped byte in shard 1: found by its CRC, rebuilt to the same bytes.
    let shard1 = train.join("shard-00001.safetensors");
    let mut bytes = std::fs::read(&shard1).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(&shard1, &bytes).unwrap();
    let o = build(&train, &["--samples", "150", "--shard-samples", "50"]);
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    let r = json(&o);
    assert_eq!(
        (r["kept"].as_u64(), r["built"].as_u64()),
        (Some(2), Some(1))
    );
    assert_eq!(r["rebuilt_corrupt"], 1);
    assert!(
        stderr.contains("shard-00001") && stderr.contains("CRC-32"),
        "{stderr}"
    );
    let after: Vec<u64> = (0..3).map(|i| crc(&manifest(&train), i)).collect();
    assert_eq!(after, before, "a rebuilt shard is the same shard");

    // Other settings on the same directory: refused, the set untouched.
    let o = build(
        &train,
        &["--samples", "150", "--shard-samples", "50", "--stride", "3"],
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("other settings") && e.contains("stride"), "{e}");
    let still: Vec<u64> = (0..3).map(|i| crc(&manifest(&train), i)).collect();
    assert_eq!(still, before);

    // Held out: other scenes.
    let r = json(&build(
        &val,
        &["--split", "val", "--samples", "40", "--shard-samples", "40"],
    ));
    assert_eq!(r["samples"], 40);

    // Step 1: held-out token accuracy rises, CE falls.
    let pt = dir.path().join("pt");
    let cfg = config();
    let args = [
        "pretrain",
        "--config",
        cfg.as_str(),
        "--train",
        train.to_str().unwrap(),
        "--val",
        val.to_str().unwrap(),
        "--out",
        pt.to_str().unwrap(),
        "--steps",
        "80",
        "--batch-size",
        "32",
        "--eval-every",
        "40",
        "--lr",
        "2e-3",
        "--threads",
        "1",
        "--json",
    ];
    let report = json(&run("descrl-learner", &args));
    let points = report["points"].as_array().unwrap();
    assert_eq!(points.len(), 3, "{points:?}");
    let first = &points[0];
    let last = &points[2];
    let acc = |p: &serde_json::Value| p["val_token_accuracy"].as_f64().unwrap();
    let ce = |p: &serde_json::Value| p["val_ce"].as_f64().unwrap();
    assert!(
        acc(last) > acc(first) + 0.1 && ce(last) < ce(first) - 0.5,
        "held-out: {first} -> {last}"
    );
    assert!(pt.join("model.safetensors").exists());

    // Step 2 starts from it...
    let run_dir = dir.path().join("run");
    let init = format!("run.init_from=\"{}\"", pt.display());
    let mut learner = Learner::start(
        Path::new(&cfg),
        &run_dir,
        &["--no-shm", "--set", &init],
        None,
    );
    assert!(
        wait_until(Duration::from_secs(30), || learner
            .service
            .log_text()
            .contains("initial weights from")),
        "{}",
        learner.service.log_text()
    );
    learner.service.signal("TERM");
    let _ = learner.service.wait_timeout(Duration::from_secs(30));

    // ...and refuses a damaged one by name, before serving anything.
    let model = pt.join("model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let at = bytes.len() - 5;
    bytes[at] ^= 0x01;
    std::fs::write(&model, &bytes).unwrap();
    let o = run(
        "descrl-learner",
        &[
            "train",
            "--config",
            cfg.as_str(),
            "--run-dir",
            dir.path().join("run2").to_str().unwrap(),
            "--no-shm",
            "--grpc-addr",
            "127.0.0.1:0",
            "--set",
            &init,
        ],
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("run.init_from") && e.contains("corrupt"), "{e}");
}
