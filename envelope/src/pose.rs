//! Tool poses: the envelope's own type ([`ToolPose`]: a point and a rotation
//! matrix) and the controller's (`Pose6`: position and rotation vector, as
//! UR controllers speak them), the conversion between them and the
//! distance between two poses.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// `[x, y, z, rx, ry, rz]`: position (m) and rotation vector (rad) of the
/// tool in the base frame.
pub type Pose6 = [f64; 6];

/// A tool pose in the robot base frame: tool origin and `base_from_tool`
/// rotation (tool z = the probe's axis, pointing out of the flange).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolPose {
    pub position_in_base: Point3<f64>,
    pub base_from_tool: Matrix3<f64>,
}

impl ToolPose {
    /// The probe's axis (tool z) in the base frame.
    #[must_use]
    pub fn tool_z_in_base(&self) -> Vector3<f64> {
        self.base_from_tool.column(2).into_owned()
    }

    /// The controller's form. Through a quaternion: the probe pointing down
    /// is a 180° rotation, where a direct matrix → axis-angle conversion
    /// loses the axis (and once commanded the tool upwards).
    #[must_use]
    pub fn to_pose6(&self) -> Pose6 {
        let p = self.position_in_base;
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            self.base_from_tool,
        ));
        let r = q.scaled_axis();
        [p.x, p.y, p.z, r.x, r.y, r.z]
    }

    /// From the controller's form.
    #[must_use]
    pub fn from_pose6(p: &Pose6) -> Self {
        Self {
            position_in_base: Point3::new(p[0], p[1], p[2]),
            base_from_tool: *Rotation3::from_scaled_axis(Vector3::new(p[3], p[4], p[5])).matrix(),
        }
    }
}

/// How far apart two poses are: the distance between the tool origins (m)
/// and the angle of the rotation between the orientations (rad).
#[must_use]
pub fn pose_distance(a: &Pose6, b: &Pose6) -> (f64, f64) {
    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let qa = UnitQuaternion::from_scaled_axis(Vector3::new(a[3], a[4], a[5]));
    let qb = UnitQuaternion::from_scaled_axis(Vector3::new(b[3], b[4], b[5]));
    (d, qa.angle_to(&qb))
}

/// A tolerance on poses: both the position and the angle must be within.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseTolerance {
    pub position_m: f64,
    pub angle_deg: f64,
}

impl PoseTolerance {
    /// Is `a` within this tolerance of `b`? Non-finite poses never are.
    #[must_use]
    pub fn holds(&self, a: &Pose6, b: &Pose6) -> bool {
        let (d, ang) = pose_distance(a, b);
        d.is_finite()
            && ang.is_finite()
            && d <= self.position_m
            && ang.to_degrees() <= self.angle_deg
    }

    /// Check the numbers: positive, finite, and no looser than `max_m` /
    /// `max_deg` (a tolerance that accepts anything checks nothing).
    pub fn validate(&self, name: &str, max_m: f64, max_deg: f64) -> Result<(), String> {
        if !(self.position_m > 0.0 && self.position_m <= max_m) {
            return Err(format!(
                "{name}: position_m = {} must be in (0, {max_m}] m",
                self.position_m
            ));
        }
        if !(self.angle_deg > 0.0 && self.angle_deg <= max_deg) {
            return Err(format!(
                "{name}: angle_deg = {} must be in (0, {max_deg}]°",
                self.angle_deg
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn a_probe_pointing_down_survives_the_round_trip() {
        // Tool z = −base z, tool x along base y: rotation by π about the
        // axis (1, 1, 0)/√2 — written down by hand, not computed.
        let r = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        let p = ToolPose {
            position_in_base: Point3::new(0.3, 0.1, 0.05),
            base_from_tool: r,
        };
        let v = p.to_pose6();
        let axis = Vector3::new(v[3], v[4], v[5]);
        assert!((axis.norm() - PI).abs() < 1e-12, "{v:?}");
        // ±(π/√2, π/√2, 0): both name the same rotation.
        let h = PI / 2f64.sqrt();
        assert!(
            (v[3].abs() - h).abs() < 1e-12 && (v[4].abs() - h).abs() < 1e-12 && v[5].abs() < 1e-12
        );
        let back = ToolPose::from_pose6(&v);
        assert!((back.base_from_tool - r).amax() < 1e-12);
        assert_eq!(back.position_in_base, p.position_in_base);
    }

    #[test]
    fn distance_and_tolerance() {
        let a = [0.3, 0.0, 0.3, PI, 0.0, 0.0];
        // 2 mm away, turned 1° about z on top of the 180° about x.
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1f64.to_radians())
            * UnitQuaternion::from_scaled_axis(Vector3::new(PI, 0.0, 0.0));
        let r = q.scaled_axis();
        let b = [0.302, 0.0, 0.3, r.x, r.y, r.z];
        let (d, ang) = pose_distance(&a, &b);
        assert!((d - 0.002).abs() < 1e-12 && (ang.to_degrees() - 1.0).abs() < 1e-9);
        let tol = PoseTolerance {
            position_m: 0.002 + 1e-9,
            angle_deg: 1.0 + 1e-6,
        };
        assert!(tol.holds(&a, &b));
        assert!(!PoseTolerance {
            position_m: 0.0019,
            ..tol
        }
        .holds(&a, &b));
        assert!(!PoseTolerance {
            angle_deg: 0.9,
            ..tol
        }
        .holds(&a, &b));
        let mut nan = b;
        nan[1] = f64::NAN;
        assert!(!tol.holds(&a, &nan));
        assert!(tol.validate("t", 0.01, 5.0).is_ok());
        assert!(PoseTolerance {
            position_m: f64::NAN,
            ..tol
        }
        .validate("t", 0.01, 5.0)
        .is_err());
        assert!(PoseTolerance {
            angle_deg: 10.0,
            ..tol
        }
        .validate("t", 0.01, 5.0)
        .is_err());
    }
}
