//! `descrl-learner bench` with the real binary: it times the update of the main job's
//! network on real segments with synthetic descriptions on the steps asked for, next
//! to the matmul peak, with its counted FLOPs and their share of that peak, and refuses
//! a label stride of 0 by name.

use std::process::{Command, Output};

use descrl_e2e::{bin, repo_root};

fn bench(extra: &[&str]) -> Output {
    Command::new(bin("descrl-learner"))
        .args([
            "bench",
            "--config",
            "configs/pdescrl-tiny.toml",
            "--updates",
            "1",
            "--set",
            "actor.num_envs=2",
            "--set",
            "actor.segment_steps=16",
            "--set",
            "learner.segments_per_update=1",
            "--set",
            "env.num_scenes=2",
        ])
        .args(extra)
        .current_dir(repo_root())
        .output()
        .expect("start")
}

#[test]
fn the_update_bench_reports_its_batch_labels_and_the_matmul_peak() {
    let o = bench(&["--label-stride", "2", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let v: serde_json::Value =
        serde_json::from_str(text.lines().last().expect("a JSON line")).expect("JSON");
    assert_eq!(v["batch_steps"], 32, "{v}");
    // Every 2nd step of each env (staggered): half of the 32.
    assert_eq!(v["labelled_steps"], 16, "{v}");
    assert_eq!(v["update_s"].as_array().map(Vec::len), Some(1), "{v}");
    assert!(v["update_s_median"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["samples_per_s"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["matmul_1024_gflops"].as_f64().unwrap() > 0.0, "{v}");
    // The counted work: 3 × (4 epochs × (32 steps' policy + 16 labels' ADPredictor))
    // + the starting pass over the 32 steps, from the per-step counts it prints.
    let f = &v["forward_mflop_per_step"];
    let policy = f["encoders"].as_f64().unwrap() + f["memory_and_heads"].as_f64().unwrap();
    let label = f["ad_predictor_per_label"].as_f64().unwrap();
    assert!(policy > 1.0 && label > 0.1, "{v}");
    let want = (3.0 * 4.0 * (32.0 * policy + 16.0 * label) + 32.0 * policy) / 1e3;
    let got = v["update_gflop"].as_f64().unwrap();
    assert!(
        (got - want).abs() < 1e-9 * want.max(1.0),
        "{got} vs {want}: {v}"
    );
    let share = v["share_of_matmul_peak"].as_f64().unwrap();
    assert!(share > 0.0 && share.is_finite(), "{v}");
    let silent = v["silent_share"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&silent), "{v}");

    let bad = bench(&["--label-stride", "0"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--label-stride must be >= 1"), "{err}");
}
