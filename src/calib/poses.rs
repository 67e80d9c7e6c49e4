//! Synthetic eye-to-hand data at the pose level: a camera above the
//! cell, a tag on the gripper, gripper poses spread in position and
//! orientation with the tag facing the camera, and the tag poses the
//! camera would measure — exactly, or with seeded measurement noise.
//! For tests and the solver table; images come later (`calibrate synth`).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::handeye::Sample;
use crate::synth::rng::Rng;

/// A cell: the true `base_from_camera` and `gripper_from_tag`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub base_from_camera: Isometry3<f64>,
    pub gripper_from_tag: Isometry3<f64>,
}

impl Truth {
    /// A D415 0.6 m above the table looking down and back at the arm, the
    /// tag 6 cm out from the flange, turned a little.
    #[must_use]
    pub fn reference_like() -> Self {
        let look = UnitQuaternion::from_euler_angles(std::f64::consts::PI - 0.45, 0.05, 0.3);
        Self {
            base_from_camera: Isometry3::from_parts(Translation3::new(0.35, -0.10, 0.65), look),
            gripper_from_tag: Isometry3::from_parts(
                Translation3::new(0.01, -0.005, 0.06),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4),
            ),
        }
    }
}

/// `n` samples: gripper positions in a 30 × 30 × 20 cm box below the
/// camera, the tag turned towards the camera then tilted by up to
/// `tilt_deg` about random axes; `noise_mm` / `noise_deg` (σ) perturb
/// each measured tag pose.
#[must_use]
pub fn samples(
    truth: &Truth,
    n: usize,
    tilt_deg: f64,
    noise_mm: f64,
    noise_deg: f64,
    seed: u64,
) -> Vec<Sample> {
    let mut rng = Rng::new(&[seed, 0x00ca_11b5]);
    let cam = truth.base_from_camera;
    (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.uniform(0.20, 0.50),
                rng.uniform(-0.25, 0.05),
                rng.uniform(0.10, 0.30),
            );
            // The tag's z (into the tag) away from the camera: its face towards it.
            let to_cam = (cam.translation.vector - p).normalize();
            let face = UnitQuaternion::rotation_between(&Vector3::z(), &-to_cam)
                .unwrap_or_else(UnitQuaternion::identity);
            let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
            let tilt = UnitQuaternion::from_scaled_axis(
                axis.try_normalize(1e-9).unwrap_or_else(Vector3::x)
                    * rng.uniform(-tilt_deg, tilt_deg).to_radians(),
            );
            let spin = UnitQuaternion::from_scaled_axis(to_cam * rng.uniform(-0.6, 0.6));
            let base_from_tag = Isometry3::from_parts(Translation3::from(p), spin * tilt * face);
            let base_from_gripper = base_from_tag * truth.gripper_from_tag.inverse();
            let exact = cam.inverse() * base_from_tag;
            let dr = UnitQuaternion::from_scaled_axis(
                Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise_deg.to_radians(),
            );
            let dt = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * (noise_mm * 1e-3);
            let camera_from_tag = Isometry3::from_parts(
                Translation3::from(exact.translation.vector + dt),
                dr * exact.rotation,
            );
            Sample {
                base_from_gripper,
                camera_from_tag,
            }
        })
        .collect()
}
