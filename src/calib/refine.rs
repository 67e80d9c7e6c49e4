//! The nonlinear refinement: `base_from_camera` X and `gripper_from_tag` Y
//! together, minimising the tag corners' pixel reprojection error over
//! every sample at once (Levenberg–Marquardt from a closed form's
//! solution). Each corner k of sample i is predicted at
//! `project(X⁻¹ G_i Y P_k)`.

use nalgebra::{DVector, Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};

use super::pnp::levenberg_marquardt;
use crate::geometry::camera::PinholeCamera;

/// One sample as the refinement sees it: the gripper pose and the
/// detected corners (px).
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    pub base_from_gripper: Isometry3<f64>,
    pub corners_px: [Point2<f64>; 4],
}

fn unpack(p: &DVector<f64>, o: usize) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[o + 3], p[o + 4], p[o + 5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(p[o], p[o + 1], p[o + 2])),
    )
}

fn pack(m: &Isometry3<f64>) -> [f64; 6] {
    let r = m.rotation.scaled_axis();
    [
        r.x,
        r.y,
        r.z,
        m.translation.x,
        m.translation.y,
        m.translation.z,
    ]
}

/// Per-sample reprojection residuals (px, 8 numbers each) of X and Y.
#[must_use]
pub fn residuals(
    cam: &PinholeCamera,
    obj: &[Point3<f64>; 4],
    obs: &[Observation],
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
) -> Option<Vec<f64>> {
    let xinv = x.inverse();
    let mut r = Vec::with_capacity(obs.len() * 8);
    for o in obs {
        let cam_from_tag = xinv * o.base_from_gripper * y;
        for (k, p) in obj.iter().enumerate() {
            let q = cam_from_tag * p;
            if q.z <= 1e-6 {
                return None;
            }
            let u = cam.project(&q)?;
            r.push(u.x - o.corners_px[k].x);
            r.push(u.y - o.corners_px[k].y);
        }
    }
    Some(r)
}

/// Refine X and Y from a starting solution; `None` if it cannot improve
/// on it (a corner behind the camera at the start).
#[must_use]
pub fn refine(
    cam: &PinholeCamera,
    obj: &[Point3<f64>; 4],
    obs: &[Observation],
    x0: &Isometry3<f64>,
    y0: &Isometry3<f64>,
) -> Option<(Isometry3<f64>, Isometry3<f64>)> {
    let mut p0 = DVector::zeros(12);
    for (i, v) in pack(x0).iter().chain(pack(y0).iter()).enumerate() {
        p0[i] = *v;
    }
    let f = |p: &DVector<f64>| {
        residuals(cam, obj, obs, &unpack(p, 0), &unpack(p, 6)).map(DVector::from_vec)
    };
    let (p, _) = levenberg_marquardt(&p0, &f, 100)?;
    Some((unpack(&p, 0), unpack(&p, 6)))
}
