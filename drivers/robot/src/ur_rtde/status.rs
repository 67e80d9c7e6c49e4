//! Following a command from the controller's reports: a linear move is
//! reached only when the controller's operation has begun and ended and
//! the arm rests within tolerance of the target; a contact search ends on
//! the host's force watch, on the controller's contact detection, or at
//! the deepest pose (anything else is an error, never a guess).

use super::lane::Priority;
use super::python::{Answer, Call, Raw};
use super::UrRtdeRobot;
use crate::checks::{linear_progress, MoveObservation, MoveProgress};
use crate::{ContactSource, MotionStatus, Pose6, RobotError};

/// Deceleration of the stop that ends a contact search on the force (m/s²).
pub(super) const CONTACT_STOP_DECEL_MPS2: f64 = 10.0;

#[derive(Debug, Clone, Copy)]
pub(super) struct ContactRun {
    pub(super) from: Pose6,
    pub(super) deepest: Pose6,
    pub(super) dir: [f64; 3],
    pub(super) force_limit_n: f64,
    pub(super) op_before: i32,
    pub(super) sent_s: f64,
}

/// A guarded move's record: where it began and the largest force read
/// along it (the controller steps back after a detected contact, so the
/// force at rest says nothing of what it met).
#[derive(Debug, Clone, Copy)]
pub(super) struct Guard {
    pub(super) from: Pose6,
    pub(super) peak_n: f64,
}

/// The command the driver is following.
#[derive(Debug, Clone, Copy)]
pub(super) enum Pending {
    None,
    Linear {
        target: Pose6,
        /// A guarded move (the controller's contact detection on).
        guard: Option<Guard>,
        op_before: i32,
        sent_s: f64,
    },
    Contact(ContactRun),
    Stopping,
}

impl UrRtdeRobot {
    /// Follow the pending command with this cycle's readings.
    pub(super) fn update_status(&mut self, raw: &Raw, speed: f64) -> Result<(), RobotError> {
        let op = raw.op;
        match self.pending {
            Pending::None => {}
            Pending::Linear {
                target,
                guard,
                op_before,
                sent_s,
            } => {
                let (begun, running) =
                    op.map_or((false, false), |o| (o.id != op_before, o.running));
                if let Some(mut g) = guard {
                    let f = (0..3).map(|i| raw.force[i].powi(2)).sum::<f64>().sqrt();
                    g.peak_n = g.peak_n.max(f);
                    self.pending = Pending::Linear {
                        target,
                        guard: Some(g),
                        op_before,
                        sent_s,
                    };
                    if self.guarded_contact(raw, speed, &target, &g, begun && !running)? {
                        return Ok(());
                    }
                }
                let o = MoveObservation {
                    pose: raw.pose,
                    speed_mps: speed,
                    begun,
                    running,
                    since_sent_s: raw.timestamp_s - sent_s,
                };
                match linear_progress(&self.checks, &target, &o) {
                    Ok(MoveProgress::Moving) => self.status = MotionStatus::Moving,
                    Ok(MoveProgress::Reached) => {
                        self.status = MotionStatus::Reached;
                        self.pending = Pending::None;
                    }
                    Err(e) => {
                        self.status = MotionStatus::Idle;
                        self.pending = Pending::None;
                        return Err(e);
                    }
                }
            }
            Pending::Contact(run) => self.contact_status(raw, speed, run)?,
            Pending::Stopping => {
                let running = op.is_some_and(|o| o.running);
                if speed < self.checks.at_rest_mps && !running {
                    self.status = MotionStatus::Stopped;
                    self.pending = Pending::None;
                } else {
                    self.status = MotionStatus::Moving;
                }
            }
        }
        Ok(())
    }

    /// Whether the control script's contact detection fired (ur_rtde's
    /// `readContactDetection`).
    fn contact_detected(&mut self) -> Result<bool, RobotError> {
        Ok(matches!(
            self.call(
                Call::ReadContactDetection,
                Priority::Normal,
                self.cfg.call_timeout_s,
                "readContactDetection",
            )?,
            Answer::Flag(true)
        ))
    }

    /// A guarded move that ended at rest short of its target: asks the
    /// controller whether its contact detection stopped it (then the move
    /// is over, `Contact { detected_by: Controller }` with the peak force
    /// read along the move, and `true`).
    fn guarded_contact(
        &mut self,
        raw: &Raw,
        speed: f64,
        target: &Pose6,
        guard: &Guard,
        ended: bool,
    ) -> Result<bool, RobotError> {
        if !ended
            || speed >= self.checks.at_rest_mps
            || self.checks.arrival_tolerance.holds(&raw.pose, target)
        {
            return Ok(false);
        }
        let detected = self.contact_detected()?;
        if !detected {
            return Ok(false);
        }
        let travel = (0..3)
            .map(|i| (raw.pose[i] - guard.from[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        self.pending = Pending::None;
        self.status = MotionStatus::Contact {
            travel_m: travel,
            force_n: guard.peak_n,
            detected_by: ContactSource::Controller,
        };
        Ok(true)
    }

    fn contact_status(&mut self, raw: &Raw, speed: f64, run: ContactRun) -> Result<(), RobotError> {
        let d = run.dir;
        let along = |v: &[f64]| v[0] * d[0] + v[1] * d[1] + v[2] * d[2];
        let travel = along(&[
            raw.pose[0] - run.from[0],
            raw.pose[1] - run.from[1],
            raw.pose[2] - run.from[2],
        ])
        .max(0.0);
        let opposing = -along(&raw.force);
        if opposing >= run.force_limit_n {
            self.stop_call(CONTACT_STOP_DECEL_MPS2)?;
            self.pending = Pending::None;
            self.status = MotionStatus::Contact {
                travel_m: travel,
                force_n: opposing,
                detected_by: ContactSource::Host,
            };
            return Ok(());
        }
        let (begun, running) = raw
            .op
            .map_or((false, false), |o| (o.id != run.op_before, o.running));
        if !begun {
            let since = raw.timestamp_s - run.sent_s;
            if since > self.checks.start_timeout_s {
                self.pending = Pending::None;
                return Err(RobotError::NotStarted { after_s: since });
            }
            self.status = MotionStatus::Moving;
            return Ok(());
        }
        if running || speed >= self.checks.at_rest_mps {
            self.status = MotionStatus::Moving;
            return Ok(());
        }
        // The move ended and the host did not stop it: the controller's
        // contact detection did, or the search reached its deepest pose.
        self.pending = Pending::None;
        let detected = self.contact_detected()?;
        self.status = if detected {
            MotionStatus::Contact {
                travel_m: travel,
                force_n: opposing,
                detected_by: ContactSource::Controller,
            }
        } else if self.checks.arrival_tolerance.holds(&raw.pose, &run.deepest) {
            MotionStatus::NoContact { travel_m: travel }
        } else {
            let (position_m, angle) = pleura_envelope::pose_distance(&raw.pose, &run.deepest);
            self.status = MotionStatus::Idle;
            return Err(RobotError::NotReached {
                position_m,
                angle_deg: angle.to_degrees(),
            });
        };
        Ok(())
    }
}
