//! Linear (DLT) triangulation from N ≥ 2 views, as `OpenCV`'s
//! `triangulatePoints`: for each view the rows `x·P₃ − P₁` and `y·P₃ − P₂`,
//! the right singular vector of the smallest singular value, de-homogenised.

use nalgebra::{DMatrix, Matrix3x4, Matrix4, Point2, Point3};

use super::camera::PinholeCamera;

/// Why a point could not be triangulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TriangulationError {
    #[error("need at least 2 views, got {0}")]
    TooFewViews(usize),
    #[error("pixel or projection matrix is not finite")]
    NotFinite,
    #[error("solution is at infinity (rays are parallel)")]
    AtInfinity,
}

/// `P = K [I|0] camera_from_base`: base-frame points to pixels.
#[must_use]
pub fn projection_matrix(
    camera: &PinholeCamera,
    camera_from_base: &Matrix4<f64>,
) -> Matrix3x4<f64> {
    camera.k_matrix() * camera_from_base.fixed_view::<3, 4>(0, 0)
}

/// Triangulate one point from pixels in several views.
pub fn triangulate(
    projections: &[Matrix3x4<f64>],
    pixels: &[Point2<f64>],
) -> Result<Point3<f64>, TriangulationError> {
    let n = projections.len().min(pixels.len());
    if n < 2 {
        return Err(TriangulationError::TooFewViews(n));
    }
    let mut a = DMatrix::<f64>::zeros(2 * n, 4);
    for (i, (p, px)) in projections.iter().zip(pixels).enumerate() {
        if !px.x.is_finite() || !px.y.is_finite() || p.iter().any(|v| !v.is_finite()) {
            return Err(TriangulationError::NotFinite);
        }
        for c in 0..4 {
            a[(2 * i, c)] = px.x * p[(2, c)] - p[(0, c)];
            a[(2 * i + 1, c)] = px.y * p[(2, c)] - p[(1, c)];
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.ok_or(TriangulationError::NotFinite)?;
    let imin = super::argmin(svd.singular_values.iter()).ok_or(TriangulationError::NotFinite)?;
    let x = v_t.row(imin);
    let w = x[3];
    if w.abs() < 1e-300 || !w.is_finite() {
        return Err(TriangulationError::AtInfinity);
    }
    Ok(Point3::new(x[0] / w, x[1] / w, x[2] / w))
}

/// Project a base-frame point with a projection matrix.
#[must_use]
pub fn project(p: &Matrix3x4<f64>, x: &Point3<f64>) -> Option<Point2<f64>> {
    let h = p * x.to_homogeneous();
    if h.z.abs() < 1e-300 {
        return None;
    }
    Some(Point2::new(h.x / h.z, h.y / h.z))
}

/// Pixel distance between a pixel and the projection of a point.
#[must_use]
pub fn reprojection_error(p: &Matrix3x4<f64>, x: &Point3<f64>, px: &Point2<f64>) -> f64 {
    project(p, x).map_or(f64::INFINITY, |q| (q - px).norm())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::transform::from_rt;
    use nalgebra::{Rotation3, Vector3};

    fn views(n: usize) -> Vec<Matrix3x4<f64>> {
        let cam = PinholeCamera::ideal(640, 480, 613.2, 612.1, 318.2, 235.9);
        (0..n)
            .map(|i| {
                let a = 0.3 * i as f64;
                let r =
                    Rotation3::from_euler_angles(std::f64::consts::PI + 0.1 * a, 0.2 - a * 0.5, a);
                let t = Vector3::new(0.1 * i as f64, -0.05, 0.6);
                projection_matrix(&cam, &from_rt(r.matrix(), &t))
            })
            .collect()
    }

    #[test]
    fn exact_projections_recover_point_two_and_more_views() {
        for n in [2, 3, 5] {
            let ps = views(n);
            for x in [Point3::new(0.1, 0.2, -0.05), Point3::new(-0.2, 0.05, 0.1)] {
                let px: Vec<_> = ps
                    .iter()
                    .map(|p| project(p, &x).expect("visible"))
                    .collect();
                let got = triangulate(&ps, &px).expect("triangulates");
                assert!((got - x).norm() < 1e-9, "n={n}: {got} vs {x}");
                for (p, q) in ps.iter().zip(&px) {
                    assert!(reprojection_error(p, &got, q) < 1e-6);
                }
            }
        }
    }

    #[test]
    fn one_view_is_an_error() {
        let ps = views(1);
        assert_eq!(
            triangulate(&ps, &[Point2::new(1.0, 2.0)]),
            Err(TriangulationError::TooFewViews(1))
        );
    }

    #[test]
    fn nan_pixel_is_an_error() {
        let ps = views(2);
        let r = triangulate(&ps, &[Point2::new(f64::NAN, 2.0), Point2::new(1.0, 2.0)]);
        assert_eq!(r, Err(TriangulationError::NotFinite));
    }
}
