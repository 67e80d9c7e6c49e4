//! Rigid transforms as 4×4 matrices (`a_from_b` maps points in frame b to a).

use nalgebra::{Matrix4, Point3, Vector3};

/// Apply a 4×4 transform to a point.
#[must_use]
pub fn transform_point(a_from_b: &Matrix4<f64>, p: &Point3<f64>) -> Point3<f64> {
    let h = a_from_b * p.to_homogeneous();
    Point3::new(h.x, h.y, h.z)
}

/// Apply the rotation part of a 4×4 transform to a vector.
#[must_use]
pub fn transform_vector(a_from_b: &Matrix4<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    a_from_b.fixed_view::<3, 3>(0, 0) * v
}

/// General 4×4 inverse (as `numpy.linalg.inv`, which the reference uses);
/// `None` when singular. Calibrated matrices printed to 8 decimals are only
/// orthonormal to ~1e-8, so a rigid inverse would differ at that level.
#[must_use]
pub fn inverse(m: &Matrix4<f64>) -> Option<Matrix4<f64>> {
    m.try_inverse()
}

/// Translation part (the frame origin of b expressed in a).
#[must_use]
pub fn origin(a_from_b: &Matrix4<f64>) -> Point3<f64> {
    Point3::new(a_from_b[(0, 3)], a_from_b[(1, 3)], a_from_b[(2, 3)])
}

/// A rigid transform from a rotation matrix (rows) and translation.
#[must_use]
pub fn from_rt(r: &nalgebra::Matrix3<f64>, t: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}
