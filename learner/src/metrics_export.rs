//! Prometheus metrics on `--metrics-addr` (docs/ARCHITECTURE.md §6: names start with `descrl_` and
//! carry units).

use std::net::SocketAddr;

use anyhow::Context;
use metrics_exporter_prometheus::PrometheusBuilder;

/// Serves `/metrics` on `addr` from a background thread, and names every metric.
pub fn install(addr: SocketAddr, service: &str) -> anyhow::Result<()> {
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .add_global_label("service", service)
        .install()
        .with_context(|| format!("cannot serve metrics on {addr}"))?;
    describe();
    tracing::info!(%addr, "Prometheus metrics at http://{addr}/metrics");
    Ok(())
}

/// Every metric the learner exports, with its unit and help text: a table, one
/// `describe_*` per metric, so it stays one function.
fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!(
        "descrl_env_steps_total",
        Unit::Count,
        "env steps trained on"
    );
    describe_counter!("descrl_updates_total", Unit::Count, "PPO updates done");
    describe_counter!(
        "descrl_updates_skipped_total",
        Unit::Count,
        "updates refused (reason=untrainable_batch: nothing changed) or ended before a step (reason=non_finite_gradient)"
    );
    describe_counter!(
        "descrl_episodes_total",
        Unit::Count,
        "episodes finished in received segments"
    );
    describe_counter!(
        "descrl_segments_received_total",
        Unit::Count,
        "segments accepted into the ingest queue, by transport (via)"
    );
    describe_counter!(
        "descrl_segments_rejected_total",
        Unit::Count,
        "segments refused at ingest, by reason (shape, dtype, non_finite, unregistered_actor, future_version, stale, ...)"
    );
    describe_counter!(
        "descrl_shm_ingest_restarts_total",
        Unit::Count,
        "times the shared-memory ingest failed after start-up and was set up again"
    );
    describe_counter!(
        "descrl_segments_dropped_total",
        Unit::Count,
        "accepted segments not trained on, by reason (stale_in_queue, shutdown)"
    );
    describe_gauge!(
        "descrl_ingest_queue_depth",
        Unit::Count,
        "segments waiting in the ingest queue"
    );
    describe_gauge!(
        "descrl_policy_version",
        Unit::Count,
        "newest published policy version"
    );
    describe_gauge!("descrl_registered_actors", Unit::Count, "actors registered");
    describe_gauge!(
        "descrl_env_steps_per_second",
        "env steps trained on per second since start"
    );
    describe_histogram!(
        "descrl_policy_lag_versions",
        Unit::Count,
        "versions between a segment's behaviour policy and the update that used it"
    );
    describe_histogram!(
        "descrl_update_seconds",
        Unit::Seconds,
        "wall time of one PPO update"
    );
    describe_histogram!(
        "descrl_checkpoint_seconds",
        Unit::Seconds,
        "wall time of writing one checkpoint"
    );
    describe_gauge!(
        "descrl_loss_policy",
        "clipped surrogate loss of the last update"
    );
    describe_gauge!("descrl_loss_value", "value loss of the last update");
    describe_gauge!("descrl_loss_entropy", "policy entropy of the last update");
    describe_gauge!("descrl_loss_ce", "action-description CE of the last update");
    describe_counter!(
        "descrl_labelled_steps_total",
        Unit::Count,
        "steps trained on with a teacher label (L_CE)"
    );
    describe_counter!(
        "descrl_late_labels_total",
        Unit::Count,
        "late descriptions (labels-only segments), in labelled steps, by outcome: stored, trained, evicted"
    );
    describe_gauge!(
        "descrl_label_coverage",
        "labelled steps / trained steps of the last update (runs with L_CE)"
    );
    describe_gauge!(
        "descrl_episode_return_mean",
        "mean return of the last 20 episodes"
    );
}
