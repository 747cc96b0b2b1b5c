//! The chaos soak end to end, short: `descrl-soak` runs a CartPole learner and two
//! actors (one over shared memory, one over gRPC) for 80 seconds with two faults of
//! each teacherless kind (an actor SIGKILLed, the learner SIGSTOPped, the learner
//! SIGKILLed and resumed), then balances the services' journals. `scripts/soak` is the
//! 30-minute one.

use std::process::Command;

use descrl_e2e::{bin, repo_root};

#[test]
fn a_short_soak_under_kills_and_stops_balances_its_ledger() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("soak");
    let status = Command::new(bin("descrl-soak"))
        .current_dir(repo_root())
        .args(["--config", "configs/cartpole.toml", "--no-teacher"])
        .args(["--minutes", "1.34", "--faults-per-kind", "2", "--seed", "3"])
        .args(["--shm-actors", "1", "--grpc-actors", "1"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let md = std::fs::read_to_string(out.join("soak.md")).unwrap_or_default();
    assert!(
        status.status.success(),
        "{}\n{md}\n{}",
        status.status,
        String::from_utf8_lossy(&status.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("soak.json")).unwrap()).unwrap();
    assert_eq!(s["balances"], true, "{md}");
    assert_eq!(s["unaccounted"], 0, "{md}");
    for kind in ["kill_actor", "stop_learner", "kill_learner"] {
        assert_eq!(s["faults"][kind], 2, "{kind}: {md}");
    }
    assert_eq!(s["faults"]["kill_teacher"], 0);
    assert_eq!(s["learner_lives"], 3, "two kills, three lives: {md}");
    assert_eq!(s["updates_continuous"], true, "{md}");
    let made = s["segments_made"].as_u64().unwrap();
    let trained = s["segments"]["trained"].as_u64().unwrap_or(0);
    assert!(made > 20 && trained > 10, "{md}");
    assert!(s["weight_versions"].as_u64().unwrap() > 5, "{md}");
    assert_eq!(s["weight_versions_non_finite"], 0);
    // Every actor life but the first was started after a kill.
    let lives: u64 = s["rss"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["service"].as_str().unwrap().starts_with("actor"))
        .map(|p| p["lives"].as_array().unwrap().len() as u64)
        .sum();
    assert_eq!(lives, 2 + 2, "{md}");
}
