//! `calibrate plan`: well-spread gripper poses for one camera placement —
//! the tag in the camera's view (all four corners inside the image, at a
//! working distance, facing the camera, tilted about varied axes), the
//! gripper inside the envelope (workspace box, UR3e reach from the
//! shoulder, outside the keep-out). Candidates are drawn along the
//! camera's rays, then chosen greedily, each the farthest (in position and
//! orientation together) from those already chosen. Pure and seeded.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use pleura_envelope::Envelope;

use super::handeye::{rotation_span_deg, Sample};
use super::tag::TagSpec;
use crate::geometry::camera::PinholeCamera;
use crate::synth::rng::Rng;

/// What to plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanSpec {
    pub samples: usize,
    /// The tag's tilt from facing the camera, at most (deg).
    pub tilt_deg: f64,
    /// The tag's distance from the camera (m).
    pub min_distance_m: f64,
    pub max_distance_m: f64,
    /// The corners' distance from the image border, at least (px).
    pub margin_px: f64,
    pub seed: u64,
}

impl Default for PlanSpec {
    fn default() -> Self {
        Self {
            samples: 30,
            tilt_deg: 35.0,
            min_distance_m: 0.30,
            max_distance_m: 0.70,
            margin_px: 25.0,
            seed: 1,
        }
    }
}

/// The planned gripper poses and their rotation span (deg).
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub base_from_gripper: Vec<Isometry3<f64>>,
    pub rotation_span_deg: f64,
    pub candidates: usize,
}

/// Whether the tag, with the gripper at `g`, is well in view.
#[must_use]
pub fn in_view(
    cam: &PinholeCamera,
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    tag: &TagSpec,
    g: &Isometry3<f64>,
    margin_px: f64,
) -> bool {
    let c = x.inverse() * g * y;
    let z = c.rotation * Vector3::z();
    if z.dot(&c.translation.vector.normalize()) < 0.3 {
        return false;
    }
    tag.corners().iter().all(|p| {
        let q = c * p;
        q.z > 0.05
            && cam.project(&q).is_some_and(|u: Point2<f64>| {
                u.x > margin_px
                    && u.y > margin_px
                    && u.x < f64::from(cam.width) - margin_px
                    && u.y < f64::from(cam.height) - margin_px
            })
    })
}

/// Plan `spec.samples` poses; an error when the camera sees too little of
/// the reachable workspace for that many.
pub fn plan(
    env: &Envelope,
    cam: &PinholeCamera,
    base_from_camera: &Isometry3<f64>,
    gripper_from_tag: &Isometry3<f64>,
    tag: &TagSpec,
    spec: &PlanSpec,
) -> Result<Plan, String> {
    let mut rng = Rng::new(&[spec.seed, 0x91a4]);
    let mut cands: Vec<Isometry3<f64>> = Vec::new();
    for _ in 0..(400 * spec.samples.max(1)) {
        if cands.len() >= 40 * spec.samples {
            break;
        }
        let u = rng.uniform(0.2, 0.8) * f64::from(cam.width);
        let v = rng.uniform(0.2, 0.8) * f64::from(cam.height);
        let d = rng.uniform(spec.min_distance_m, spec.max_distance_m);
        let p_cam = cam.deproject(&Point2::new(u, v), d);
        let p = base_from_camera * p_cam;
        let to_cam = (base_from_camera.translation.vector - p.coords).normalize();
        let face = UnitQuaternion::rotation_between(&Vector3::z(), &-to_cam)
            .unwrap_or_else(UnitQuaternion::identity);
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal())
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::x);
        let tilt =
            UnitQuaternion::from_scaled_axis(axis * rng.uniform(0.0, spec.tilt_deg).to_radians());
        let spin = UnitQuaternion::from_scaled_axis(to_cam * rng.uniform(-0.7, 0.7));
        let base_from_tag = Isometry3::from_parts(Translation3::from(p.coords), spin * tilt * face);
        let g = base_from_tag * gripper_from_tag.inverse();
        let gp = Point3::from(g.translation.vector);
        if env.check_position(&gp).is_err() {
            continue;
        }
        if !in_view(
            cam,
            base_from_camera,
            gripper_from_tag,
            tag,
            &g,
            spec.margin_px,
        ) {
            continue;
        }
        cands.push(g);
    }
    if cands.len() < spec.samples {
        return Err(format!(
            "only {} reachable poses put the tag in this camera's view (of the {} wanted): check the camera's placement and the envelope",
            cands.len(),
            spec.samples
        ));
    }
    // Farthest-point selection in position (per 10 cm) and orientation
    // (per 30°) together.
    let dist = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
        let dp = (a.translation.vector - b.translation.vector).norm() / 0.10;
        let dr = a.rotation.angle_to(&b.rotation).to_degrees() / 30.0;
        dp.hypot(dr)
    };
    let mut chosen = vec![cands.swap_remove(0)];
    let mut nearest: Vec<f64> = cands.iter().map(|c| dist(c, &chosen[0])).collect();
    while chosen.len() < spec.samples {
        let (i, _) = nearest
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .ok_or("no candidates left")?;
        let c = cands.swap_remove(i);
        nearest.swap_remove(i);
        for (k, n) in nearest.iter_mut().enumerate() {
            *n = n.min(dist(&cands[k], &c));
        }
        chosen.push(c);
    }
    let as_samples: Vec<Sample> = chosen
        .iter()
        .map(|g| Sample {
            base_from_gripper: *g,
            camera_from_tag: Isometry3::identity(),
        })
        .collect();
    Ok(Plan {
        rotation_span_deg: rotation_span_deg(&as_samples),
        candidates: nearest.len() + chosen.len(),
        base_from_gripper: chosen,
    })
}
