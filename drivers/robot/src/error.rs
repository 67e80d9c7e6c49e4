//! Why a driver call failed, classified exhaustively.

use crate::{Lifecycle, RobotMode, SafetyMode};

/// Why a driver call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    #[error("bad robot configuration: {0}")]
    Config(String),
    #[error("the driver is {0:?}; that call needs it connected/active")]
    WrongLifecycle(Lifecycle),
    #[error("cannot connect to the controller at {address}: {reason}")]
    Connect { address: String, reason: String },
    #[error("connection to the controller lost: {0}")]
    ConnectionLost(String),
    #[error("the controller's state stream stopped {silent_s:.3} s ago")]
    StreamLost { silent_s: f64 },
    #[error("reading the controller's state failed: {0}")]
    ReadFailed(String),
    #[error("the controller is in safety mode {0:?}")]
    Safety(SafetyMode),
    #[error("the robot is not running (robot mode {0:?})")]
    NotRunning(RobotMode),
    #[error("the controller refused the motion program: {0}")]
    ProgramRefused(String),
    #[error("the controller's program is not running")]
    ProgramNotRunning,
    #[error("the controller rejected the command: {0}")]
    Rejected(String),
    #[error("the arm is {position_m:.4} m / {angle_deg:.2}° from the pose the command was validated from (limit {limit_m:.4} m / {limit_deg:.2}°)")]
    StartPoseDrift {
        position_m: f64,
        angle_deg: f64,
        limit_m: f64,
        limit_deg: f64,
    },
    #[error("the controller did not begin the move within {after_s:.3} s")]
    NotStarted { after_s: f64 },
    #[error("the move ended {position_m:.4} m / {angle_deg:.2}° from its target")]
    NotReached { position_m: f64, angle_deg: f64 },
    #[error("stopping failed: {0}")]
    StopFailed(String),
    #[error("{what} did not answer within {after_s:.3} s")]
    Timeout { what: String, after_s: f64 },
    /// The controller reported a state with a NaN or an infinity in it:
    /// the arm cannot be seen, whatever the rest of the state says.
    #[error("the controller reported a non-finite {field}")]
    NonFinite { field: &'static str },
}

impl RobotError {
    /// Whether reconnecting may clear it (motion still needs a new
    /// operator command).
    #[must_use]
    pub fn is_retryable(&self) -> bool {
        match self {
            Self::Connect { .. }
            | Self::ConnectionLost(_)
            | Self::StreamLost { .. }
            | Self::ReadFailed(_)
            | Self::NonFinite { .. }
            | Self::Timeout { .. } => true,
            Self::Config(_)
            | Self::WrongLifecycle(_)
            | Self::Safety(_)
            | Self::NotRunning(_)
            | Self::ProgramRefused(_)
            | Self::ProgramNotRunning
            | Self::Rejected(_)
            | Self::StartPoseDrift { .. }
            | Self::NotStarted { .. }
            | Self::NotReached { .. }
            | Self::StopFailed(_) => false,
        }
    }

    /// Whether the motion task must treat the arm as faulted (stop what it
    /// does, report, and never resume without a new operator command).
    #[must_use]
    pub fn requires_safe_stop(&self) -> bool {
        match self {
            Self::ConnectionLost(_)
            | Self::StreamLost { .. }
            | Self::ReadFailed(_)
            | Self::Safety(_)
            | Self::NotRunning(_)
            | Self::ProgramNotRunning
            | Self::NotStarted { .. }
            | Self::NotReached { .. }
            | Self::StopFailed(_)
            | Self::NonFinite { .. }
            | Self::Timeout { .. } => true,
            Self::Config(_)
            | Self::WrongLifecycle(_)
            | Self::Connect { .. }
            | Self::ProgramRefused(_)
            | Self::Rejected(_)
            | Self::StartPoseDrift { .. } => false,
        }
    }
}
