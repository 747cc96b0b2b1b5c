//! The `Teacher` over iceoryx2 for actors on the teacher's host: one thread reads
//! `P/label-requests` ([`descrl_transport::shm::ShmLabelServer`]), hands each request
//! to the same batcher as the gRPC stream (so both kinds of client share batches and
//! the cache) and publishes each answer to its actor as it finishes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Duration;

use descrl_proto::v1::LabelResponse;
use descrl_transport::shm::{ShmConfig, ShmLabelServer};

use super::batcher::Batcher;
use super::grpc::{answer, refuse};

/// Longest a wait for requests lasts before finished answers are sent.
const POLL: Duration = Duration::from_millis(1);

/// Serves label requests under `cfg.prefix` until `stop` is set. The services are
/// opened before this returns, so an error (e.g. no `/dev/shm`) is the caller's.
pub fn spawn(
    cfg: ShmConfig,
    batcher: Batcher,
    runtime: tokio::runtime::Handle,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<JoinHandle<()>> {
    let (ready_tx, ready_rx) = mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("teacher-shm".into())
        .spawn(move || {
            let mut server = match ShmLabelServer::new(cfg) {
                Ok(s) => {
                    let _ = ready_tx.send(Ok(()));
                    s
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let (done_tx, done_rx) = mpsc::channel::<(u64, LabelResponse)>();
            while !stop.load(Ordering::Relaxed) {
                match server.recv(POLL) {
                    Ok(requests) => {
                        for r in requests {
                            match r {
                                Ok((actor, req)) => {
                                    let (b, tx) = (batcher.clone(), done_tx.clone());
                                    runtime.spawn(async move {
                                        let resp = answer(&b, req).await;
                                        let _ = tx.send((actor, resp));
                                    });
                                }
                                Err(u) => {
                                    refuse("invalid_request");
                                    tracing::warn!(actor = u.actor_id, reason = %u.reason, "unreadable label request over shared memory");
                                }
                            }
                        }
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "label requests over shared memory");
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
                for (actor, resp) in done_rx.try_iter() {
                    if let Err(e) = server.answer(actor, &resp) {
                        tracing::warn!(actor, error = %e, "label answer over shared memory not sent");
                    }
                }
            }
        })?;
    ready_rx
        .recv()
        .map_err(|_| anyhow::anyhow!("the shared-memory label thread ended at start"))??;
    Ok(handle)
}
