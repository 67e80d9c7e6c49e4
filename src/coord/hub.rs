//! The session task's logic: the one owner of the scan session. It takes
//! requests, job results, the motion loop's messages, journal commits and
//! the STOP signal, feeds them to the session, and carries out what the
//! session says through its [`Ports`] — the journal, the event bus, the
//! jobs, the motion loop, the STOP epoch. Deterministic given its inputs
//! and their times: the daemon's session task and the simulation drive the
//! same code.
//!
//! The rules it keeps:
//! - a reply goes out only once its record has committed (`Then::Reply`),
//!   but for `status` and the refusals of a journal that cannot record;
//! - a STOP is one stop epoch however many paths carry it (the fast path
//!   bumps it and tells the hub; the request carries the epoch it made),
//!   and its reply waits until the motion loop has acted on that epoch;
//! - every command to the motion loop carries the highest epoch the hub
//!   has handled, so one queued before a STOP the hub has not yet seen is
//!   dropped there;
//! - an approach moves only once its plan's record has committed
//!   (`Then::Commit` → [`MotionCmd::Go`]), else it is refused
//!   `journal_unavailable`.

use serde_json::{json, Value};

use crate::motion::events::{Event, OperatorInput, Outcome};
use crate::protocol::Command;
use crate::session::{
    Action, Input, LocalizationRecord, Posture, Refusal, Request, Session, State,
};

use super::motion::{MotionCmd, MotionMsg};

/// How long a STOP's reply may wait for the motion loop to act on it
/// before the hub says so and faults the session (s).
pub const STOP_ACK_TIMEOUT_S: f64 = 0.5;

/// What is done once a record has committed.
#[derive(Debug)]
pub enum Then<R> {
    Nothing,
    /// Send this reply.
    Reply(R, Value),
    /// Tell the hub ([`Hub::committed`]).
    Commit(Commit),
}

/// A record whose commit the hub waits for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Commit {
    /// Approach number `approach`'s plan: it moves once this is on disk.
    Plan { approach: u64 },
}

/// Whether the journal can take a request's record now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JournalState {
    Ok,
    /// Too many records wait for the writer.
    Backlogged,
    /// A write failed: nothing can be recorded.
    Failed(String),
    /// The journal's file system is below its free-space floor: every
    /// request but STOP, HALT and a retract is refused (`disk_low`) before a
    /// full disk could fail a write; what runs goes on and is recorded.
    DiskLow(String),
}

/// The blocking work the hub asks for; its result comes back as
/// [`Hub::job_done`] with the same id.
#[derive(Debug, Clone)]
pub enum Job {
    /// Take both views (a `capture` request).
    Capture { posture: Posture },
    /// Take both views for a localization.
    CaptureForLocalization { posture: Posture },
    /// Pose and targets on the frames job `capture` took, as localization
    /// `id`.
    Localize {
        capture: u64,
        id: String,
        posture: Posture,
    },
    /// A fresh depth capture compared with localization `localization_id`
    /// around `fix`.
    CheckPatient {
        localization_id: String,
        posture: Posture,
        fix: crate::motion::plan::TargetFix,
    },
    /// The depth-on-colour pictures of localization `localization_id`.
    CheckImages { localization_id: String },
}

/// A capture's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct Captured {
    /// Wall time it was taken (s since the Unix epoch).
    pub at_s: f64,
    pub views: Vec<String>,
}

/// A finished localization as the hub uses it: the record the session
/// moves on and what the protocol says of it.
#[derive(Debug, Clone)]
pub struct Localized {
    pub record: LocalizationRecord,
    /// The `localize` reply (`ok`, id, targets, warnings, timings).
    pub reply: Value,
    /// The journal's `localization` record.
    pub journal: Value,
    /// The `localized` event every client gets (not journaled again).
    pub event: Value,
    /// Its frames were written (the check pictures can follow).
    pub has_capture_dir: bool,
}

/// A job's result.
#[derive(Debug, Clone)]
pub enum JobResult {
    Captured(Result<Captured, String>),
    Localized(Result<Box<Localized>, String>),
    /// The largest displacement of the surface around the target (m).
    PatientChecked(Result<f64, String>),
    CheckImages(Result<Vec<String>, String>),
}

/// What the hub drives. The daemon's are the journal's writer thread, a
/// broadcast bus, the blocking pool, the motion thread and its STOP
/// signal; the simulation's are deterministic models of them.
pub trait Ports {
    /// A reply slot.
    type Reply;
    /// Record `body` as `kind`; once committed, do `then`. Never blocks.
    fn journal(&mut self, kind: &str, body: Value, then: Then<Self::Reply>);
    fn journal_state(&self) -> JournalState;
    /// Answer without a record (`status`; refusals the journal cannot take).
    fn reply_now(&mut self, to: Self::Reply, v: Value);
    /// Send an event to every client (not journaled by this call).
    fn broadcast(&mut self, event: &Value);
    /// Start a blocking job.
    fn job(&mut self, id: u64, job: Job);
    /// Queue a command for the motion loop; `Err` when its queue is full.
    fn motion(&mut self, cmd: MotionCmd) -> Result<(), String>;
    /// Bump the stop epoch and wake the motion loop: the new epoch.
    fn stop(&mut self) -> u64;
    /// Bump the stop and the halt epochs and wake the motion loop: the new
    /// stop epoch.
    fn halt(&mut self) -> u64;
    /// Add what only the owner knows to a `status` reply (components, the
    /// motion loop's own cycle count).
    fn decorate_status(&self, v: &mut Value);
}

/// A refusal as the protocol writes it.
#[must_use]
pub fn error(kind: &str, message: &str) -> Value {
    json!({"ok": false, "error": {"kind": kind, "message": message}})
}

fn refusal(r: &Refusal) -> Value {
    error(r.kind, &r.message)
}

/// A request awaiting its reply: the slot and the request as journaled.
struct Slot<R> {
    reply: R,
    request: Value,
}

/// A STOP (or halt) whose reply waits for the motion loop to act on it.
struct PendingStop<R> {
    slot: Slot<R>,
    epoch: u64,
    since_s: f64,
    note: Option<&'static str>,
}

/// Requests answered when their work ends.
struct Pending<R> {
    capture: Option<Slot<R>>,
    localize: Option<Slot<R>>,
    /// A move, scan or recovery retract, answered when the approach begins
    /// or is refused.
    motion: Option<Slot<R>>,
    clear: Option<Slot<R>>,
    stops: Vec<PendingStop<R>>,
}

impl<R> Default for Pending<R> {
    fn default() -> Self {
        Self {
            capture: None,
            localize: None,
            motion: None,
            clear: None,
            stops: Vec::new(),
        }
    }
}

/// Settings the hub needs.
#[derive(Debug, Clone)]
pub struct HubConfig {
    /// The patient check's limit (m), for its event.
    pub max_displacement_m: f64,
    /// The park pose, for the `parked` event.
    pub park_pose: [f64; 6],
}

/// Jobs under way: what each is for.
#[derive(Debug, Clone)]
enum Running {
    Capture,
    CaptureForLocalization { posture: Posture },
    Localize,
    CheckPatient { target: String },
    CheckImages { localization_id: String },
}

/// The session task's state.
pub struct Hub<P: Ports> {
    session: Session,
    cfg: HubConfig,
    pending: Pending<P::Reply>,
    /// The posture of the last `localize` (the patient check takes the
    /// same).
    posture: Posture,
    next_job: u64,
    jobs: Vec<(u64, Running)>,
    next_localization: u64,
    /// The localization the session holds, for the patient check's job.
    localization_id: Option<String>,
    /// The highest stop epoch handled: commands carry it.
    epoch: u64,
    /// The highest stop epoch the motion loop has acted on.
    acted: u64,
    /// A stop epoch given with the request being handled (the fast path
    /// bumped it already: one press is one stop).
    handling_epoch: Option<u64>,
    /// The stop epoch the last STOP or halt handled made (or brought).
    last_stop: u64,
    /// The request being handled began the operator's recovery retract.
    recovering: bool,
    /// The journal failure was acted on.
    journal_failed: bool,
    motion_cycles: u64,
    motion_phase: crate::motion::events::Phase,
    /// Stop accepting requests and exit (after the arm is at rest).
    pub exiting: bool,
}

impl<P: Ports> Hub<P> {
    #[must_use]
    pub fn new(session: Session, cfg: HubConfig) -> Self {
        Self {
            session,
            cfg,
            pending: Pending::default(),
            posture: Posture::Front,
            next_job: 0,
            jobs: Vec::new(),
            next_localization: 0,
            localization_id: None,
            epoch: 0,
            acted: 0,
            handling_epoch: None,
            last_stop: 0,
            recovering: false,
            journal_failed: false,
            motion_cycles: 0,
            motion_phase: crate::motion::events::Phase::Idle,
            exiting: false,
        }
    }

    #[must_use]
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// The highest stop epoch handled.
    #[must_use]
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// STOP replies still waiting for the motion loop.
    #[must_use]
    pub fn stops_waiting(&self) -> usize {
        self.pending.stops.len()
    }

    /// Journal it and send it to every client.
    fn emit(p: &mut P, v: &Value) {
        let kind = v["event"].as_str().unwrap_or("event").to_owned();
        p.journal(&kind, v.clone(), Then::Nothing);
        p.broadcast(v);
    }

    /// Answer a request once its record (request and reply) is on disk.
    fn answer(p: &mut P, s: Slot<P::Reply>, v: Value) {
        let body = json!({"request": s.request, "reply": v});
        p.journal("request", body, Then::Reply(s.reply, v));
    }

    fn state_event(&self, p: &mut P, now_s: f64) {
        let mut v = serde_json::to_value(self.session.state()).unwrap_or_else(|_| json!({}));
        v["event"] = json!("state");
        v["at_s"] = json!(now_s);
        Self::emit(p, &v);
    }

    /// Feed the session and carry out what it says; a state change is an
    /// event.
    fn feed(&mut self, p: &mut P, input: Input, now_s: f64) -> Result<(), Refusal> {
        let before = self.session.state().clone();
        let r = self.session.handle(input, now_s);
        if *self.session.state() != before {
            self.state_event(p, now_s);
        }
        r.map(|actions| {
            for a in actions {
                self.act(p, a, now_s);
            }
        })
    }

    /// A request whose work the session has left (a fault, a STOP, a
    /// refusal) is answered now: its work's result will change nothing,
    /// and a request is never left without a reply. Called once an input's
    /// own replies have gone out.
    fn settle(&mut self, p: &mut P) {
        let state = self.session.state().clone();
        let why = || match &state {
            State::Faulted { reason } => {
                error("faulted", &format!("a fault ended this request: {reason}"))
            }
            State::Stopped => error("stopped", "STOP ended this request"),
            s => error("cut_short", &format!("the session is {} now", s.name())),
        };
        if self.pending.capture.is_some() && state != State::Capturing {
            let s = self.pending.capture.take().expect("some");
            Self::answer(p, s, why());
        }
        if self.pending.localize.is_some() && !matches!(state, State::Capturing | State::Estimating)
        {
            let s = self.pending.localize.take().expect("some");
            Self::answer(p, s, why());
        }
        if self.pending.motion.is_some() && !state.in_motion() {
            let s = self.pending.motion.take().expect("some");
            Self::answer(p, s, why());
        }
    }

    fn job(&mut self, p: &mut P, job: Job, running: Running) -> u64 {
        self.next_job += 1;
        let id = self.next_job;
        self.jobs.push((id, running));
        p.job(id, job);
        id
    }

    /// A stop epoch: the one the request being handled brought, else a
    /// new one.
    fn stop_epoch(&mut self, p: &mut P, halt: bool) -> u64 {
        let e = match self.handling_epoch {
            Some(e) => e,
            None if halt => p.halt(),
            None => p.stop(),
        };
        self.epoch = self.epoch.max(e);
        self.last_stop = e;
        e
    }

    fn send(&mut self, p: &mut P, cmd: MotionCmd, now_s: f64) {
        let approach = match &cmd {
            MotionCmd::Approach { approach, .. } | MotionCmd::Recover { approach, .. } => {
                Some(*approach)
            }
            _ => None,
        };
        if let Err(e) = p.motion(cmd) {
            match approach {
                Some(a) => self.motion_refused(p, a, "busy", &e, now_s),
                None => {
                    // The arm must not be left moving: stop it.
                    self.stop_epoch(p, false);
                }
            }
        }
    }

    fn act(&mut self, p: &mut P, a: Action, now_s: f64) {
        match a {
            Action::Capture { posture } => {
                self.job(p, Job::Capture { posture }, Running::Capture);
            }
            Action::Localize { posture } => {
                self.job(
                    p,
                    Job::CaptureForLocalization { posture },
                    Running::CaptureForLocalization { posture },
                );
            }
            Action::CheckPatient { fix } => {
                let Some(id) = self.localization_id.clone() else {
                    let _ = self.feed(
                        p,
                        Input::PatientChecked {
                            target: fix.name.clone(),
                            result: Err("no localization scene to compare with".into()),
                        },
                        now_s,
                    );
                    return;
                };
                let target = fix.name.clone();
                self.job(
                    p,
                    Job::CheckPatient {
                        localization_id: id,
                        posture: self.posture,
                        fix,
                    },
                    Running::CheckPatient { target },
                );
            }
            Action::Approach { fix, approach } => {
                let epoch = self.epoch;
                self.send(
                    p,
                    MotionCmd::Approach {
                        approach,
                        fix,
                        now_s,
                        epoch,
                    },
                    now_s,
                );
            }
            Action::Recover { approach } => {
                self.recovering = true;
                let epoch = self.epoch;
                self.send(p, MotionCmd::Recover { approach, epoch }, now_s);
            }
            Action::ClearMotionFault { approach } => {
                self.send(p, MotionCmd::ClearFault { approach }, now_s);
            }
            Action::Motion(OperatorInput::Stop) => {
                self.stop_epoch(p, false);
            }
            Action::Motion(OperatorInput::Halt) => {
                self.stop_epoch(p, true);
            }
            Action::Motion(OperatorInput::Abort) => {
                if let Some(approach) = self.session.outstanding_approach() {
                    let epoch = self.epoch;
                    self.send(p, MotionCmd::Abort { approach, epoch }, now_s);
                }
            }
            Action::Motion(OperatorInput::None) => {}
            Action::Notify(n) => {
                let mut v = serde_json::to_value(&n).unwrap_or_else(|_| json!({}));
                v["event"] = json!("notice");
                Self::emit(p, &v);
            }
            Action::Exit => self.exiting = true,
        }
    }

    fn motion_refused(&mut self, p: &mut P, approach: u64, kind: &str, message: &str, now_s: f64) {
        let ours = self.session.outstanding_approach() == Some(approach);
        let _ = self.feed(
            p,
            Input::ApproachRefused {
                approach,
                kind: kind.into(),
                message: message.into(),
            },
            now_s,
        );
        if ours {
            if let Some(slot) = self.pending.motion.take() {
                Self::answer(p, slot, error(kind, message));
            }
        }
    }

    /// `status`'s reply.
    #[must_use]
    pub fn status(&self, p: &P) -> Value {
        let mut v = serde_json::to_value(self.session.state()).unwrap_or_else(|_| json!({}));
        v["ok"] = json!(true);
        v["localization_id"] = json!(self.session.localization().map(|l| l.id.clone()));
        v["scan_remaining"] = json!(self.session.scan_remaining());
        v["motion_cycles"] = json!(self.motion_cycles);
        v["motion_phase"] = json!(self.motion_phase);
        v["shutting_down"] = json!(self.session.shutting_down());
        v["stop_epoch"] = json!(self.epoch);
        v["approach"] = json!(self.session.outstanding_approach());
        p.decorate_status(&mut v);
        v
    }

    /// One request. `stop_epoch`: the epoch the fast path bumped for this
    /// STOP or halt (`None`: the hub makes one).
    pub fn request(
        &mut self,
        p: &mut P,
        command: &Command,
        reply: P::Reply,
        stop_epoch: Option<u64>,
        now_s: f64,
    ) {
        let slot = Slot {
            reply,
            request: serde_json::to_value(command).unwrap_or(Value::Null),
        };
        let Some(req) = command.request() else {
            // `status` reads, it does not ask: not journaled.
            let v = self.status(p);
            p.reply_now(slot.reply, v);
            return;
        };
        let stopping = matches!(req, Request::Stop | Request::Halt);
        if !stopping {
            let state = p.journal_state();
            let why = match &state {
                JournalState::Ok => None,
                JournalState::Failed(e) => Some(("journal_unavailable", format!(
                    "the journal cannot be written ({e}): nothing is done that could not be recorded"
                ))),
                JournalState::Backlogged => Some((
                    "journal_unavailable",
                    "the journal is not keeping up: nothing is done that could not be recorded"
                        .to_owned(),
                )),
                // The journal still writes: what takes the probe off the
                // patient goes on; new work waits for room.
                JournalState::DiskLow(_) if matches!(req, Request::Retract) => None,
                JournalState::DiskLow(e) => Some(("disk_low", e.clone())),
            };
            if let Some((kind, why)) = why {
                p.reply_now(slot.reply, error(kind, &why));
                return;
            }
        }
        if let Request::Localize { posture } = &req {
            self.posture = *posture;
        }
        self.handling_epoch = stop_epoch;
        self.recovering = false;
        let fed = self.feed(p, Input::Request(req.clone()), now_s);
        self.handling_epoch = None;
        match fed {
            Err(e) => Self::answer(p, slot, refusal(&e)),
            Ok(()) => match req {
                Request::Capture { .. } => self.pending.capture = Some(slot),
                Request::Localize { .. } => self.pending.localize = Some(slot),
                Request::Move { .. } | Request::Scan { .. } => self.pending.motion = Some(slot),
                // The operator's recovery is answered when it begins; a
                // retract that aborts the running approach, at once.
                Request::Retract if self.recovering => self.pending.motion = Some(slot),
                Request::ClearFault => self.pending.clear = Some(slot),
                Request::Stop | Request::Halt => {
                    let note = match p.journal_state() {
                        JournalState::Failed(_) => {
                            Some("the journal cannot be written: this STOP is not recorded")
                        }
                        _ => None,
                    };
                    self.pending.stops.push(PendingStop {
                        slot,
                        epoch: self.last_stop,
                        since_s: now_s,
                        note,
                    });
                    self.answer_stops(p);
                }
                _ => {
                    let v = self.status(p);
                    Self::answer(p, slot, v);
                }
            },
        }
        if stopping {
            self.answer_cut_short(p);
        }
        self.settle(p);
    }

    /// Work cut short by a STOP (a capture, a localization, a motion
    /// request waiting) is answered now.
    fn answer_cut_short(&mut self, p: &mut P) {
        for s in [
            self.pending.capture.take(),
            self.pending.localize.take(),
            self.pending.motion.take(),
        ]
        .into_iter()
        .flatten()
        {
            Self::answer(p, s, error("stopped", "STOP ended this request"));
        }
    }

    /// STOP replies whose epoch the motion loop has acted on.
    fn answer_stops(&mut self, p: &mut P) {
        let acted = self.acted;
        let (done, wait): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending.stops)
            .into_iter()
            .partition(|s| s.epoch <= acted);
        self.pending.stops = wait;
        for s in done {
            let mut v = self.status(p);
            if let Some(n) = s.note {
                v["note"] = json!(n);
                // (The journal failed: no record can be waited for.)
                p.reply_now(s.slot.reply, v);
            } else {
                Self::answer(p, s.slot, v);
            }
        }
    }

    /// The fast path's STOP signal: stop epoch `epoch` happened (its
    /// request, if it reaches the hub at all, comes later).
    pub fn stop_signal(&mut self, p: &mut P, epoch: u64, halt: bool, now_s: f64) {
        if epoch <= self.epoch {
            return;
        }
        self.handling_epoch = Some(epoch);
        let req = if halt { Request::Halt } else { Request::Stop };
        let _ = self.feed(p, Input::Request(req), now_s);
        self.handling_epoch = None;
        self.epoch = self.epoch.max(epoch);
        self.answer_cut_short(p);
        self.settle(p);
    }

    /// The periodic check: a STOP the motion loop has not acted on in time
    /// is a fault (the arm may not have stopped); a journal that failed
    /// stops the arm and faults the session, once.
    pub fn tick(&mut self, p: &mut P, now_s: f64) {
        let late: Vec<u64> = self
            .pending
            .stops
            .iter()
            .filter(|s| {
                let waited = now_s - s.since_s;
                waited.is_nan() || waited > STOP_ACK_TIMEOUT_S
            })
            .map(|s| s.epoch)
            .collect();
        if !late.is_empty() {
            let (overdue, wait): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending.stops)
                .into_iter()
                .partition(|s| late.contains(&s.epoch));
            self.pending.stops = wait;
            let why = format!(
                "the motion loop did not confirm a STOP within {STOP_ACK_TIMEOUT_S} s: the arm may still move"
            );
            for s in overdue {
                Self::answer(p, s.slot, error("stop_unconfirmed", &why));
            }
            Self::emit(p, &json!({"event": "fault", "reason": why}));
            let _ = self.feed(p, Input::Fault(why), now_s);
        }
        self.check_journal(p, now_s);
        self.settle(p);
    }

    /// A journal that cannot be written stops the arm (it would move
    /// unrecorded) and faults the session, once; requests are refused
    /// meanwhile ([`Hub::request`]).
    pub fn check_journal(&mut self, p: &mut P, now_s: f64) {
        if self.journal_failed {
            return;
        }
        let JournalState::Failed(e) = p.journal_state() else {
            return;
        };
        self.journal_failed = true;
        self.stop_epoch(p, false);
        let why = format!("the journal cannot be written: {e}");
        p.broadcast(&json!({"event": "fault", "reason": why}));
        let _ = self.feed(p, Input::Fault(why), now_s);
        self.settle(p);
    }

    /// A record the hub waited for has committed (or could not be).
    pub fn committed(&mut self, p: &mut P, c: Commit, r: Result<(), String>, now_s: f64) {
        self.commit_result(p, c, r, now_s);
        self.settle(p);
    }

    fn commit_result(&mut self, p: &mut P, c: Commit, r: Result<(), String>, now_s: f64) {
        match c {
            Commit::Plan { approach } => {
                // Only while the session still waits for this very
                // approach (a STOP since has ended it for the session).
                let wanted = self.session.current_approach() == Some(approach);
                match (r, wanted) {
                    (Ok(()), true) => {
                        let epoch = self.epoch;
                        self.send(p, MotionCmd::Go { approach, epoch }, now_s);
                    }
                    (Ok(()), false) => {
                        let _ = p.motion(MotionCmd::Cancel { approach });
                    }
                    (Err(e), _) => {
                        let _ = p.motion(MotionCmd::Cancel { approach });
                        self.motion_refused(
                            p,
                            approach,
                            "journal_unavailable",
                            &format!("the approach's record could not be written ({e}): the arm does not move unrecorded"),
                            now_s,
                        );
                    }
                }
            }
        }
    }

    /// A blocking job's result.
    pub fn job_done(&mut self, p: &mut P, id: u64, r: JobResult, now_s: f64) {
        self.job_result(p, id, r, now_s);
        self.settle(p);
    }

    fn job_result(&mut self, p: &mut P, id: u64, r: JobResult, now_s: f64) {
        let Some(i) = self.jobs.iter().position(|(j, _)| *j == id) else {
            return;
        };
        let (_, running) = self.jobs.remove(i);
        match (running, r) {
            (Running::Capture, JobResult::Captured(r)) => {
                let ok = r.as_ref().map(|_| ()).map_err(Clone::clone);
                let _ = self.feed(p, Input::Captured(ok), now_s);
                if let Some(slot) = self.pending.capture.take() {
                    let v = match r {
                        Ok(c) => json!({"ok": true, "captured_at_s": c.at_s, "views": c.views}),
                        Err(e) => error("capture_failed", &e),
                    };
                    Self::answer(p, slot, v);
                }
            }
            (Running::CaptureForLocalization { posture }, JobResult::Captured(r)) => match r {
                Err(e) => {
                    let _ = self.feed(p, Input::CapturedForLocalization(Err(e.clone())), now_s);
                    if let Some(slot) = self.pending.localize.take() {
                        Self::answer(p, slot, error("capture_failed", &e));
                    }
                }
                Ok(c) => {
                    if self
                        .feed(p, Input::CapturedForLocalization(Ok(())), now_s)
                        .is_err()
                        || *self.session.state() != State::Estimating
                    {
                        return; // stopped meanwhile
                    }
                    self.next_localization += 1;
                    let lid = format!("L{}-{}", self.next_localization, (c.at_s * 1e3) as u64);
                    self.job(
                        p,
                        Job::Localize {
                            capture: id,
                            id: lid,
                            posture,
                        },
                        Running::Localize,
                    );
                }
            },
            (Running::Localize, JobResult::Localized(r)) => self.localized(p, r, now_s),
            (Running::CheckPatient { target }, JobResult::PatientChecked(result)) => {
                // The check's outcome for every client (the page's table).
                let limit = self.cfg.max_displacement_m;
                Self::emit(
                    p,
                    &match &result {
                        Ok(d) => json!({"event": "patient_check", "target": target,
                            "displacement_m": d, "max_displacement_m": limit, "moved": d.is_nan() || *d > limit}),
                        Err(e) => json!({"event": "patient_check", "target": target, "error": e}),
                    },
                );
                if let Err(e) = self.feed(p, Input::PatientChecked { target, result }, now_s) {
                    self.localization_id = None;
                    if let Some(slot) = self.pending.motion.take() {
                        Self::answer(p, slot, refusal(&e));
                    }
                }
            }
            (Running::CheckImages { localization_id }, JobResult::CheckImages(r)) => {
                let v = match r {
                    Ok(files) => {
                        json!({"event": "check_images", "localization_id": localization_id, "files": files})
                    }
                    Err(e) => {
                        json!({"event": "warning", "message": format!("the check pictures of {localization_id}: {e}")})
                    }
                };
                Self::emit(p, &v);
            }
            (_, other) => {
                tracing::warn!("a job's result of the wrong kind: {other:?}");
            }
        }
    }

    fn localized(&mut self, p: &mut P, r: Result<Box<Localized>, String>, now_s: f64) {
        let record = r.as_ref().map(|d| d.record.clone()).map_err(Clone::clone);
        if self.feed(p, Input::Localized(record), now_s).is_err() {
            return;
        }
        let slot = self.pending.localize.take();
        let v = match r {
            Ok(done) if *self.session.state() == State::Localized => {
                p.journal("localization", done.journal.clone(), Then::Nothing);
                p.broadcast(&done.event);
                let id = done.record.id.clone();
                self.localization_id = Some(id.clone());
                if done.has_capture_dir {
                    self.job(
                        p,
                        Job::CheckImages {
                            localization_id: id.clone(),
                        },
                        Running::CheckImages {
                            localization_id: id,
                        },
                    );
                }
                done.reply
            }
            Ok(_) => error("stopped", "the localization was cut short"),
            Err(e) => error("localization_failed", &e),
        };
        if let Some(slot) = slot {
            Self::answer(p, slot, v);
        }
    }

    /// A message of the motion loop.
    pub fn motion_msg(&mut self, p: &mut P, m: MotionMsg, now_s: f64) {
        self.check_journal(p, now_s);
        self.motion_message(p, m, now_s);
        self.settle(p);
    }

    fn motion_message(&mut self, p: &mut P, m: MotionMsg, now_s: f64) {
        match m {
            MotionMsg::Planned {
                approach,
                target,
                commands,
            } => {
                if self.session.outstanding_approach() != Some(approach) {
                    let _ = p.motion(MotionCmd::Cancel { approach });
                    return;
                }
                let fix = self.session.localization().and_then(|l| {
                    l.targets
                        .get(&target)
                        .and_then(|t| t.as_ref().ok())
                        .cloned()
                });
                let body = json!({
                    "approach": approach,
                    "target": target,
                    "position_in_base": fix.as_ref().map(|f| [f.position_in_base.x, f.position_in_base.y, f.position_in_base.z]),
                    "normal_in_base": fix.as_ref().map(|f| [f.normal_in_base.x, f.normal_in_base.y, f.normal_in_base.z]),
                    "base_from_tool": fix.as_ref().map(|f| f.base_from_tool.as_slice().to_vec()),
                    "captured_at_s": fix.as_ref().map(|f| f.captured_at_s),
                    "single_view_inputs": fix.as_ref().map(|f| f.single_view_inputs.clone()),
                    "commands": commands,
                    "stop_epoch": self.epoch,
                });
                match p.journal_state() {
                    JournalState::Ok | JournalState::Backlogged | JournalState::DiskLow(_) => {
                        p.journal("approach", body, Then::Commit(Commit::Plan { approach }));
                    }
                    JournalState::Failed(e) => {
                        self.commit_result(p, Commit::Plan { approach }, Err(e), now_s);
                    }
                }
            }
            MotionMsg::Begun { approach, target } => {
                if self.session.outstanding_approach() == Some(approach) {
                    if let Some(slot) = self.pending.motion.take() {
                        let mut v = self.status(p);
                        v["target"] = json!(target);
                        Self::answer(p, slot, v);
                    }
                }
            }
            MotionMsg::Refused {
                approach,
                kind,
                message,
            } => self.motion_refused(p, approach, kind, &message, now_s),
            MotionMsg::Dropped {
                command,
                approach,
                epoch,
                stop_epoch,
            } => {
                Self::emit(
                    p,
                    &json!({"event": "dropped", "command": command, "approach": approach,
                        "epoch": epoch, "stop_epoch": stop_epoch,
                        "why": "a STOP came after it was issued"}),
                );
                if let (Some(a), "approach" | "go" | "recover") = (approach, command) {
                    self.motion_refused(
                        p,
                        a,
                        "stopped",
                        "a STOP came after this motion was asked for: nothing moved",
                        now_s,
                    );
                }
            }
            MotionMsg::StopActed { epoch } => {
                self.acted = self.acted.max(epoch);
                self.answer_stops(p);
            }
            MotionMsg::Force { force_n, at_s } => {
                Self::emit(
                    p,
                    &json!({"event": "force", "force_n": force_n, "controller_s": at_s}),
                );
            }
            MotionMsg::Tcp { pose, at_s } => {
                Self::emit(
                    p,
                    &json!({"event": "tcp", "pose": pose, "controller_s": at_s}),
                );
            }
            MotionMsg::Fault(why) => {
                Self::emit(p, &json!({"event": "fault", "reason": why}));
                let _ = self.feed(p, Input::Fault(why), now_s);
            }
            MotionMsg::Commanded { approach, record } => {
                let mut v = serde_json::to_value(&record).unwrap_or_else(|_| json!({}));
                v["event"] = json!("command");
                v["approach"] = json!(approach);
                Self::emit(p, &v);
            }
            MotionMsg::FaultCleared(r) => {
                let fed = self.feed(p, Input::FaultCleared(r), now_s);
                if let Some(slot) = self.pending.clear.take() {
                    let v = match fed {
                        Ok(()) => self.status(p),
                        Err(e) => refusal(&e),
                    };
                    Self::answer(p, slot, v);
                }
            }
            MotionMsg::Parked(r) => {
                let v = match r {
                    Ok(()) => json!({"event": "parked", "ok": true, "pose": self.cfg.park_pose}),
                    Err(e) => json!({"event": "parked", "ok": false, "reason": e}),
                };
                Self::emit(p, &v);
            }
            MotionMsg::Alive { cycles, phase } => {
                self.motion_cycles = cycles;
                self.motion_phase = phase;
            }
            MotionMsg::Event { approach, event } => {
                Self::emit(p, &event_json(&event, approach));
                let finished = matches!(event, Event::Finished(_));
                match (approach, &event) {
                    (Some(a), _) => {
                        let _ = self.feed(p, Input::Motion { approach: a, event }, now_s);
                    }
                    // The resting arm's own watch latched a fault.
                    (None, Event::Fault(f)) => {
                        let _ = self.feed(p, Input::Fault(f.to_string()), now_s);
                    }
                    (None, _) => {}
                }
                if finished {
                    // A scan goes on with its next target once the arm rests.
                    let before = self.session.state().clone();
                    let actions = self.session.continue_scan(now_s);
                    if *self.session.state() != before {
                        self.state_event(p, now_s);
                    }
                    for a in actions {
                        self.act(p, a, now_s);
                    }
                }
            }
        }
    }
}

/// The executor's event as the protocol writes it.
#[must_use]
pub fn event_json(e: &Event, approach: Option<u64>) -> Value {
    let mut v = match e {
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
    v["approach"] = json!(approach);
    v
}

/// The `finished` event: the outcome and the arm's feedback summary.
fn finished(o: &Outcome) -> Value {
    let mut v = json!({"event": "finished", "outcome": o.name()});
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
        Outcome::Retracted => v["retracted"] = json!(true),
        Outcome::Faulted(f) => v["fault"] = json!(f.to_string()),
    }
    v
}
