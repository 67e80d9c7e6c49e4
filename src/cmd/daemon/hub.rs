//! The session task: the one owner of the scan session. Requests from the
//! command server, results of the cell's blocking jobs and the motion
//! thread's messages arrive on bounded channels; it feeds them to the
//! session, carries out the actions the session returns, answers the
//! requests and broadcasts an event for every state change.

use std::sync::Arc;
use std::time::Duration;

use pleura::motion::events::{Event, OperatorInput, Outcome};
use pleura::protocol::Command;
use pleura::session::{Action, Input, Posture, Refusal, Request, Session, State};
use serde_json::{json, Value};
use tokio::sync::{broadcast, mpsc, oneshot};

use super::cell::{now_s, Cell, Done, Taken};
use super::journal::Journal;
use super::motion::{MotionCmd, MotionHandle, MotionMsg};

/// A request's reply slot.
pub type Reply = oneshot::Sender<Value>;

/// What the session task receives.
pub enum Msg {
    Request {
        command: Command,
        reply: Reply,
    },
    Captured {
        result: Result<Box<Taken>, String>,
        purpose: Purpose,
    },
    LocalizeDone(Result<Box<Done>, String>),
    /// The depth-on-colour pictures of a localization, written (or not).
    CheckImages {
        localization_id: String,
        result: Result<Vec<String>, String>,
    },
    PatientChecked {
        target: String,
        result: Result<f64, String>,
    },
}

/// Why a capture was taken.
pub enum Purpose {
    Capture,
    Localize { posture: Posture },
}

/// A request awaiting its reply: the reply slot and the request as
/// journaled.
type Slot = (Reply, Value);

/// Requests answered when their work ends.
#[derive(Default)]
struct Pending {
    capture: Option<Slot>,
    localize: Option<Slot>,
    /// A move or scan, answered when the approach begins or is refused.
    motion: Option<Slot>,
}

/// The session task's state.
pub struct Hub {
    session: Session,
    cell: Arc<Cell>,
    motion: MotionHandle,
    events: broadcast::Sender<String>,
    tx: mpsc::Sender<Msg>,
    done: Option<Box<Done>>,
    posture: Posture,
    pending: Pending,
    next_id: u64,
    pub exiting: bool,
    journal: Journal,
    /// The supervised components (cameras, pose).
    registry: super::components::Registry,
    /// A journal failure was acted on.
    journal_failed: bool,
    /// The motion thread's last heartbeat.
    motion_cycles: u64,
    motion_phase: pleura::motion::events::Phase,
}

/// A refusal as the protocol writes it.
pub fn error(kind: &str, message: &str) -> Value {
    json!({"ok": false, "error": {"kind": kind, "message": message}})
}

fn refusal(r: &Refusal) -> Value {
    error(r.kind, &r.message)
}

impl Hub {
    pub fn new(
        session: Session,
        cell: Arc<Cell>,
        motion: MotionHandle,
        events: broadcast::Sender<String>,
        tx: mpsc::Sender<Msg>,
        journal: Journal,
        registry: super::components::Registry,
    ) -> Self {
        Self {
            session,
            cell,
            motion,
            events,
            tx,
            done: None,
            posture: Posture::Front,
            pending: Pending::default(),
            next_id: 0,
            exiting: false,
            journal,
            registry,
            journal_failed: false,
            motion_cycles: 0,
            motion_phase: pleura::motion::events::Phase::Idle,
        }
    }

    pub fn motion(&self) -> &MotionHandle {
        &self.motion
    }

    pub fn journal(&self) -> &Journal {
        &self.journal
    }

    pub fn into_parts(self) -> (MotionHandle, Journal) {
        (self.motion, self.journal)
    }

    /// Journal it and send it to every client.
    fn emit(&self, v: &Value) {
        let kind = v["event"].as_str().unwrap_or("event");
        self.journal.record(now_s(), kind, v);
        // No subscriber is fine; a lagging one is told by its own reader.
        let _ = self.events.send(v.to_string());
    }

    /// A new localization for every client (the page draws it): sent, not
    /// journaled again (its `localization` record was just written). Its
    /// depth-on-colour pictures follow as `check_images` once written
    /// (after the reply: they are not on the trigger → targets path).
    fn localized_event(&self, done: &Done) {
        let loc = &done.localized.localization;
        let views: Vec<Value> = done
            .colors
            .iter()
            .map(|c| json!({"name": c.name, "color": c.file, "width": c.image.width, "height": c.image.height}))
            .collect();
        let v = json!({
            "event": "localized",
            "localization_id": done.record.id,
            "posture": done.record.posture,
            "captured_at_s": done.record.captured_at_s,
            "capture": done.capture_dir,
            "views": views,
            "keypoints": loc.keypoints,
            "targets": loc.targets,
            "warnings": loc.warnings,
        });
        let _ = self.events.send(v.to_string());
        if let Some(dir) = &done.capture_dir {
            let dir = std::path::PathBuf::from(dir);
            let id = done.record.id.clone();
            let job = CheckJob {
                scene: done.scene.clone(),
                colors: done
                    .colors
                    .iter()
                    .map(|c| (c.name.clone(), c.image.clone()))
                    .collect(),
            };
            self.spawn_job(
                self.cell.cfg.daemon.localize_timeout_s,
                "the check pictures",
                move || job.write(&dir),
                move |r| Msg::CheckImages {
                    localization_id: id,
                    result: r.and_then(|x| x),
                },
            );
        }
    }

    /// Answer a request once its record (request and reply) is on disk.
    fn answer(&self, (reply, request): Slot, v: Value) {
        let body = json!({"request": request, "reply": v});
        self.journal.record_then_reply(now_s(), &body, reply, v);
    }

    fn state_event(&self) {
        let mut v = serde_json::to_value(self.session.state()).unwrap_or_else(|_| json!({}));
        v["event"] = json!("state");
        v["at_s"] = json!(now_s());
        self.emit(&v);
    }

    /// Feed the session and carry out what it says; a state change is an
    /// event.
    fn feed(&mut self, input: Input) -> Result<(), Refusal> {
        let before = self.session.state().clone();
        let r = self.session.handle(input, now_s());
        let actions = match r {
            Ok(a) => a,
            Err(e) => {
                if *self.session.state() != before {
                    self.state_event();
                }
                return Err(e);
            }
        };
        if *self.session.state() != before {
            self.state_event();
        }
        for a in actions {
            self.act(a);
        }
        Ok(())
    }

    /// Run `job` on the blocking pool under a timeout; its result, wrapped,
    /// comes back to the session task.
    fn spawn_job<T: Send + 'static>(
        &self,
        timeout_s: f64,
        what: &'static str,
        job: impl FnOnce() -> T + Send + 'static,
        wrap: impl FnOnce(Result<T, String>) -> Msg + Send + 'static,
    ) {
        let tx = self.tx.clone();
        tokio::spawn(async move {
            let h = tokio::task::spawn_blocking(job);
            let r = match tokio::time::timeout(Duration::from_secs_f64(timeout_s), h).await {
                Ok(Ok(v)) => Ok(v),
                Ok(Err(e)) => Err(format!("{what} failed: {e}")),
                Err(_) => Err(format!("{what} took longer than {timeout_s} s")),
            };
            let _ = tx.send(wrap(r)).await;
        });
    }

    fn act(&mut self, a: Action) {
        match a {
            Action::Capture { posture } | Action::Localize { posture } => {
                let purpose = if matches!(a, Action::Capture { .. }) {
                    Purpose::Capture
                } else {
                    Purpose::Localize { posture }
                };
                let cell = self.cell.clone();
                self.spawn_job(
                    self.cell.cfg.daemon.capture_timeout_s,
                    "the capture",
                    move || cell.capture(posture).map(Box::new),
                    move |r| Msg::Captured {
                        result: r.and_then(|x| x),
                        purpose,
                    },
                );
            }
            Action::CheckPatient { fix } => {
                let Some(done) = &self.done else {
                    let _ = self.feed(Input::PatientChecked {
                        target: fix.name.clone(),
                        result: Err("no localization scene to compare with".into()),
                    });
                    return;
                };
                let (cell, scene, posture) = (self.cell.clone(), done.scene.clone(), self.posture);
                let target = fix.name.clone();
                self.spawn_job(
                    self.cell.cfg.daemon.capture_timeout_s,
                    "the patient check",
                    move || cell.check_patient(posture, &scene, &fix),
                    move |r| Msg::PatientChecked {
                        target,
                        result: r.and_then(|x| x),
                    },
                );
            }
            Action::Approach { fix } => {
                let target = fix.name.clone();
                self.journal.record(
                    now_s(),
                    "approach",
                    &json!({
                        "target": target,
                        "position_in_base": [fix.position_in_base.x, fix.position_in_base.y, fix.position_in_base.z],
                        "normal_in_base": [fix.normal_in_base.x, fix.normal_in_base.y, fix.normal_in_base.z],
                        "base_from_tool": fix.base_from_tool.as_slice(),
                        "captured_at_s": fix.captured_at_s,
                    }),
                );
                if let Err(e) = self.motion.send(MotionCmd::Approach {
                    fix,
                    now_s: now_s(),
                }) {
                    self.motion_refused(&target, "busy", &e);
                }
            }
            Action::Motion(OperatorInput::Stop) => self.motion.stop(),
            Action::Motion(i) => {
                if let Err(e) = self.motion.send(MotionCmd::Input(i)) {
                    // The arm must not be left moving: stop it.
                    tracing::warn!("motion input {i:?} not queued ({e}): stopping");
                    self.motion.stop();
                }
            }
            Action::Notify(n) => {
                let mut v = serde_json::to_value(&n).unwrap_or_else(|_| json!({}));
                v["event"] = json!("notice");
                self.emit(&v);
            }
            Action::Exit => self.exiting = true,
        }
    }

    fn motion_refused(&mut self, target: &str, kind: &str, message: &str) {
        let _ = self.feed(Input::ApproachRefused {
            target: target.into(),
            kind: kind.into(),
            message: message.into(),
        });
        if let Some(slot) = self.pending.motion.take() {
            self.answer(slot, error(kind, message));
        }
    }

    fn status(&self) -> Value {
        let mut v = serde_json::to_value(self.session.state()).unwrap_or_else(|_| json!({}));
        v["ok"] = json!(true);
        v["localization_id"] = json!(self.session.localization().map(|l| l.id.clone()));
        v["scan_remaining"] = json!(self.session.scan_remaining());
        v["motion_cycles"] = json!(self.motion_cycles.max(self.motion.cycles()));
        v["motion_phase"] = json!(self.motion_phase);
        v["shutting_down"] = json!(self.session.shutting_down());
        v["components"] = json!(self.registry.snapshots());
        v
    }

    /// A component's lifecycle changed: an event (journaled). A camera
    /// or the pose worker recovering is reported, not a fault: the
    /// session refuses what needs it, typed, while it recovers.
    pub fn component(&self, c: &super::components::Change, lost: u64) {
        self.emit(&json!({
            "event": "component",
            "component": c.name,
            "state": c.state,
            "error": c.error,
            "restarts": c.restarts,
            "retry_in_s": c.retry_in_s,
            "changes_lost": lost,
        }));
    }

    /// One request from a client.
    pub fn request(&mut self, command: &Command, reply: Reply) {
        let slot: Slot = (reply, serde_json::to_value(command).unwrap_or(Value::Null));
        if *command == (Command::Status {}) {
            let v = self.status();
            let _ = slot.0.send(v);
            return;
        }
        let Some(req) = command.request() else {
            let v = self.status();
            let _ = slot.0.send(v);
            return;
        };
        let stop = req == Request::Stop;
        if !stop {
            if let Some(e) = self.journal.failed() {
                let _ = slot.0.send(error(
                    "journal_unavailable",
                    &format!("the journal cannot be written ({e}): nothing is done that could not be recorded"),
                ));
                return;
            }
        }
        if !stop && !self.journal.has_room() {
            let _ = slot.0.send(error(
                "journal_unavailable",
                "the journal is not keeping up: nothing is done that could not be recorded",
            ));
            return;
        }
        if let Request::Localize { posture } = &req {
            self.posture = *posture;
        }
        match self.feed(Input::Request(req.clone())) {
            Err(e) => self.answer(slot, refusal(&e)),
            Ok(()) => match req {
                Request::Capture { .. } => self.pending.capture = Some(slot),
                Request::Localize { .. } => self.pending.localize = Some(slot),
                Request::Move { .. } | Request::Scan { .. } => self.pending.motion = Some(slot),
                Request::ClearFault => {
                    self.clear_motion_fault();
                    let v = self.status();
                    self.answer(slot, v);
                }
                _ if stop && self.journal.failed().is_some() => {
                    // The arm was stopped (the server set the flag first and
                    // the session has just been told): say so, not that the
                    // record failed, which it would.
                    let mut v = self.status();
                    v["note"] = json!("the journal cannot be written: this STOP is not recorded");
                    let _ = slot.0.send(v);
                }
                _ => {
                    let v = self.status();
                    self.answer(slot, v);
                }
            },
        }
        if stop {
            // Work cut short by the STOP is answered now.
            for s in [
                self.pending.capture.take(),
                self.pending.localize.take(),
                self.pending.motion.take(),
            ]
            .into_iter()
            .flatten()
            {
                self.answer(s, error("stopped", "STOP ended this request"));
            }
        }
    }

    /// A blocking job's result.
    pub fn result(&mut self, m: Msg) {
        match m {
            Msg::Request { command, reply } => self.request(&command, reply),
            Msg::Captured { result, purpose } => match purpose {
                Purpose::Capture => {
                    let ok = result.as_ref().map(|_| ()).map_err(Clone::clone);
                    let _ = self.feed(Input::Captured(ok.clone()));
                    if let Some(slot) = self.pending.capture.take() {
                        let v = match (ok, result) {
                            (Ok(()), Ok(t)) => json!({"ok": true, "captured_at_s": t.at_s,
                                "views": t.capture.views.iter().map(|v| v.meta.name.clone()).collect::<Vec<_>>()}),
                            (Err(e), _) | (_, Err(e)) => error("capture_failed", &e),
                        };
                        self.answer(slot, v);
                    }
                }
                Purpose::Localize { posture } => match result {
                    Err(e) => {
                        let _ = self.feed(Input::CapturedForLocalization(Err(e.clone())));
                        if let Some(slot) = self.pending.localize.take() {
                            self.answer(slot, error("capture_failed", &e));
                        }
                    }
                    Ok(taken) => {
                        if self.feed(Input::CapturedForLocalization(Ok(()))).is_err()
                            || *self.session.state() != State::Estimating
                        {
                            return; // stopped meanwhile
                        }
                        self.next_id += 1;
                        let id = format!("L{}-{}", self.next_id, (taken.at_s * 1e3) as u64);
                        let cell = self.cell.clone();
                        self.spawn_job(
                            self.cell.cfg.daemon.localize_timeout_s,
                            "the localization",
                            move || cell.localize(id, posture, &taken).map(Box::new),
                            |r| Msg::LocalizeDone(r.and_then(|x| x)),
                        );
                    }
                },
            },
            Msg::LocalizeDone(r) => {
                let record = r.as_ref().map(|d| d.record.clone()).map_err(Clone::clone);
                if self.feed(Input::Localized(record)).is_err() {
                    return;
                }
                let slot = self.pending.localize.take();
                let v = match r {
                    Ok(done) if *self.session.state() == State::Localized => {
                        let loc = &done.localized.localization;
                        self.journal.record(
                            now_s(),
                            "localization",
                            &json!({
                                "localization_id": done.record.id,
                                "captured_at_s": done.record.captured_at_s,
                                "capture": done.capture_dir,
                                "camera_skew_ms": done.camera_skew_ms,
                                "keypoints": loc.keypoints,
                                "targets": loc.targets,
                                "warnings": loc.warnings,
                            }),
                        );
                        let v = json!({
                            "ok": true,
                            "localization_id": done.record.id,
                            "captured_at_s": done.record.captured_at_s,
                            "capture": done.capture_dir,
                            "camera_skew_ms": done.camera_skew_ms,
                            "targets": loc.targets,
                            "warnings": loc.warnings,
                            "timing_ms": loc.timing_ms,
                        });
                        self.localized_event(&done);
                        self.done = Some(done);
                        v
                    }
                    Ok(_) => error("stopped", "the localization was cut short"),
                    Err(e) => error("localization_failed", &e),
                };
                if let Some(slot) = slot {
                    self.answer(slot, v);
                }
            }
            Msg::CheckImages {
                localization_id,
                result,
            } => {
                let v = match result {
                    Ok(files) => {
                        json!({"event": "check_images", "localization_id": localization_id, "files": files})
                    }
                    Err(e) => {
                        json!({"event": "warning", "message": format!("the check pictures of {localization_id}: {e}")})
                    }
                };
                self.emit(&v);
            }
            Msg::PatientChecked { target, result } => {
                // The check's outcome for every client (the page's table).
                let limit = self.cell.cfg.daemon.max_displacement_m;
                self.emit(&match &result {
                    Ok(d) => json!({"event": "patient_check", "target": target,
                        "displacement_m": d, "max_displacement_m": limit, "moved": *d > limit}),
                    Err(e) => json!({"event": "patient_check", "target": target, "error": e}),
                });
                if let Err(e) = self.feed(Input::PatientChecked { target, result }) {
                    self.done = None;
                    if let Some(slot) = self.pending.motion.take() {
                        self.answer(slot, refusal(&e));
                    }
                }
            }
        }
    }

    /// A journal that cannot be written stops the arm (it would move
    /// unrecorded) and faults the session, once; requests are refused
    /// meanwhile (`request`).
    pub fn check_journal(&mut self) {
        if self.journal_failed {
            return;
        }
        let Some(e) = self.journal.failed() else {
            return;
        };
        self.journal_failed = true;
        tracing::error!("the journal cannot be written ({e}): stopping the arm");
        self.motion.stop();
        let why = format!("the journal cannot be written: {e}");
        self.emit(&json!({"event": "fault", "reason": why}));
        let _ = self.feed(Input::Fault(why));
    }

    /// A message of the motion thread.
    pub fn motion_msg(&mut self, m: MotionMsg) {
        self.check_journal();
        match m {
            MotionMsg::Begun { target } => {
                if let Some(slot) = self.pending.motion.take() {
                    let mut v = self.status();
                    v["target"] = json!(target);
                    self.answer(slot, v);
                }
            }
            MotionMsg::Refused {
                target,
                kind,
                message,
            } => self.motion_refused(&target, kind, &message),
            MotionMsg::Force { force_n, at_s } => {
                self.emit(&json!({"event": "force", "force_n": force_n, "controller_s": at_s}));
            }
            MotionMsg::Tcp { pose, at_s } => {
                self.emit(&json!({"event": "tcp", "pose": pose, "controller_s": at_s}));
            }
            MotionMsg::Fault(why) => {
                self.emit(&json!({"event": "fault", "reason": why}));
                let _ = self.feed(Input::Fault(why));
            }
            MotionMsg::Commanded {
                command,
                kind,
                pose,
                speed_mps,
            } => {
                self.emit(
                    &json!({"event": "command", "command": command, "move": kind,
                    "pose": pose, "speed_mps": speed_mps}),
                );
            }
            MotionMsg::Parked(r) => {
                let v = match r {
                    Ok(()) => {
                        json!({"event": "parked", "ok": true, "pose": self.cell.cfg.motion.park.pose})
                    }
                    Err(e) => json!({"event": "parked", "ok": false, "reason": e}),
                };
                self.emit(&v);
            }
            MotionMsg::Alive { cycles, phase } => {
                self.motion_cycles = cycles;
                self.motion_phase = phase;
            }
            MotionMsg::Event(e) => {
                let v = match &e {
                    Event::Phase { phase, at_s } => {
                        json!({"event": "phase", "phase": phase, "controller_s": at_s})
                    }
                    Event::Contact {
                        travel_m,
                        force_n,
                        detected_by,
                    } => {
                        json!({"event": "contact", "travel_m": travel_m, "force_n": force_n, "detected_by": detected_by})
                    }
                    Event::Fault(f) => json!({"event": "fault", "reason": f.to_string()}),
                    Event::Warning(w) => json!({"event": "warning", "message": w}),
                    Event::Finished(o) => finished(o),
                };
                self.emit(&v);
                let finished = matches!(e, Event::Finished(_));
                let _ = self.feed(Input::Motion(e));
                if finished {
                    for a in self.session.continue_scan(now_s()) {
                        self.act(a);
                    }
                    self.state_after_scan();
                }
            }
        }
    }

    fn state_after_scan(&self) {
        if self.session.state().in_motion() {
            self.state_event();
        }
    }

    /// A STOP from the server's fast path, before the request itself.
    pub fn stop_now(&self) {
        self.motion.stop();
    }

    /// The operator cleared a fault: the executor's latch too.
    pub fn clear_motion_fault(&self) {
        let _ = self.motion.send(MotionCmd::ClearFault);
    }
}

/// The `finished` event: the outcome and the arm's feedback summary.
fn finished(o: &Outcome) -> Value {
    let mut v = json!({"event": "finished", "outcome": outcome_name(o)});
    match o {
        Outcome::Completed(r) => {
            v["report"] = json!({
                "target": r.target,
                "contact_travel_m": r.contact_travel_m,
                "contact_force_n": r.contact_force_n,
                "detected_by": r.detected_by,
                "phases_s": r.phases.iter().map(|(p, s)| json!([p, s])).collect::<Vec<_>>(),
            });
        }
        Outcome::Stopped { phase, retracted } | Outcome::Aborted { phase, retracted } => {
            v["phase"] = json!(phase);
            v["retracted"] = json!(retracted);
        }
        Outcome::NoContact {
            travel_m,
            retracted,
        } => {
            v["travel_m"] = json!(travel_m);
            v["retracted"] = json!(retracted);
        }
        Outcome::Faulted(f) => v["fault"] = json!(f.to_string()),
    }
    v
}

fn outcome_name(o: &Outcome) -> &'static str {
    match o {
        Outcome::Completed(_) => "completed",
        Outcome::Stopped { .. } => "stopped",
        Outcome::Aborted { .. } => "aborted",
        Outcome::NoContact { .. } => "no_contact",
        Outcome::Faulted(_) => "faulted",
    }
}

/// What the check pictures are made from (a copy: the job outlives the
/// localization it belongs to, which STOP may drop).
struct CheckJob {
    scene: pleura::scene::Scene,
    colors: Vec<(String, pleura_camera::ColorImage)>,
}

impl CheckJob {
    fn write(&self, dir: &std::path::Path) -> Result<Vec<String>, String> {
        super::cell::write_check_images(&self.scene, &self.colors, dir)
    }
}
