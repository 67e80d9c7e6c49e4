//! What every driver checks around a validated command: the arm is where
//! the command was validated from before it is sent, and a move is
//! reported reached only once the arm is confirmed at rest at the
//! commanded pose. Shared, so the simulator and the real driver cannot
//! disagree on what "reached" means.

use pleura_envelope::{pose_distance, Pose6, PoseTolerance};
use serde::{Deserialize, Serialize};

use crate::RobotError;

/// `[robot]` checks common to every driver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionChecks {
    /// A command is refused when the arm is further than this from the
    /// pose it was validated from (the arm moved since it was planned).
    pub start_tolerance: PoseTolerance,
    /// A move is reached only within this of its target, at rest.
    pub arrival_tolerance: PoseTolerance,
    /// Below this TCP speed the arm is at rest (m/s).
    pub at_rest_mps: f64,
    /// A move the controller has not begun this long after it was sent is
    /// an error (s).
    pub start_timeout_s: f64,
    /// Deceleration of a STOP (m/s²).
    pub stop_decel_mps2: f64,
}

impl Default for MotionChecks {
    fn default() -> Self {
        Self {
            start_tolerance: PoseTolerance {
                position_m: 0.002,
                angle_deg: 1.0,
            },
            arrival_tolerance: PoseTolerance {
                position_m: 0.001,
                angle_deg: 0.5,
            },
            at_rest_mps: 1e-4,
            start_timeout_s: 0.5,
            stop_decel_mps2: 2.0,
        }
    }
}

impl MotionChecks {
    /// Check every number; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        self.start_tolerance
            .validate("start_tolerance", 0.01, 5.0)?;
        self.arrival_tolerance
            .validate("arrival_tolerance", 0.005, 2.0)?;
        if !(self.at_rest_mps > 0.0 && self.at_rest_mps <= 0.005) {
            return Err(format!(
                "at_rest_mps = {} must be in (0, 0.005] m/s",
                self.at_rest_mps
            ));
        }
        if !(self.start_timeout_s > 0.0 && self.start_timeout_s <= 5.0) {
            return Err(format!(
                "start_timeout_s = {} must be in (0, 5] s",
                self.start_timeout_s
            ));
        }
        if !(self.stop_decel_mps2 >= 0.5 && self.stop_decel_mps2 <= 10.0) {
            return Err(format!(
                "stop_decel_mps2 = {} must be in [0.5, 10] m/s²",
                self.stop_decel_mps2
            ));
        }
        Ok(())
    }

    /// Refuse a command whose validated start is not where the arm is.
    pub fn check_start(&self, actual: &Pose6, validated_from: &Pose6) -> Result<(), RobotError> {
        if self.start_tolerance.holds(actual, validated_from) {
            return Ok(());
        }
        let (d, a) = pose_distance(actual, validated_from);
        Err(RobotError::StartPoseDrift {
            position_m: d,
            angle_deg: a.to_degrees(),
            limit_m: self.start_tolerance.position_m,
            limit_deg: self.start_tolerance.angle_deg,
        })
    }
}

/// What a driver observed of a linear move this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveObservation {
    pub pose: Pose6,
    pub speed_mps: f64,
    /// The controller reports the move's operation as begun (it may have
    /// finished since).
    pub begun: bool,
    /// The controller reports the operation still running.
    pub running: bool,
    /// Seconds since the move was sent (controller clock).
    pub since_sent_s: f64,
}

/// Where a linear move stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MoveProgress {
    Moving,
    /// Confirmed: at rest, within the arrival tolerance, the operation over.
    Reached,
}

/// Decide a linear move's progress from what was observed — never from a
/// missing value: the caller passes only readings that succeeded.
pub fn linear_progress(
    checks: &MotionChecks,
    target: &Pose6,
    o: &MoveObservation,
) -> Result<MoveProgress, RobotError> {
    let at_rest = o.speed_mps.is_finite() && o.speed_mps < checks.at_rest_mps;
    if !o.begun {
        if o.since_sent_s > checks.start_timeout_s {
            return Err(RobotError::NotStarted {
                after_s: o.since_sent_s,
            });
        }
        return Ok(MoveProgress::Moving);
    }
    if o.running || !at_rest {
        return Ok(MoveProgress::Moving);
    }
    if checks.arrival_tolerance.holds(&o.pose, target) {
        return Ok(MoveProgress::Reached);
    }
    let (d, a) = pose_distance(&o.pose, target);
    Err(RobotError::NotReached {
        position_m: d,
        angle_deg: a.to_degrees(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const TARGET: Pose6 = [0.3, 0.1, 0.2, PI, 0.0, 0.0];

    fn obs(pose: Pose6, speed: f64, begun: bool, running: bool, t: f64) -> MoveObservation {
        MoveObservation {
            pose,
            speed_mps: speed,
            begun,
            running,
            since_sent_s: t,
        }
    }

    #[test]
    fn reached_only_at_rest_at_the_target_once_the_controller_is_done() {
        let c = MotionChecks::default();
        let start = [0.3, 0.0, 0.3, PI, 0.0, 0.0];
        // The race of the old driver: the controller has not yet begun the
        // move, the arm rests at the start — not reached.
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(start, 0.0, false, false, 0.01)),
            Ok(MoveProgress::Moving)
        );
        // Begun, at rest at the start (the stale "finished" of the last
        // operation): still moving, since the operation runs.
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(start, 0.0, true, true, 0.02)),
            Ok(MoveProgress::Moving)
        );
        // Passing through the target at speed: not reached.
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(TARGET, 0.05, true, false, 1.0)),
            Ok(MoveProgress::Moving)
        );
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(TARGET, 0.0, true, false, 2.0)),
            Ok(MoveProgress::Reached)
        );
        // 0.9 mm off: within 1 mm.
        let mut near = TARGET;
        near[0] += 0.0009;
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(near, 0.0, true, false, 2.0)),
            Ok(MoveProgress::Reached)
        );
        // Finished 5 mm short: an error, not a success.
        let mut short = TARGET;
        short[2] += 0.005;
        assert!(matches!(
            linear_progress(&c, &TARGET, &obs(short, 0.0, true, false, 2.0)),
            Err(RobotError::NotReached { position_m, .. }) if (position_m - 0.005).abs() < 1e-12
        ));
        // Never begun: an error once the start timeout has passed.
        assert!(matches!(
            linear_progress(&c, &TARGET, &obs(start, 0.0, false, false, 0.6)),
            Err(RobotError::NotStarted { .. })
        ));
        // A non-finite speed is not "at rest".
        assert_eq!(
            linear_progress(&c, &TARGET, &obs(TARGET, f64::NAN, true, false, 2.0)),
            Ok(MoveProgress::Moving)
        );
    }

    #[test]
    fn a_start_pose_that_drifted_is_refused() {
        let c = MotionChecks::default();
        let mut a = TARGET;
        a[1] += 0.0015;
        assert!(c.check_start(&a, &TARGET).is_ok());
        a[1] += 0.001;
        assert!(matches!(
            c.check_start(&a, &TARGET),
            Err(RobotError::StartPoseDrift { position_m, .. }) if (position_m - 0.0025).abs() < 1e-12
        ));
        assert!(MotionChecks {
            stop_decel_mps2: 0.0,
            ..c
        }
        .validate()
        .is_err());
        assert!(c.validate().is_ok());
    }
}
