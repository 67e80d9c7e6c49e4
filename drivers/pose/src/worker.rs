//! The pose worker: a dedicated, named thread (`pleura-pose`) that owns the
//! ONNX Runtime sessions, so inference never runs on an async runtime or a
//! control loop. Requests go in over a bounded channel ([`QUEUE`]; a full
//! queue blocks the caller) with their own reply channel; a failed or panicking estimate is reported to its caller and the
//! worker carries on with the next request. A model that failed to load
//! stays failed (its error is returned for every request naming it); the
//! others keep working.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::onnx::{OnnxEstimator, RuntimeOptions};
use crate::spec::ModelSpec;
use crate::{PersonHint, PoseError, PoseEstimator, PoseResult, PoseService};

pub use crate::OwnedImage;

/// Requests the worker holds before callers block (back-pressure: one
/// estimate per camera view in flight, no unbounded queue).
pub const QUEUE: usize = 4;

enum Job {
    Estimate {
        model: String,
        image: OwnedImage,
        hint: PersonHint,
        reply: SyncSender<Result<PoseResult, PoseError>>,
    },
    Status(SyncSender<BTreeMap<String, Result<String, PoseError>>>),
}

/// Handle to the worker thread; dropping it stops the thread.
pub struct PoseWorker {
    tx: Option<SyncSender<Job>>,
    handle: Option<JoinHandle<()>>,
    default_model: String,
}

struct Slot {
    estimator: Result<OnnxEstimator, PoseError>,
}

fn serve(rx: &Receiver<Job>, mut slots: BTreeMap<String, Slot>) {
    while let Ok(job) = rx.recv() {
        match job {
            Job::Estimate {
                model,
                image,
                hint,
                reply,
            } => {
                let _span = tracing::info_span!("pose_estimate", model = %model).entered();
                let result = match slots.get_mut(&model) {
                    None => Err(PoseError::UnknownModel(model.clone())),
                    Some(Slot { estimator: Err(e) }) => Err(e.clone()),
                    Some(Slot { estimator: Ok(est) }) => {
                        catch_unwind(AssertUnwindSafe(|| est.estimate(image.view(), &hint)))
                            .unwrap_or_else(|p| {
                                let why = p
                                    .downcast_ref::<String>()
                                    .cloned()
                                    .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_string()))
                                    .unwrap_or_default();
                                Err(PoseError::Inference {
                                    model: model.clone(),
                                    reason: format!("panicked: {why}"),
                                })
                            })
                    }
                };
                if let Err(e) = &result {
                    tracing::warn!(model = %model, "pose estimate failed: {e}");
                }
                // The caller may have gone; nothing to do then.
                let _ = reply.send(result);
            }
            Job::Status(reply) => {
                let s = slots
                    .iter()
                    .map(|(k, v)| {
                        (
                            k.clone(),
                            v.estimator
                                .as_ref()
                                .map(|_| "ready".to_string())
                                .map_err(Clone::clone),
                        )
                    })
                    .collect();
                let _ = reply.send(s);
            }
        }
    }
}

impl PoseWorker {
    /// Start the worker and load `models` on it. Load failures do not stop
    /// it: see [`PoseWorker::status`].
    pub fn start(
        models: Vec<ModelSpec>,
        default_model: &str,
        model_dir: PathBuf,
        opts: RuntimeOptions,
    ) -> Result<Self, PoseError> {
        if !models.iter().any(|m| m.name == default_model) {
            return Err(PoseError::UnknownModel(default_model.into()));
        }
        let (tx, rx) = sync_channel::<Job>(QUEUE);
        let handle = std::thread::Builder::new()
            .name("pleura-pose".into())
            .spawn(move || {
                let slots = models
                    .into_iter()
                    .map(|spec| {
                        let estimator = OnnxEstimator::load(&spec, &model_dir, &opts);
                        if let Err(e) = &estimator {
                            tracing::error!(model = %spec.name, "pose model not available: {e}");
                        }
                        (spec.name.clone(), Slot { estimator })
                    })
                    .collect();
                serve(&rx, slots);
            })
            .map_err(|e| PoseError::WorkerGone(format!("cannot start the pose thread: {e}")))?;
        Ok(Self {
            tx: Some(tx),
            handle: Some(handle),
            default_model: default_model.into(),
        })
    }

    /// Estimate with `model` (the default when `None`); blocks the caller
    /// (from async code: `spawn_blocking`) until the worker answers, at most
    /// `timeout` in all (a full queue included): then
    /// [`PoseError::Timeout`], and the late answer is dropped.
    pub fn estimate(
        &self,
        model: Option<&str>,
        image: OwnedImage,
        hint: PersonHint,
        timeout: Duration,
    ) -> Result<PoseResult, PoseError> {
        let deadline = Instant::now() + timeout;
        let timed_out = || PoseError::Timeout {
            after_s: timeout.as_secs_f64(),
        };
        let (reply, answer) = sync_channel(1);
        let gone = || PoseError::WorkerGone("the pose thread has exited".into());
        let tx = self.tx.as_ref().ok_or_else(gone)?;
        let mut job = Job::Estimate {
            model: model.unwrap_or(&self.default_model).to_string(),
            image,
            hint,
            reply,
        };
        // A full queue is back-pressure, bounded by the deadline.
        loop {
            match tx.try_send(job) {
                Ok(()) => break,
                Err(TrySendError::Disconnected(_)) => return Err(gone()),
                Err(TrySendError::Full(j)) => {
                    if Instant::now() >= deadline {
                        return Err(timed_out());
                    }
                    job = j;
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
        let left = deadline.saturating_duration_since(Instant::now());
        match answer.recv_timeout(left) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => Err(timed_out()),
            Err(RecvTimeoutError::Disconnected) => Err(gone()),
        }
    }

    /// Each model: `Ok("ready")` or why it cannot be used.
    pub fn status(&self) -> Result<BTreeMap<String, Result<String, PoseError>>, PoseError> {
        let (reply, answer) = sync_channel(1);
        let gone = || PoseError::WorkerGone("the pose thread has exited".into());
        self.tx
            .as_ref()
            .ok_or_else(gone)?
            .send(Job::Status(reply))
            .map_err(|_| gone())?;
        answer.recv().map_err(|_| gone())
    }
}

impl PoseService for PoseWorker {
    fn estimate(
        &self,
        model: Option<&str>,
        image: OwnedImage,
        hint: PersonHint,
        timeout: Duration,
    ) -> Result<PoseResult, PoseError> {
        PoseWorker::estimate(self, model, image, hint, timeout)
    }
}

impl Drop for PoseWorker {
    fn drop(&mut self) {
        drop(self.tx.take());
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
