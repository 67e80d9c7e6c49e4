//! One view is sometimes all there is: a torso keypoint usable in one view
//! only (the other view's detection missing, below the confidence gate or
//! outside its image) is placed from that view's depth instead of being
//! triangulated. Default mode only; the reference refuses such a joint.
//!
//! The view's ray through the keypoint meets the view's depth map at the
//! skin (`surface_hit_in_base`). A joint lies under the skin, so the
//! placement continues along the ray until it is `depth_below_surface_m`
//! below that hit (base z is the vertical, as in the depth update): the
//! mirror joint's own depth under the skin when the mirror was triangulated
//! in the same capture, else the configured population median. From there
//! the keypoint is depth-corrected like a triangulated one (its XY is what
//! the targets use). What this costs is the depth's error times the ray's
//! slope, measured in docs/evaluation.md.
//!
//! Its own gates: the keypoint must lie inside its image by a margin (a
//! pose model puts joints beyond the frame on its border), the ray must
//! meet the depth map (within the depth range,
//! not through a hole), the depth around the hit must be smooth (a hit on
//! a silhouette jumps to the stretcher with a pixel's error), and the ray
//! must not be too flat, and (checked in `localize` once the patient is
//! segmented) the hit must be on the patient in that view. A target built
//! on such a keypoint says so.

use nalgebra::{Matrix4, Point2, Point3, Vector3};
use serde::Serialize;

use super::keypoints::{Joint, KeypointResult};
use super::options::Gates;
use crate::geometry::transform::transform_point;
use crate::scene::SceneView;

/// How a single-view keypoint was placed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SingleView {
    /// The one view it was usable in.
    pub view: String,
    /// Where that view's ray through it meets the view's depth (base frame).
    pub surface_hit_in_base: [f64; 3],
    /// The depth under the skin taken for the joint (m), vertically.
    pub depth_below_surface_m: f64,
    pub depth_source: DepthSource,
    /// The ray's angle from the vertical (degrees).
    pub ray_from_vertical_deg: f64,
}

/// Where [`SingleView::depth_below_surface_m`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DepthSource {
    /// The mirror joint, triangulated in the same capture.
    Mirror { joint: &'static str },
    /// `gates.single_view_depth_m` (the population's median).
    Assumed,
}

/// A view's ray (base frame) and where it first meets that view's depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    pub origin: Point3<f64>,
    /// Unit direction, away from the camera.
    pub direction: Vector3<f64>,
    pub hit: Point3<f64>,
}

/// Ray-march step along the colour ray, metres.
const STEP_M: f64 = 0.002;
/// Half-width of the depth window checked around the hit, pixels.
const WINDOW_PX: i64 = 3;

/// The colour pixel `px`'s ray in the base frame and its first crossing of
/// the view's depth map (`base_from_depth`: the depth sensor's pose),
/// marched from `range_m[0]` to `range_m[1]` (capped at 5 m) in 2 mm steps
/// and interpolated between the last sample in front and the first behind.
/// `Err` says why there is none.
pub fn ray_hit(
    view: &SceneView,
    base_from_depth: &Matrix4<f64>,
    px: &Point2<f64>,
    range_m: [f64; 2],
    max_depth_step_m: f64,
) -> Result<RayHit, String> {
    let depth_from_base = base_from_depth
        .try_inverse()
        .ok_or_else(|| format!("{}: the depth pose is singular", view.name))?;
    let (x, y) = view.color_camera.normalized(px);
    let origin = transform_point(&view.base_from_color, &Point3::origin());
    let toward = transform_point(&view.base_from_color, &Point3::new(x, y, 1.0));
    let direction = (toward - origin).normalize();
    let cam = &view.depth_camera;
    let (w, h) = (i64::from(cam.width), i64::from(cam.height));
    if view.depth_raw.len() as i64 != w * h {
        return Err(format!("{}: no depth image", view.name));
    }
    let depth_at = |u: i64, v: i64| -> Option<f64> {
        if u < 0 || v < 0 || u >= w || v >= h {
            return None;
        }
        let raw = view.depth_raw[(v * w + u) as usize];
        (raw != 0).then(|| f64::from(raw) * view.depth_scale_m)
    };
    // The gap along the depth sensor's axis between the depth seen where
    // the ray point projects and the ray point: > 0 in front of the skin.
    let gap = |t: f64| -> Option<(f64, [i64; 2])> {
        let q = transform_point(&depth_from_base, &(origin + direction * t));
        let p = cam.project(&q)?;
        let (u, v) = (p.x.round() as i64, p.y.round() as i64);
        depth_at(u, v).map(|d| (d - q.z, [u, v]))
    };
    let (t0, t1) = (range_m[0].max(0.0), range_m[1].min(5.0));
    let steps = ((t1 - t0) / STEP_M).ceil().max(0.0) as usize;
    let mut prev: Option<(f64, f64)> = None;
    for i in 0..=steps {
        let t = t0 + i as f64 * STEP_M;
        let Some((g, [u, v])) = gap(t) else {
            prev = None;
            continue;
        };
        if let Some((tp, gp)) = prev {
            if gp > 0.0 && g <= 0.0 {
                // A jump across the step is an occluding edge, not skin.
                if gp - g > max_depth_step_m {
                    return Err(format!(
                        "the ray in {} meets a depth edge ({:.0} mm step)",
                        view.name,
                        (gp - g) * 1e3
                    ));
                }
                let mut lo = f64::INFINITY;
                let mut hi = f64::NEG_INFINITY;
                let mut seen = 0;
                for dv in -WINDOW_PX..=WINDOW_PX {
                    for du in -WINDOW_PX..=WINDOW_PX {
                        if let Some(d) = depth_at(u + du, v + dv) {
                            lo = lo.min(d);
                            hi = hi.max(d);
                            seen += 1;
                        }
                    }
                }
                let side = 2 * WINDOW_PX + 1;
                if seen * 2 < side * side {
                    return Err(format!(
                        "the ray in {} meets the depth where most of it is missing",
                        view.name
                    ));
                }
                if hi - lo > max_depth_step_m {
                    return Err(format!(
                        "the depth around the ray's hit in {} steps by {:.0} mm (limit {:.0} mm): a silhouette",
                        view.name,
                        (hi - lo) * 1e3,
                        max_depth_step_m * 1e3
                    ));
                }
                let ts = tp + (t - tp) * gp / (gp - g);
                return Ok(RayHit {
                    origin,
                    direction,
                    hit: origin + direction * ts,
                });
            }
        }
        prev = Some((t, g));
    }
    Err(format!(
        "the ray in {} does not meet its depth within {:.2}–{:.2} m",
        view.name, t0, t1
    ))
}

/// A single-view keypoint must lie `gates.single_view_min_edge_px` inside
/// its image: `Err` says how near the edge it is.
pub fn inside_edge(view: &SceneView, px: &Point2<f64>, gates: &Gates) -> Result<(), String> {
    let (w, h) = (
        f64::from(view.color_camera.width),
        f64::from(view.color_camera.height),
    );
    // Pixel centres at integers: the image spans [-0.5, w - 0.5).
    let margin = (px.x + 0.5)
        .min(px.y + 0.5)
        .min(w - 0.5 - px.x)
        .min(h - 0.5 - px.y);
    if margin >= gates.single_view_min_edge_px {
        Ok(())
    } else {
        Err(format!(
            "the keypoint is {:.0} px from {}'s image edge (limit {:.0} px): a pose model extrapolates there, and one view cannot check it",
            margin.max(0.0),
            view.name,
            gates.single_view_min_edge_px
        ))
    }
}

/// The joint whose mirror image `j` is.
#[must_use]
pub fn mirror(j: Joint) -> Joint {
    match j {
        Joint::LeftShoulder => Joint::RightShoulder,
        Joint::RightShoulder => Joint::LeftShoulder,
        Joint::LeftHip => Joint::RightHip,
        Joint::RightHip => Joint::LeftHip,
    }
}

/// The depth under the skin to take for `j`: its mirror's, when the
/// mirror was triangulated (two views) and depth-corrected in this
/// capture and its correction is positive, else the configured default.
#[must_use]
pub fn depth_below(
    j: Joint,
    mirror_result: Option<&KeypointResult>,
    gates: &Gates,
) -> (f64, DepthSource) {
    let m = mirror(j);
    let measured = mirror_result
        .filter(|k| k.ok && k.single_view.is_none())
        .and_then(|k| k.depth_correction_m)
        .filter(|d| *d > 0.0 && *d <= 0.3);
    if let Some(d) = measured {
        (d, DepthSource::Mirror { joint: m.name() })
    } else {
        let i = usize::from(matches!(j, Joint::LeftHip | Joint::RightHip));
        (gates.single_view_depth_m[i], DepthSource::Assumed)
    }
}

/// Place `kp` (usable in `view` alone) from `hit`, `depth` under the skin:
/// sets its position (`triangulated_in_base`), `single_view` and `ok`;
/// `Err` (with `kp` unchanged) when the ray is too flat.
pub fn place(
    kp: &mut KeypointResult,
    view: &str,
    hit: &RayHit,
    depth: (f64, DepthSource),
    gates: &Gates,
) -> Result<(), String> {
    let down = -hit.direction.z;
    if down < gates.single_view_min_ray_z {
        return Err(format!(
            "the ray in {view} is {:.0}° from the vertical (limit {:.0}°): too flat to place from depth",
            down.clamp(-1.0, 1.0).acos().to_degrees(),
            gates.single_view_min_ray_z.acos().to_degrees()
        ));
    }
    let j = hit.hit + hit.direction * (depth.0 / down);
    kp.triangulated_in_base = Some([j.x, j.y, j.z]);
    kp.after_nn_in_base = None;
    kp.nn_xy_distance_m = None;
    kp.depth_correction_m = None;
    kp.single_view = Some(SingleView {
        view: view.to_owned(),
        surface_hit_in_base: [hit.hit.x, hit.hit.y, hit.hit.z],
        depth_below_surface_m: depth.0,
        depth_source: depth.1,
        ray_from_vertical_deg: down.acos().to_degrees(),
    });
    kp.ok = true;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::PinholeCamera;

    /// A camera 1 m above a table (base z up), looking straight down, with
    /// a 0.1 m step in the depth at column 200.
    fn view() -> SceneView {
        let cam = PinholeCamera::ideal(320, 240, 300.0, 300.0, 160.0, 120.0);
        // camera_from_base: x → x, y → −y, z → −z, camera at z = 1.
        let base_from_color = Matrix4::new(
            1.0, 0.0, 0.0, 0.0, //
            0.0, -1.0, 0.0, 0.0, //
            0.0, 0.0, -1.0, 1.0, //
            0.0, 0.0, 0.0, 1.0,
        );
        let depth_raw = (0..240)
            .flat_map(|_| (0..320).map(|u| if u < 200 { 1000u16 } else { 900 }))
            .collect();
        SceneView {
            name: "cam0".into(),
            color_camera: cam,
            depth_camera: cam,
            base_from_color,
            color_from_depth: None,
            depth_raw,
            depth_scale_m: 0.001,
            keypoints: None,
        }
    }

    /// `ray_hit` through pixel `(u, v)` of `view`, its colour pose as the
    /// depth pose, the default depth step.
    fn hit_at(view: &SceneView, u: f64, v: f64, range_m: [f64; 2]) -> Result<RayHit, String> {
        ray_hit(
            view,
            &view.base_from_color,
            &Point2::new(u, v),
            range_m,
            0.03,
        )
    }

    #[test]
    fn the_ray_meets_the_depth_where_the_skin_is() {
        let v = view();
        // Pixel (100, 60): x = −0.2, y = −0.2 in the camera at 1 m depth,
        // so base (−0.2, 0.2, 0) on the table.
        let r = hit_at(&v, 100.0, 60.0, [0.16, 10.0]).expect("hits");
        let want = Point3::new(-0.2 / 1.0, 0.2, 0.0);
        assert!((r.hit - want).norm() < 1e-3, "{:?}", r.hit);
        assert!((r.direction.norm() - 1.0).abs() < 1e-12 && r.direction.z < 0.0);
        // Beyond the step: the raised part, 0.1 m higher.
        let r = hit_at(&v, 260.0, 120.0, [0.16, 10.0]).expect("hits");
        assert!((r.hit.z - 0.1).abs() < 1e-3, "{:?}", r.hit);
    }

    #[test]
    fn a_silhouette_a_hole_or_no_depth_is_refused_with_why() {
        let mut v = view();
        let e = hit_at(&v, 199.0, 120.0, [0.16, 10.0]).expect_err("at the step");
        assert!(e.contains("edge") || e.contains("silhouette"), "{e}");
        v.depth_raw.iter_mut().for_each(|d| *d = 0);
        let e = hit_at(&v, 100.0, 60.0, [0.16, 10.0]).expect_err("no depth");
        assert!(e.contains("does not meet"), "{e}");
        let e = hit_at(&view(), 100.0, 60.0, [0.16, 0.5]).expect_err("out of range");
        assert!(e.contains("0.16–0.50"), "{e}");
    }

    #[test]
    fn the_joint_lies_its_depth_under_the_hit_along_the_ray() {
        let v = view();
        let r = hit_at(&v, 100.0, 60.0, [0.16, 10.0]).expect("hits");
        let mut kp = crate::method::keypoints::triangulate_joint(Joint::LeftHip, &[], None, false);
        let gates = Gates::default();
        place(&mut kp, "cam0", &r, (0.12, DepthSource::Assumed), &gates).expect("places");
        let p = kp.triangulated_in_base.expect("placed");
        // 0.12 m below the hit, on the ray: the ray's slope carries it outwards.
        assert!((p[2] - (r.hit.z - 0.12)).abs() < 1e-9, "{p:?}");
        let along = (Point3::new(p[0], p[1], p[2]) - r.origin).normalize();
        assert!((along - r.direction).norm() < 1e-9);
        assert!(kp.ok);
        let sv = kp.single_view.expect("flagged");
        assert!(
            (sv.ray_from_vertical_deg - (r.direction.z.abs().acos().to_degrees())).abs() < 1e-9
        );
        // A flat ray is refused and changes nothing.
        let flat = RayHit {
            direction: Vector3::new(1.0, 0.0, -0.3).normalize(),
            ..r
        };
        let mut kp2 = crate::method::keypoints::triangulate_joint(Joint::LeftHip, &[], None, false);
        let e = place(
            &mut kp2,
            "cam0",
            &flat,
            (0.12, DepthSource::Assumed),
            &gates,
        )
        .expect_err("flat");
        assert!(e.contains("too flat"), "{e}");
        assert!(kp2.triangulated_in_base.is_none() && !kp2.ok);
    }

    #[test]
    fn a_keypoint_at_the_image_edge_is_refused() {
        let v = view();
        let g = Gates::default();
        assert!(inside_edge(&v, &Point2::new(160.0, 120.0), &g).is_ok());
        assert!(inside_edge(&v, &Point2::new(9.5, 120.0), &g).is_ok());
        let e = inside_edge(&v, &Point2::new(160.0, 236.6), &g).expect_err("3 px from the bottom");
        assert!(e.contains("3 px from cam0's image edge"), "{e}");
        assert!(inside_edge(&v, &Point2::new(309.6, 20.0), &g).is_err());
        assert!(inside_edge(&v, &Point2::new(-3.0, 20.0), &g).is_err());
    }

    #[test]
    fn the_depth_comes_from_a_triangulated_mirror_or_the_default() {
        let g = Gates::default();
        assert_eq!(
            depth_below(Joint::LeftHip, None, &g),
            (0.12, DepthSource::Assumed)
        );
        assert_eq!(
            depth_below(Joint::RightShoulder, None, &g),
            (0.06, DepthSource::Assumed)
        );
        let mut m = crate::method::keypoints::triangulate_joint(Joint::RightHip, &[], None, false);
        m.ok = true;
        m.depth_correction_m = Some(0.09);
        assert_eq!(
            depth_below(Joint::LeftHip, Some(&m), &g),
            (0.09, DepthSource::Mirror { joint: "right_hip" })
        );
        // A mirror that is itself single-view, or above the skin, is not a measurement.
        m.single_view = Some(SingleView {
            view: "cam0".into(),
            surface_hit_in_base: [0.0; 3],
            depth_below_surface_m: 0.12,
            depth_source: DepthSource::Assumed,
            ray_from_vertical_deg: 0.0,
        });
        assert_eq!(
            depth_below(Joint::LeftHip, Some(&m), &g).1,
            DepthSource::Assumed
        );
        m.single_view = None;
        m.depth_correction_m = Some(-0.01);
        assert_eq!(
            depth_below(Joint::LeftHip, Some(&m), &g).1,
            DepthSource::Assumed
        );
    }
}
