//! A pure in-process robot: the shared [`Kinematics`] stepped one control
//! cycle per [`Robot::read_state`] on its own simulated clock (no sockets,
//! no sleeps, deterministic), with a typed [`FaultPlan`].

use serde::{Deserialize, Serialize};

use crate::motion::{ContactModel, Kinematics};
use crate::{
    ContactSearch, Lifecycle, LinearMove, Pose6, Robot, RobotError, RobotState, SafetyMode,
};

/// Faults to inject, at simulated times (s since connect).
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
    /// The chest the probe meets.
    pub contact: Option<ContactModel>,
}

/// `[robot.sim]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub start_pose: Pose6,
    pub cycle_s: f64,
    /// A silent stream is reported lost after this long (s).
    pub stream_timeout_s: f64,
    pub faults: FaultPlan,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            start_pose: [0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0],
            cycle_s: 0.002,
            stream_timeout_s: 0.1,
            faults: FaultPlan::default(),
        }
    }
}

/// The simulated arm.
pub struct SimRobot {
    cfg: SimConfig,
    lifecycle: Lifecycle,
    kin: Kinematics,
    now_s: f64,
    safety: SafetyMode,
    connected: bool,
    /// Commands executed, for tests and logs.
    pub log: Vec<String>,
}

impl SimRobot {
    /// Construct (no I/O, nothing starts).
    #[must_use]
    pub fn new(cfg: SimConfig) -> Self {
        let kin = Kinematics::new(cfg.start_pose);
        Self {
            cfg,
            lifecycle: Lifecycle::Unconfigured,
            kin,
            now_s: 0.0,
            safety: SafetyMode::Normal,
            connected: false,
            log: Vec::new(),
        }
    }

    /// Simulated time (s).
    #[must_use]
    pub fn now_s(&self) -> f64 {
        self.now_s
    }

    fn live(&self) -> Result<(), RobotError> {
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        match self.safety {
            SafetyMode::Normal => Ok(()),
            SafetyMode::ProtectiveStop => Err(RobotError::ProtectiveStop(format!(
                "simulated at {:.3} s",
                self.now_s
            ))),
            SafetyMode::EmergencyStop => Err(RobotError::EmergencyStop),
            SafetyMode::Fault => Err(RobotError::Rejected("controller fault".into())),
        }
    }

    fn active(&self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Active {
            self.live()
        } else {
            Err(RobotError::WrongLifecycle(self.lifecycle))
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
            self.kin.stop(1.0, self.now_s);
            self.lifecycle = Lifecycle::Connected;
        }
        Ok(())
    }

    fn shutdown(&mut self) {
        self.kin.stop(1.0, self.now_s);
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
        let f = self.cfg.faults.clone();
        if f.disconnect_at_s.is_some_and(|t| self.now_s >= t) {
            self.connected = false;
        }
        if f.protective_stop_at_s.is_some_and(|t| self.now_s >= t)
            && self.safety == SafetyMode::Normal
        {
            // The controller stops the arm hard.
            self.safety = SafetyMode::ProtectiveStop;
            self.kin.stop(10.0, self.now_s);
        }
        self.kin.step(self.now_s, f.contact.as_ref());
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        if let Some(t) = f.stream_stops_at_s {
            let silent = self.now_s - t;
            if silent >= self.cfg.stream_timeout_s {
                return Err(RobotError::StreamLost { silent_s: silent });
            }
        }
        let force = self.kin.force();
        Ok(RobotState {
            timestamp_s: self.now_s,
            tcp_pose: self.kin.pose(),
            tcp_speed_mps: self.kin.speed_mps(),
            joint_positions_rad: [0.0; 6],
            tcp_force: [force[0], force[1], force[2], 0.0, 0.0, 0.0],
            safety: self.safety,
            program_running: self.lifecycle == Lifecycle::Active
                && self.safety == SafetyMode::Normal,
            motion: self.kin.status(),
        })
    }

    fn start_linear(&mut self, m: &LinearMove) -> Result<(), RobotError> {
        self.active()?;
        self.log.push(format!(
            "t={:.3} moveL {:?} v={} a={}",
            self.now_s, m.pose, m.speed_mps, m.accel_mps2
        ));
        self.kin.start_linear(m, self.now_s);
        Ok(())
    }

    fn start_contact(&mut self, c: &ContactSearch) -> Result<(), RobotError> {
        self.active()?;
        self.log.push(format!(
            "t={:.3} moveUntilContact {:?} v={} F={}",
            self.now_s, c.direction, c.speed_mps, c.force_limit_n
        ));
        self.kin.start_contact(c, self.now_s);
        Ok(())
    }

    fn stop(&mut self, decel_mps2: f64) -> Result<(), RobotError> {
        // Stopping is always allowed while the arm listens.
        if !self.connected {
            return Err(RobotError::ConnectionLost("simulated disconnect".into()));
        }
        self.log
            .push(format!("t={:.3} stopL {decel_mps2}", self.now_s));
        self.kin.stop(decel_mps2, self.now_s);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MotionStatus;

    #[test]
    fn lifecycle_gates_motion_and_moves_complete() {
        let mut r = SimRobot::new(SimConfig::default());
        let m = LinearMove {
            pose: [0.3, 0.1, 0.2, std::f64::consts::PI, 0.0, 0.0],
            speed_mps: 0.1,
            accel_mps2: 0.5,
        };
        assert!(matches!(
            r.start_linear(&m),
            Err(RobotError::WrongLifecycle(Lifecycle::Unconfigured))
        ));
        r.connect().expect("connect");
        assert!(matches!(
            r.start_linear(&m),
            Err(RobotError::WrongLifecycle(Lifecycle::Connected))
        ));
        r.activate().expect("activate");
        r.start_linear(&m).expect("start");
        let mut s = r.read_state().expect("state");
        while s.motion == MotionStatus::Moving {
            assert!(s.tcp_speed_mps <= 0.1 + 1e-12);
            s = r.read_state().expect("state");
        }
        assert_eq!(s.motion, MotionStatus::Reached);
        assert!((s.tcp_pose[1] - 0.1).abs() < 1e-12 && (s.tcp_pose[2] - 0.2).abs() < 1e-12);
        r.shutdown();
        assert!(matches!(
            r.read_state(),
            Err(RobotError::WrongLifecycle(Lifecycle::Finalized))
        ));
    }

    #[test]
    fn faults_are_typed() {
        let mk = |faults: FaultPlan| {
            let mut r = SimRobot::new(SimConfig {
                faults,
                ..SimConfig::default()
            });
            r.connect().map(|()| r)
        };
        assert!(matches!(
            mk(FaultPlan {
                refuse_connect: true,
                ..FaultPlan::default()
            }),
            Err(RobotError::Connect { .. })
        ));
        let mut r = mk(FaultPlan {
            refuse_program: true,
            ..FaultPlan::default()
        })
        .expect("connects");
        assert!(matches!(r.activate(), Err(RobotError::ProgramRefused(_))));
        for (plan, want) in [
            (
                FaultPlan {
                    protective_stop_at_s: Some(0.01),
                    ..FaultPlan::default()
                },
                "protective",
            ),
            (
                FaultPlan {
                    disconnect_at_s: Some(0.01),
                    ..FaultPlan::default()
                },
                "lost",
            ),
            (
                FaultPlan {
                    stream_stops_at_s: Some(0.01),
                    ..FaultPlan::default()
                },
                "stream",
            ),
        ] {
            let mut r = mk(plan).expect("connects");
            r.activate().expect("active");
            let mut seen = None;
            for _ in 0..200 {
                match r.read_state() {
                    Ok(s) if s.safety == SafetyMode::ProtectiveStop => {
                        seen = Some("protective".to_string());
                        assert!(matches!(
                            r.start_linear(&LinearMove {
                                pose: s.tcp_pose,
                                speed_mps: 0.1,
                                accel_mps2: 0.1
                            }),
                            Err(RobotError::ProtectiveStop(_))
                        ));
                        break;
                    }
                    Ok(_) => {}
                    Err(RobotError::ConnectionLost(_)) => {
                        seen = Some("lost".into());
                        break;
                    }
                    Err(RobotError::StreamLost { silent_s }) => {
                        assert!(silent_s >= 0.1);
                        seen = Some("stream".into());
                        break;
                    }
                    Err(e) => panic!("{e}"),
                }
            }
            assert_eq!(seen.as_deref(), Some(want));
        }
    }
}
