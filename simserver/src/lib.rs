//! The embedded simulator over the wire: `descrl.v1.Simulator` served ([`server`],
//! what `descrl-sim serve` runs) and consumed ([`remote`], what an actor with
//! `env.backend = "remote"` steps), plus the `descrl-sim` command line.
//!
//! The service is a batch of N envs stepped in lock-step (`proto/descrl/v1/simulator.proto`):
//! `GetSpec` says what they observe and which actions they take, `Reset` starts new
//! episodes (optionally from a seed), `Step` takes one action per env and answers the
//! observations, rewards, ends and the metrics of every episode that ended. Any
//! process that speaks it can stand in for the embedded simulator (a Python
//! gymnasium env, a Habitat bridge); the actor does not know the difference.

use std::collections::HashMap;

use descrl_sim::metrics::EpisodeMetrics;

pub mod remote;
pub mod server;

/// `http://` in front of a bare `host:port`; a URL with a scheme stays as it is.
pub fn endpoint_url(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// `EnvInfo.metrics` keys and the episode metrics they carry, both ways.
pub fn metrics_to_map(m: &EpisodeMetrics) -> HashMap<String, f64> {
    [
        ("success", m.success as f64),
        ("spl", m.spl as f64),
        ("sna", m.sna as f64),
        ("dtg", m.dtg as f64),
        ("sws", m.sws as f64),
        ("ne", m.ne as f64),
        ("return", m.episode_return as f64),
        ("length", m.steps as f64),
        ("path_length", m.path_length as f64),
        ("geodesic", m.geodesic as f64),
        ("optimal_actions", m.optimal_actions as f64),
        ("collisions", m.collisions as f64),
        ("oracle_success", m.oracle_success as f64),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The inverse of [`metrics_to_map`]; a key a server did not send reads as 0 (a
/// gymnasium server sends `return` and `length` only).
pub fn metrics_from_map(map: &HashMap<String, f64>) -> EpisodeMetrics {
    let get = |k: &str| map.get(k).copied().unwrap_or(0.0);
    EpisodeMetrics {
        success: get("success") as f32,
        spl: get("spl") as f32,
        sna: get("sna") as f32,
        dtg: get("dtg") as f32,
        sws: get("sws") as f32,
        ne: get("ne") as f32,
        oracle_success: get("oracle_success") as f32,
        episode_return: get("return") as f32,
        steps: get("length") as u32,
        path_length: get("path_length") as f32,
        geodesic: get("geodesic") as f32,
        optimal_actions: get("optimal_actions") as u32,
        collisions: get("collisions") as u32,
    }
}
