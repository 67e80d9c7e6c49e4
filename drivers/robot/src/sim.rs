//! A pure in-process robot: the shared [`Kinematics`] stepped one control
//! cycle per [`Robot::read_state`] on its own simulated clock (no sockets,
//! no sleeps, deterministic), with a typed [`FaultPlan`]. It applies the
//! same [`MotionChecks`] as the real driver: a command whose validated
//! start is not where the arm is gets refused, and "reached" is confirmed.

use serde::{Deserialize, Serialize};

use crate::checks::{linear_progress, MotionChecks, MoveObservation, MoveProgress};
use crate::motion::{ContactModel, ContactPath, Kinematics, LinearPath};
use crate::{
    ContactSource, Lifecycle, MotionStatus, Pose6, Robot, RobotError, RobotMode, RobotState,
    SafetyMode, ValidatedContact, ValidatedMove,
};

/// How a stop command goes wrong (fault plans).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopFault {
    /// The stop is refused with an error.
    Refuse,
    /// The stop is acknowledged and ignored: the arm keeps moving.
    Ignore,
    /// The stop is never acknowledged (the controller hangs on it; the
    /// real ur_rtde then blocks its caller).
    Hang,
}

/// Faults to inject, at simulated (controller) times (s since start).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultPlan {
    /// The controller refuses the connection.
    pub refuse_connect: bool,
    /// The controller refuses to start the motion program.
    pub refuse_program: bool,
    /// The connection drops at this time.
    pub disconnect_at_s: Option<f64>,
    /// … and the controller accepts connections again at this time (fake
    /// controller only; the simulator's disconnect is for good).
    pub online_again_at_s: Option<f64>,
    /// The state stream stops (the connection stays open) at this time.
    pub stream_stops_at_s: Option<f64>,
    /// A protective stop at this time.
    pub protective_stop_at_s: Option<f64>,
    /// Someone presses the emergency stop at this time.
    pub emergency_stop_at_s: Option<f64>,
    /// Stop commands go wrong.
    pub stop_fault: Option<StopFault>,
    /// The escalation (protective stop) fails too.
    pub halt_fails: bool,
    /// Fake controller: the delay between accepting an asynchronous move
    /// and beginning it (the control script's move thread starting), s.
    pub progress_delay_s: f64,
    /// The chest the probe meets.
    pub contact: Option<ContactModel>,
    /// The force/torque sensor's bias (N, base frame): its reading is the
    /// force felt plus this until `zeroFtSensor` zeroes it where the tool
    /// then is (a real sensor drifts by several newtons with temperature).
    pub ft_bias_n: [f64; 3],
}

impl FaultPlan {
    /// Check every number (a NaN time would never fire, a zero normal makes
    /// every contact force NaN); the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let times = [
            ("disconnect_at_s", self.disconnect_at_s),
            ("online_again_at_s", self.online_again_at_s),
            ("stream_stops_at_s", self.stream_stops_at_s),
            ("protective_stop_at_s", self.protective_stop_at_s),
            ("emergency_stop_at_s", self.emergency_stop_at_s),
        ];
        for (key, t) in times {
            if let Some(t) = t {
                if !(t.is_finite() && (0.0..=1e6).contains(&t)) {
                    return Err(format!("{key} = {t} must be in [0, 1e6] s"));
                }
            }
        }
        match (self.disconnect_at_s, self.online_again_at_s) {
            (None, Some(_)) => {
                return Err("online_again_at_s needs disconnect_at_s".into());
            }
            (Some(d), Some(o)) if o <= d => {
                return Err(format!(
                    "online_again_at_s = {o} must be after disconnect_at_s = {d}"
                ));
            }
            _ => {}
        }
        if !(self.progress_delay_s.is_finite() && (0.0..=10.0).contains(&self.progress_delay_s)) {
            return Err(format!(
                "progress_delay_s = {} must be in [0, 10] s",
                self.progress_delay_s
            ));
        }
        if !self
            .ft_bias_n
            .iter()
            .all(|b| b.is_finite() && b.abs() <= 100.0)
        {
            return Err(format!(
                "ft_bias_n = {:?} must be 3 numbers within 100 N",
                self.ft_bias_n
            ));
        }
        if let Some(c) = &self.contact {
            if !c
                .surface_point
                .iter()
                .all(|v| v.is_finite() && v.abs() <= 10.0)
            {
                return Err("contact.surface_point must be 3 finite numbers within 10 m".into());
            }
            let n2: f64 = c.normal.iter().map(|v| v * v).sum();
            if !(n2.is_finite() && (n2.sqrt() - 1.0).abs() <= 1e-3) {
                return Err(format!(
                    "contact.normal = {:?} must be a unit vector",
                    c.normal
                ));
            }
            if !(c.stiffness_n_per_m.is_finite()
                && c.stiffness_n_per_m > 0.0
                && c.stiffness_n_per_m <= 1e7)
            {
                return Err(format!(
                    "contact.stiffness_n_per_m = {} must be in (0, 1e7] N/m",
                    c.stiffness_n_per_m
                ));
            }
        }
        Ok(())
    }
}

/// `[robot.sim]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub start_pose: Pose6,
    pub cycle_s: f64,
    /// A silent stream is reported lost after this long (s).
    pub stream_timeout_s: f64,
    /// The force at which the controller's contact detection (`tool_contact`)
    /// stops a guarded move (N); the fake UR controller's default.
    pub tool_contact_n: f64,
    pub faults: FaultPlan,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            start_pose: [0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0],
            cycle_s: 0.002,
            stream_timeout_s: 0.1,
            tool_contact_n: 10.0,
            faults: FaultPlan::default(),
        }
    }
}

impl SimConfig {
    /// Check every number; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !self.start_pose.iter().all(|v| v.is_finite()) {
            return Err("start_pose must be 6 finite numbers".into());
        }
        if !(self.cycle_s >= 0.0005 && self.cycle_s <= 0.1) {
            return Err(format!(
                "cycle_s = {} must be in [0.0005, 0.1] s",
                self.cycle_s
            ));
        }
        if !(self.tool_contact_n >= 1.0 && self.tool_contact_n <= 100.0) {
            return Err(format!(
                "tool_contact_n = {} must be in [1, 100] N",
                self.tool_contact_n
            ));
        }
        if !(self.stream_timeout_s >= self.cycle_s && self.stream_timeout_s <= 1.0) {
            return Err(format!(
                "stream_timeout_s = {} must be in [cycle_s, 1] s",
                self.stream_timeout_s
            ));
        }
        self.faults.validate().map_err(|e| format!("faults.{e}"))
    }
}

/// What the simulated arm was last told.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Command {
    None,
    Linear { target: Pose6, sent_s: f64 },
    Contact,
    Stop,
}

/// The simulated arm.
pub struct SimRobot {
    cfg: SimConfig,
    checks: MotionChecks,
    lifecycle: Lifecycle,
    kin: Kinematics,
    now_s: f64,
    safety: SafetyMode,
    connected: bool,
    command: Command,
    /// What the sensor read when it was last zeroed (N): subtracted from
    /// every reading since.
    ft_zero_n: [f64; 3],
    payload: Option<crate::Payload>,
    /// Commands executed, for tests and logs.
    pub log: Vec<String>,
    /// Every path the simulated arm was set on, as it executed it.
    pub executed: crate::motion::ExecutedLog,
}

impl SimRobot {
    /// Construct (no I/O, nothing starts); the configuration is checked.
    pub fn new(cfg: SimConfig, checks: MotionChecks) -> Result<Self, RobotError> {
        cfg.validate()
            .map_err(|e| RobotError::Config(format!("robot.sim.{e}")))?;
        checks
            .validate()
            .map_err(|e| RobotError::Config(format!("robot.{e}")))?;
        let kin = Kinematics::new(cfg.start_pose);
        Ok(Self {
            cfg,
            checks,
            lifecycle: Lifecycle::Unconfigured,
            kin,
            now_s: 0.0,
            safety: SafetyMode::Normal,
            connected: false,
            command: Command::None,
            ft_zero_n: [0.0; 3],
            payload: None,
            log: Vec::new(),
            executed: crate::motion::ExecutedLog::default(),
        })
    }

    /// The force the tool really feels (N, base frame), whatever its sensor
    /// reads: for tests' oracles.
    #[must_use]
    pub fn true_force(&self) -> [f64; 3] {
        self.kin.force()
    }

    /// Where the tool is (for tests' oracles: no cycle passes).
    #[must_use]
    pub fn tcp_pose(&self) -> Pose6 {
        self.kin.pose()
    }

    /// The payload the controller was last given.
    #[must_use]
    pub fn payload(&self) -> Option<crate::Payload> {
        self.payload
    }

    /// Change the fault plan from now on (a test's injected fault; times in
    /// the plan are simulated seconds since start). Checked like any plan.
    pub fn set_faults(&mut self, faults: FaultPlan) -> Result<(), RobotError> {
        faults
            .validate()
            .map_err(|e| RobotError::Config(format!("robot.sim.faults.{e}")))?;
        self.cfg.faults = faults;
        Ok(())
    }

    /// The fault plan now.
    #[must_use]
    pub fn faults(&self) -> &FaultPlan {
        &self.cfg.faults
    }

    /// The controller's safety mode now.
    #[must_use]
    pub fn safety(&self) -> SafetyMode {
        self.safety
    }

    /// A person releases the safety stop at the controller (a protective
    /// stop unlocked on the pendant; an emergency stop released by whoever
    /// pressed it): the safety mode is normal again and the plan's stops
    /// are spent. Motion still needs a new activation. pleura never does
    /// this itself; tests play the person.
    pub fn release_safety_stop(&mut self) {
        self.cfg.faults.protective_stop_at_s = None;
        self.cfg.faults.emergency_stop_at_s = None;
        self.safety = SafetyMode::Normal;
        self.log
            .push(format!("t={:.3} safety stop released", self.now_s));
    }

    /// The sensor's reading: the force felt, its bias, less its zero.
    fn ft_reading(&self) -> [f64; 3] {
        let f = self.kin.force();
        let b = self.cfg.faults.ft_bias_n;
        std::array::from_fn(|i| f[i] + b[i] - self.ft_zero_n[i])
    }

    /// Simulated time (s).
    #[must_use]
    pub fn now_s(&self) -> f64 {
        self.now_s
    }

    /// Where the simulated patient's skin is (the daemon's replay cell puts
    /// it at the localized target before an approach: the sim has no other
    /// way to know where the replayed patient lies). Checked like a fault
    /// plan's contact.
    pub fn set_patient(&mut self, contact: Option<ContactModel>) -> Result<(), RobotError> {
        let plan = FaultPlan {
            contact,
            ..self.cfg.faults.clone()
        };
        plan.validate()
            .map_err(|e| RobotError::Config(format!("robot.sim patient: {e}")))?;
        self.cfg.faults = plan;
        Ok(())
    }

    fn live(&self) -> Result<(), RobotError> {
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        if self.safety.allows_motion() {
            Ok(())
        } else {
            Err(RobotError::Safety(self.safety))
        }
    }

    fn active(&self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Active {
            self.live()
        } else {
            Err(RobotError::WrongLifecycle(self.lifecycle))
        }
    }

    /// A validated linear move, guarded by the controller's contact
    /// detection at `guard_n` when given.
    fn linear(&mut self, m: &ValidatedMove, guard_n: Option<f64>) -> Result<(), RobotError> {
        self.active()?;
        self.checks.check_start(&self.kin.pose(), &m.from_pose6())?;
        let pose = m.target_pose6();
        self.log.push(format!(
            "t={:.3} moveL {pose:?} v={} a={}{}",
            self.now_s,
            m.speed_mps(),
            m.accel_mps2(),
            guard_n.map_or(String::new(), |g| format!(" contact detection {g} N"))
        ));
        let path = LinearPath {
            pose,
            speed_mps: m.speed_mps(),
            accel_mps2: m.accel_mps2(),
        };
        self.executed.push(crate::motion::Executed {
            at_s: self.now_s,
            from: self.kin.pose(),
            to: path.pose,
            speed_mps: path.speed_mps,
            accel_mps2: path.accel_mps2,
            contact: guard_n.map(|g| crate::motion::ContactWatch {
                force_limit_n: g,
                along: None,
            }),
            by_controller: false,
        });
        match guard_n {
            Some(g) => self.kin.start_guarded_linear(&path, g, self.now_s),
            None => self.kin.start_linear(&path, self.now_s),
        }
        self.command = Command::Linear {
            target: pose,
            sent_s: self.now_s,
        };
        Ok(())
    }

    fn status(&mut self) -> Result<MotionStatus, RobotError> {
        let k = self.kin.status();
        match (self.command, k) {
            (Command::Linear { target, sent_s }, MotionStatus::Moving | MotionStatus::Reached) => {
                let p = linear_progress(
                    &self.checks,
                    &target,
                    &MoveObservation {
                        pose: self.kin.pose(),
                        speed_mps: self.kin.speed_mps(),
                        begun: true,
                        running: self.kin.is_moving(),
                        since_sent_s: self.now_s - sent_s,
                    },
                )?;
                Ok(match p {
                    MoveProgress::Moving => MotionStatus::Moving,
                    MoveProgress::Reached => MotionStatus::Reached,
                })
            }
            (Command::Stop, MotionStatus::Moving) => Ok(MotionStatus::Moving),
            (Command::Stop, _) => Ok(MotionStatus::Stopped),
            _ => Ok(k),
        }
    }
}

impl Robot for SimRobot {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn connect(&mut self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Finalized {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        if self.cfg.faults.refuse_connect {
            return Err(RobotError::Connect {
                address: "sim".into(),
                reason: "refused by the fault plan".into(),
            });
        }
        self.connected = true;
        self.lifecycle = Lifecycle::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Connected {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.live()?;
        if self.cfg.faults.refuse_program {
            return Err(RobotError::ProgramRefused(
                "refused by the fault plan".into(),
            ));
        }
        self.lifecycle = Lifecycle::Active;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Active {
            self.kin.stop(self.checks.stop_decel_mps2, self.now_s);
            self.lifecycle = Lifecycle::Connected;
        }
        Ok(())
    }

    fn shutdown(&mut self) {
        self.kin.stop(self.checks.stop_decel_mps2, self.now_s);
        self.connected = false;
        self.lifecycle = Lifecycle::Finalized;
    }

    fn cycle_s(&self) -> f64 {
        self.cfg.cycle_s
    }

    fn read_state(&mut self) -> Result<RobotState, RobotError> {
        if matches!(
            self.lifecycle,
            Lifecycle::Unconfigured | Lifecycle::Finalized
        ) {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.now_s += self.cfg.cycle_s;
        let now = self.now_s;
        let f = self.cfg.faults.clone();
        if f.disconnect_at_s.is_some_and(|t| now >= t) {
            self.connected = false;
        }
        for (at, mode) in [
            (f.protective_stop_at_s, SafetyMode::ProtectiveStop),
            (f.emergency_stop_at_s, SafetyMode::RobotEmergencyStop),
        ] {
            if at.is_some_and(|t| now >= t) && self.safety.allows_motion() {
                // The controller stops the arm hard.
                self.safety = mode;
                self.kin.stop(10.0, now);
            }
        }
        self.kin.step(now, f.contact.as_ref());
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        if let Some(t) = f.stream_stops_at_s {
            let silent = now - t;
            if silent >= self.cfg.stream_timeout_s {
                return Err(RobotError::StreamLost { silent_s: silent });
            }
        }
        let motion = self.status()?;
        let force = self.ft_reading();
        Ok(RobotState {
            timestamp_s: now,
            tcp_pose: self.kin.pose(),
            tcp_speed_mps: self.kin.speed_mps(),
            joint_positions_rad: [0.0; 6],
            tcp_force: [force[0], force[1], force[2], 0.0, 0.0, 0.0],
            safety: self.safety,
            robot_mode: RobotMode::Running,
            program_running: self.lifecycle == Lifecycle::Active && self.safety.allows_motion(),
            motion,
        })
    }

    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.linear(m, None)
    }

    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.linear(m, Some(self.cfg.tool_contact_n))
    }

    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError> {
        self.active()?;
        self.checks.check_start(&self.kin.pose(), &c.from_pose6())?;
        let to = c.deepest_pose6();
        self.log.push(format!(
            "t={:.3} contact towards {to:?} v={} F={}",
            self.now_s,
            c.speed_mps(),
            c.force_limit_n()
        ));
        let path = ContactPath {
            to,
            speed_mps: c.speed_mps(),
            accel_mps2: c.accel_mps2(),
            force_limit_n: c.force_limit_n(),
            detected_by: ContactSource::Host,
        };
        self.executed.push(crate::motion::Executed {
            at_s: self.now_s,
            from: self.kin.pose(),
            to: path.to,
            speed_mps: path.speed_mps,
            accel_mps2: path.accel_mps2,
            contact: Some(crate::motion::ContactWatch {
                force_limit_n: path.force_limit_n,
                along: None,
            }),
            by_controller: false,
        });
        self.kin.start_contact(&path, self.now_s);
        self.command = Command::Contact;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), RobotError> {
        // Stopping is always allowed while the arm listens.
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        let decel = self.checks.stop_decel_mps2;
        match self.cfg.faults.stop_fault {
            Some(StopFault::Refuse) => {
                self.log
                    .push(format!("t={:.3} stopL refused (fault plan)", self.now_s));
                return Err(RobotError::Rejected("stopL refused (fault plan)".into()));
            }
            Some(StopFault::Hang) => {
                self.log
                    .push(format!("t={:.3} stopL hangs (fault plan)", self.now_s));
                return Err(RobotError::Timeout {
                    what: "stopL".into(),
                    after_s: 0.1,
                });
            }
            Some(StopFault::Ignore) => {
                self.log
                    .push(format!("t={:.3} stopL ignored (fault plan)", self.now_s));
                return Ok(());
            }
            None => {}
        }
        self.log.push(format!("t={:.3} stopL {decel}", self.now_s));
        self.kin.stop(decel, self.now_s);
        self.command = Command::Stop;
        Ok(())
    }

    fn halt(&mut self) -> Result<(), RobotError> {
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        if self.cfg.faults.halt_fails {
            self.log
                .push(format!("t={:.3} halt failed (fault plan)", self.now_s));
            return Err(RobotError::StopFailed(
                "protective stop refused (fault plan)".into(),
            ));
        }
        self.log
            .push(format!("t={:.3} halt: protective stop", self.now_s));
        self.safety = SafetyMode::ProtectiveStop;
        self.kin.stop(10.0, self.now_s);
        self.command = Command::Stop;
        self.lifecycle = Lifecycle::Connected;
        Ok(())
    }

    fn zero_ft_sensor(&mut self) -> Result<(), RobotError> {
        self.active()?;
        let f = self.kin.force();
        let b = self.cfg.faults.ft_bias_n;
        self.ft_zero_n = std::array::from_fn(|i| f[i] + b[i]);
        self.log.push(format!(
            "t={:.3} zeroFtSensor {:?}",
            self.now_s, self.ft_zero_n
        ));
        Ok(())
    }

    fn set_payload(&mut self, payload: &crate::Payload) -> Result<(), RobotError> {
        self.active()?;
        payload
            .validate()
            .map_err(|e| RobotError::Rejected(format!("setPayload: {e}")))?;
        self.payload = Some(*payload);
        self.log.push(format!(
            "t={:.3} setPayload {} kg at {:?}",
            self.now_s, payload.mass_kg, payload.cog_m
        ));
        Ok(())
    }
}

#[cfg(test)]
mod tests;
