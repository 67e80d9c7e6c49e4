//! UR3e kinematics for the fake controller: forward kinematics from the
//! published DH parameters, inverse kinematics by damped least squares from
//! the previous joint solution (continuous motion needs one or two
//! iterations per 2 ms tick), and the joint limits.

use nalgebra::{Matrix4, Matrix6, Rotation3, UnitQuaternion, Vector3, Vector6};

use crate::Pose6;

/// UR3e DH parameters (Universal Robots' published values).
const D: [f64; 6] = [0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921];
/// The shoulder joint's height above the base frame's origin (DH d1): the
/// centre of the arm's reach sphere.
pub const SHOULDER_HEIGHT_M: f64 = D[0];
const A: [f64; 6] = [0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0];
const ALPHA: [f64; 6] = [
    std::f64::consts::FRAC_PI_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// Joint limits (rad): ±360° for every joint, the elbow ±180° (it cannot
/// pass through the upper arm).
pub const LIMITS: [f64; 6] = [
    2.0 * std::f64::consts::PI,
    2.0 * std::f64::consts::PI,
    std::f64::consts::PI,
    2.0 * std::f64::consts::PI,
    2.0 * std::f64::consts::PI,
    2.0 * std::f64::consts::PI,
];

/// A typical "home" configuration, the IK seed of a fresh controller.
pub const HOME: [f64; 6] = [
    0.0,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    Matrix4::new(
        ct,
        -st * ca,
        st * sa,
        a * ct,
        st,
        ct * ca,
        -ct * sa,
        a * st,
        0.0,
        sa,
        ca,
        d,
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

/// Flange pose of joint angles `q`.
#[must_use]
pub fn forward(q: &[f64; 6]) -> Pose6 {
    let mut t = Matrix4::identity();
    for i in 0..6 {
        t *= dh(q[i], D[i], A[i], ALPHA[i]);
    }
    // Through a quaternion (Shepperd's method): robust at 180°, where the
    // probe pointing down puts every pose of this cell.
    let r = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        t.fixed_view::<3, 3>(0, 0).into_owned(),
    ))
    .scaled_axis();
    [t[(0, 3)], t[(1, 3)], t[(2, 3)], r.x, r.y, r.z]
}

/// Pose error `target − current` as (position, rotation vector in base).
fn error(target: &Pose6, current: &Pose6) -> Vector6<f64> {
    let rt = UnitQuaternion::from_scaled_axis(Vector3::new(target[3], target[4], target[5]));
    let rc = UnitQuaternion::from_scaled_axis(Vector3::new(current[3], current[4], current[5]));
    let ro = (rt * rc.inverse()).scaled_axis();
    Vector6::new(
        target[0] - current[0],
        target[1] - current[1],
        target[2] - current[2],
        ro.x,
        ro.y,
        ro.z,
    )
}

/// Why no joint solution was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("no joint solution near the current configuration (residual {residual:.2e})")]
    NoSolution { residual: f64 },
    #[error("joint {joint} would be at {angle_rad:.3} rad, beyond its ±{limit_rad:.3} rad limit")]
    JointLimit {
        joint: usize,
        angle_rad: f64,
        limit_rad: f64,
    },
}

/// Joint angles reaching `target`, starting from `seed`.
pub fn inverse(target: &Pose6, seed: &[f64; 6]) -> Result<[f64; 6], IkError> {
    let mut q = Vector6::from_row_slice(seed);
    let h = 1e-7;
    let mut residual = f64::INFINITY;
    for _ in 0..200 {
        let qa: [f64; 6] = q.into();
        let cur = forward(&qa);
        let e = error(target, &cur);
        residual = e.norm();
        if residual < 1e-11 {
            for (joint, (&angle_rad, &limit_rad)) in qa.iter().zip(&LIMITS).enumerate() {
                if angle_rad.abs() > limit_rad {
                    return Err(IkError::JointLimit {
                        joint,
                        angle_rad,
                        limit_rad,
                    });
                }
            }
            return Ok(qa);
        }
        let mut j = Matrix6::zeros();
        for k in 0..6 {
            let mut qk = qa;
            qk[k] += h;
            // d(pose)/dq_k, in the metric of the error.
            j.set_column(k, &(error(&forward(&qk), &cur) / h));
        }
        let lambda2 = 1e-6;
        let jt = j.transpose();
        let Some(inv) = (j * jt + Matrix6::identity() * lambda2).try_inverse() else {
            break;
        };
        let mut dq = jt * inv * e;
        // Bounded steps keep the iteration on the seed's branch.
        let m = dq.amax();
        if m > 0.3 {
            dq *= 0.3 / m;
        }
        q += dq;
    }
    Err(IkError::NoSolution { residual })
}

/// Joint angles reaching `target` from any of the usual configurations
/// (shoulder left/right, wrist up/down): for a controller with no history.
pub fn inverse_any(target: &Pose6) -> Result<[f64; 6], IkError> {
    use std::f64::consts::{FRAC_PI_2, PI};
    let mut last = IkError::NoSolution {
        residual: f64::INFINITY,
    };
    for q0 in [0.0, PI, -FRAC_PI_2, FRAC_PI_2] {
        for q3 in [-FRAC_PI_2, FRAC_PI_2] {
            for q4 in [-FRAC_PI_2, FRAC_PI_2] {
                match inverse(target, &[q0, -FRAC_PI_2, FRAC_PI_2, q3, q4, 0.0]) {
                    Ok(q) => return Ok(q),
                    Err(e) => last = e,
                }
            }
        }
    }
    Err(last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_kinematics_matches_poses_worked_out_by_hand() {
        // Universal Robots' published UR3e DH table, written out here as
        // literals (not the module's constants): d1 0.15185, a2 −0.24355,
        // a3 −0.2132, d4 0.13105, d5 0.08535, d6 0.0921. At q = 0 the arm
        // lies stretched along −x: x = a2 + a3, y = −(d4 + d6), z = d1 − d5,
        // and the flange is turned by α1 + α4 + α5 = +90° about x.
        let p = forward(&[0.0; 6]);
        let want = [-0.45675, -0.22315, 0.0665];
        for i in 0..3 {
            assert!((p[i] - want[i]).abs() < 1e-12, "{p:?}");
        }
        assert!(
            (p[3] - std::f64::consts::FRAC_PI_2).abs() < 1e-12
                && p[4].abs() < 1e-12
                && p[5].abs() < 1e-12,
            "{p:?}"
        );
        // The base joint at +90° turns all of that about z: (x, y) → (−y, x).
        let p = forward(&[std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let want = [0.22315, -0.45675, 0.0665];
        for i in 0..3 {
            assert!((p[i] - want[i]).abs() < 1e-12, "{p:?}");
        }
        // Shoulder at −90°: upper arm and forearm stand straight up (z =
        // d1 + |a2| + |a3|); frame by frame, d4 then runs along −y, d5 along
        // −x and d6 along −y: the flange at (−d5, −(d4 + d6), 0.6086).
        let p = forward(&[0.0, -std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]);
        let want = [-0.08535, -0.22315, 0.15185 + 0.24355 + 0.2132];
        for i in 0..3 {
            assert!((p[i] - want[i]).abs() < 1e-12, "{p:?} vs {want:?}");
        }
    }

    #[test]
    fn ik_inverts_fk_at_a_working_pose_and_follows_small_steps() {
        let target = [0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0];
        let q = inverse_any(&target).expect("reachable");
        let back = forward(&q);
        let e = error(&target, &back).norm();
        assert!(e < 1e-10, "{e}");
        // Small steps converge from the previous solution.
        let next = [0.3, 0.001, 0.299, std::f64::consts::PI, 0.0, 0.0];
        let q2 = inverse(&next, &q).expect("step");
        assert!(q2.iter().zip(&q).all(|(a, b)| (a - b).abs() < 0.05));
    }

    #[test]
    fn a_path_with_the_probe_straight_down_is_followed_step_by_step() {
        // Rotation vectors at exactly 180° (this cell's probe pose) are
        // where a naive matrix → axis-angle conversion returns NaN.
        let mut q = inverse_any(&[0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0]).expect("start");
        for i in 1..=500 {
            let y = 0.05 * f64::from(i) / 500.0;
            let target = [0.3, y, 0.3 - y, std::f64::consts::PI, 0.0, 0.0];
            q = inverse(&target, &q).unwrap_or_else(|e| panic!("step {i}: {e}"));
            assert!(error(&target, &forward(&q)).norm() < 1e-10);
        }
    }

    #[test]
    fn unreachable_poses_have_no_solution() {
        let far = [0.7, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0];
        assert!(matches!(inverse_any(&far), Err(IkError::NoSolution { .. })));
    }
}
