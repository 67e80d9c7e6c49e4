//! `calibrate plan`: well-spread gripper poses for one camera placement —
//! the tag in the camera's view (all four corners inside the image, at a
//! working distance, facing the camera, tilted about varied axes), the
//! gripper inside the envelope (workspace box, UR3e reach from the
//! shoulder, outside the keep-out) with a UR3e joint solution near the
//! home configuration, and the tag assembly above the calibration floor
//! (`min_gripper_z_m`). Candidates are drawn along the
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
    /// The lowest the gripper may be (base z, m): the calibration floor
    /// plus how far below the flange the tag assembly reaches.
    pub min_gripper_z_m: f64,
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
            min_gripper_z_m: f64::NEG_INFINITY,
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

/// The legs the run moves by (up to the higher height keeping the
/// orientation, across while turning, down), each inside the envelope as
/// the run validates it (a rise can leave the reach sphere even when both
/// ends are in it), followed step by step (1 cm, 2°) with a UR3e joint
/// solution near the previous one at every step and no joint jumping more
/// than 0.3 rad: the joints at the end, or `None` where the envelope would
/// refuse a leg or the arm would stop (a singularity, a joint limit, a
/// branch jump).
#[must_use]
pub fn route(
    env: &Envelope,
    from: &Isometry3<f64>,
    to: &Isometry3<f64>,
    q: [f64; 6],
) -> Option<[f64; 6]> {
    use pleura_robot::ur3e;
    let z = from.translation.z.max(to.translation.z);
    let rise = Isometry3::from_parts(
        Translation3::new(from.translation.x, from.translation.y, z),
        from.rotation,
    );
    let over = Isometry3::from_parts(
        Translation3::new(to.translation.x, to.translation.y, z),
        to.rotation,
    );
    let mut q = q;
    let mut at = *from;
    for next in [rise, over, *to] {
        env.check_segment(
            &Point3::from(at.translation.vector),
            &Point3::from(next.translation.vector),
        )
        .ok()?;
        let d = (next.translation.vector - at.translation.vector).norm();
        let a = at.rotation.angle_to(&next.rotation).to_degrees();
        let n = ((d / 0.01).max(a / 2.0).ceil() as usize).max(1);
        for k in 1..=n {
            let f = k as f64 / n as f64;
            let p = at.translation.vector.lerp(&next.translation.vector, f);
            let r = at.rotation.slerp(&next.rotation, f);
            let tool = pleura_envelope::ToolPose {
                position_in_base: Point3::from(p),
                base_from_tool: r.to_rotation_matrix().into_inner(),
            };
            let qn = ur3e::inverse(&tool.to_pose6(), &q).ok()?;
            if qn.iter().zip(&q).any(|(a, b)| (a - b).abs() > 0.3) {
                return None;
            }
            q = qn;
        }
        at = next;
    }
    Some(q)
}

/// Plan `spec.samples` poses, in the order the arm visits them from
/// `start` (each reached from the previous by legs it can follow); an
/// error when the camera sees too little of the reachable workspace for
/// that many.
pub fn plan(
    env: &Envelope,
    cam: &PinholeCamera,
    base_from_camera: &Isometry3<f64>,
    gripper_from_tag: &Isometry3<f64>,
    tag: &TagSpec,
    spec: &PlanSpec,
    start: &Isometry3<f64>,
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
        if env.check_position(&gp).is_err() || gp.z < spec.min_gripper_z_m {
            continue;
        }
        // A UR3e joint solution exists (the controller stops where none does).
        let tool = pleura_envelope::ToolPose {
            position_in_base: gp,
            base_from_tool: g.rotation.to_rotation_matrix().into_inner(),
        };
        if pleura_robot::ur3e::inverse(&tool.to_pose6(), &pleura_robot::ur3e::HOME).is_err() {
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
    let want = spec.samples + spec.samples / 2;
    let mut chosen = vec![cands.swap_remove(0)];
    let mut nearest: Vec<f64> = cands.iter().map(|c| dist(c, &chosen[0])).collect();
    while chosen.len() < want && !cands.is_empty() {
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
    // The visiting order: from the start, the nearest pose the arm can
    // reach by its legs, until enough.
    if start.translation.vector.z < spec.min_gripper_z_m {
        return Err(format!(
            "the arm starts at z = {:.3} m, below the calibration floor's {:.3} m for the gripper: move it up first",
            start.translation.vector.z, spec.min_gripper_z_m
        ));
    }
    let start_tool = pleura_envelope::ToolPose {
        position_in_base: Point3::from(start.translation.vector),
        base_from_tool: start.rotation.to_rotation_matrix().into_inner(),
    };
    let mut q = pleura_robot::ur3e::inverse_any(&start_tool.to_pose6())
        .map_err(|e| format!("the start pose has no joint solution: {e}"))?;
    let mut at = *start;
    let mut order = Vec::with_capacity(spec.samples);
    let mut left = chosen;
    while order.len() < spec.samples && !left.is_empty() {
        left.sort_by(|a, b| dist(a, &at).total_cmp(&dist(b, &at)));
        let Some((i, qn)) = left
            .iter()
            .enumerate()
            .find_map(|(i, g)| route(env, &at, g, q).map(|qn| (i, qn)))
        else {
            break;
        };
        let g = left.remove(i);
        q = qn;
        at = g;
        order.push(g);
    }
    if order.len() < spec.samples {
        return Err(format!(
            "only {} of {} poses can be visited in turn without a singularity or a joint limit on the way",
            order.len(),
            spec.samples
        ));
    }
    let chosen = order;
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
