//! The session task's shell: the hub's logic ([`pleura::coord::hub`]) on
//! the daemon's real parts. Requests from the command server, results of
//! the cell's blocking jobs, the journal's commits and the motion thread's
//! messages arrive on bounded channels; the STOP signal wakes it first.
//! The [`DaemonPorts`] are what the logic drives: the journal's writer
//! thread, the event bus, the blocking pool, the motion thread.

use std::sync::Arc;
use std::time::Duration;

use pleura::coord::hub::{
    Captured, Hub, HubConfig, Job, JobResult, JournalState, Localized, Ports, Then,
};
use pleura::coord::motion::{MotionCmd, MotionMsg};
use pleura::protocol::Command;
use pleura::session::Session;
use serde_json::{json, Value};
use tokio::sync::{broadcast, mpsc, oneshot};

use super::cell::{now_s, Cell, Done, Taken};
use super::journal::{Committed, Journal};
use super::motion::{MotionHandle, Signal};

/// A request's reply slot.
pub type Reply = oneshot::Sender<Value>;

pub use pleura::coord::hub::error;

/// What the session task receives besides the motion thread's messages
/// and the journal's commits.
pub enum Msg {
    Request {
        command: Command,
        reply: Reply,
        /// The stop epoch the fast path bumped for this STOP or halt.
        stop_epoch: Option<u64>,
    },
    JobDone {
        id: u64,
        output: Output,
    },
}

/// A blocking job's result, with what only the shell keeps (frames,
/// scenes).
pub enum Output {
    Captured(Result<Box<Taken>, String>),
    Localized(Result<Box<Done>, String>),
    PatientChecked(Result<f64, String>),
    CheckImages(Result<Vec<String>, String>),
}

/// What the hub's logic drives, for real.
pub struct DaemonPorts {
    cell: Arc<Cell>,
    motion: MotionHandle,
    signal: Arc<Signal>,
    events: broadcast::Sender<String>,
    tx: mpsc::Sender<Msg>,
    journal: Journal,
    registry: super::components::Registry,
    pages_open: Arc<std::sync::atomic::AtomicUsize>,
    /// The last capture taken for a localization (its job id).
    taken: Option<(u64, Box<Taken>)>,
    /// The localization the session holds: its scene (the patient check),
    /// its colours (the check pictures).
    done: Option<Arc<Done>>,
}

/// The session task.
pub struct Shell {
    hub: Hub<DaemonPorts>,
    ports: DaemonPorts,
    /// The highest halt epoch seen on the signal.
    halt_seen: u64,
    /// When retention last ran and the free space was last read (s);
    /// retention ran in the journal's open.
    pruned_s: f64,
    checked_disk_s: f64,
}

impl DaemonPorts {
    /// Run `job` on the blocking pool under a timeout; its result, wrapped,
    /// comes back to the session task.
    fn spawn<T: Send + 'static>(
        &self,
        id: u64,
        timeout_s: f64,
        what: &'static str,
        job: impl FnOnce() -> T + Send + 'static,
        wrap: impl FnOnce(Result<T, String>) -> Output + Send + 'static,
    ) {
        let tx = self.tx.clone();
        tokio::spawn(async move {
            let h = tokio::task::spawn_blocking(job);
            let r = match tokio::time::timeout(Duration::from_secs_f64(timeout_s), h).await {
                Ok(Ok(v)) => Ok(v),
                Ok(Err(e)) => Err(format!("{what} failed: {e}")),
                Err(_) => Err(format!("{what} took longer than {timeout_s} s")),
            };
            let _ = tx
                .send(Msg::JobDone {
                    id,
                    output: wrap(r),
                })
                .await;
        });
    }

    /// A job that cannot run: its failure, delivered like a result.
    fn fail(&self, id: u64, output: Output) {
        let tx = self.tx.clone();
        tokio::spawn(async move {
            let _ = tx.send(Msg::JobDone { id, output }).await;
        });
    }

    fn done_for(&self, id: &str) -> Option<Arc<Done>> {
        self.done.clone().filter(|d| d.record.id == id)
    }
}

impl Ports for DaemonPorts {
    type Reply = Reply;

    fn journal(&mut self, kind: &str, body: Value, then: Then<Reply>) {
        self.journal.record_then(now_s(), kind, &body, then);
    }

    fn journal_state(&self) -> JournalState {
        if let Some(e) = self.journal.failed() {
            JournalState::Failed(e)
        } else if let Some(e) = self.journal.disk_critical() {
            JournalState::DiskLow(e)
        } else if self.journal.has_room() {
            JournalState::Ok
        } else {
            JournalState::Backlogged
        }
    }

    fn reply_now(&mut self, to: Reply, v: Value) {
        let _ = to.send(v);
    }

    fn broadcast(&mut self, event: &Value) {
        // No subscriber is fine; a lagging one is told by its own reader.
        let _ = self.events.send(event.to_string());
    }

    fn job(&mut self, id: u64, job: Job) {
        let cfg = &self.cell.cfg.daemon;
        match job {
            Job::Capture { posture } | Job::CaptureForLocalization { posture } => {
                let cell = self.cell.clone();
                self.spawn(
                    id,
                    cfg.capture_timeout_s,
                    "the capture",
                    move || cell.capture(posture).map(Box::new),
                    |r| Output::Captured(r.and_then(|x| x)),
                );
            }
            Job::Localize {
                capture,
                id: lid,
                posture,
            } => match self.taken.take_if(|(j, _)| *j == capture) {
                Some((_, taken)) => {
                    let cell = self.cell.clone();
                    self.spawn(
                        id,
                        cfg.localize_timeout_s,
                        "the localization",
                        move || cell.localize(lid, posture, &taken).map(Box::new),
                        |r| Output::Localized(r.and_then(|x| x)),
                    );
                }
                None => self.fail(
                    id,
                    Output::Localized(Err("the capture to localize on is gone".into())),
                ),
            },
            Job::CheckPatient {
                localization_id,
                posture,
                fix,
            } => match self.done_for(&localization_id) {
                Some(done) => {
                    let cell = self.cell.clone();
                    self.spawn(
                        id,
                        cfg.capture_timeout_s,
                        "the patient check",
                        move || cell.check_patient(posture, &done.scene, &fix),
                        |r| Output::PatientChecked(r.and_then(|x| x)),
                    );
                }
                None => self.fail(
                    id,
                    Output::PatientChecked(Err("no localization scene to compare with".into())),
                ),
            },
            Job::CheckImages { localization_id } => {
                let done = self.done_for(&localization_id);
                match done.as_ref().and_then(|d| d.capture_dir.clone()) {
                    Some(dir) => {
                        let done = done.expect("checked");
                        self.spawn(
                            id,
                            cfg.localize_timeout_s,
                            "the check pictures",
                            move || {
                                let colors: Vec<_> = done
                                    .colors
                                    .iter()
                                    .map(|c| (c.name.clone(), c.image.clone()))
                                    .collect();
                                super::cell::write_check_images(
                                    &done.scene,
                                    &colors,
                                    std::path::Path::new(&dir),
                                )
                            },
                            |r| Output::CheckImages(r.and_then(|x| x)),
                        );
                    }
                    None => self.fail(
                        id,
                        Output::CheckImages(Err(
                            "the localization's frames were not written".into()
                        )),
                    ),
                }
            }
        }
    }

    fn motion(&mut self, cmd: MotionCmd) -> Result<(), String> {
        self.motion.send(cmd)
    }

    fn stop(&mut self) -> u64 {
        self.signal.stop()
    }

    fn halt(&mut self) -> u64 {
        self.signal.halt()
    }

    fn decorate_status(&self, v: &mut Value) {
        let cycles = v["motion_cycles"].as_u64().unwrap_or(0);
        v["motion_cycles"] = json!(cycles.max(self.motion.cycles()));
        v["components"] = json!(self.registry.snapshots());
        v["journal"] = self.journal.disk_status();
        v["pages"] = json!(self.pages_open.load(std::sync::atomic::Ordering::SeqCst));
    }
}

/// What the protocol says of a finished localization.
fn localized(done: &Done) -> Localized {
    let loc = &done.localized.localization;
    let views: Vec<Value> = done
        .colors
        .iter()
        .map(|c| json!({"name": c.name, "color": c.file, "width": c.image.width, "height": c.image.height}))
        .collect();
    Localized {
        record: done.record.clone(),
        reply: json!({
            "ok": true,
            "localization_id": done.record.id,
            "captured_at_s": done.record.captured_at_s,
            "capture": done.capture_dir,
            "camera_skew_ms": done.camera_skew_ms,
            "targets": loc.targets,
            "warnings": loc.warnings,
            "timing_ms": loc.timing_ms,
        }),
        journal: json!({
            "localization_id": done.record.id,
            "captured_at_s": done.record.captured_at_s,
            "capture": done.capture_dir,
            "camera_skew_ms": done.camera_skew_ms,
            "keypoints": loc.keypoints,
            "targets": loc.targets,
            "warnings": loc.warnings,
        }),
        event: json!({
            "event": "localized",
            "localization_id": done.record.id,
            "posture": done.record.posture,
            "captured_at_s": done.record.captured_at_s,
            "capture": done.capture_dir,
            "views": views,
            "keypoints": loc.keypoints,
            "targets": loc.targets,
            "warnings": loc.warnings,
        }),
        has_capture_dir: done.capture_dir.is_some(),
    }
}

/// Everything the session task is built from.
pub struct Parts {
    pub session: Session,
    pub cell: Arc<Cell>,
    pub motion: MotionHandle,
    pub events: broadcast::Sender<String>,
    pub tx: mpsc::Sender<Msg>,
    pub journal: Journal,
    pub registry: super::components::Registry,
    pub pages_open: Arc<std::sync::atomic::AtomicUsize>,
}

impl Shell {
    pub fn new(p: Parts) -> Self {
        let cfg = HubConfig {
            max_displacement_m: p.cell.cfg.daemon.max_displacement_m,
            park_pose: p.cell.cfg.motion.park.pose,
        };
        let signal = p.motion.signal();
        Self {
            hub: Hub::new(p.session, cfg),
            ports: DaemonPorts {
                cell: p.cell,
                motion: p.motion,
                signal,
                events: p.events,
                tx: p.tx,
                journal: p.journal,
                registry: p.registry,
                pages_open: p.pages_open,
                taken: None,
                done: None,
            },
            halt_seen: 0,
            pruned_s: now_s(),
            checked_disk_s: f64::NEG_INFINITY,
        }
    }

    pub fn exiting(&self) -> bool {
        self.hub.exiting
    }

    /// Leave at once (a second shutdown, or one refused).
    pub fn exit_now(&mut self) {
        self.ports.signal.stop();
        self.hub.exiting = true;
    }

    pub fn motion(&self) -> &MotionHandle {
        &self.ports.motion
    }

    pub fn journal(&self) -> &Journal {
        &self.ports.journal
    }

    pub fn into_parts(self) -> (MotionHandle, Journal) {
        (self.ports.motion, self.ports.journal)
    }

    /// One request or job result.
    pub fn message(&mut self, m: Msg) {
        let now = now_s();
        match m {
            Msg::Request {
                command,
                reply,
                stop_epoch,
            } => self
                .hub
                .request(&mut self.ports, &command, reply, stop_epoch, now),
            Msg::JobDone { id, output } => {
                let (result, keep) = match output {
                    Output::Captured(r) => match r {
                        Ok(taken) => {
                            let c = Captured {
                                at_s: taken.at_s,
                                views: taken
                                    .capture
                                    .views
                                    .iter()
                                    .map(|v| v.meta.name.clone())
                                    .collect(),
                            };
                            self.ports.taken = Some((id, taken));
                            (JobResult::Captured(Ok(c)), None)
                        }
                        Err(e) => (JobResult::Captured(Err(e)), None),
                    },
                    Output::Localized(Ok(done)) => {
                        let l = localized(&done);
                        (JobResult::Localized(Ok(Box::new(l))), Some(Arc::new(*done)))
                    }
                    Output::Localized(Err(e)) => (JobResult::Localized(Err(e)), None),
                    Output::PatientChecked(r) => (JobResult::PatientChecked(r), None),
                    Output::CheckImages(r) => (JobResult::CheckImages(r), None),
                };
                if let Some(done) = &keep {
                    // Kept before the hub sees it: its check pictures' job
                    // is asked for at once.
                    self.ports.done = Some(done.clone());
                }
                self.hub.job_done(&mut self.ports, id, result, now);
                if let Some(done) = keep {
                    let held = self.hub.session().localization().map(|l| l.id.as_str());
                    if held != Some(done.record.id.as_str()) {
                        // Cut short (a STOP): the session does not hold it.
                        self.ports.done = None;
                    }
                }
            }
        }
    }

    pub fn motion_msg(&mut self, m: MotionMsg) {
        self.hub.motion_msg(&mut self.ports, m, now_s());
    }

    pub fn committed(&mut self, (c, r): Committed) {
        self.hub.committed(&mut self.ports, c, r, now_s());
    }

    /// The STOP signal moved: the hub hears of the STOP (its request, if
    /// it could be queued at all, comes after).
    pub fn stop_signal(&mut self) {
        let (e, h) = self.ports.signal.read();
        let halt = h > self.halt_seen;
        self.halt_seen = self.halt_seen.max(h);
        self.hub.stop_signal(&mut self.ports, e, halt, now_s());
    }

    /// The 1 Hz check: STOPs the motion thread has not confirmed, a
    /// journal that failed.
    pub fn tick(&mut self) {
        self.hub.tick(&mut self.ports, now_s());
    }

    /// A component's lifecycle changed: an event (journaled). A camera
    /// or the pose worker recovering is reported, not a fault: the
    /// session refuses what needs it, typed, while it recovers.
    pub fn component(&mut self, c: &super::components::Change, lost: u64) {
        let v = json!({
            "event": "component",
            "component": c.name,
            "state": c.state,
            "error": c.error,
            "restarts": c.restarts,
            "retry_in_s": c.retry_in_s,
            "changes_lost": lost,
        });
        self.ports.journal("component", v.clone(), Then::Nothing);
        self.ports.broadcast(&v);
    }

    /// The journal's housekeeping, from the health tick: retention every
    /// `every_s` (at once when the disk falls below its floor), the free
    /// space read every second — a change of level is an event, journaled
    /// and shown.
    pub fn housekeeping(&mut self, every_s: f64) {
        let now = now_s();
        if now - self.checked_disk_s >= 1.0 {
            self.checked_disk_s = now;
            if let Some((level, v)) = self.ports.journal.check_disk() {
                match level {
                    super::journal::DiskLevel::Ok => tracing::info!("journal disk: {v}"),
                    super::journal::DiskLevel::Low => tracing::warn!("journal disk: {v}"),
                    super::journal::DiskLevel::Critical => {
                        tracing::error!("journal disk: {v}");
                        self.pruned_s = f64::NEG_INFINITY;
                    }
                }
                self.ports.journal("disk", v.clone(), Then::Nothing);
                self.ports.broadcast(&v);
            }
        }
        if now - self.pruned_s >= every_s {
            self.pruned_s = now;
            self.ports.journal.prune(now);
        }
    }

    /// A request from outside the protocol (a signal's shutdown).
    pub fn request(&mut self, command: &Command, reply: Reply) {
        self.hub
            .request(&mut self.ports, command, reply, None, now_s());
    }
}
