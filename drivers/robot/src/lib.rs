//! Robot arm drivers: the [`Robot`] trait every arm driver implements, in
//! the lifecycle construct (no I/O) → connect → activate (motion allowed)
//! → deactivate → shutdown; and [`sim::SimRobot`], a pure in-process
//! kinematic simulator with a typed fault plan for the layers above.
//!
//! The trait is cycle-based: a motion is *started* (never a blocking call)
//! and the caller's control loop reads the state once per cycle, so a STOP
//! can reach the arm within one cycle whatever the arm is doing. Poses are
//! `[x, y, z, rx, ry, rz]` in the base frame (metres, rotation vector in
//! radians), as UR controllers speak them. Drivers do not validate poses:
//! the core's safety envelope does, before any call here.

#![allow(clippy::doc_markdown)] // ur_rtde, UR3e, URScript names are prose here

pub mod fake_ur;
pub mod motion;
pub mod sim;
pub mod stream;
pub mod ur3e;
#[cfg(feature = "ur-rtde")]
pub mod ur_rtde;

use serde::{Deserialize, Serialize};

/// The venv holding ur_rtde (scripts/setup_ur.sh): `$PLEURA_UR_VENV`, else
/// `${XDG_CACHE_HOME:-~/.cache}/pleura/ur-venv`.
#[must_use]
pub fn default_ur_venv() -> std::path::PathBuf {
    use std::path::PathBuf;
    if let Some(v) = std::env::var_os("PLEURA_UR_VENV").filter(|v| !v.is_empty()) {
        return PathBuf::from(v);
    }
    std::env::var_os("XDG_CACHE_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"))
        .join("pleura")
        .join("ur-venv")
}

/// `[x, y, z, rx, ry, rz]`: position (m) and rotation vector (rad) of the
/// tool in the base frame.
pub type Pose6 = [f64; 6];

/// Lifecycle states (`ros2_control`'s, reduced).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lifecycle {
    /// Constructed from configuration; nothing opened.
    Unconfigured,
    /// Connected, state streaming; motion refused.
    Connected,
    /// Motion allowed.
    Active,
    /// Shut down; construct a new driver to use the arm again.
    Finalized,
}

/// The controller's safety state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyMode {
    Normal,
    ProtectiveStop,
    EmergencyStop,
    Fault,
}

/// What the arm is doing with the last motion command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionStatus {
    /// No motion commanded since the last one finished.
    Idle,
    Moving,
    /// The last linear move reached its pose.
    Reached,
    /// The contact search met the force limit after travelling this far (m).
    Contact {
        travel_m: f64,
        force_n: f64,
    },
    /// The contact search travelled its whole length without contact.
    NoContact {
        travel_m: f64,
    },
    /// Stopped by `stop` before finishing.
    Stopped,
}

/// One cycle's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Controller time (s).
    pub timestamp_s: f64,
    pub tcp_pose: Pose6,
    /// TCP speed (m/s).
    pub tcp_speed_mps: f64,
    pub joint_positions_rad: [f64; 6],
    /// Force/torque at the TCP, base frame (N, N·m).
    pub tcp_force: [f64; 6],
    pub safety: SafetyMode,
    /// The controller's program (the motion server) is running.
    pub program_running: bool,
    pub motion: MotionStatus,
}

/// A straight-line move of the tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearMove {
    pub pose: Pose6,
    pub speed_mps: f64,
    pub accel_mps2: f64,
}

/// A slow move along a direction until the force along it reaches a limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactSearch {
    /// Unit direction of travel in the base frame.
    pub direction: [f64; 3],
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Give up after this much travel (m).
    pub max_travel_m: f64,
    /// Stop when the force opposing the motion reaches this (N).
    pub force_limit_n: f64,
}

/// Why a driver call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    #[error("the driver is {0:?}; that call needs it connected/active")]
    WrongLifecycle(Lifecycle),
    #[error("cannot connect to the controller at {address}: {reason}")]
    Connect { address: String, reason: String },
    #[error("connection to the controller lost: {0}")]
    ConnectionLost(String),
    #[error("the controller's state stream stopped {silent_s:.3} s ago")]
    StreamLost { silent_s: f64 },
    #[error("protective stop: {0}")]
    ProtectiveStop(String),
    #[error("emergency stop")]
    EmergencyStop,
    #[error("the controller refused the motion program: {0}")]
    ProgramRefused(String),
    #[error("the controller's program is not running")]
    ProgramNotRunning,
    #[error("the controller rejected the command: {0}")]
    Rejected(String),
    #[error("{what} did not answer within {after_s:.3} s")]
    Timeout { what: String, after_s: f64 },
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
            | Self::Timeout { .. } => true,
            Self::WrongLifecycle(_)
            | Self::ProtectiveStop(_)
            | Self::EmergencyStop
            | Self::ProgramRefused(_)
            | Self::ProgramNotRunning
            | Self::Rejected(_) => false,
        }
    }

    /// Whether the motion task must treat the arm as faulted (stop what it
    /// does, report, and never resume without a new operator command).
    #[must_use]
    pub fn requires_safe_stop(&self) -> bool {
        match self {
            Self::ConnectionLost(_)
            | Self::StreamLost { .. }
            | Self::ProtectiveStop(_)
            | Self::EmergencyStop
            | Self::ProgramNotRunning
            | Self::Timeout { .. } => true,
            Self::WrongLifecycle(_)
            | Self::Connect { .. }
            | Self::ProgramRefused(_)
            | Self::Rejected(_) => false,
        }
    }
}

/// A robot arm driver. All calls are quick (no call blocks for a motion);
/// the caller's loop calls [`Robot::read_state`] once per
/// [`Robot::cycle_s`].
pub trait Robot: Send {
    /// Short name for logs.
    fn name(&self) -> &str;
    fn lifecycle(&self) -> Lifecycle;
    /// Open the connection(s) and start the state stream.
    fn connect(&mut self) -> Result<(), RobotError>;
    /// Allow motion (start the controller's motion program).
    fn activate(&mut self) -> Result<(), RobotError>;
    /// Stop any motion and refuse further motion.
    fn deactivate(&mut self) -> Result<(), RobotError>;
    /// Stop, disconnect, release everything.
    fn shutdown(&mut self);
    /// The control cycle (s).
    fn cycle_s(&self) -> f64;
    /// The latest state; waits at most one cycle for a fresh one.
    fn read_state(&mut self) -> Result<RobotState, RobotError>;
    /// Start a linear move; returns at once.
    fn start_linear(&mut self, m: &LinearMove) -> Result<(), RobotError>;
    /// Start a contact search; returns at once.
    fn start_contact(&mut self, c: &ContactSearch) -> Result<(), RobotError>;
    /// Decelerate to standstill at `decel_mps2`; returns at once.
    fn stop(&mut self, decel_mps2: f64) -> Result<(), RobotError>;
}
