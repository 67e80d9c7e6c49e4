//! Robot arm drivers: the [`Robot`] trait every arm driver implements, in
//! the lifecycle construct (no I/O) → connect → activate (motion allowed)
//! → deactivate → shutdown; and [`sim::SimRobot`], a pure in-process
//! kinematic simulator with a typed fault plan for the layers above.
//!
//! The trait's motion methods take only the envelope's validated commands
//! ([`ValidatedMove`], [`ValidatedContact`]); a driver commands exactly
//! their poses and refuses one whose validated start is not where the arm
//! is ([`checks::MotionChecks`]). A raw pose does not compile:
//!
//! ```compile_fail
//! use pleura_robot::{Robot, sim::{SimConfig, SimRobot}};
//! let mut r = SimRobot::new(SimConfig::default(), pleura_robot::checks::MotionChecks::default()).unwrap();
//! r.start_linear(&[0.3, 0.0, 0.3, 3.14159, 0.0, 0.0]);
//! ```
//!
//! ```compile_fail
//! // Nor does a request the envelope has not seen.
//! use nalgebra::{Matrix3, Point3};
//! use pleura_envelope::{MoveKind, MoveRequest, ToolPose};
//! use pleura_robot::{Robot, sim::{SimConfig, SimRobot}};
//! let mut r = SimRobot::new(SimConfig::default(), pleura_robot::checks::MotionChecks::default()).unwrap();
//! let p = ToolPose { position_in_base: Point3::new(0.3, 0.0, 0.3), base_from_tool: Matrix3::identity() };
//! let m = MoveRequest { kind: MoveKind::Transit, from: p, target: p, speed_mps: 0.1, accel_mps2: 0.5, normal_in_base: None };
//! r.start_linear(&m);
//! ```
//!
//! Only this compiles (and runs):
//!
//! ```
//! use nalgebra::{Matrix3, Point3};
//! use pleura_envelope::{Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose};
//! use pleura_robot::{Robot, sim::{SimConfig, SimRobot}};
//! let mut r = SimRobot::new(SimConfig::default(), pleura_robot::checks::MotionChecks::default()).unwrap();
//! r.connect().unwrap();
//! r.activate().unwrap();
//! let here = ToolPose::from_pose6(&r.read_state().unwrap().tcp_pose);
//! let there = ToolPose { position_in_base: Point3::new(0.3, 0.05, 0.3), ..here };
//! let env = Envelope::new(EnvelopeConfig::default()).unwrap();
//! let m = env.validate_move(MoveRequest { kind: MoveKind::Transit, from: here, target: there, speed_mps: 0.1, accel_mps2: 0.5, normal_in_base: None }).unwrap();
//! r.start_linear(&m).unwrap();
//! ```
//!
//! The trait is cycle-based: a motion is *started* (never a blocking call)
//! and the loop owner reads the state once per cycle, so a STOP can reach
//! the arm within one cycle whatever the arm is doing. Drivers never sleep
//! or reconnect inside [`Robot::read_state`]: pacing belongs to the loop
//! owner, reconnection runs beside it. Poses are `[x, y, z, rx, ry, rz]` in
//! the base frame (metres, rotation vector in radians), as UR controllers
//! speak them.

#![allow(clippy::doc_markdown)] // ur_rtde, UR3e, URScript names are prose here

pub mod checks;
pub mod dashboard;
mod error;
pub mod fake_ur;
mod modes;
pub mod motion;
pub mod sim;
pub mod stream;
pub mod ur3e;
mod ur_config;
#[cfg(feature = "ur-rtde")]
pub mod ur_rtde;

pub use error::RobotError;

pub use modes::{RobotMode, SafetyClass, SafetyMode};
pub use pleura_envelope::{Pose6, ValidatedContact, ValidatedMove};
pub use ur_config::UrRtdeConfig;

use serde::{Deserialize, Serialize};

/// The venv holding ur_rtde (scripts/setup_ur.sh): `$PLEURA_UR_VENV`, else
/// the installed package's (`<prefix>/lib/pleura/ur-venv` beside a binary in
/// `<prefix>/bin`, scripts/package.sh), else
/// `${XDG_CACHE_HOME:-~/.cache}/pleura/ur-venv`.
#[must_use]
pub fn default_ur_venv() -> std::path::PathBuf {
    use std::path::PathBuf;
    if let Some(v) = std::env::var_os("PLEURA_UR_VENV").filter(|v| !v.is_empty()) {
        return PathBuf::from(v);
    }
    let installed = std::env::current_exe().ok().and_then(|exe| {
        let bin = exe.parent()?;
        let d = bin.parent()?.join("lib/pleura/ur-venv");
        (bin.file_name()? == "bin" && d.is_dir()).then_some(d)
    });
    if let Some(d) = installed {
        return d;
    }
    std::env::var_os("XDG_CACHE_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"))
        .join("pleura")
        .join("ur-venv")
}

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

/// Who ended a contact search on the force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContactSource {
    /// The host's per-cycle force watch (the configured contact force).
    Host,
    /// The controller's own contact detection, which stops the arm even
    /// when the host is frozen (and backs it to where contact began).
    Controller,
}

/// What the arm is doing with the last motion command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "status")]
pub enum MotionStatus {
    /// No motion commanded since the last one finished.
    Idle,
    Moving,
    /// The last linear move is confirmed at its pose, at rest.
    Reached,
    /// The contact search met the force after travelling this far (m).
    Contact {
        travel_m: f64,
        force_n: f64,
        detected_by: ContactSource,
    },
    /// The contact search reached its deepest pose without contact.
    NoContact {
        travel_m: f64,
    },
    /// Stopped by `stop` (or `halt`) before finishing, and at rest.
    Stopped,
}

/// One cycle's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Controller time (s): the clock the motion task measures with.
    pub timestamp_s: f64,
    pub tcp_pose: Pose6,
    /// TCP speed (m/s).
    pub tcp_speed_mps: f64,
    pub joint_positions_rad: [f64; 6],
    /// Force/torque at the TCP, base frame (N, N·m).
    pub tcp_force: [f64; 6],
    pub safety: SafetyMode,
    pub robot_mode: RobotMode,
    /// The controller's program (the motion server) is running.
    pub program_running: bool,
    pub motion: MotionStatus,
}

impl RobotState {
    /// The first field holding a NaN or an infinity, if any: such a state
    /// says nothing about where the arm is or how fast it goes (a NaN speed
    /// is neither "at rest" nor "too fast"), so the loop owner treats it as
    /// a read that failed.
    #[must_use]
    pub fn non_finite(&self) -> Option<&'static str> {
        let all = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !self.timestamp_s.is_finite() {
            Some("timestamp")
        } else if !all(&self.tcp_pose) {
            Some("TCP pose")
        } else if !self.tcp_speed_mps.is_finite() {
            Some("TCP speed")
        } else if !all(&self.tcp_force) {
            Some("TCP force")
        } else if !all(&self.joint_positions_rad) {
            Some("joint position")
        } else {
            match self.motion {
                MotionStatus::Contact {
                    travel_m, force_n, ..
                } if !(travel_m.is_finite() && force_n.is_finite()) => Some("contact report"),
                MotionStatus::NoContact { travel_m } if !travel_m.is_finite() => {
                    Some("contact report")
                }
                _ => None,
            }
        }
    }

    /// The force's magnitude (N).
    #[must_use]
    pub fn force_n(&self) -> f64 {
        self.tcp_force[..3]
            .iter()
            .map(|f| f * f)
            .sum::<f64>()
            .sqrt()
    }
}

/// What the tool carries (`[robot.payload]`): the controller subtracts its
/// weight from the force/torque readings, so a wrong payload shifts every
/// force the host compares with its contact force and hard limit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Payload {
    /// The probe and its holder (kg).
    pub mass_kg: f64,
    /// Their centre of gravity in the tool flange's frame (m).
    pub cog_m: [f64; 3],
}

impl Default for Payload {
    /// A linear ultrasound probe in a printed holder: about 0.35 kg, 60 mm
    /// out along the flange's z.
    fn default() -> Self {
        Self {
            mass_kg: 0.35,
            cog_m: [0.0, 0.0, 0.06],
        }
    }
}

impl Payload {
    /// Check the numbers (the UR3e carries at most 3 kg); the message names
    /// the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.mass_kg.is_finite() && (0.0..=3.0).contains(&self.mass_kg)) {
            return Err(format!("mass_kg = {} must be in [0, 3] kg", self.mass_kg));
        }
        if !self.cog_m.iter().all(|c| c.is_finite() && c.abs() <= 0.3) {
            return Err(format!(
                "cog_m = {:?} must be 3 numbers within 0.3 m of the flange",
                self.cog_m
            ));
        }
        Ok(())
    }
}

/// A robot arm driver. All calls are quick (no call blocks for a motion);
/// the loop owner calls [`Robot::read_state`] once per [`Robot::cycle_s`].
pub trait Robot: Send {
    /// Short name for logs.
    fn name(&self) -> &str;
    fn lifecycle(&self) -> Lifecycle;
    /// Open the connection(s) and start the state stream.
    fn connect(&mut self) -> Result<(), RobotError>;
    /// Allow motion (start the controller's motion program and arm its
    /// watchdog).
    fn activate(&mut self) -> Result<(), RobotError>;
    /// Stop any motion and refuse further motion.
    fn deactivate(&mut self) -> Result<(), RobotError>;
    /// Stop, disconnect, release everything.
    fn shutdown(&mut self);
    /// The control cycle (s).
    fn cycle_s(&self) -> f64;
    /// The latest state, at once: no sleeping, no reconnecting. While
    /// active this read is also the heartbeat of the controller-side
    /// watchdog: a loop owner that stops reading lets the controller stop
    /// the arm.
    fn read_state(&mut self) -> Result<RobotState, RobotError>;
    /// Start a validated linear move; returns at once. Refused when the
    /// arm is not at the move's validated start.
    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError>;
    /// [`Robot::start_linear`] with the controller's own contact detection
    /// on in every direction (ur_rtde's `startContactDetection` with a null
    /// direction): the controller stops the arm where it meets something,
    /// even if this host has frozen, and the move ends
    /// `Contact { detected_by: Controller }` instead of `Reached`. For moves
    /// that should touch nothing (calibration); the host's force watch
    /// stays on top.
    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError>;
    /// Start a validated contact search; returns at once. Refused when the
    /// arm is not at the search's validated start.
    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError>;
    /// Decelerate to standstill at the configured deceleration; returns at
    /// once. Never queued behind anything else the driver does.
    fn stop(&mut self) -> Result<(), RobotError>;
    /// The escalation when `stop` failed or did not stop the arm: the
    /// strongest stop the driver has by a path `stop` does not use (a
    /// protective stop on the controller, the dashboard's program stop),
    /// and no more watchdog heartbeats. Motion needs a new activation.
    fn halt(&mut self) -> Result<(), RobotError>;
    /// Zero the force/torque sensor where the tool is now (ur_rtde's
    /// `zeroFtSensor`): called at the stand-off, at rest and touching
    /// nothing, before each contact search, so that a sensor's drift does
    /// not move the contact force or the hard limit. Needs the driver
    /// active.
    fn zero_ft_sensor(&mut self) -> Result<(), RobotError>;
    /// Tell the controller what the tool carries (ur_rtde's `setPayload`);
    /// called after every activation. Needs the driver active.
    fn set_payload(&mut self, payload: &Payload) -> Result<(), RobotError>;
}
