//! The pose of a square tag from its four corners: the plane's homography
//! (DLT on normalised, undistorted coordinates), decomposed into a
//! rotation and translation, then refined by Levenberg–Marquardt on the
//! corners' pixel reprojection error through the camera's distortion
//! model. For a planar square this is the role IPPE plays; the homography
//! start is unique for a tag in front of the camera.

use nalgebra::{
    DMatrix, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
    Vector6,
};

use crate::geometry::camera::PinholeCamera;

/// The homography mapping `from[i]` to `to[i]` (four or more points; DLT
/// with Hartley normalisation).
#[must_use]
pub fn homography(from: &[Point2<f64>], to: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    if from.len() < 4 || from.len() != to.len() {
        return None;
    }
    let norm = |p: &[Point2<f64>]| {
        let n = p.len() as f64;
        let c = p
            .iter()
            .fold(Vector3::zeros(), |a, q| a + Vector3::new(q.x, q.y, 0.0))
            / n;
        let d = p
            .iter()
            .map(|q| ((q.x - c.x).powi(2) + (q.y - c.y).powi(2)).sqrt())
            .sum::<f64>()
            / n;
        let s = if d > 0.0 {
            std::f64::consts::SQRT_2 / d
        } else {
            1.0
        };
        Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
    };
    let (tf, tt) = (norm(from), norm(to));
    let mut a = DMatrix::<f64>::zeros(2 * from.len(), 9);
    for (i, (p, q)) in from.iter().zip(to).enumerate() {
        let p = tf * Vector3::new(p.x, p.y, 1.0);
        let q = tt * Vector3::new(q.x, q.y, 1.0);
        let (x, y, u, v) = (p.x / p.z, p.y / p.z, q.x / q.z, q.y / q.z);
        let r1 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r2 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for c in 0..9 {
            a[(2 * i, c)] = r1[c];
            a[(2 * i + 1, c)] = r2[c];
        }
    }
    // The null vector: the eigenvector of AᵀA with the smallest eigenvalue.
    let ata = a.transpose() * &a;
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = eig.eigenvectors.column(k);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let m = tt.try_inverse()? * hn * tf;
    let s = m[(2, 2)];
    if !s.is_finite() || s.abs() < 1e-300 {
        return None;
    }
    Some(m / s)
}

/// A tag's pose and how well it explains its corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagPose {
    pub camera_from_tag: Isometry3<f64>,
    /// RMS of the corners' reprojection error (px).
    pub rms_px: f64,
}

fn params(m: &Isometry3<f64>) -> Vector6<f64> {
    let r = m.rotation.scaled_axis();
    Vector6::new(
        r.x,
        r.y,
        r.z,
        m.translation.x,
        m.translation.y,
        m.translation.z,
    )
}

fn from_params(p: &Vector6<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[3], p[4], p[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(p[0], p[1], p[2])),
    )
}

/// The reprojection residuals (px) of `obj` under `pose`; `None` when a
/// point is behind the camera.
#[must_use]
pub fn reprojection(
    cam: &PinholeCamera,
    pose: &Isometry3<f64>,
    obj: &[Point3<f64>],
    px: &[Point2<f64>],
) -> Option<Vec<f64>> {
    let mut r = Vec::with_capacity(2 * obj.len());
    for (o, p) in obj.iter().zip(px) {
        let q = pose * o;
        if q.z <= 1e-6 {
            return None;
        }
        let u = cam.project(&q)?;
        r.push(u.x - p.x);
        r.push(u.y - p.y);
    }
    Some(r)
}

/// Levenberg–Marquardt on a residual function of a parameter vector
/// (numeric Jacobian). Returns the parameters and the final residuals.
pub fn levenberg_marquardt(
    p0: &nalgebra::DVector<f64>,
    f: &dyn Fn(&nalgebra::DVector<f64>) -> Option<nalgebra::DVector<f64>>,
    iterations: usize,
) -> Option<(nalgebra::DVector<f64>, nalgebra::DVector<f64>)> {
    let mut p = p0.clone();
    let mut r = f(&p)?;
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let n = p.len();
        let mut j = DMatrix::<f64>::zeros(r.len(), n);
        for k in 0..n {
            let h = 1e-7 * p[k].abs().max(1e-3);
            let mut q = p.clone();
            q[k] += h;
            let rq = f(&q)?;
            for i in 0..r.len() {
                j[(i, k)] = (rq[i] - r[i]) / h;
            }
        }
        let jtj = j.transpose() * &j;
        let jtr = j.transpose() * &r;
        let cost = r.norm_squared();
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..n {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.lu().solve(&(-&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let q = &p + &step;
            if let Some(rq) = f(&q) {
                if rq.norm_squared() < cost {
                    p = q;
                    r = rq;
                    lambda = (lambda / 10.0).max(1e-12);
                    improved = true;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved || (cost - r.norm_squared()).abs() < 1e-18 * cost.max(1e-30) {
            break;
        }
    }
    Some((p, r))
}

/// The tag's pose from its corners (`px`, the detector's order) seen by
/// `cam`; `obj` are the corners in the tag frame.
#[must_use]
pub fn square_pose(
    cam: &PinholeCamera,
    obj: &[Point3<f64>; 4],
    px: &[Point2<f64>; 4],
) -> Option<TagPose> {
    let plane: Vec<Point2<f64>> = obj.iter().map(|p| Point2::new(p.x, p.y)).collect();
    let norm: Vec<Point2<f64>> = px
        .iter()
        .map(|p| {
            let (x, y) = cam.normalized(p);
            Point2::new(x, y)
        })
        .collect();
    let mut h = homography(&plane, &norm)?;
    // Columns: λ [r1 r2 t].
    let (h1, h2, h3) = (
        h.column(0).into_owned(),
        h.column(1).into_owned(),
        h.column(2).into_owned(),
    );
    let mut lambda = 2.0 / (h1.norm() + h2.norm());
    if h3.z * lambda < 0.0 {
        lambda = -lambda;
        h = -h;
    }
    let _ = h;
    let r1 = h1 * lambda;
    let r2 = h2 * lambda;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    let t = h3 * lambda;
    let init = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    );
    let f = |p: &nalgebra::DVector<f64>| {
        let pose = from_params(&Vector6::from_iterator(p.iter().copied()));
        reprojection(cam, &pose, obj, px).map(nalgebra::DVector::from_vec)
    };
    let p0 = nalgebra::DVector::from_iterator(6, params(&init).iter().copied());
    let (p, res) = levenberg_marquardt(&p0, &f, 50)?;
    let pose = from_params(&Vector6::from_iterator(p.iter().copied()));
    Some(TagPose {
        camera_from_tag: pose,
        rms_px: (res.norm_squared() / 4.0).sqrt(),
    })
}
