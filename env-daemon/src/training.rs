//! The daemon's side of synchronous training: open window k when the
//! learner's version k arrives, and close it (one window end on `window`)
//! when every thread's worlds wait at its boundary. What a world gives a
//! window is `crate::window`'s.

use crate::{DaemonError, RunPlan, SharedRun};
use shm_schemas::run;
use shm_schemas::training::{WEIGHTS_LAST, WindowEnd, decode_weights_header};
use shm_schemas::transport;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// Where the training protocol stands.
pub(crate) enum Trainer {
    /// Looking for the learner's weights service.
    Connecting { since: Instant },
    /// Window `next` opens when version `next` arrives.
    AwaitVersion {
        weights: transport::BytesSubscriber,
        _service: transport::BytesService,
        next: u64,
    },
    /// Window `version` is open.
    Open {
        weights: transport::BytesSubscriber,
        _service: transport::BytesService,
        version: u64,
    },
}

impl Trainer {
    pub(crate) fn new() -> Trainer {
        Trainer::Connecting {
            since: Instant::now(),
        }
    }

    pub(crate) fn is_connecting(&self) -> bool {
        matches!(self, Trainer::Connecting { .. })
    }

    /// One look: the learner's service found, a version arrived, or every
    /// thread closed the open window.
    pub(crate) fn advance(
        &mut self,
        plan: &RunPlan,
        node: &iceoryx2::node::Node<transport::Ipc>,
        shared: &SharedRun,
        threads: usize,
        window_pub: &transport::WordsPublisher,
    ) -> Result<(), DaemonError> {
        let state = std::mem::replace(self, Trainer::new());
        *self = match state {
            Trainer::Connecting { since } => connect(plan, node, since)?,
            Trainer::AwaitVersion {
                weights,
                _service,
                next,
            } => match latest_version(&weights)? {
                Some((v, last)) if v == next && last => {
                    shared.finish.store(true, Ordering::SeqCst);
                    Trainer::AwaitVersion {
                        weights,
                        _service,
                        next,
                    }
                }
                Some((v, _)) if v == next => {
                    open(shared, next);
                    Trainer::Open {
                        weights,
                        _service,
                        version: next,
                    }
                }
                Some((v, _)) if v > next => {
                    return Err(DaemonError::Learner(format!(
                        "published version {v} while window {next} was awaited"
                    )));
                }
                _ => Trainer::AwaitVersion {
                    weights,
                    _service,
                    next,
                },
            },
            Trainer::Open {
                weights,
                _service,
                version,
            } if shared.threads_closed.load(Ordering::SeqCst) >= threads => {
                close(shared, version, window_pub)?;
                Trainer::AwaitVersion {
                    weights,
                    _service,
                    next: version + 1,
                }
            }
            open @ Trainer::Open { .. } => open,
        };
        Ok(())
    }
}

/// The learner's weights service, once it is there (within the hello timeout).
fn connect(
    plan: &RunPlan,
    node: &iceoryx2::node::Node<transport::Ipc>,
    since: Instant,
) -> Result<Trainer, DaemonError> {
    match transport::open_bytes(node, &run::weights_service(&plan.run_id)) {
        Ok(service) => {
            let weights = service
                .subscriber_builder()
                .create()
                .map_err(transport::ctx("creating the weights subscriber"))?;
            Ok(Trainer::AwaitVersion {
                weights,
                _service: service,
                next: plan.first_window(),
            })
        }
        Err(_) if since.elapsed() > plan.hello_timeout => Err(DaemonError::NoLearner {
            service: run::weights_service(&plan.run_id),
            waited: plan.hello_timeout,
        }),
        Err(_) => Ok(Trainer::Connecting { since }),
    }
}

/// The newest version waiting on `weights` (its number, and whether it is
/// the last), its header checked.
fn latest_version(
    weights: &transport::BytesSubscriber,
) -> Result<Option<(u64, bool)>, DaemonError> {
    let mut arrived = None;
    while let Some(sample) = weights
        .receive()
        .map_err(transport::ctx("receiving weights"))?
    {
        let h = decode_weights_header(sample.payload()).map_err(|e| {
            DaemonError::Learner(format!("sent a weights sample it cannot read: {e}"))
        })?;
        arrived = Some((h.version, h.flags & WEIGHTS_LAST != 0));
    }
    Ok(arrived)
}

/// Window `version` opens: its counts start from zero.
fn open(shared: &SharedRun, version: u64) {
    shared.window_published.store(0, Ordering::SeqCst);
    shared.threads_closed.store(0, Ordering::SeqCst);
    shared.window_boundary.store(0, Ordering::SeqCst);
    shared.window_episodes.store(0, Ordering::SeqCst);
    shared.window_fallbacks.store(0, Ordering::SeqCst);
    shared.window.store(version, Ordering::SeqCst);
}

/// Every thread's worlds hold: the window's end, with its counts.
fn close(
    shared: &SharedRun,
    version: u64,
    window_pub: &transport::WordsPublisher,
) -> Result<(), DaemonError> {
    let end = WindowEnd {
        version,
        decisions: shared.window_published.load(Ordering::SeqCst),
        boundary: shared.window_boundary.load(Ordering::SeqCst),
        episodes: shared.window_episodes.load(Ordering::SeqCst),
        fallbacks: shared.window_fallbacks.load(Ordering::SeqCst),
    };
    transport::send_words(window_pub, bytemuck::cast_slice(std::slice::from_ref(&end)))?;
    Ok(())
}
