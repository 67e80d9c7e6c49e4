//! Executing an approach on a robot, one control cycle at a time: transit
//! to the stand-off, contact search along −normal, hold, retract. The loop
//! reads the arm once per cycle and checks STOP every cycle, so a STOP
//! reaches the driver within one cycle whatever phase it is in; after a
//! STOP near the skin the probe retracts along the normal. A protective
//! stop, a lost connection or stream, or an excessive force puts the
//! executor in a faulted state that refuses motion until an operator
//! clears it. Pure: the clock is the robot's cycle; no I/O of its own.

use pleura_robot::{
    ContactSearch, LinearMove, MotionStatus, Robot, RobotError, RobotState, SafetyMode,
};

use super::envelope::{Envelope, ToolPose, ValidatedMove};
use super::plan::{plan_approach, ApproachConfig, ApproachPlan, PlanError, TargetFix};
use crate::geometry::rotation::{matrix_from_rotvec, rotvec_from_matrix};

/// Phases of an approach.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Transit,
    Approach,
    Hold,
    Retract,
    Stopping,
}

/// Why an approach ended without reaching its hold.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error("motion is faulted ({0}); an operator must clear it before the arm moves again")]
    Faulted(String),
    #[error("robot fault during {phase:?}: {source}")]
    Robot { phase: Phase, source: RobotError },
    #[error("the controller reports {safety:?} during {phase:?}")]
    Safety { phase: Phase, safety: SafetyMode },
    #[error("force {force_n:.1} N during {phase:?} exceeds the {limit_n:.1} N hard limit")]
    Force {
        phase: Phase,
        force_n: f64,
        limit_n: f64,
    },
    #[error("no contact after {travel_m:.4} m of approach (the surface is not where it was localized); retracted")]
    NoContact { travel_m: f64 },
    #[error("stopped by the operator during {phase:?}{}", if *.retracted { "; retracted along the normal" } else { "" })]
    Stopped { phase: Phase, retracted: bool },
    #[error("{phase:?} did not finish within {limit_s:.1} s")]
    Overrun { phase: Phase, limit_s: f64 },
}

/// What a finished approach did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ApproachReport {
    pub target: String,
    /// Travel of the contact search and the force that ended it.
    pub contact_travel_m: f64,
    pub contact_force_n: f64,
    /// Cycles spent per phase, in order.
    pub phases: Vec<(Phase, usize)>,
}

/// Deceleration of a STOP (m/s²).
pub const STOP_DECEL_MPS2: f64 = 2.0;

/// The motion task's state across commands.
#[derive(Debug, Clone)]
pub struct Executor {
    pub envelope: Envelope,
    pub approach: ApproachConfig,
    /// Hold at contact this long (s).
    pub hold_s: f64,
    /// A force above `hard_force_factor × contact_force_n` at any time is a fault.
    pub hard_force_factor: f64,
    fault: Option<String>,
}

fn tool_pose(s: &RobotState) -> ToolPose {
    let p = s.tcp_pose;
    ToolPose {
        position_in_base: nalgebra::Point3::new(p[0], p[1], p[2]),
        base_from_tool: matrix_from_rotvec(&nalgebra::Vector3::new(p[3], p[4], p[5])),
    }
}

/// The driver command of a validated move.
#[must_use]
pub fn linear(m: &ValidatedMove) -> LinearMove {
    let r = m.request();
    let p = r.target.position_in_base;
    // Through a quaternion: the probe pointing down is a 180° rotation,
    // where a direct matrix → axis-angle conversion loses the axis.
    let rv = rotvec_from_matrix(&r.target.base_from_tool);
    LinearMove {
        pose: [p.x, p.y, p.z, rv.x, rv.y, rv.z],
        speed_mps: r.speed_mps,
        accel_mps2: r.accel_mps2,
    }
}

fn force_norm(s: &RobotState) -> f64 {
    s.tcp_force[..3].iter().map(|f| f * f).sum::<f64>().sqrt()
}

impl Executor {
    #[must_use]
    pub fn new(envelope: Envelope, approach: ApproachConfig) -> Self {
        Self {
            envelope,
            approach,
            hold_s: 1.0,
            hard_force_factor: 2.0,
            fault: None,
        }
    }

    /// The fault that blocks motion, if any.
    #[must_use]
    pub fn fault(&self) -> Option<&str> {
        self.fault.as_deref()
    }

    /// An operator command clears the fault (the arm still does not move
    /// until the next approach is commanded).
    pub fn clear_fault(&mut self) {
        self.fault = None;
    }

    fn faulted(&mut self, robot: &mut dyn Robot, e: MotionError) -> MotionError {
        // Try to bring the arm to rest whatever went wrong; the original
        // error is what is reported.
        let _ = robot.stop(STOP_DECEL_MPS2);
        self.fault = Some(e.to_string());
        e
    }

    /// One cycle: read the state, check faults and force.
    fn cycle(&mut self, robot: &mut dyn Robot, phase: Phase) -> Result<RobotState, MotionError> {
        let s = match robot.read_state() {
            Ok(s) => s,
            Err(source) => {
                let e = MotionError::Robot { phase, source };
                return Err(self.faulted(robot, e));
            }
        };
        if s.safety != SafetyMode::Normal {
            let e = MotionError::Safety {
                phase,
                safety: s.safety,
            };
            return Err(self.faulted(robot, e));
        }
        let limit = self.hard_force_factor * self.approach.contact_force_n;
        let f = force_norm(&s);
        if f > limit {
            let e = MotionError::Force {
                phase,
                force_n: f,
                limit_n: limit,
            };
            return Err(self.faulted(robot, e));
        }
        Ok(s)
    }

    fn start(
        &mut self,
        robot: &mut dyn Robot,
        phase: Phase,
        r: Result<(), RobotError>,
    ) -> Result<(), MotionError> {
        r.map_err(|source| {
            let e = MotionError::Robot { phase, source };
            if e_requires_stop(&e) {
                self.faulted(robot, e)
            } else {
                e
            }
        })
    }

    /// A cycle near the skin: on an excessive force the probe is also
    /// backed out along the normal (best effort; the fault stays latched).
    fn near_skin(
        &mut self,
        robot: &mut dyn Robot,
        plan: &ApproachPlan,
        phase: Phase,
    ) -> Result<RobotState, MotionError> {
        let r = self.cycle(robot, phase);
        if let Err(MotionError::Force { .. }) = &r {
            Self::retract_best_effort(robot, plan);
        }
        r
    }

    /// After a fault that leaves the arm able to move: wait for rest, then
    /// retract to the stand-off (bounded; errors ignored: the fault is
    /// what is reported).
    fn retract_best_effort(robot: &mut dyn Robot, plan: &ApproachPlan) {
        let limit = (10.0 / robot.cycle_s()) as usize;
        for _ in 0..limit {
            match robot.read_state() {
                Ok(s) if s.motion == MotionStatus::Moving => {}
                Ok(s) if s.safety == SafetyMode::Normal => break,
                _ => return,
            }
        }
        if robot.start_linear(&linear(&plan.retract)).is_err() {
            return;
        }
        for _ in 0..limit {
            match robot.read_state() {
                Ok(s) if s.motion == MotionStatus::Moving && s.safety == SafetyMode::Normal => {}
                _ => return,
            }
        }
    }

    /// Bring the arm to rest after a STOP; retract when near the skin.
    fn on_stop(&mut self, robot: &mut dyn Robot, plan: &ApproachPlan, phase: Phase) -> MotionError {
        if let Err(source) = robot.stop(STOP_DECEL_MPS2) {
            return self.faulted(robot, MotionError::Robot { phase, source });
        }
        loop {
            match self.cycle(robot, Phase::Stopping) {
                Ok(s) if s.motion == MotionStatus::Moving => {}
                Ok(_) => break,
                Err(e) => return e,
            }
        }
        let near_skin = matches!(phase, Phase::Approach | Phase::Hold);
        if near_skin {
            let m = linear(&plan.retract);
            let started = robot.start_linear(&m);
            if let Err(e) = self.start(robot, Phase::Retract, started) {
                return e;
            }
            loop {
                match self.cycle(robot, Phase::Retract) {
                    Ok(s) if s.motion == MotionStatus::Moving => {}
                    Ok(_) => break,
                    Err(e) => return e,
                }
            }
        }
        MotionError::Stopped {
            phase,
            retracted: near_skin,
        }
    }

    /// Run the whole approach to `fix`. `stop` is polled once per cycle.
    pub fn run_approach(
        &mut self,
        robot: &mut dyn Robot,
        fix: &TargetFix,
        stop: &mut dyn FnMut() -> bool,
    ) -> Result<ApproachReport, MotionError> {
        if let Some(f) = &self.fault {
            return Err(MotionError::Faulted(f.clone()));
        }
        let s = self.cycle(robot, Phase::Transit)?;
        let plan = plan_approach(fix, &tool_pose(&s), &self.envelope, &self.approach)?;
        let cycle = robot.cycle_s();
        let mut phases = Vec::new();
        let budget = |len_m: f64, speed: f64| ((len_m / speed + 5.0) / cycle) as usize;

        // Transit to the stand-off.
        let m = linear(&plan.standoff);
        let started = robot.start_linear(&m);
        self.start(robot, Phase::Transit, started)?;
        let limit = budget(1.0, m.speed_mps);
        let mut n = 0usize;
        loop {
            if stop() {
                return Err(self.on_stop(robot, &plan, Phase::Transit));
            }
            let s = self.cycle(robot, Phase::Transit)?;
            n += 1;
            match s.motion {
                MotionStatus::Moving if n < limit => {}
                MotionStatus::Reached => break,
                _ => {
                    let e = MotionError::Overrun {
                        phase: Phase::Transit,
                        limit_s: limit as f64 * cycle,
                    };
                    return Err(self.faulted(robot, e));
                }
            }
        }
        phases.push((Phase::Transit, n));

        // Contact search along −normal.
        let c = plan.contact;
        let search = ContactSearch {
            direction: [
                c.direction_in_base.x,
                c.direction_in_base.y,
                c.direction_in_base.z,
            ],
            speed_mps: c.limit.request().speed_mps,
            accel_mps2: c.limit.request().accel_mps2,
            max_travel_m: c.max_travel_m,
            force_limit_n: c.force_limit_n,
        };
        let started = robot.start_contact(&search);
        self.start(robot, Phase::Approach, started)?;
        let limit = budget(c.max_travel_m, search.speed_mps);
        let mut n = 0usize;
        let (travel, force) = loop {
            if stop() {
                return Err(self.on_stop(robot, &plan, Phase::Approach));
            }
            let s = self.near_skin(robot, &plan, Phase::Approach)?;
            n += 1;
            match s.motion {
                MotionStatus::Moving if n < limit => {}
                MotionStatus::Contact { travel_m, force_n } => break (travel_m, force_n),
                MotionStatus::NoContact { travel_m } => {
                    let _ = self.on_stop(robot, &plan, Phase::Approach);
                    return Err(MotionError::NoContact { travel_m });
                }
                _ => {
                    let e = MotionError::Overrun {
                        phase: Phase::Approach,
                        limit_s: limit as f64 * cycle,
                    };
                    return Err(self.faulted(robot, e));
                }
            }
        };
        phases.push((Phase::Approach, n));

        // Hold.
        let hold = (self.hold_s / cycle).ceil() as usize;
        for _ in 0..hold {
            if stop() {
                return Err(self.on_stop(robot, &plan, Phase::Hold));
            }
            self.near_skin(robot, &plan, Phase::Hold)?;
        }
        phases.push((Phase::Hold, hold));

        // Retract to the stand-off.
        let m = linear(&plan.retract);
        let started = robot.start_linear(&m);
        self.start(robot, Phase::Retract, started)?;
        let mut n = 0usize;
        loop {
            // STOP while retracting: stop (moving away from the skin anyway).
            if stop() {
                let _ = robot.stop(STOP_DECEL_MPS2);
                return Err(MotionError::Stopped {
                    phase: Phase::Retract,
                    retracted: false,
                });
            }
            let s = self.cycle(robot, Phase::Retract)?;
            n += 1;
            if s.motion != MotionStatus::Moving {
                break;
            }
        }
        phases.push((Phase::Retract, n));
        Ok(ApproachReport {
            target: plan.target,
            contact_travel_m: travel,
            contact_force_n: force,
            phases,
        })
    }
}

fn e_requires_stop(e: &MotionError) -> bool {
    match e {
        MotionError::Robot { source, .. } => source.requires_safe_stop(),
        MotionError::Plan(_)
        | MotionError::Faulted(_)
        | MotionError::Safety { .. }
        | MotionError::Force { .. }
        | MotionError::NoContact { .. }
        | MotionError::Stopped { .. }
        | MotionError::Overrun { .. } => true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::frame_from_z_and_x_hint;
    use crate::motion::envelope::{EnvelopeConfig, MoveKind, MoveRequest};
    use nalgebra::{Point3, Vector3};

    #[test]
    fn driver_commands_keep_a_probe_pointing_straight_down() {
        // Tool z = −base z is a 180° rotation: the command's rotation
        // vector must give the same orientation back (it came out as zero,
        // tool up, before).
        let env = Envelope::new(EnvelopeConfig::default()).expect("envelope");
        for hint in [Vector3::y(), Vector3::x(), Vector3::new(1.0, 1.0, 0.0)] {
            let r = frame_from_z_and_x_hint(&-Vector3::z(), &hint).expect("frame");
            let m = env
                .validate(MoveRequest {
                    kind: MoveKind::Transit,
                    target: ToolPose {
                        position_in_base: Point3::new(0.3, 0.1, 0.1),
                        base_from_tool: r,
                    },
                    speed_mps: 0.05,
                    accel_mps2: 0.3,
                    normal_in_base: None,
                })
                .expect("valid");
            let p = linear(&m).pose;
            let back = matrix_from_rotvec(&nalgebra::Vector3::new(p[3], p[4], p[5]));
            assert!((back - r).abs().max() < 1e-9, "{hint:?}: {p:?}");
        }
    }
}
