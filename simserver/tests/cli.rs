//! The `descrl-sim` binary as a user runs it: outputs exist, bad input gets a clear
//! error and a non-zero exit, never a panic.

use std::path::PathBuf;
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_descrl-sim"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("descrl-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run(cmd: &mut Command) -> (Output, String) {
    let out = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out, text)
}

#[test]
fn tour_writes_maps_and_an_episode_log_and_prints_metrics() {
    let dir = tmp("tour");
    let (out, text) = run(bin().args(["tour", "--size", "small", "--out"]).arg(&dir));
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("oracle         SR 1.00  SPL 1.000  SNA 1.000"),
        "{text}"
    );
    for f in ["tour-oracle.png", "tour-noisy-oracle.png", "episodes.jsonl"] {
        let meta = std::fs::metadata(dir.join(f)).unwrap();
        assert!(meta.len() > 100, "{f}");
    }
    let log = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    for key in [
        "scene_seed",
        "start",
        "goal_nodes",
        "path",
        "actions",
        "metrics",
        "descriptions",
    ] {
        assert!(first.get(key).is_some(), "episode log has {key}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bench_prints_one_json_line_with_the_settings() {
    let (out, text) = run(bin().args([
        "bench",
        "--json",
        "--task",
        "objnav",
        "--envs",
        "16",
        "--threads",
        "2",
        "--steps",
        "50",
    ]));
    assert!(out.status.success(), "{text}");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "{text}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(v["task"], "objnav");
    assert_eq!(v["envs"], 16);
    assert_eq!(v["threads"], 2);
    assert!(v["steps_per_sec"].as_f64().unwrap() > 0.0);
}

#[test]
fn episodes_and_speaker_write_their_files() {
    let dir = tmp("sets");
    let set = dir.join("val.json");
    let (out, text) = run(bin()
        .args([
            "episodes",
            "--task",
            "savnav",
            "--split",
            "val",
            "--scenes",
            "3",
            "--episodes",
            "12",
            "--out",
        ])
        .arg(&set));
    assert!(out.status.success(), "{text}");
    let loaded = descrl_sim::episode::EpisodeSet::load(&set).unwrap();
    assert_eq!(loaded.episodes.len(), 12);
    assert_eq!(loaded.sounds, descrl_sim::sound::SoundSplit::Unheard);
    let speaker = dir.join("speaker.jsonl");
    let (out, text) = run(bin()
        .args(["speaker", "--scenes", "3", "--samples", "20", "--out"])
        .arg(&speaker));
    assert!(out.status.success(), "{text}");
    assert_eq!(
        std::fs::read_to_string(&speaker).unwrap().lines().count(),
        20
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_a_clear_error_not_a_panic() {
    let dir = tmp("bad");
    let out_file = dir.join("x").display().to_string();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["tour", "--task", "pointnav", "--out", &out_file],
            "unknown task `pointnav`",
        ),
        (
            vec!["map", "--size", "huge", "--out", &out_file],
            "unknown house size preset `huge`",
        ),
        (
            vec!["episodes", "--split", "dev", "--out", &out_file],
            "allowed are train, val, test",
        ),
        (vec!["bench", "--envs", "0"], "num_envs"),
        (vec!["bench", "--task", "cartpol"], "unknown task `cartpol`"),
    ];
    for (args, expected) in cases {
        let (out, text) = run(bin().args(&args));
        assert!(!out.status.success(), "{args:?}: {text}");
        assert!(text.contains(expected), "{args:?}: {text}");
        assert!(!text.contains("panicked"), "{args:?}: {text}");
    }
    let configs = [
        ("[house]\nmin_rooms = 0\nmax_rooms = 0\n", "house.min_rooms"),
        ("[task]\nsuccess_distance = -1.0\n", "task.success_distance"),
        (
            "[task]\ngoal_categories = [\"lamp\"]\n",
            "unknown category `lamp`",
        ),
        ("[robot]\nspeed = 2\n", "unknown field `robot`"),
    ];
    for (i, (toml, expected)) in configs.iter().enumerate() {
        let path = dir.join(format!("c{i}.toml"));
        std::fs::write(&path, toml).unwrap();
        let (out, text) = run(bin()
            .args(["tour", "--config"])
            .arg(&path)
            .arg("--out")
            .arg(dir.join("t")));
        assert!(!out.status.success(), "{toml}: {text}");
        assert!(text.contains(expected), "{toml}: {text}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Starts `descrl-sim serve` with `args` on a free port; returns the child and the
/// address it printed.
fn serve(args: &[&str]) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = bin()
        .arg("serve")
        .args(args)
        .args(["--addr", "127.0.0.1:0"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split("listening on ")
        .nth(1)
        .and_then(|r| r.split(':').take(2).collect::<Vec<_>>().join(":").into())
        .unwrap_or_default();
    assert!(
        line.contains("task cartpole, 2 envs, 2 actions, auto-reset true")
            || line.contains("task savnav"),
        "{line}"
    );
    (child, addr)
}

#[test]
fn serve_steps_envs_for_a_remote_client_and_refuses_a_bad_config() {
    use descrl_sim::vec_env::BatchEnv;
    use descrl_simserver::remote::{RemoteEnv, RemoteOptions};
    let (mut child, addr) = serve(&["--task", "cartpole", "--num-envs", "2"]);
    let result = std::panic::catch_unwind(|| {
        let opts = RemoteOptions::new(descrl_sim::task::TaskKind::CartPole);
        let mut env = RemoteEnv::connect(std::slice::from_ref(&addr), opts).unwrap();
        assert_eq!((env.num_envs(), env.num_actions()), (2, 2));
        let mut ended = 0;
        for t in 0..300 {
            let out = env.step(&[t % 2, (t / 3) % 2]).unwrap();
            ended += out.reports.iter().flatten().count();
        }
        assert!(ended > 0, "no CartPole episode ended in 300 steps");
    });
    child.kill().ok();
    child.wait().ok();
    result.unwrap();

    // A run config's [env] table is what it serves: one with a field that does not
    // exist is refused with its name.
    let dir = tmp("serve-bad");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[env]\ntask = \"savnav\"\nnum_scense = 4\n").unwrap();
    let (out, text) = run(bin().arg("serve").arg("--config").arg(&cfg));
    assert!(!out.status.success());
    assert!(text.contains("num_scense"), "{text}");
    let (out, text) = run(bin().args(["serve", "--task", "chess"]));
    assert!(!out.status.success());
    assert!(text.contains("chess") && text.contains("savnav"), "{text}");
}
