//! iceoryx2 shared-memory transport, for actors on the learner's host.
//!
//! Messages are the same prost messages as over gRPC, encoded straight into a loaned
//! `[u8]` slice of shared memory (one copy, like a memcpy). The learner decodes a
//! segment in place, its tensors pointing into the sample, and holds up to `window`
//! of an actor's samples that way; past that it copies a segment out and returns the
//! sample at once, so it may keep segments as long as it likes. Smaller messages
//! (acks, weights, labels) are copied out. An event service wakes each reader, so
//! nobody polls.
//!
//! Services of a run, under the prefix `P` the learner hands out at `Register`:
//!
//! | service | publishers → subscribers | payload |
//! |---|---|---|
//! | `P/segments` (+ `P/segments.wake`) | every actor → the learner | `Segment`, user header = actor id |
//! | `P/acks/<actor id>` (+ `.wake`) | the learner → that actor | `Ack` |
//! | `P/weights` (+ `P/weights.wake`) | the learner → every actor, history 1 | `WeightChunk` holding the whole blob |
//!
//! and, under the teacher's own prefix, `label-requests` / `label-answers/<actor>`
//! ([`ShmLabelClient`], [`ShmLabelServer`]).
//!
//! The known traps, handled here:
//! - **Stale resources after a crash.** A killed process leaves its node's shared
//!   memory behind. [`open_node`] removes the resources of dead nodes on start-up and
//!   logs how many it cleaned, so a restarted learner or actor can reopen the same
//!   services. Segments the learner holds of a killed actor stay readable: removing
//!   the files does not unmap them.
//! - **`/dev/shm` size** (docker defaults to 64 MiB). [`check_shm_space`] compares the
//!   free space with what the publisher will map, before mapping, and fails with a
//!   message that says how to enlarge it.
//! - **Slice growth.** Publishers start at `initial_slice_bytes` and grow by powers of
//!   two ([`AllocationStrategy::PowerOfTwo`]) when a bigger message comes; each
//!   growth re-checks the free space first.
//! - **Flow control.** A segment that no subscriber could take would be lost, so the
//!   sender keeps at most `window` segments un-acked (the subscriber's buffer holds
//!   exactly that many) and waits for the learner to exist before the first send.

mod labels;
mod segment_ingest;
mod segments;
mod weights;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use bytes::BufMut;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::Service;
use prost::Message;

use crate::interface::TransportError;

pub use labels::{read_request, ShmLabelClient, ShmLabelServer, Unreadable};
pub use segment_ingest::{ingest_sample, ShmIngest};
pub use segments::ShmSegmentSender;
pub use weights::{ShmWeightPublisher, ShmWeightSubscriber};

/// Sizes and names of a run's shared-memory services. Every process of a run must use
/// the same values (iceoryx2 refuses to open a service with other limits).
#[derive(Debug, Clone)]
pub struct ShmConfig {
    /// Service name prefix, unique per run (e.g. `descrl/<run id>`).
    pub prefix: String,
    /// Most actors that publish segments at once.
    pub max_actors: usize,
    /// Un-acked segments per actor (the learner's subscriber buffer per actor), and
    /// how many of an actor's segments the learner holds in shared memory before it
    /// copies them out. An actor's publisher maps `2 * window + 2` slices.
    pub window: usize,
    /// Starting slice size of a publisher; grows by powers of two.
    pub initial_slice_bytes: usize,
    /// How long a sender waits for the learner's first subscriber; and how often,
    /// while no ack comes, it checks that the learner is alive (a dead one's node is
    /// cleaned up and the send fails; a live one is waited for: back-pressure).
    pub timeout: Duration,
    /// Directory whose free space is checked (iceoryx2 maps shared memory there).
    pub shm_dir: String,
    /// When set and true, blocking waits (for the learner, for acks) give up at once
    /// with [`TransportError::Closed`]: a process's SIGTERM flag goes here.
    pub stop: Option<Arc<AtomicBool>>,
}

impl ShmConfig {
    pub fn new(prefix: impl Into<String>) -> Self {
        ShmConfig {
            prefix: prefix.into(),
            max_actors: 16,
            window: 4,
            initial_slice_bytes: 1 << 20,
            timeout: Duration::from_secs(30),
            shm_dir: "/dev/shm".into(),
            stop: None,
        }
    }

    /// Whether [`ShmConfig::stop`] asks blocking waits to give up.
    pub(crate) fn stopping(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Relaxed))
    }

    pub(crate) fn name(&self, suffix: &str) -> Result<ServiceName, TransportError> {
        let full = format!("{}/{suffix}", self.prefix);
        ServiceName::new(&full).map_err(|e| shm_err(format!("service name `{full}`"), e))
    }
}

/// A shared-memory error with what was being done.
pub(crate) fn shm_err(what: impl Into<String>, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Shm {
        what: what.into(),
        reason: format!("{e:?}"),
    }
}

/// Free bytes of the file system holding `dir`.
pub fn free_bytes(dir: &str) -> Result<u64, TransportError> {
    let path = std::ffi::CString::new(dir).map_err(|e| shm_err(format!("path {dir}"), e))?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: `path` is a valid NUL-terminated string and `st` points to writable
    // memory of the right type; statvfs writes it fully on success.
    let rc = unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return Err(shm_err(
            format!("statvfs({dir})"),
            std::io::Error::last_os_error(),
        ));
    }
    // SAFETY: rc == 0, so statvfs initialised the struct.
    let st = unsafe { st.assume_init() };
    // The field types are platform-dependent (u32 on 32-bit targets).
    #[allow(clippy::unnecessary_cast)]
    let free = st.f_bavail as u64 * st.f_frsize as u64;
    Ok(free)
}

/// Fails with a clear message when `dir` has less than `need` bytes free.
pub fn check_shm_space(dir: &str, need: u64) -> Result<(), TransportError> {
    let free = free_bytes(dir)?;
    if free < need {
        return Err(TransportError::ShmSpace {
            path: dir.to_string(),
            free_mib: free >> 20,
            need_mib: need.div_ceil(1 << 20),
        });
    }
    Ok(())
}

/// Sets iceoryx2's own log level to errors only, once, before its first call.
/// iceoryx2 warns on stderr that it runs without a config file, and that is the
/// intended set-up; `IOX2_LOG_LEVEL` still overrides. Every entry point of this
/// module that reaches iceoryx2 calls it first.
fn quiet_iceoryx2() {
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// Creates this process's iceoryx2 node and removes what dead nodes left behind.
pub fn open_node(name: &str) -> Result<Node<ipc::Service>, TransportError> {
    open_node_of(name)
}

/// [`open_node`] for a chosen service variant: `ipc_threadsafe` where samples are
/// dropped on another thread than the one that received them.
pub(crate) fn open_node_of<S: Service>(name: &str) -> Result<Node<S>, TransportError> {
    quiet_iceoryx2();
    let node_name = NodeName::new(name).map_err(|e| shm_err(format!("node name `{name}`"), e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        // The services handle SIGINT/SIGTERM themselves.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| shm_err(format!("create node `{name}`"), e))?;
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(
            cleaned = state.cleanups,
            failed = state.failed_cleanups,
            "removed shared memory left by dead iceoryx2 nodes"
        );
    }
    Ok(node)
}

/// Removes the resources of dead nodes of this machine; returns (cleaned, failed).
pub fn cleanup_dead_nodes() -> Result<(u64, u64), TransportError> {
    let mut cleaned = 0;
    let mut failed = 0;
    quiet_iceoryx2();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                Err(_) => failed += 1,
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| shm_err("list nodes", e))?;
    Ok((cleaned, failed))
}

/// Names of the dead nodes (crashed processes) whose resources are still there.
pub fn dead_nodes() -> Result<Vec<String>, TransportError> {
    use iceoryx2::node::NodeView;
    let mut names = Vec::new();
    quiet_iceoryx2();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::<ipc::Service>::Dead(view) = &state {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_default();
            names.push(name);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| shm_err("list nodes", e))?;
    Ok(names)
}

/// Smallest power of two ≥ `n` (the slice size a growing publisher maps).
pub(crate) fn grown(n: usize) -> usize {
    n.max(1).next_power_of_two()
}

/// Waits up to `timeout` for a wake-up on `listener`. A signal that interrupts the
/// wait (the process stopped and continued, a debugger, `SIGCHLD`) counts as a
/// spurious wake-up: every caller re-checks its condition and waits again, so it
/// must not end the wait loop, and with it the transport, with an error.
pub(crate) fn wait_events<S: Service>(
    listener: &iceoryx2::port::listener::Listener<S>,
    timeout: Duration,
    what: &str,
) -> Result<(), TransportError> {
    match listener.timed_wait(|_| {}, timeout) {
        Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(shm_err(what, e)),
    }
}

/// Opens (or creates) the event service `name`, with room for `max_actors` + 1 ports
/// on either side.
pub(crate) fn event_service<S: Service>(
    node: &Node<S>,
    cfg: &ShmConfig,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, TransportError> {
    node.service_builder(&cfg.name(name)?)
        .event()
        .max_notifiers(cfg.max_actors + 1)
        .max_listeners(cfg.max_actors + 1)
        .max_nodes(cfg.max_actors + 2)
        // Only the default id 0 is used. Each wait resets every id's counter, so the
        // default range (0..=255) would cost 256 atomic swaps per wake-up.
        .event_id_max_value(0)
        .open_or_create()
        .map_err(|e| shm_err(format!("event service `{}/{name}`", cfg.prefix), e))
}

/// Encodes `msg` into a fresh loaned slice and sends it. Returns the bytes sent.
pub(crate) fn publish<S: Service, H: Default + std::fmt::Debug + ZeroCopySend>(
    publisher: &Publisher<S, [u8], H>,
    msg: &impl Message,
    header: H,
    what: &'static str,
) -> Result<usize, TransportError> {
    publish_sized(publisher, msg, msg.encoded_len(), header, what)
}

/// [`publish`] for a caller that already knows `len`, `msg.encoded_len()` (a walk
/// over the whole message).
pub(crate) fn publish_sized<S: Service, H: Default + std::fmt::Debug + ZeroCopySend>(
    publisher: &Publisher<S, [u8], H>,
    msg: &impl Message,
    len: usize,
    header: H,
    what: &'static str,
) -> Result<usize, TransportError> {
    let mut sample = publisher
        .loan_slice_uninit(len)
        .map_err(|e| shm_err(format!("loan {len} bytes for {what}"), e))?;
    *sample.user_header_mut() = header;
    {
        let mut buf = sample.payload_mut();
        msg.encode(&mut buf)
            .map_err(|e| shm_err(format!("encode {what}"), e))?;
        if buf.remaining_mut() != 0 {
            return Err(shm_err(format!("encode {what}"), "short write"));
        }
    }
    // SAFETY: `encode` wrote exactly `len` bytes (checked above: nothing remains),
    // so the whole slice is initialised.
    let sample = unsafe { sample.assume_init() };
    sample
        .send()
        .map_err(|e| shm_err(format!("send {what}"), e))?;
    Ok(len)
}
