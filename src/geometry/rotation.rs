//! Rotations: rotation vectors (axis·angle, as UR poses use), the smallest
//! rotation between two directions, and probe orientations.

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

/// Rotation vector (axis·angle, |v| ≤ π) of a rotation matrix.
#[must_use]
pub fn rotvec_from_matrix(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    q.scaled_axis()
}

/// Rotation matrix of a rotation vector.
#[must_use]
pub fn matrix_from_rotvec(v: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*v).matrix()
}

/// The smallest rotation taking unit direction `from` onto `to`. For
/// opposite directions any axis perpendicular to `from` is used.
#[must_use]
pub fn smallest_rotation(from: &Vector3<f64>, to: &Vector3<f64>) -> Option<Rotation3<f64>> {
    let a = Unit::try_new(*from, 1e-12)?;
    let b = Unit::try_new(*to, 1e-12)?;
    if let Some(r) = Rotation3::rotation_between(&a, &b) {
        return Some(r);
    }
    // Antiparallel: turn by π about any perpendicular axis.
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let axis = Unit::try_new(a.cross(&helper), 1e-12)?;
    Some(Rotation3::from_axis_angle(&axis, std::f64::consts::PI))
}

/// A right-handed frame whose Z axis is `z` and whose X axis is the part of
/// `x_hint` perpendicular to Z. `None` if `z` is zero or `x_hint` is
/// parallel to it.
#[must_use]
pub fn frame_from_z_and_x_hint(z: &Vector3<f64>, x_hint: &Vector3<f64>) -> Option<Matrix3<f64>> {
    let z = Unit::try_new(*z, 1e-12)?;
    let x = Unit::try_new(x_hint - z.as_ref() * z.dot(x_hint), 1e-9)?;
    let y = z.cross(&x);
    Some(Matrix3::from_columns(&[*x, y, *z]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotvec_round_trip_including_near_pi() {
        for v in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.3, -0.2, 0.1),
            Vector3::new(std::f64::consts::PI - 1e-9, 0.0, 0.0),
            Vector3::new(2.0, 1.0, -1.5).normalize() * 3.1,
        ] {
            let m = matrix_from_rotvec(&v);
            let back = rotvec_from_matrix(&m);
            let m2 = matrix_from_rotvec(&back);
            assert!((m - m2).amax() < 1e-9, "{v} -> {back}");
            assert!(back.norm() <= std::f64::consts::PI + 1e-12);
        }
    }

    #[test]
    fn smallest_rotation_maps_from_to_to() {
        let pairs = [
            (Vector3::z(), Vector3::new(0.1, 0.2, -0.97)),
            (Vector3::z(), -Vector3::z()),
            (Vector3::x(), Vector3::x()),
        ];
        for (a, b) in pairs {
            let r = smallest_rotation(&a, &b).expect("defined");
            assert!((r * a - b.normalize()).norm() < 1e-12);
        }
        assert!(smallest_rotation(&Vector3::zeros(), &Vector3::z()).is_none());
    }

    #[test]
    fn frame_is_orthonormal_right_handed() {
        let m = frame_from_z_and_x_hint(&Vector3::new(0.2, 0.1, -1.0), &Vector3::y()).expect("ok");
        assert!((m.transpose() * m - Matrix3::identity()).amax() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        assert!(frame_from_z_and_x_hint(&Vector3::z(), &Vector3::z()).is_none());
    }
}
