//! Pure geometry: cameras, transforms, triangulation, TSDF fusion, point
//! clouds, k-d trees and rotations. No I/O, no threads beyond scoped data
//! parallelism, no hardware. Units: metres and radians.

pub mod camera;
pub mod cloud;
pub mod kdtree;
pub mod registration;
pub mod rotation;
pub mod transform;
pub mod triangulate;
pub mod tsdf;

pub use nalgebra::{Matrix3, Matrix3x4, Matrix4, Point2, Point3, Vector2, Vector3};

/// Index of the smallest value (the first one on ties); `None` when empty
/// or all values are NaN. Used to pick the smallest singular value or
/// eigenvalue, which nalgebra does not return sorted.
#[must_use]
pub fn argmin<'a>(values: impl IntoIterator<Item = &'a f64>) -> Option<usize> {
    values
        .into_iter()
        .enumerate()
        .filter(|(_, v)| !v.is_nan())
        .fold(None, |best: Option<(usize, f64)>, (i, &v)| match best {
            Some((_, b)) if b <= v => best,
            _ => Some((i, v)),
        })
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    #[test]
    fn argmin_first_on_ties_and_skips_nan() {
        assert_eq!(super::argmin(&[3.0, 1.0, 1.0, 2.0]), Some(1));
        assert_eq!(super::argmin(&[f64::NAN, 2.0]), Some(1));
        assert_eq!(super::argmin(&[]), None);
    }
}
