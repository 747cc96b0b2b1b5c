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
