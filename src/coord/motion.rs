//! The motion loop's logic, stepped by its owner (the daemon's motion
//! thread, or the simulation): the executor, the STOP epochs, the plan that
//! waits for its journal record, the shutdown's retract and park. No clock
//! but the controller's timestamps, no threads, no channels: the owner
//! calls [`MotionLoop::signal`] when the stop epoch moves, hands it each
//! command with the epoch current as it runs it, calls
//! [`MotionLoop::cycle`] once per control cycle, and delivers what comes
//! out.
//!
//! One ordered way for intent to reach the arm: every command carries the
//! stop epoch it was issued under, and one issued before a STOP that this
//! loop has seen is dropped, typed (`Dropped`) — so an approach queued just
//! before a STOP cannot run after it. A STOP is one epoch however many
//! paths carry it; it is acted on once (and at most one driver stop a cycle
//! on a resting arm, so a flood cannot starve the state reads).

use serde::Serialize;

use pleura_robot::{Lifecycle, MotionStatus, Payload, Robot, RobotState};

use crate::motion::envelope::{ToolPose, ValidatedMove};
use crate::motion::events::{Command, Event, MotionError, Observation, OperatorInput, Phase, Step};
use crate::motion::executor::Executor;
use crate::motion::plan::{plan_park, ApproachPlan, ParkConfig, TargetFix};
use crate::motion::resume::{resume, LastApproach, Resume};
use crate::motion::runner::apply;

/// Stop the arm outside a run (the parking's end), reported like every
/// command.
fn stop_reported(robot: &mut dyn Robot, out: &mut Vec<MotionMsg>) {
    match robot.stop() {
        Ok(()) => out.push(MotionMsg::Commanded {
            approach: None,
            record: CommandRecord::of(&Command::Stop),
        }),
        Err(e) => out.push(MotionMsg::Fault(format!(
            "the arm did not take a stop: {e}"
        ))),
    }
}

/// A plan waits this long (controller time) for its record to commit
/// before it is dropped (s).
pub const PLAN_COMMIT_TIMEOUT_S: f64 = 5.0;
/// Reads failing this many cycles in a row at rest is a robot fault.
pub const IDLE_READ_FAILURES: u32 = 50;
/// The loop's heartbeat, every this many cycles.
pub const ALIVE_EVERY: u64 = 250;
/// Force and tool pose are reported this often (s, controller time).
const REPORT_EVERY_S: f64 = 0.1;
/// Below this speed the arm rests (m/s).
const AT_REST_MPS: f64 = 1e-3;

/// The arm as the loop drives it: a driver, plus what only a simulated arm
/// needs (where the replayed patient lies).
pub trait Arm {
    fn robot(&mut self) -> &mut dyn Robot;
    /// A simulated arm's patient at `fix` before an approach (a real arm
    /// has a real patient: nothing to do).
    fn place_patient(&mut self, fix: &TargetFix) -> Result<(), String>;
}

/// What the motion loop is asked. Every command that can move the arm
/// carries the stop epoch it was issued under.
#[derive(Debug, Clone)]
pub enum MotionCmd {
    /// Plan approach number `approach` to `fix`; nothing moves until
    /// [`MotionCmd::Go`] says its record has committed.
    Approach {
        approach: u64,
        fix: TargetFix,
        /// Wall time for the localization's age (s since the Unix epoch).
        now_s: f64,
        epoch: u64,
    },
    /// The plan's record is on disk: begin.
    Go { approach: u64, epoch: u64 },
    /// The plan's record could not be written: forget it.
    Cancel { approach: u64 },
    /// End the running approach in a controlled way (pause, skip, retract).
    Abort { approach: u64, epoch: u64 },
    /// The operator's retract after a stop or a fault, as approach number
    /// `approach`.
    Recover { approach: u64, epoch: u64 },
    /// The operator cleared the fault: the executor may begin again, a
    /// driver that lost its activation is re-armed, and a probe left below
    /// its stand-off is backed out to it (as approach `approach`).
    ClearFault { approach: u64 },
    /// Bring the arm to rest (backed out, parked) and end.
    Shutdown,
}

impl MotionCmd {
    /// The epoch it was issued under, for those that can move the arm.
    #[must_use]
    pub fn epoch(&self) -> Option<u64> {
        match self {
            Self::Approach { epoch, .. }
            | Self::Go { epoch, .. }
            | Self::Abort { epoch, .. }
            | Self::Recover { epoch, .. } => Some(*epoch),
            Self::Cancel { .. } | Self::ClearFault { .. } | Self::Shutdown => None,
        }
    }

    /// The command's name in logs and the journal.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Self::Approach { .. } => "approach",
            Self::Go { .. } => "go",
            Self::Cancel { .. } => "cancel",
            Self::Abort { .. } => "abort",
            Self::Recover { .. } => "recover",
            Self::ClearFault { .. } => "clear_fault",
            Self::Shutdown => "shutdown",
        }
    }

    fn approach(&self) -> Option<u64> {
        match self {
            Self::Approach { approach, .. }
            | Self::Go { approach, .. }
            | Self::Cancel { approach }
            | Self::Abort { approach, .. }
            | Self::Recover { approach, .. }
            | Self::ClearFault { approach } => Some(*approach),
            Self::Shutdown => None,
        }
    }
}

/// A command as the journal keeps it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommandRecord {
    pub command: &'static str,
    /// Transit, approach or retract (a linear move).
    #[serde(rename = "move")]
    pub kind: Option<&'static str>,
    /// Where it goes (a contact search: its deepest pose), base frame,
    /// `[x, y, z, rx, ry, rz]`.
    pub pose: Option<[f64; 6]>,
    pub speed_mps: Option<f64>,
}

impl CommandRecord {
    #[must_use]
    pub fn of(c: &Command) -> Self {
        let (command, kind, pose, speed_mps) = match c {
            Command::Linear(m) => (
                "linear",
                Some(match m.kind() {
                    crate::motion::envelope::MoveKind::Transit => "transit",
                    crate::motion::envelope::MoveKind::Approach => "approach",
                    crate::motion::envelope::MoveKind::Retract => "retract",
                }),
                Some(m.target_pose6()),
                Some(m.speed_mps()),
            ),
            Command::Contact(m) => (
                "contact",
                None,
                Some(m.deepest_pose6()),
                Some(m.speed_mps()),
            ),
            Command::Stop => ("stop", None, None, None),
            Command::Halt => ("halt", None, None, None),
            Command::ZeroFt => ("zero_ft_sensor", None, None, None),
        };
        Self {
            command,
            kind,
            pose,
            speed_mps,
        }
    }
}

/// What the motion loop reports.
#[derive(Debug, Clone)]
pub enum MotionMsg {
    /// Approach `approach` is planned: these are the commands it will send
    /// towards the patient. Journal them, then [`MotionCmd::Go`].
    Planned {
        approach: u64,
        target: String,
        commands: Vec<CommandRecord>,
    },
    /// Approach (or recovery) `approach` began.
    Begun { approach: u64, target: String },
    /// It was not begun; nothing moved.
    Refused {
        approach: u64,
        kind: &'static str,
        message: String,
    },
    /// A command issued before a STOP this loop has acted on: dropped.
    Dropped {
        command: &'static str,
        approach: Option<u64>,
        epoch: u64,
        stop_epoch: u64,
    },
    /// Every STOP up to this epoch has been acted on: nothing issued before
    /// it will reach the arm.
    StopActed { epoch: u64 },
    /// The executor's events, with the approach they belong to (`None`:
    /// the resting arm's own watch, e.g. a force over the limit at rest).
    Event { approach: Option<u64>, event: Event },
    /// The tool force (10 Hz while an approach runs).
    Force { force_n: f64, at_s: f64 },
    /// Where the tool is (10 Hz while an approach runs).
    Tcp { pose: [f64; 6], at_s: f64 },
    /// The arm cannot be seen or re-armed.
    Fault(String),
    /// A command reached the driver (journaled; `approach` it belongs to).
    Commanded {
        approach: Option<u64>,
        record: CommandRecord,
    },
    /// The `clear_fault`'s answer: `Ok(true)` when the probe was below its
    /// stand-off and now backs out (its approach's `Begun` came first).
    FaultCleared(Result<bool, String>),
    /// Parking at shutdown ended: `Ok` at the park pose, or why not.
    Parked(Result<(), String>),
    /// The heartbeat.
    Alive { cycles: u64, phase: Phase },
}

#[derive(Debug, Clone)]
struct Planned {
    approach: u64,
    plan: ApproachPlan,
    epoch: u64,
    at_s: f64,
}

/// The shutdown's progress.
#[derive(Debug, Clone, PartialEq)]
enum Shutdown {
    No,
    /// Asked: waiting for the run to end, then back out, then park.
    Asked,
    /// Backing out below the stand-off before parking.
    BackingOut,
    Parking {
        legs: Vec<ValidatedMove>,
        leg: usize,
        deadline_s: Option<f64>,
    },
    Done,
}

/// An arm a start could not explain, and the journal's last approach it
/// is judged against again.
#[derive(Debug, Clone)]
struct Unexplained {
    last: Option<LastApproach>,
}

/// The motion loop.
pub struct MotionLoop {
    exec: Executor,
    park: ParkConfig,
    payload: Payload,
    /// The last stop and halt epochs acted on.
    acted_epoch: u64,
    acted_halt: u64,
    planned: Option<Planned>,
    /// The approach the executor runs (its events carry it).
    running: Option<u64>,
    shutdown: Shutdown,
    /// A driver stop went out since the last state read.
    stopped_this_cycle: bool,
    cycles: u64,
    read_failures: u32,
    last_report_s: f64,
    last_s: f64,
    /// The start found the arm where nothing explains it: judged again
    /// (against the journal's last approach) at `clear_fault`.
    unexplained: Option<Unexplained>,
}

impl MotionLoop {
    #[must_use]
    pub fn new(exec: Executor, park: ParkConfig, payload: Payload) -> Self {
        Self {
            exec,
            park,
            payload,
            acted_epoch: 0,
            acted_halt: 0,
            planned: None,
            running: None,
            shutdown: Shutdown::No,
            stopped_this_cycle: false,
            cycles: 0,
            read_failures: 0,
            last_report_s: f64::NEG_INFINITY,
            last_s: f64::NAN,
            unexplained: None,
        }
    }

    /// The executor (for status and tests).
    #[must_use]
    pub fn executor(&self) -> &Executor {
        &self.exec
    }

    /// The phase now (parking counts as transit).
    #[must_use]
    pub fn phase(&self) -> Phase {
        match self.shutdown {
            Shutdown::Parking { .. } => Phase::Transit,
            _ => self.exec.phase(),
        }
    }

    /// The approach the executor runs, if any.
    #[must_use]
    pub fn running(&self) -> Option<u64> {
        self.running
    }

    /// A plan waits for its record.
    #[must_use]
    pub fn planned(&self) -> Option<u64> {
        self.planned.as_ref().map(|p| p.approach)
    }

    /// The stop epoch acted on last.
    #[must_use]
    pub fn acted_epoch(&self) -> u64 {
        self.acted_epoch
    }

    /// Cycles run.
    #[must_use]
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// The shutdown is over: the arm rests (backed out and parked, or why
    /// not was said) and the driver is shut down.
    #[must_use]
    pub fn done(&self) -> bool {
        self.shutdown == Shutdown::Done
    }

    /// The arm was armed (activated) by the owner: give the controller the
    /// payload, then zero the force sensor where the tool rests (again at
    /// each stand-off, before each contact search). A failure is a fault
    /// to report.
    pub fn armed(&mut self, arm: &mut dyn Arm, out: &mut Vec<MotionMsg>) {
        if !self.payload_set(arm, out) {
            return;
        }
        match arm.robot().zero_ft_sensor() {
            // Journaled like every command that reached the arm.
            Ok(()) => out.push(MotionMsg::Commanded {
                approach: None,
                record: CommandRecord::of(&Command::ZeroFt),
            }),
            Err(e) => out.push(MotionMsg::Fault(format!(
                "the force sensor could not be zeroed: {e}"
            ))),
        }
    }

    /// The payload given to the controller (`false`: refused, reported).
    fn payload_set(&mut self, arm: &mut dyn Arm, out: &mut Vec<MotionMsg>) -> bool {
        if let Err(e) = arm.robot().set_payload(&self.payload) {
            out.push(MotionMsg::Fault(format!(
                "the controller refused the payload: {e}"
            )));
            return false;
        }
        true
    }

    /// The start, before anything is commanded and instead of [`armed`]:
    /// the arm's first reading against the journal's last approach
    /// ([`crate::motion::resume`]). Clear: armed as usual. The probe below
    /// that approach's stand-off (a crash, a kill, a power cut mid-scan):
    /// the payload only — the sensor is not zeroed while pressed on the
    /// patient — and the fault `interrupted_in_contact`, whose
    /// `clear_fault` retracts along the normal before anything else.
    /// Unexplained: the fault `arm_unexplained`, and pleura does not move
    /// it.
    ///
    /// [`armed`]: MotionLoop::armed
    pub fn start(
        &mut self,
        arm: &mut dyn Arm,
        last: Option<LastApproach>,
        out: &mut Vec<MotionMsg>,
    ) {
        let s = match arm.robot().read_state() {
            Ok(s) => s,
            Err(e) => {
                self.unexplained = Some(Unexplained { last });
                return out.push(MotionMsg::Fault(format!(
                    "arm_unexplained: the arm cannot be read at start ({e}): nothing moves until it is, and clear_fault"
                )));
            }
        };
        match self.judge(last.as_ref(), &s) {
            Resume::Clear => self.armed(arm, out),
            Resume::InContact {
                plan,
                below_m,
                force_n,
            } => {
                let target = plan.target.clone();
                self.exec.resume_interrupted(*plan);
                self.payload_set(arm, out);
                out.push(MotionMsg::Fault(format!(
                    "interrupted_in_contact: the probe is {:.0} mm below {target}'s stand-off ({force_n:.1} N) as the daemon starts: clear_fault retracts it along the normal to the stand-off before anything else",
                    below_m * 1e3
                )));
            }
            Resume::Unexplained(why) => {
                self.unexplained = Some(Unexplained { last });
                self.payload_set(arm, out);
                out.push(MotionMsg::Fault(format!(
                    "arm_unexplained: {why}: pleura will not move it; free it on the teach pendant, then clear_fault"
                )));
            }
        }
    }

    fn judge(&self, last: Option<&LastApproach>, s: &RobotState) -> Resume {
        resume(
            last,
            &ToolPose::from_pose6(&s.tcp_pose),
            s.force_n(),
            self.exec.envelope(),
            self.exec.config(),
        )
    }

    /// `clear_fault` after an unexplained start: the arm judged again
    /// (freed on the pendant: clear; now on the approach's axis: its
    /// retract planned; still unexplained: refused).
    fn judged_again(&mut self, arm: &mut dyn Arm) -> Result<(), String> {
        let Some(Unexplained { last }) = self.unexplained.clone() else {
            return Ok(());
        };
        let s = arm
            .robot()
            .read_state()
            .map_err(|e| format!("the arm cannot be read: {e}"))?;
        match self.judge(last.as_ref(), &s) {
            Resume::Clear => {}
            Resume::InContact { plan, .. } => self.exec.resume_interrupted(*plan),
            Resume::Unexplained(why) => {
                return Err(format!(
                    "{why}: pleura will not move it; free it on the teach pendant first"
                ))
            }
        }
        self.unexplained = None;
        Ok(())
    }

    /// The stop epoch is `epoch` and the halt epoch `halt` (both only ever
    /// grow): act on a new one once, at once. Whatever waits (a plan) and
    /// whatever was issued before it is dropped; the parking stops.
    pub fn signal(&mut self, arm: &mut dyn Arm, epoch: u64, halt: u64, out: &mut Vec<MotionMsg>) {
        let new_halt = halt > self.acted_halt;
        let new_stop = epoch > self.acted_epoch;
        if !(new_halt || new_stop) {
            return;
        }
        if new_halt {
            self.acted_halt = halt;
            let step = self.exec.step(&Observation::NoRead, OperatorInput::Halt);
            self.carry_out(arm, step, out);
        } else if self.exec.phase() != Phase::Idle || !self.stopped_this_cycle {
            // (A resting arm is sent one stop a cycle, however many come.)
            let step = self.exec.step(&Observation::NoRead, OperatorInput::Stop);
            self.carry_out(arm, step, out);
        }
        self.acted_epoch = self.acted_epoch.max(epoch);
        if let Some(p) = self.planned.take() {
            out.push(MotionMsg::Dropped {
                command: "approach",
                approach: Some(p.approach),
                epoch: p.epoch,
                stop_epoch: self.acted_epoch,
            });
        }
        if let Shutdown::Parking { .. } = self.shutdown {
            stop_reported(arm.robot(), out);
            out.push(MotionMsg::Parked(Err("STOP while parking".into())));
            self.finish_shutdown(arm);
        }
        out.push(MotionMsg::StopActed {
            epoch: self.acted_epoch,
        });
    }

    /// The arm cannot be reported on (the owner could not deliver a
    /// message): stop it, it would be moving with nobody watching.
    pub fn unwatched(&mut self, arm: &mut dyn Arm, out: &mut Vec<MotionMsg>) {
        let step = self.exec.step(&Observation::NoRead, OperatorInput::Stop);
        self.carry_out(arm, step, out);
    }

    /// One command; `epoch_now` is the stop epoch as the owner reads it
    /// just before (a command issued before it is dropped).
    pub fn command(
        &mut self,
        arm: &mut dyn Arm,
        cmd: MotionCmd,
        epoch_now: u64,
        out: &mut Vec<MotionMsg>,
    ) {
        let current = epoch_now.max(self.acted_epoch);
        if let Some(e) = cmd.epoch() {
            if e < current {
                out.push(MotionMsg::Dropped {
                    command: cmd.name(),
                    approach: cmd.approach(),
                    epoch: e,
                    stop_epoch: current,
                });
                return;
            }
        }
        if self.shutdown != Shutdown::No
            && matches!(
                cmd,
                MotionCmd::Approach { .. } | MotionCmd::Go { .. } | MotionCmd::Recover { .. }
            )
        {
            out.push(MotionMsg::Refused {
                approach: cmd.approach().unwrap_or(0),
                kind: "shutting_down",
                message: "the daemon is shutting down".into(),
            });
            return;
        }
        match cmd {
            MotionCmd::Approach {
                approach,
                fix,
                now_s,
                epoch,
            } => self.plan(arm, approach, &fix, now_s, epoch, out),
            MotionCmd::Go { approach, .. } => self.go(arm, approach, out),
            MotionCmd::Cancel { approach } => {
                if self
                    .planned
                    .as_ref()
                    .is_some_and(|p| p.approach == approach)
                {
                    self.planned = None;
                }
            }
            MotionCmd::Abort { approach, .. } => {
                if self.running == Some(approach) {
                    let step = self.exec.step(&Observation::NoRead, OperatorInput::Abort);
                    self.carry_out(arm, step, out);
                }
            }
            MotionCmd::Recover { approach, .. } => self.recover(arm, approach, out),
            MotionCmd::ClearFault { approach } => {
                let r = self
                    .judged_again(arm)
                    .and_then(|()| self.clear_fault(arm))
                    .map(|()| {
                        // Below a stand-off it backs out first, the sensor
                        // not zeroed while pressed on the patient (it is
                        // at the next stand-off, before the next search).
                        if self.below_standoff(arm) {
                            self.payload_set(arm, out);
                            self.back_out(arm, approach, out)
                        } else {
                            self.armed(arm, out);
                            false
                        }
                    });
                out.push(MotionMsg::FaultCleared(r));
            }
            MotionCmd::Shutdown => {
                if self.shutdown == Shutdown::No {
                    self.shutdown = Shutdown::Asked;
                }
                if let Some(p) = self.planned.take() {
                    out.push(MotionMsg::Refused {
                        approach: p.approach,
                        kind: "shutting_down",
                        message: "the daemon is shutting down".into(),
                    });
                }
            }
        }
    }

    fn refuse(out: &mut Vec<MotionMsg>, approach: u64, e: &MotionError) {
        let kind = match e {
            MotionError::Plan(_) => "plan_refused",
            MotionError::Faulted(_) => "faulted",
            MotionError::Busy => "busy",
            MotionError::NotReady(_) => "robot_not_ready",
            MotionError::NothingToRetract(_) => "nothing_to_retract",
        };
        out.push(MotionMsg::Refused {
            approach,
            kind,
            message: e.to_string(),
        });
    }

    fn plan(
        &mut self,
        arm: &mut dyn Arm,
        approach: u64,
        fix: &TargetFix,
        now_s: f64,
        epoch: u64,
        out: &mut Vec<MotionMsg>,
    ) {
        if self.planned.is_some() || self.running.is_some() {
            return Self::refuse(out, approach, &MotionError::Busy);
        }
        let Some(s) = Self::state_for(arm, approach, out) else {
            return;
        };
        if let Err(e) = arm.place_patient(fix) {
            return out.push(MotionMsg::Refused {
                approach,
                kind: "robot",
                message: e,
            });
        }
        match self.exec.plan(fix, &s, now_s) {
            Ok(plan) => {
                let mut commands: Vec<CommandRecord> = plan
                    .transit
                    .iter()
                    .map(|m| CommandRecord::of(&Command::Linear(*m)))
                    .collect();
                commands.push(CommandRecord::of(&Command::ZeroFt));
                commands.push(CommandRecord::of(&Command::Contact(plan.contact)));
                out.push(MotionMsg::Planned {
                    approach,
                    target: plan.target.clone(),
                    commands,
                });
                self.planned = Some(Planned {
                    approach,
                    plan,
                    epoch,
                    at_s: s.timestamp_s,
                });
            }
            Err(e) => Self::refuse(out, approach, &e),
        }
    }

    fn go(&mut self, arm: &mut dyn Arm, approach: u64, out: &mut Vec<MotionMsg>) {
        let Some(p) = self.planned.take_if(|p| p.approach == approach) else {
            return out.push(MotionMsg::Refused {
                approach,
                kind: "not_planned",
                message: format!("approach {approach} has no plan waiting"),
            });
        };
        let Some(s) = Self::state_for(arm, approach, out) else {
            return;
        };
        let target = p.plan.target.clone();
        match self.exec.start(p.plan, &s) {
            Ok(step) => {
                self.running = Some(approach);
                out.push(MotionMsg::Begun { approach, target });
                self.carry_out(arm, step, out);
            }
            Err(e) => Self::refuse(out, approach, &e),
        }
    }

    /// The arm's state for `approach`'s request; `None` (refused, typed
    /// `robot`) when it cannot be read.
    fn state_for(arm: &mut dyn Arm, approach: u64, out: &mut Vec<MotionMsg>) -> Option<RobotState> {
        match arm.robot().read_state() {
            Ok(s) => Some(s),
            Err(e) => {
                out.push(MotionMsg::Refused {
                    approach,
                    kind: "robot",
                    message: format!("the arm cannot be read: {e}"),
                });
                None
            }
        }
    }

    /// A retract began as approach `approach` (towards the last plan's
    /// target): said, and its first step carried out.
    fn retract_begun(
        &mut self,
        arm: &mut dyn Arm,
        approach: u64,
        step: Step,
        out: &mut Vec<MotionMsg>,
    ) {
        self.running = Some(approach);
        let target = self
            .exec
            .last_plan()
            .map_or_else(String::new, |p| p.target.clone());
        out.push(MotionMsg::Begun { approach, target });
        self.carry_out(arm, step, out);
    }

    fn recover(&mut self, arm: &mut dyn Arm, approach: u64, out: &mut Vec<MotionMsg>) {
        if self.planned.is_some() || self.running.is_some() {
            return Self::refuse(out, approach, &MotionError::Busy);
        }
        let Some(s) = Self::state_for(arm, approach, out) else {
            return;
        };
        match self.exec.begin_retract(&s) {
            Ok(step) => {
                self.retract_begun(arm, approach, step, out);
            }
            Err(e) => Self::refuse(out, approach, &e),
        }
    }

    /// The tool is below the last approach's stand-off (by more than a
    /// retract's minimum).
    fn below_standoff(&mut self, arm: &mut dyn Arm) -> bool {
        arm.robot().read_state().is_ok_and(|s| {
            self.exec.below_standoff_m(&s).unwrap_or(0.0) >= crate::motion::plan::RETRACT_MIN_M
        })
    }

    /// Re-armed with the probe below its stand-off (a halt on the skin, a
    /// refused retract): it backs out now, the safe state, as approach
    /// `approach`. `true` when it does.
    fn back_out(&mut self, arm: &mut dyn Arm, approach: u64, out: &mut Vec<MotionMsg>) -> bool {
        let Ok(s) = arm.robot().read_state() else {
            return false;
        };
        if self.exec.below_standoff_m(&s).unwrap_or(0.0) < crate::motion::plan::RETRACT_MIN_M {
            return false;
        }
        match self.exec.begin_retract(&s) {
            Ok(step) => {
                self.retract_begun(arm, approach, step, out);
                true
            }
            Err(e) => {
                out.push(MotionMsg::Event {
                    approach: None,
                    event: Event::Warning(format!(
                        "re-armed with the probe below its stand-off, and it cannot back out: {e}"
                    )),
                });
                false
            }
        }
    }

    fn clear_fault(&mut self, arm: &mut dyn Arm) -> Result<(), String> {
        if !self.exec.clear_fault() {
            return Err("the arm is still coming to rest: clear_fault once it has".into());
        }
        // The operator's command is what re-arms the arm (never done
        // automatically): a driver that lost its activation (a reconnect,
        // a halt) is activated again here.
        let robot = arm.robot();
        if robot.lifecycle() != Lifecycle::Active {
            robot
                .activate()
                .map_err(|e| format!("the arm cannot be re-armed: {e}"))?;
        }
        Ok(())
    }

    /// Apply a step's commands and report its events; a failed command is
    /// stepped at once.
    fn carry_out(&mut self, arm: &mut dyn Arm, mut step: Step, out: &mut Vec<MotionMsg>) {
        for _ in 0..8 {
            let approach = self.running;
            let mut ended = false;
            for e in &step.events {
                ended |= matches!(e, Event::Finished(_));
                out.push(MotionMsg::Event {
                    approach,
                    event: e.clone(),
                });
            }
            if ended {
                self.running = None;
            }
            match apply(arm.robot(), &step.commands) {
                Ok(()) => {
                    for c in &step.commands {
                        if matches!(c, Command::Stop | Command::Halt) {
                            self.stopped_this_cycle = true;
                        }
                        out.push(MotionMsg::Commanded {
                            approach,
                            record: CommandRecord::of(c),
                        });
                    }
                    return;
                }
                Err(failed) => step = self.exec.step(&failed, OperatorInput::None),
            }
        }
    }

    /// One control cycle: read the arm, step, send; report force and pose
    /// at 10 Hz while it works; the shutdown's next move.
    pub fn cycle(&mut self, arm: &mut dyn Arm, out: &mut Vec<MotionMsg>) {
        self.cycles += 1;
        self.stopped_this_cycle = false;
        if self.cycles.is_multiple_of(ALIVE_EVERY) {
            out.push(MotionMsg::Alive {
                cycles: self.cycles,
                phase: self.phase(),
            });
        }
        if self.shutdown == Shutdown::Done {
            return;
        }
        if let Shutdown::Parking { .. } = self.shutdown {
            return self.park_cycle(arm, out);
        }
        let obs = match arm.robot().read_state() {
            Ok(s) => {
                self.read_failures = 0;
                self.report(&s, out);
                self.last_s = s.timestamp_s;
                Observation::State(s)
            }
            Err(e) => {
                self.read_failures += 1;
                if matches!(self.exec.phase(), Phase::Idle | Phase::Faulted)
                    && self.read_failures == IDLE_READ_FAILURES
                {
                    out.push(MotionMsg::Fault(format!("the arm cannot be read: {e}")));
                }
                Observation::ReadFailed(e)
            }
        };
        // (At rest the executor watches the force: a run it begins on its
        // own, backing the probe out, has no approach of the session's.)
        let step = self.exec.step(&obs, OperatorInput::None);
        self.carry_out(arm, step, out);
        if let (Some(p), Observation::State(s)) = (&self.planned, &obs) {
            if s.timestamp_s - p.at_s > PLAN_COMMIT_TIMEOUT_S {
                let approach = p.approach;
                self.planned = None;
                out.push(MotionMsg::Refused {
                    approach,
                    kind: "journal_unavailable",
                    message: format!(
                        "the approach's record did not commit within {PLAN_COMMIT_TIMEOUT_S} s"
                    ),
                });
            }
        }
        match obs {
            Observation::State(s) => self.shutdown_step(arm, &s, out),
            Observation::ReadFailed(e)
                if matches!(self.shutdown, Shutdown::Asked | Shutdown::BackingOut)
                    && matches!(self.exec.phase(), Phase::Idle | Phase::Faulted) =>
            {
                // Nothing can be done for an arm that cannot be seen: the
                // controller's own watchdog holds it.
                out.push(MotionMsg::Parked(Err(format!(
                    "the arm cannot be read at shutdown: {e}"
                ))));
                self.finish_shutdown(arm);
            }
            _ => {}
        }
    }

    fn report(&mut self, s: &RobotState, out: &mut Vec<MotionMsg>) {
        let phase = self.exec.phase();
        if matches!(phase, Phase::Idle | Phase::Faulted)
            || s.timestamp_s - self.last_report_s < REPORT_EVERY_S
        {
            return;
        }
        self.last_report_s = s.timestamp_s;
        out.push(MotionMsg::Tcp {
            pose: s.tcp_pose,
            at_s: s.timestamp_s,
        });
        if matches!(phase, Phase::ContactSearch | Phase::Hold) {
            out.push(MotionMsg::Force {
                force_n: s.force_n(),
                at_s: s.timestamp_s,
            });
        }
    }

    /// At shutdown, once the run has ended: back the probe out if it is
    /// below its stand-off (faulted or not, where the controller lets the
    /// arm move), then park from rest unless a fault is latched.
    fn shutdown_step(&mut self, arm: &mut dyn Arm, s: &RobotState, out: &mut Vec<MotionMsg>) {
        let resting = matches!(self.exec.phase(), Phase::Idle | Phase::Faulted);
        if !matches!(self.shutdown, Shutdown::Asked | Shutdown::BackingOut)
            || !resting
            || self.planned.is_some()
        {
            return;
        }
        if self.shutdown == Shutdown::Asked {
            let below = self.exec.below_standoff_m(s).unwrap_or(0.0);
            if below >= crate::motion::plan::RETRACT_MIN_M {
                self.shutdown = Shutdown::BackingOut;
                match self.exec.begin_retract(s) {
                    Ok(step) => return self.carry_out(arm, step, out),
                    Err(e) => out.push(MotionMsg::Event {
                        approach: None,
                        event: Event::Warning(format!(
                            "the probe is {:.1} mm below its stand-off at shutdown and cannot be backed out: {e}",
                            below * 1e3
                        )),
                    }),
                }
            }
        }
        // Backed out (or nothing to back out of): park from rest only, a
        // faulted arm stays put.
        if self.exec.phase() == Phase::Idle
            && self.park.enabled
            && s.tcp_speed_mps < AT_REST_MPS
            && s.safety.allows_motion()
            && s.program_running
        {
            let from = ToolPose::from_pose6(&s.tcp_pose);
            let to = ToolPose::from_pose6(&self.park.pose);
            match plan_park(&from, &to, self.exec.envelope(), self.exec.config()) {
                Ok(legs) => {
                    self.shutdown = Shutdown::Parking {
                        legs,
                        leg: 0,
                        deadline_s: None,
                    };
                    return self.park_cycle(arm, out);
                }
                Err(e) => out.push(MotionMsg::Parked(Err(e.to_string()))),
            }
        } else if self.park.enabled {
            let why = if self.exec.phase() == Phase::Faulted {
                "a fault is latched: the arm stays where it is".to_owned()
            } else {
                format!(
                    "the arm cannot move (safety {:?}, program running {})",
                    s.safety, s.program_running
                )
            };
            out.push(MotionMsg::Parked(Err(why)));
        }
        self.finish_shutdown(arm);
    }

    fn finish_shutdown(&mut self, arm: &mut dyn Arm) {
        arm.robot().shutdown();
        self.shutdown = Shutdown::Done;
    }

    /// Parking, leg by leg, each validated by the envelope: every cycle a
    /// read; a read that fails, a safety or program state that forbids
    /// motion, a force over the limit, an unexpected status or an overrun
    /// stops the arm and ends the parking with the reason (STOP does too:
    /// [`MotionLoop::signal`]).
    fn park_cycle(&mut self, arm: &mut dyn Arm, out: &mut Vec<MotionMsg>) {
        let Shutdown::Parking {
            legs,
            leg,
            deadline_s,
        } = &mut self.shutdown
        else {
            return;
        };
        let robot = arm.robot();
        let fail = |robot: &mut dyn Robot, why: String, out: &mut Vec<MotionMsg>| {
            stop_reported(robot, out);
            out.push(MotionMsg::Parked(Err(why)));
        };
        let s = match robot.read_state() {
            Ok(s) => s,
            Err(e) => {
                fail(
                    robot,
                    format!("the arm cannot be read while parking: {e}"),
                    out,
                );
                return self.finish_shutdown(arm);
            }
        };
        if let Some(field) = s.non_finite() {
            fail(robot, format!("a non-finite {field} while parking"), out);
            return self.finish_shutdown(arm);
        }
        let limit = self.exec.envelope().config().max_contact_force_n;
        if s.force_n() > limit {
            fail(
                robot,
                format!(
                    "force {:.1} N over the {limit:.1} N limit while parking",
                    s.force_n()
                ),
                out,
            );
            return self.finish_shutdown(arm);
        }
        if !s.safety.allows_motion() || !s.program_running {
            fail(
                robot,
                format!(
                    "safety {:?}, program running {} while parking",
                    s.safety, s.program_running
                ),
                out,
            );
            return self.finish_shutdown(arm);
        }
        let start = |robot: &mut dyn Robot, m: &ValidatedMove, out: &mut Vec<MotionMsg>| {
            robot
                .start_linear(m)
                .map(|()| {
                    out.push(MotionMsg::Commanded {
                        approach: None,
                        record: CommandRecord::of(&Command::Linear(*m)),
                    });
                })
                .map_err(|e| format!("the park move was refused: {e}"))
        };
        let budget = |m: &ValidatedMove, margin: f64| {
            m.length_m() / m.speed_mps() + m.speed_mps() / m.accel_mps2() + margin
        };
        let margin = self.exec.config().phase_margin_s;
        let Some(m) = legs.get(*leg).copied() else {
            out.push(MotionMsg::Parked(Ok(())));
            return self.finish_shutdown(arm);
        };
        let Some(deadline) = *deadline_s else {
            // The leg's first cycle: command it.
            if let Err(e) = start(robot, &m, out) {
                fail(robot, e, out);
                return self.finish_shutdown(arm);
            }
            *deadline_s = Some(s.timestamp_s + budget(&m, margin));
            return;
        };
        match s.motion {
            MotionStatus::Reached => {
                *leg += 1;
                *deadline_s = None;
                if *leg == legs.len() {
                    out.push(MotionMsg::Parked(Ok(())));
                    self.finish_shutdown(arm);
                }
            }
            MotionStatus::Moving if s.timestamp_s <= deadline => {}
            MotionStatus::Moving => {
                fail(
                    robot,
                    format!("the park move took longer than {:.1} s", budget(&m, margin)),
                    out,
                );
                self.finish_shutdown(arm);
            }
            other => {
                fail(robot, format!("the park move ended {other:?}"), out);
                self.finish_shutdown(arm);
            }
        }
    }
}

#[cfg(test)]
mod resume_tests {
    use super::*;
    use crate::motion::envelope::Envelope;
    use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
    use pleura_robot::sim::{SimConfig, SimRobot};

    struct Sim(SimRobot);
    impl Arm for Sim {
        fn robot(&mut self) -> &mut dyn Robot {
            &mut self.0
        }
        fn place_patient(&mut self, _: &TargetFix) -> Result<(), String> {
            Ok(())
        }
    }

    /// The journal's last approach (T2, its normal 20° off vertical) and a
    /// simulated arm that comes up `pressed_m` below the target along the
    /// normal (a crash mid-hold; negative: above it).
    fn cell(pressed_m: f64) -> (MotionLoop, Sim, LastApproach) {
        let cfg = crate::config::PleuraConfig::default();
        let n = Vector3::new(20f64.to_radians().sin(), 0.0, 20f64.to_radians().cos());
        let z = -n;
        let x = Vector3::y().cross(&z).normalize();
        let r = Matrix3::from_columns(&[x, z.cross(&x), z]);
        let last = LastApproach {
            target: "T2".into(),
            position_in_base: Point3::new(0.35, 0.05, 0.0),
            normal_in_base: n,
            base_from_tool: r,
        };
        let p = last.position_in_base - n * pressed_m;
        let rv = Rotation3::from_matrix_unchecked(r).scaled_axis();
        let mut sim = SimRobot::new(
            SimConfig {
                start_pose: [p.x, p.y, p.z, rv.x, rv.y, rv.z],
                ..SimConfig::default()
            },
            cfg.robot.checks,
        )
        .expect("sim");
        sim.connect().expect("connect");
        sim.activate().expect("activate");
        let env = Envelope::new(cfg.motion.envelope).expect("envelope");
        let exec = Executor::new(env, cfg.motion.approach, cfg.robot.checks.stop_decel_mps2)
            .expect("executor");
        (
            MotionLoop::new(exec, cfg.motion.park, cfg.robot.payload),
            Sim(sim),
            last,
        )
    }

    fn faults(out: &[MotionMsg]) -> Vec<String> {
        out.iter()
            .filter_map(|m| match m {
                MotionMsg::Fault(f) => Some(f.clone()),
                _ => None,
            })
            .collect()
    }

    fn zeroed(out: &[MotionMsg]) -> bool {
        out.iter().any(|m| {
            matches!(m, MotionMsg::Commanded { record, .. } if format!("{record:?}").contains("zero_ft_sensor"))
        })
    }

    /// A start that finds the probe pressed 3 mm into the last target's
    /// skin comes up faulted `interrupted_in_contact`, moves nothing and
    /// does not zero the sensor on the patient; the operator's `clear_fault`
    /// then retracts along the normal to the stand-off (by the test's own
    /// arithmetic on the path the simulated arm executed), before any
    /// zeroing.
    #[test]
    fn a_start_pressed_on_the_patient_is_faulted_and_clear_fault_retracts_along_the_normal() {
        let (mut core, mut arm, last) = cell(0.003);
        let mut out = Vec::new();
        core.start(&mut arm, Some(last.clone()), &mut out);
        let f = faults(&out);
        let standoff = crate::motion::plan::ApproachConfig::default().standoff_m;
        let below = format!(
            "interrupted_in_contact: the probe is {:.0} mm below T2's stand-off",
            (standoff + 0.003) * 1e3
        );
        assert!(f.len() == 1 && f[0].starts_with(&below), "{f:?}");
        assert!(!zeroed(&out), "the sensor zeroed on the patient");
        for _ in 0..200 {
            core.cycle(&mut arm, &mut out);
        }
        assert!(
            arm.0.executed.paths.is_empty(),
            "it moved before the operator's word"
        );
        let from = arm.0.tcp_pose();
        out.clear();
        core.command(&mut arm, MotionCmd::ClearFault { approach: 7 }, 0, &mut out);
        assert!(
            out.iter()
                .any(|m| matches!(m, MotionMsg::FaultCleared(Ok(true)))),
            "{out:?}"
        );
        assert!(!zeroed(&out), "the sensor zeroed before backing out");
        for _ in 0..5000 {
            core.cycle(&mut arm, &mut out);
            if core.running().is_none() {
                break;
            }
        }
        assert!(core.running().is_none(), "the retract did not end");
        let paths = &arm.0.executed.paths;
        assert_eq!(paths.len(), 1, "{paths:?}");
        let a = Vector3::new(from[0], from[1], from[2]);
        let b = Vector3::new(paths[0].to[0], paths[0].to[1], paths[0].to[2]);
        let n = last.normal_in_base;
        // Out along the normal by the stand-off and the 3 mm pressed in.
        assert!(
            ((b - a) - n * (standoff + 0.003)).norm() < 1e-9,
            "{a} → {b}"
        );
        let at = arm.0.tcp_pose();
        let end = Vector3::new(at[0], at[1], at[2]);
        assert!((end - b).norm() < 1e-3, "the arm rests at {end}, not {b}");
    }

    /// A start at the stand-off or clear of it starts as usual (armed, the
    /// sensor zeroed); one below the plane but off the axis is faulted
    /// `arm_unexplained` and `clear_fault` is refused until the arm is freed.
    #[test]
    fn a_start_clear_is_armed_and_an_unexplained_one_refuses_to_move() {
        let standoff = crate::motion::plan::ApproachConfig::default().standoff_m;
        let (mut core, mut arm, last) = cell(-(standoff + 0.05));
        let mut out = Vec::new();
        core.start(&mut arm, Some(last), &mut out);
        assert!(faults(&out).is_empty() && zeroed(&out), "{out:?}");

        let (mut core, arm, last) = cell(0.003);
        let p = arm.0.tcp_pose();
        let mut sim = SimRobot::new(
            SimConfig {
                start_pose: [p[0], p[1] + 0.05, p[2], p[3], p[4], p[5]],
                ..SimConfig::default()
            },
            crate::config::PleuraConfig::default().robot.checks,
        )
        .expect("sim");
        sim.connect().expect("connect");
        sim.activate().expect("activate");
        let mut arm = Sim(sim);
        let mut out = Vec::new();
        core.start(&mut arm, Some(last), &mut out);
        let f = faults(&out);
        assert!(
            f.len() == 1 && f[0].starts_with("arm_unexplained:") && f[0].contains("off its axis"),
            "{f:?}"
        );
        out.clear();
        core.command(&mut arm, MotionCmd::ClearFault { approach: 1 }, 0, &mut out);
        assert!(
            out.iter().any(
                |m| matches!(m, MotionMsg::FaultCleared(Err(e)) if e.contains("teach pendant"))
            ),
            "{out:?}"
        );
        for _ in 0..100 {
            core.cycle(&mut arm, &mut out);
        }
        assert!(arm.0.executed.paths.is_empty(), "an unexplained arm moved");
    }
}
