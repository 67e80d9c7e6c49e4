//! The scan session: what the operator may ask for, when, and what the cell
//! does about it — an explicit state machine, pure (no clock of its own, no
//! I/O, no threads: the daemon feeds it inputs with the time and carries
//! out the actions it returns).
//!
//! ```text
//!  Idle ─capture─> Capturing ─> Idle
//!  Idle/Localized ─localize─> Capturing ─> Estimating ─> Localized
//!  Localized ─move/scan─> Approaching(t) [patient check, transit, contact search]
//!     ─> InContact(t) ─> Holding(t) ─> Retracting(t) ─> Localized (next target of a scan)
//!  any ─stop─> Stopped          any ─fault / halt─> Faulted(reason) ─clear_fault─> Localized/Idle
//!  Stopped/Faulted ─retract─> Retracting(t) ─> Stopped/Faulted (the probe backed out)
//! ```
//!
//! Motion is begun only on an operator's `move` or `scan` naming the current
//! localization, while it is younger than `max_localization_age_s`, for
//! targets the localizer placed (one resting on a joint placed from a single
//! view only with the operator's `confirm_single_view`), and only after a
//! fresh depth check finds the patient within `max_displacement_m` of where
//! they were localized. Nothing here re-arms the arm after a fault: only
//! `clear_fault` does, once the motion thread confirms it.
//!
//! Every approach has a number. The motion thread's events carry it, and
//! only the events of the approach the session is waiting for count: a
//! late or duplicated `finished` of an approach a STOP ended can never end
//! the next one. Until the approach it started has finished, the session
//! starts no other (`busy`).

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;

use serde::Serialize;

use crate::motion::events::{Event as MotionEvent, OperatorInput, Outcome, Phase};
use crate::motion::plan::{FixRefusal, TargetFix};

/// The order a scan visits targets in: the front targets, T4, then the
/// mirrors.
pub const PROTOCOL_ORDER: [&str; 6] = ["T1", "T2", "T4", "T1L", "T2L", "T4L"];

/// The patient's posture for a capture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Posture {
    Front,
    Side,
}

/// The session's state, as the operator sees it (`status`, `state` events).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state")]
pub enum State {
    Idle,
    Capturing,
    Estimating,
    /// Targets and overlays ready, awaiting the operator.
    Localized,
    /// Checking the patient, in transit or searching for contact.
    Approaching {
        target: String,
    },
    InContact {
        target: String,
    },
    Holding {
        target: String,
    },
    Retracting {
        target: String,
    },
    /// Latched until `clear_fault`.
    Faulted {
        reason: String,
    },
    /// STOP: the arm is brought to rest (and backed out near the skin).
    Stopped,
}

impl State {
    /// The state's name as the protocol writes it.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Self::Idle => "Idle",
            Self::Capturing => "Capturing",
            Self::Estimating => "Estimating",
            Self::Localized => "Localized",
            Self::Approaching { .. } => "Approaching",
            Self::InContact { .. } => "InContact",
            Self::Holding { .. } => "Holding",
            Self::Retracting { .. } => "Retracting",
            Self::Faulted { .. } => "Faulted",
            Self::Stopped => "Stopped",
        }
    }

    /// An approach is under way (the arm may be moving towards or on the
    /// patient).
    #[must_use]
    pub fn in_motion(&self) -> bool {
        matches!(
            self,
            Self::Approaching { .. }
                | Self::InContact { .. }
                | Self::Holding { .. }
                | Self::Retracting { .. }
        )
    }
}

/// One localization the operator may move on: its id, when its views were
/// captured, and each target as a fix or the reason it is not one.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizationRecord {
    pub id: String,
    pub posture: Posture,
    /// Wall time of the capture (s since the Unix epoch).
    pub captured_at_s: f64,
    pub targets: BTreeMap<String, Result<TargetFix, FixRefusal>>,
}

/// `[session]`-level limits (validated by the daemon's configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionLimits {
    /// A localization older than this is not moved on (s).
    pub max_localization_age_s: f64,
    /// The patient may have moved this much since the localization (m).
    pub max_displacement_m: f64,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_localization_age_s: 30.0,
            max_displacement_m: 0.010,
        }
    }
}

/// An operator's request (the protocol's commands that change the session).
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    Capture {
        posture: Posture,
    },
    Localize {
        posture: Posture,
    },
    Move {
        target: String,
        localization_id: String,
        /// The operator has seen that the target rests on a joint placed
        /// from one view's depth and moves on it anyway.
        confirm_single_view: bool,
    },
    Scan {
        localization_id: String,
        targets: Option<Vec<String>>,
        confirm_single_view: bool,
    },
    Pause,
    Resume,
    Skip,
    Stop,
    /// Freeze the arm now, the retract included.
    Halt,
    Retract,
    ClearFault,
    Shutdown,
}

/// What happened, fed to the session.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    Request(Request),
    /// A `capture` request's frames were taken (or not).
    Captured(Result<(), String>),
    /// A `localize` request's capture was taken; estimation begins.
    CapturedForLocalization(Result<(), String>),
    /// Pose + targets finished.
    Localized(Result<LocalizationRecord, String>),
    /// The fresh depth check before an approach: the largest displacement
    /// of the surface around the target since the localization (m).
    PatientChecked {
        target: String,
        result: Result<f64, String>,
    },
    /// The motion executor's events, with the number of the approach
    /// they belong to.
    Motion {
        approach: u64,
        event: MotionEvent,
    },
    /// The motion thread would not begin approach `approach` (its plan or
    /// the envelope refused it, the arm was not ready, a STOP came since
    /// it was asked, its record could not be journaled); nothing moved.
    ApproachRefused {
        approach: u64,
        kind: String,
        message: String,
    },
    /// The motion thread cleared its latched fault (re-arming the arm), or
    /// why it did not; `Ok(true)`: the probe was below its stand-off and
    /// backs out now, as the approach the clear was given.
    FaultCleared(Result<bool, String>),
    /// A component failed in a way that leaves motion unsafe (a camera
    /// vanished mid-approach, the robot link is gone).
    Fault(String),
}

/// What the daemon must do.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Take both views (a `capture` request).
    Capture { posture: Posture },
    /// Take both views, then estimate and localize.
    Localize { posture: Posture },
    /// Take a fresh depth capture and compare it with the localization's
    /// surface around `fix`.
    CheckPatient { fix: TargetFix },
    /// Begin approach number `approach` (the executor plans and validates
    /// it).
    Approach { fix: TargetFix, approach: u64 },
    /// Back the probe out along the last approach's normal to its
    /// stand-off (the operator's `retract` after a stop or a fault), as
    /// approach number `approach`.
    Recover { approach: u64 },
    /// Clear the motion thread's latched fault and re-arm the arm (backing
    /// a probe left below its stand-off out, as approach `approach`); the
    /// answer comes back as [`Input::FaultCleared`].
    ClearMotionFault { approach: u64 },
    /// Pass an operator input to the running approach.
    Motion(OperatorInput),
    /// Tell the operator (an event line, a journal record).
    Notify(Notice),
    /// Stop accepting requests and exit (after the arm is at rest).
    Exit,
}

/// Something the operator is told that is not a state change.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "notice", rename_all = "snake_case")]
pub enum Notice {
    TargetDone {
        target: String,
        outcome: String,
    },
    TargetSkipped {
        target: String,
        why: String,
    },
    ScanDone {
        visited: Vec<String>,
        skipped: Vec<String>,
    },
    ScanPaused {
        remaining: Vec<String>,
    },
    Refused {
        kind: String,
        message: String,
    },
}

/// Why a request was refused: a stable kind and a message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct Refusal {
    pub kind: &'static str,
    pub message: String,
}

fn refuse(kind: &'static str, message: impl Into<String>) -> Refusal {
    Refusal {
        kind,
        message: message.into(),
    }
}

/// A scan in progress: the targets left, in order.
#[derive(Debug, Clone, PartialEq)]
struct Scan {
    remaining: Vec<String>,
    visited: Vec<String>,
    skipped: Vec<String>,
    paused: bool,
    /// The current approach was aborted by `pause` or `skip`.
    aborting: Option<AbortReason>,
    /// The operator confirmed the single-view targets when the scan began.
    confirmed_single_view: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AbortReason {
    Pause,
    Skip,
}

/// The target whose patient check or approach the session's state
/// describes, and its approach's number.
#[derive(Debug, Clone)]
struct Current {
    fix: TargetFix,
    approach: u64,
}

/// An approach the motion thread was asked for and has not finished.
#[derive(Debug, Clone, PartialEq)]
struct Outstanding {
    approach: u64,
    target: String,
    /// An operator's retract after a stop or a fault: the state it ends in.
    recovery: Option<State>,
}

/// The session.
#[derive(Debug, Clone)]
pub struct Session {
    state: State,
    limits: SessionLimits,
    localization: Option<LocalizationRecord>,
    scan: Option<Scan>,
    /// The target whose patient check or approach the state describes
    /// (cleared by STOP and faults: what the motion thread still reports
    /// of it is bookkeeping only).
    current: Option<Current>,
    /// The approach the motion thread runs or may still run.
    outstanding: Option<Outstanding>,
    /// The number the next approach gets.
    next_approach: u64,
    /// The last target an approach went to (the operator's retract backs
    /// out of it).
    last_target: Option<String>,
    /// A `clear_fault` the motion thread has not answered yet: the approach
    /// number a back-out would take.
    clearing: Option<u64>,
    shutting_down: bool,
}

impl Session {
    #[must_use]
    pub fn new(limits: SessionLimits) -> Self {
        Self {
            state: State::Idle,
            limits,
            localization: None,
            scan: None,
            current: None,
            outstanding: None,
            next_approach: 1,
            last_target: None,
            clearing: None,
            shutting_down: false,
        }
    }

    /// The approach the session's state describes (its number): the one it
    /// checks the patient for, or waits on.
    #[must_use]
    pub fn current_approach(&self) -> Option<u64> {
        self.current.as_ref().map(|c| c.approach)
    }

    /// The approach the motion thread runs or may still run (its number).
    #[must_use]
    pub fn outstanding_approach(&self) -> Option<u64> {
        self.outstanding.as_ref().map(|o| o.approach)
    }

    #[must_use]
    pub fn state(&self) -> &State {
        &self.state
    }

    /// The localization the operator may move on.
    #[must_use]
    pub fn localization(&self) -> Option<&LocalizationRecord> {
        self.localization.as_ref()
    }

    /// The scan's remaining targets, when one is under way.
    #[must_use]
    pub fn scan_remaining(&self) -> Option<&[String]> {
        self.scan.as_ref().map(|s| s.remaining.as_slice())
    }

    #[must_use]
    pub fn shutting_down(&self) -> bool {
        self.shutting_down
    }

    /// Handle one input at wall time `now_s` (s since the Unix epoch).
    /// `Err`: the request is refused and nothing changed.
    pub fn handle(&mut self, input: Input, now_s: f64) -> Result<Vec<Action>, Refusal> {
        match input {
            Input::Request(r) => self.request(r, now_s),
            Input::Captured(r) => Ok(self.captured(r)),
            Input::CapturedForLocalization(r) => Ok(self.captured_for_localization(r)),
            Input::Localized(r) => Ok(self.localized(r)),
            Input::PatientChecked { target, result } => self.patient_checked(&target, result),
            Input::Motion { approach, event } => Ok(self.motion(approach, &event)),
            Input::ApproachRefused {
                approach,
                kind,
                message,
            } => Ok(self.approach_refused(approach, kind, message)),
            Input::FaultCleared(r) => self.fault_cleared(r),
            Input::Fault(why) => Ok(self.fault(why)),
        }
    }

    fn request(&mut self, r: Request, now_s: f64) -> Result<Vec<Action>, Refusal> {
        // STOP and halt are always accepted, whatever the state (shutting
        // down too).
        if r == Request::Stop {
            return Ok(self.stop());
        }
        if r == Request::Halt {
            return Ok(self.halt());
        }
        if self.shutting_down {
            return Err(refuse("shutting_down", "the daemon is shutting down"));
        }
        match r {
            Request::Stop | Request::Halt => unreachable!("handled above"),
            Request::Shutdown => {
                self.shutting_down = true;
                // Whatever may be queued for the arm is cancelled.
                let a = vec![Action::Motion(OperatorInput::Stop), Action::Exit];
                if self.state.in_motion() {
                    self.state = State::Stopped;
                }
                self.current = None;
                self.scan = None;
                Ok(a)
            }
            Request::ClearFault => match &self.state {
                State::Faulted { .. } if self.outstanding.is_some() || self.clearing.is_some() => {
                    Err(refuse(
                        "busy",
                        "the arm is still coming to rest: clear_fault once it has",
                    ))
                }
                State::Faulted { .. } => {
                    let approach = self.new_approach();
                    self.clearing = Some(approach);
                    Ok(vec![Action::ClearMotionFault { approach }])
                }
                s => Err(refuse(
                    "invalid_state",
                    format!("nothing to clear in {}", s.name()),
                )),
            },
            Request::Capture { posture } => {
                self.idle_for("capture")?;
                self.scan = None;
                self.state = State::Capturing;
                Ok(vec![Action::Capture { posture }])
            }
            Request::Localize { posture } => {
                self.idle_for("localize")?;
                self.scan = None;
                self.state = State::Capturing;
                self.localization = None;
                Ok(vec![Action::Localize { posture }])
            }
            Request::Move {
                target,
                localization_id,
                confirm_single_view,
            } => {
                self.idle_for("move")?;
                self.arm_at_rest("move")?;
                let fix = self.fix(&target, &localization_id, now_s)?;
                confirmed(&[&fix], confirm_single_view)?;
                self.scan = None;
                Ok(self.check_patient(fix))
            }
            Request::Scan {
                localization_id,
                targets,
                confirm_single_view,
            } => {
                self.idle_for("scan")?;
                self.arm_at_rest("scan")?;
                let rec = self.current_localization(&localization_id, now_s)?;
                let names: Vec<String> = match targets {
                    Some(t) => {
                        if t.is_empty() {
                            return Err(refuse("bad_request", "a scan needs at least one target"));
                        }
                        let mut seen = std::collections::BTreeSet::new();
                        for n in &t {
                            if !seen.insert(n.as_str()) {
                                return Err(refuse(
                                    "bad_request",
                                    format!("target {n} is listed twice"),
                                ));
                            }
                        }
                        // Protocol order, whatever order they were asked in.
                        let mut t = t;
                        t.sort_by_key(|n| {
                            PROTOCOL_ORDER
                                .iter()
                                .position(|p| p == n)
                                .unwrap_or(usize::MAX)
                        });
                        t
                    }
                    None => PROTOCOL_ORDER
                        .iter()
                        .filter(|n| matches!(rec.targets.get(**n), Some(Ok(_))))
                        .map(|n| (*n).to_owned())
                        .collect(),
                };
                if names.is_empty() {
                    return Err(refuse(
                        "target_refused",
                        "the localization placed no target to scan",
                    ));
                }
                // Every target must be movable now, or the scan is refused.
                let fixes = names
                    .iter()
                    .map(|n| self.fix(n, &localization_id, now_s))
                    .collect::<Result<Vec<_>, _>>()?;
                confirmed(&fixes.iter().collect::<Vec<_>>(), confirm_single_view)?;
                let first = fixes.into_iter().next().expect("non-empty");
                self.scan = Some(Scan {
                    remaining: names[1..].to_vec(),
                    visited: Vec::new(),
                    skipped: Vec::new(),
                    paused: false,
                    aborting: None,
                    confirmed_single_view: confirm_single_view,
                });
                Ok(self.check_patient(first))
            }
            Request::Pause => {
                let Some(scan) = self.scan.as_mut() else {
                    return Err(refuse("invalid_state", "no scan to pause"));
                };
                if scan.paused {
                    return Err(refuse("invalid_state", "the scan is already paused"));
                }
                if self.state.in_motion() && self.outstanding.is_none() {
                    // The patient check still runs: nothing has moved. The
                    // target waits for the resume.
                    return Ok(self.cancel_check(AbortReason::Pause, now_s));
                }
                if self.state.in_motion() {
                    scan.aborting = Some(AbortReason::Pause);
                    Ok(vec![Action::Motion(OperatorInput::Abort)])
                } else {
                    scan.paused = true;
                    let remaining = scan.remaining.clone();
                    Ok(vec![Action::Notify(Notice::ScanPaused { remaining })])
                }
            }
            Request::Resume => {
                let paused = self.scan.as_ref().is_some_and(|s| s.paused);
                if !paused || self.state != State::Localized {
                    return Err(refuse("invalid_state", "no paused scan to resume"));
                }
                self.arm_at_rest("resume")?;
                Ok(self.next_target(now_s))
            }
            Request::Skip => {
                let Some(scan) = self.scan.as_mut() else {
                    return Err(refuse("invalid_state", "no scan to skip in"));
                };
                if self.state.in_motion() && self.outstanding.is_none() {
                    return Ok(self.cancel_check(AbortReason::Skip, now_s));
                }
                if self.state.in_motion() {
                    scan.aborting = Some(AbortReason::Skip);
                    Ok(vec![Action::Motion(OperatorInput::Abort)])
                } else if scan.paused && !scan.remaining.is_empty() {
                    let t = scan.remaining.remove(0);
                    scan.skipped.push(t.clone());
                    Ok(vec![Action::Notify(Notice::TargetSkipped {
                        target: t,
                        why: "skipped by the operator".into(),
                    })])
                } else {
                    Err(refuse("invalid_state", "nothing to skip"))
                }
            }
            Request::Retract => {
                if matches!(
                    self.state,
                    State::InContact { .. } | State::Holding { .. } | State::Approaching { .. }
                ) && self.current.is_some()
                {
                    if self.outstanding.is_none() {
                        // Only the patient check runs: the approach is
                        // called off before anything moves.
                        return Ok(self.cancel_check(AbortReason::Pause, now_s));
                    }
                    if let Some(scan) = self.scan.as_mut() {
                        // A retract ends the scan where it is (paused).
                        scan.aborting = Some(AbortReason::Pause);
                    }
                    return Ok(vec![Action::Motion(OperatorInput::Abort)]);
                }
                // After a stop or a fault the probe may be left below its
                // stand-off: the operator's retract backs it out (the
                // motion thread says whether there is anything to do).
                let recoverable = matches!(
                    self.state,
                    State::Stopped | State::Faulted { .. } | State::Localized | State::Idle
                );
                match (&self.last_target, recoverable, &self.outstanding) {
                    (Some(t), true, None) if self.clearing.is_none() => {
                        let target = t.clone();
                        let approach = self.new_approach();
                        self.outstanding = Some(Outstanding {
                            approach,
                            target: target.clone(),
                            recovery: Some(self.state.clone()),
                        });
                        self.state = State::Retracting { target };
                        Ok(vec![Action::Recover { approach }])
                    }
                    (_, true, Some(_)) => Err(refuse(
                        "busy",
                        "the arm is still coming to rest: retract once it has",
                    )),
                    (None, true, None) => Err(refuse(
                        "nothing_to_retract",
                        "no approach has run: there is nothing to back out of",
                    )),
                    _ => Err(refuse(
                        "invalid_state",
                        format!("nothing to retract from in {}", self.state.name()),
                    )),
                }
            }
        }
    }

    /// Pause, skip or retract while the patient check runs, before any
    /// motion was asked: the check's result will change nothing, the
    /// session rests; a scan pauses with the target first again (pause,
    /// retract) or goes on to its next (skip). (Before, the abort went to a
    /// motion thread with nothing running and was lost: the approach began
    /// once the check came back.)
    fn cancel_check(&mut self, why: AbortReason, now_s: f64) -> Vec<Action> {
        let target = self.current.take().map(|c| c.fix.name);
        self.state = State::Localized;
        let Some(scan) = self.scan.as_mut() else {
            return Vec::new();
        };
        match (why, target) {
            (AbortReason::Skip, Some(t)) => {
                scan.skipped.push(t.clone());
                let mut a = vec![Action::Notify(Notice::TargetSkipped {
                    target: t,
                    why: "skipped by the operator".into(),
                })];
                a.extend(self.next_target(now_s));
                a
            }
            (_, t) => {
                scan.remaining.splice(0..0, t);
                scan.paused = true;
                vec![Action::Notify(Notice::ScanPaused {
                    remaining: scan.remaining.clone(),
                })]
            }
        }
    }

    fn new_approach(&mut self) -> u64 {
        let a = self.next_approach;
        self.next_approach += 1;
        a
    }

    /// Motion is begun only once the last approach has finished (a STOP
    /// leaves the arm winding down for a moment: retracting near the skin).
    fn arm_at_rest(&self, what: &str) -> Result<(), Refusal> {
        match &self.outstanding {
            None => Ok(()),
            Some(o) => Err(refuse(
                "busy",
                format!(
                    "{what}: the arm is still coming to rest from {} (approach {})",
                    o.target, o.approach
                ),
            )),
        }
    }

    /// Requests that start work need a resting session. Once accepted they
    /// end a paused scan (a new scan replaces it).
    fn idle_for(&self, what: &str) -> Result<(), Refusal> {
        if self.clearing.is_some() {
            return Err(refuse(
                "busy",
                format!("{what}: a clear_fault is under way"),
            ));
        }
        match &self.state {
            State::Idle | State::Localized | State::Stopped => Ok(()),
            State::Faulted { reason } => Err(refuse(
                "faulted",
                format!("{what}: motion is faulted ({reason}); clear_fault first"),
            )),
            s => Err(refuse(
                "busy",
                format!("{what}: the session is {}", s.name()),
            )),
        }
    }

    fn current_localization(&self, id: &str, now_s: f64) -> Result<&LocalizationRecord, Refusal> {
        let Some(rec) = &self.localization else {
            return Err(refuse(
                "unknown_localization",
                format!("no localization {id:?}: localize first"),
            ));
        };
        if rec.id != id {
            return Err(refuse(
                "unknown_localization",
                format!("localization {id:?} is not the current one ({:?})", rec.id),
            ));
        }
        let age = now_s - rec.captured_at_s;
        // NaN (an unknown clock) is never fresh.
        let fresh = age <= self.limits.max_localization_age_s;
        if !fresh {
            return Err(refuse(
                "stale_localization",
                format!(
                    "localization {id:?} is {age:.1} s old (at most {:.1} s): localize again",
                    self.limits.max_localization_age_s
                ),
            ));
        }
        Ok(rec)
    }

    fn fix(&self, target: &str, id: &str, now_s: f64) -> Result<TargetFix, Refusal> {
        let rec = self.current_localization(id, now_s)?;
        match rec.targets.get(target) {
            None => Err(refuse(
                "unknown_target",
                format!("localization {id:?} has no target {target:?}"),
            )),
            Some(Err(e)) => Err(refuse("target_refused", e.to_string())),
            Some(Ok(f)) => Ok(f.clone()),
        }
    }

    fn check_patient(&mut self, fix: TargetFix) -> Vec<Action> {
        self.state = State::Approaching {
            target: fix.name.clone(),
        };
        let approach = self.new_approach();
        self.current = Some(Current {
            fix: fix.clone(),
            approach,
        });
        vec![Action::CheckPatient { fix }]
    }

    /// The scan's end, told: what was visited, what was not (the target
    /// under way among the latter).
    fn end_scan(&mut self) -> Option<Action> {
        let current = self.current.as_ref().map(|c| c.fix.name.clone());
        self.scan.take().map(|scan| {
            Action::Notify(Notice::ScanDone {
                visited: scan.visited,
                skipped: scan
                    .skipped
                    .into_iter()
                    .chain(current)
                    .chain(scan.remaining)
                    .collect(),
            })
        })
    }

    fn stop(&mut self) -> Vec<Action> {
        let mut a = vec![Action::Motion(OperatorInput::Stop)];
        a.extend(self.end_scan());
        // What the motion thread still reports of the approach it stops is
        // bookkeeping; nothing of it changes the state from here.
        self.current = None;
        // A fault stays latched: STOP does not clear it.
        if !matches!(self.state, State::Faulted { .. }) {
            self.state = State::Stopped;
        }
        if let Some(o) = self.outstanding.as_mut() {
            if o.recovery.is_some() {
                // The recovery retract goes on (STOP does not cancel a
                // retract); it ends in Stopped now, or the fault.
                if !matches!(o.recovery, Some(State::Faulted { .. })) {
                    o.recovery = Some(State::Stopped);
                }
                if let Some(r) = &o.recovery {
                    self.state = r.clone();
                }
            }
        }
        a
    }

    fn halt(&mut self) -> Vec<Action> {
        self.clearing = None;
        let mut a = vec![Action::Motion(OperatorInput::Halt)];
        a.extend(self.end_scan());
        self.current = None;
        let reason =
            "halted by the operator: the arm is frozen where it is; clear_fault re-arms it";
        if let Some(o) = self.outstanding.as_mut() {
            o.recovery = None;
        }
        if !matches!(self.state, State::Faulted { .. }) {
            self.state = State::Faulted {
                reason: reason.into(),
            };
        }
        a
    }

    fn fault(&mut self, why: String) -> Vec<Action> {
        let a = vec![Action::Motion(OperatorInput::Stop)];
        self.scan = None;
        self.current = None;
        if let Some(o) = self.outstanding.as_mut() {
            o.recovery = None;
        }
        self.state = State::Faulted { reason: why };
        a
    }

    fn fault_cleared(&mut self, r: Result<bool, String>) -> Result<Vec<Action>, Refusal> {
        let Some(approach) = self.clearing.take() else {
            return Ok(Vec::new());
        };
        match r {
            Ok(backing_out) if matches!(self.state, State::Faulted { .. }) => {
                let rest = if self.localization.is_some() {
                    State::Localized
                } else {
                    State::Idle
                };
                match (backing_out, &self.last_target) {
                    (true, Some(t)) => {
                        // Re-armed with the probe below its stand-off: it
                        // backs out first, then the session rests.
                        let target = t.clone();
                        self.outstanding = Some(Outstanding {
                            approach,
                            target: target.clone(),
                            recovery: Some(rest),
                        });
                        self.state = State::Retracting { target };
                    }
                    _ => self.state = rest,
                }
                Ok(Vec::new())
            }
            Ok(_) => Ok(Vec::new()),
            Err(e) => Err(refuse("clear_refused", e)),
        }
    }

    fn captured(&mut self, r: Result<(), String>) -> Vec<Action> {
        if self.state != State::Capturing {
            return Vec::new(); // a STOP or fault came first
        }
        match r {
            Ok(()) => {
                self.state = if self.localization.is_some() {
                    State::Localized
                } else {
                    State::Idle
                };
                Vec::new()
            }
            Err(e) => self.soft_failure("capture_failed", e),
        }
    }

    fn captured_for_localization(&mut self, r: Result<(), String>) -> Vec<Action> {
        if self.state != State::Capturing {
            return Vec::new();
        }
        match r {
            Ok(()) => {
                self.state = State::Estimating;
                Vec::new()
            }
            Err(e) => self.soft_failure("capture_failed", e),
        }
    }

    fn localized(&mut self, r: Result<LocalizationRecord, String>) -> Vec<Action> {
        if !matches!(self.state, State::Estimating | State::Capturing) {
            return Vec::new();
        }
        match r {
            Ok(rec) => {
                self.localization = Some(rec);
                self.scan = None;
                self.state = State::Localized;
                Vec::new()
            }
            Err(e) => self.soft_failure("localization_failed", e),
        }
    }

    /// A capture or localization that failed leaves the arm untouched: the
    /// session rests again and the operator is told.
    fn soft_failure(&mut self, kind: &str, e: String) -> Vec<Action> {
        self.state = if self.localization.is_some() {
            State::Localized
        } else {
            State::Idle
        };
        vec![Action::Notify(Notice::Refused {
            kind: kind.into(),
            message: e,
        })]
    }

    fn patient_checked(
        &mut self,
        target: &str,
        r: Result<f64, String>,
    ) -> Result<Vec<Action>, Refusal> {
        let waiting = matches!(&self.state, State::Approaching { target: t } if t == target)
            && self.current.as_ref().is_some_and(|c| c.fix.name == target)
            && self.outstanding.is_none();
        if !waiting {
            return Ok(Vec::new()); // a STOP or fault came first
        }
        let Current { fix, approach } = self.current.clone().expect("checked");
        let moved = match r {
            Ok(d) if d.is_finite() && d <= self.limits.max_displacement_m => None,
            Ok(d) => Some(refuse(
                "patient_moved",
                format!(
                    "the surface around {target} moved {:.1} mm since the localization (at most {:.1} mm): localize again",
                    d * 1e3,
                    self.limits.max_displacement_m * 1e3
                ),
            )),
            Err(e) => Some(refuse(
                "patient_unverified",
                format!("the patient check before {target} failed: {e}"),
            )),
        };
        if let Some(r) = moved {
            // The localization no longer describes the patient.
            self.localization = None;
            self.scan = None;
            self.current = None;
            self.state = State::Idle;
            return Err(r);
        }
        self.outstanding = Some(Outstanding {
            approach,
            target: fix.name.clone(),
            recovery: None,
        });
        self.last_target = Some(fix.name.clone());
        Ok(vec![Action::Approach { fix, approach }])
    }

    fn approach_refused(&mut self, approach: u64, kind: String, message: String) -> Vec<Action> {
        if self
            .outstanding
            .as_ref()
            .is_none_or(|o| o.approach != approach)
        {
            return Vec::new(); // not the one asked for last: nothing to undo
        }
        let o = self.outstanding.take().expect("checked");
        let ours = self
            .current
            .as_ref()
            .is_some_and(|c| c.approach == approach);
        if let Some(back) = o.recovery {
            // The operator's retract had nothing to do, or could not.
            self.state = back;
        } else if ours {
            self.current = None;
            self.scan = None;
            self.state = State::Localized;
        }
        vec![Action::Notify(Notice::Refused { kind, message })]
    }

    fn motion(&mut self, approach: u64, e: &MotionEvent) -> Vec<Action> {
        // Only the approach the session asked for last counts: anything
        // else is late or duplicated.
        let Some(o) = self.outstanding.clone().filter(|o| o.approach == approach) else {
            return Vec::new();
        };
        let ours = self
            .current
            .as_ref()
            .is_some_and(|c| c.approach == approach);
        let target = o.target.clone();
        match e {
            MotionEvent::Phase { phase, .. } => {
                if !ours || matches!(self.state, State::Faulted { .. } | State::Stopped) {
                    return Vec::new();
                }
                match phase {
                    Phase::Transit | Phase::ContactSearch => {
                        self.state = State::Approaching { target };
                    }
                    Phase::Hold => self.state = State::Holding { target },
                    Phase::Retract => self.state = State::Retracting { target },
                    Phase::Idle
                    | Phase::Stopping
                    | Phase::Halting
                    | Phase::Done
                    | Phase::Faulted => {}
                }
                Vec::new()
            }
            MotionEvent::Contact { .. } => {
                if ours && self.state.in_motion() {
                    self.state = State::InContact { target };
                }
                Vec::new()
            }
            MotionEvent::Fault(f) => {
                // A fault latches whatever the session thought.
                self.scan = None;
                self.current = None;
                if let Some(o) = self.outstanding.as_mut() {
                    o.recovery = None;
                }
                self.state = State::Faulted {
                    reason: f.to_string(),
                };
                Vec::new()
            }
            MotionEvent::Warning(_) => Vec::new(),
            MotionEvent::Finished(out) => self.finished(&o, ours, out),
        }
    }

    fn finished(&mut self, o: &Outstanding, ours: bool, out: &Outcome) -> Vec<Action> {
        self.outstanding = None;
        let target = o.target.as_str();
        let mut a = vec![Action::Notify(Notice::TargetDone {
            target: target.to_owned(),
            outcome: out.name().into(),
        })];
        if let Outcome::Faulted(f) = out {
            self.current = None;
            self.scan = None;
            self.state = State::Faulted {
                reason: f.to_string(),
            };
            return a;
        }
        if let Some(back) = &o.recovery {
            // The operator's retract ended: back where it was asked.
            self.state = back.clone();
            return a;
        }
        if !ours {
            // STOP (or a fault, told already) ended this approach for the
            // session; the arm has come to rest now.
            return a;
        }
        self.current = None;
        let o = out;
        match o {
            Outcome::Faulted(_) => unreachable!("handled above"),
            Outcome::Stopped { .. } => {
                self.scan = None;
                if !matches!(self.state, State::Faulted { .. }) {
                    self.state = State::Stopped;
                }
                return a;
            }
            _ => {}
        }
        if matches!(self.state, State::Faulted { .. } | State::Stopped) {
            self.scan = None;
            return a;
        }
        self.state = State::Localized;
        let Some(scan) = self.scan.as_mut() else {
            return a;
        };
        match (o, scan.aborting.take()) {
            (Outcome::Aborted { .. }, Some(AbortReason::Pause)) => {
                // The target is visited again on resume.
                scan.remaining.insert(0, target.to_owned());
                scan.paused = true;
                a.push(Action::Notify(Notice::ScanPaused {
                    remaining: scan.remaining.clone(),
                }));
                return a;
            }
            (Outcome::Aborted { .. }, _) => scan.skipped.push(target.to_owned()),
            (Outcome::NoContact { .. }, _) => {
                scan.skipped.push(target.to_owned());
                a.push(Action::Notify(Notice::TargetSkipped {
                    target: target.to_owned(),
                    why: "no contact where the surface was localized".into(),
                }));
            }
            _ => scan.visited.push(target.to_owned()),
        }
        a
    }

    /// After a target of a scan: the next one (its patient check), or the
    /// scan's end. Called by the daemon once the arm rests
    /// ([`Session::continue_scan`]) and by `resume`.
    fn next_target(&mut self, now_s: f64) -> Vec<Action> {
        let Some(scan) = self.scan.as_mut() else {
            return Vec::new();
        };
        scan.paused = false;
        if scan.remaining.is_empty() {
            let scan = self.scan.take().expect("present");
            return vec![Action::Notify(Notice::ScanDone {
                visited: scan.visited,
                skipped: scan.skipped,
            })];
        }
        let next = scan.remaining.remove(0);
        let id = self
            .localization
            .as_ref()
            .map(|r| r.id.clone())
            .unwrap_or_default();
        let confirm = scan.confirmed_single_view;
        match self
            .fix(&next, &id, now_s)
            .and_then(|f| confirmed(&[&f], confirm).map(|()| f))
        {
            Ok(fix) => self.check_patient(fix),
            Err(r) => {
                // The localization went stale during the scan: it ends.
                let scan = self.scan.take().expect("present");
                let mut skipped = scan.skipped;
                skipped.push(next);
                skipped.extend(scan.remaining);
                vec![
                    Action::Notify(Notice::Refused {
                        kind: r.kind.into(),
                        message: r.message,
                    }),
                    Action::Notify(Notice::ScanDone {
                        visited: scan.visited,
                        skipped,
                    }),
                ]
            }
        }
    }

    /// Once an approach of a scan has finished and the arm rests: go on
    /// with the next target unless the scan is paused.
    pub fn continue_scan(&mut self, now_s: f64) -> Vec<Action> {
        if self.state != State::Localized
            || self.outstanding.is_some()
            || self.scan.as_ref().is_none_or(|s| s.paused)
        {
            return Vec::new();
        }
        self.next_target(now_s)
    }
}

/// A target resting on a joint placed from one view's depth needs the
/// operator's word: its joint's depth under the skin is the mirror joint's
/// measurement or the population's assumed value, not a triangulation.
fn confirmed(fixes: &[&TargetFix], confirm: bool) -> Result<(), Refusal> {
    if confirm {
        return Ok(());
    }
    let single: Vec<String> = fixes
        .iter()
        .filter(|f| !f.single_view_inputs.is_empty())
        .map(|f| format!("{} (on {})", f.name, f.single_view_inputs.join(", ")))
        .collect();
    if single.is_empty() {
        return Ok(());
    }
    Err(refuse(
        "needs_confirmation",
        format!(
            "{} rest on joints placed from one view's depth only: check them on the page, then send confirm_single_view: true",
            single.join(", ")
        ),
    ))
}
