//! What the motion state machine takes and gives: operator inputs,
//! observations, commands for the driver, events for the operator, typed
//! faults and outcomes. Serialisable where the daemon reports them.

use pleura_robot::{ContactSource, RobotError, RobotState, SafetyMode};
use serde::Serialize;

use super::envelope::{EnvelopeError, ValidatedContact, ValidatedMove};
use super::plan::PlanError;

/// The operator's input for one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorInput {
    None,
    /// Stop now (works in every phase); near the skin the probe then backs
    /// out along the normal.
    Stop,
    /// End the approach in a controlled way: stop what moves towards the
    /// patient and retract; a retract already running is let finish.
    Abort,
    /// Freeze everything now, the retract included (for when the retract
    /// itself is the danger): the driver's halt — a protective stop on the
    /// controller — in every phase. Latched as a fault: the arm moves
    /// again only after `clear_fault` re-arms it.
    Halt,
}

/// What the loop owner observed this step.
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// This cycle's state read.
    State(RobotState),
    /// The read failed: the arm cannot be seen.
    ReadFailed(RobotError),
    /// A command of the previous step failed (the loop owner steps again at
    /// once, without a new read).
    CommandFailed {
        command: CommandKind,
        error: RobotError,
    },
    /// No new state: an operator input arrived between cycles and is acted
    /// on at once.
    NoRead,
}

/// A command for the driver, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    Linear(ValidatedMove),
    Contact(ValidatedContact),
    Stop,
    /// The escalation when a stop failed or did not stop the arm.
    Halt,
    /// Zero the force/torque sensor (at the stand-off, before a contact
    /// search).
    ZeroFt,
}

impl Command {
    #[must_use]
    pub fn kind(&self) -> CommandKind {
        match self {
            Self::Linear(_) => CommandKind::Linear,
            Self::Contact(_) => CommandKind::Contact,
            Self::Stop => CommandKind::Stop,
            Self::Halt => CommandKind::Halt,
            Self::ZeroFt => CommandKind::ZeroFt,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandKind {
    Linear,
    Contact,
    Stop,
    Halt,
    ZeroFt,
}

/// Phases of an approach, as the operator sees them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Idle,
    Transit,
    ContactSearch,
    Hold,
    Retract,
    /// Bringing the arm to rest (after STOP, abort or a fault).
    Stopping,
    /// A stop failed or did not stop the arm: the escalation runs.
    Halting,
    Done,
    Faulted,
}

/// Why motion is faulted: latched until an operator clears it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionFault {
    #[error("robot fault during {phase:?}: {error}")]
    Robot { phase: Phase, error: RobotError },
    #[error("the controller reports {mode:?} during {phase:?}")]
    Safety { phase: Phase, mode: SafetyMode },
    #[error("the controller's motion program stopped during {phase:?} (its watchdog, the dashboard or an error)")]
    ProgramStopped { phase: Phase },
    #[error("force {force_n:.1} N during {phase:?} exceeds the {limit_n:.1} N hard limit")]
    Force {
        phase: Phase,
        force_n: f64,
        limit_n: f64,
    },
    #[error("{phase:?} did not finish within {limit_s:.1} s")]
    Overrun { phase: Phase, limit_s: f64 },
    #[error("{phase:?}: the arm reports {status} where the plan expects otherwise")]
    Unexpected { phase: Phase, status: String },
    #[error("stopping failed during {phase:?} ({error}); escalated to a halt")]
    StopFailed { phase: Phase, error: RobotError },
    #[error("the arm still moves at {speed_mps:.3} m/s after STOP during {phase:?}; escalated to a halt")]
    StopIneffective { phase: Phase, speed_mps: f64 },
    #[error(
        "the halt failed too ({error}): only the controller's watchdog is left to stop the arm"
    )]
    HaltFailed { error: RobotError },
    #[error("the arm still moves at {speed_mps:.3} m/s after the halt")]
    DoesNotStop { speed_mps: f64 },
    #[error("the retract was refused by the envelope: {0}")]
    RetractRefused(EnvelopeError),
    #[error("halted by the operator during {phase:?}: the arm is frozen where it is; clear_fault re-arms it")]
    OperatorHalt { phase: Phase },
    #[error(
        "{phase:?}: the tool is {deviation_m:.4} m off its commanded path (at most {limit_m:.4} m)"
    )]
    PathDeviation {
        phase: Phase,
        deviation_m: f64,
        limit_m: f64,
    },
}

impl MotionFault {
    /// The controller itself holds the arm (a safety stop, a halt, a link
    /// or a stream that is gone): the host cannot move it, so a probe left
    /// below its stand-off is the controller's to hold until an operator
    /// acts. Every other fault leaves the host able to back the probe out.
    #[must_use]
    pub fn controller_holds_the_arm(&self) -> bool {
        match self {
            Self::Safety { .. }
            | Self::ProgramStopped { .. }
            | Self::StopFailed { .. }
            | Self::StopIneffective { .. }
            | Self::HaltFailed { .. }
            | Self::DoesNotStop { .. }
            | Self::OperatorHalt { .. } => true,
            Self::Robot { error, .. } => error.requires_safe_stop(),
            Self::Force { .. }
            | Self::Overrun { .. }
            | Self::Unexpected { .. }
            | Self::RetractRefused(_)
            | Self::PathDeviation { .. } => false,
        }
    }
}

/// What a finished approach did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ApproachReport {
    pub target: String,
    /// Travel of the contact search and the force that ended it.
    pub contact_travel_m: f64,
    pub contact_force_n: f64,
    pub detected_by: ContactSource,
    /// Controller time spent per phase, in order (s).
    pub phases: Vec<(Phase, f64)>,
}

/// How an approach ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Completed(ApproachReport),
    /// STOP: the arm stopped; near the skin it backed out along the normal.
    Stopped {
        phase: Phase,
        retracted: bool,
    },
    Aborted {
        phase: Phase,
        retracted: bool,
    },
    /// The surface was not where it was localized: no contact within the
    /// depth allowed; retracted.
    NoContact {
        travel_m: f64,
        retracted: bool,
    },
    /// The operator's retract after a stop or a fault: the probe backed
    /// out along the normal to its stand-off (a latched fault stays).
    Retracted,
    Faulted(MotionFault),
}

impl Outcome {
    /// The outcome's name as the protocol writes it.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Self::Completed(_) => "completed",
            Self::Stopped { .. } => "stopped",
            Self::Aborted { .. } => "aborted",
            Self::NoContact { .. } => "no_contact",
            Self::Retracted => "retracted",
            Self::Faulted(_) => "faulted",
        }
    }
}

/// What the operator is told.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Phase {
        phase: Phase,
        at_s: f64,
    },
    Contact {
        travel_m: f64,
        force_n: f64,
        detected_by: ContactSource,
    },
    /// A fault was latched (the approach may still be backing out).
    Fault(MotionFault),
    Warning(String),
    Finished(Outcome),
}

/// One step's output.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Step {
    pub commands: Vec<Command>,
    pub events: Vec<Event>,
}

impl Step {
    /// The outcome, when this step finished the approach.
    #[must_use]
    pub fn finished(&self) -> Option<&Outcome> {
        self.events.iter().find_map(|e| match e {
            Event::Finished(o) => Some(o),
            _ => None,
        })
    }
}

/// Why an approach was not begun.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error("motion is faulted ({0}); an operator must clear it before the arm moves again")]
    Faulted(MotionFault),
    #[error("an approach is already running")]
    Busy,
    #[error("the arm is not ready to move: {0}")]
    NotReady(String),
    #[error("nothing to retract: {0}")]
    NothingToRetract(String),
}
