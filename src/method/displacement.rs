//! Has the patient moved since the localization? Before an approach the
//! daemon takes a fresh capture and compares each camera's depth around
//! the target with the depth the localization was computed from: the same
//! camera, the same pixels, so no fusion or registration is needed and the
//! answer is in millimetres of the sensor's own measurement.

use nalgebra::{Matrix4, Point3};

use crate::geometry::transform::transform_point;
use crate::scene::{Scene, SceneView};

/// Depth pixels both captures must have around the target in a view for
/// that view to count.
pub const MIN_SAMPLES: usize = 30;

/// What one view saw.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewShift {
    pub view: String,
    /// Median absolute depth change of the pixels valid in both (m).
    pub shift_m: f64,
    pub samples: usize,
}

/// The surface around `point` (base frame) moved by at most this much:
/// per view, the median absolute change in depth of the pixels within
/// `radius_m` of the point's projection that are valid in both captures;
/// the largest over the views that saw it. `Err` when no view saw it in
/// both (the patient cannot be verified), or the captures are of
/// different cameras.
pub fn surface_shift(
    before: &Scene,
    after: &Scene,
    point: &Point3<f64>,
    radius_m: f64,
) -> Result<(f64, Vec<ViewShift>), String> {
    let mut shifts = Vec::new();
    for b in &before.views {
        let Some(a) = after.views.iter().find(|v| v.name == b.name) else {
            continue;
        };
        if a.depth_camera != b.depth_camera
            || a.base_from_color != b.base_from_color
            || a.depth_raw.len() != b.depth_raw.len()
        {
            return Err(format!(
                "{}: the fresh capture's camera or calibration differs from the localization's",
                b.name
            ));
        }
        if let Some(s) = view_shift(b, a, point, radius_m) {
            shifts.push(s);
        }
    }
    let worst = shifts
        .iter()
        .map(|s| s.shift_m)
        .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
    match worst {
        Some(w) => Ok((w, shifts)),
        None => Err(format!(
            "no view has {MIN_SAMPLES} depth samples within {:.0} mm of the target in both captures",
            radius_m * 1e3
        )),
    }
}

fn depth_pose(v: &SceneView) -> Matrix4<f64> {
    v.base_from_color * v.color_from_depth.unwrap_or_else(Matrix4::identity)
}

fn view_shift(
    b: &SceneView,
    a: &SceneView,
    point: &Point3<f64>,
    radius_m: f64,
) -> Option<ViewShift> {
    let cam_from_base = depth_pose(b).try_inverse()?;
    let q = transform_point(&cam_from_base, point);
    let px = b.depth_camera.project(&q)?;
    let (w, h) = (
        i64::from(b.depth_camera.width),
        i64::from(b.depth_camera.height),
    );
    let r_px = (radius_m * b.depth_camera.fx / q.z).clamp(1.0, 200.0);
    let r = r_px.ceil() as i64;
    let (cx, cy) = (px.x.round() as i64, px.y.round() as i64);
    let mut d = Vec::new();
    for y in (cy - r).max(0)..=(cy + r).min(h - 1) {
        for x in (cx - r).max(0)..=(cx + r).min(w - 1) {
            let (dx, dy) = ((x - cx) as f64, (y - cy) as f64);
            if dx * dx + dy * dy > r_px * r_px {
                continue;
            }
            let i = (y * w + x) as usize;
            let (rb, ra) = (b.depth_raw[i], a.depth_raw[i]);
            if rb == 0 || ra == 0 {
                continue;
            }
            d.push((f64::from(ra) * a.depth_scale_m - f64::from(rb) * b.depth_scale_m).abs());
        }
    }
    if d.len() < MIN_SAMPLES {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(ViewShift {
        view: b.name.clone(),
        shift_m: d[d.len() / 2],
        samples: d.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sim-fixtures/torso-01");
        crate::ingest::scene_from_capture(&pleura_camera::read_capture(&dir).expect("capture"))
    }

    /// T1 of the project's capture (truth.json).
    fn t1() -> Point3<f64> {
        Point3::new(0.42, 0.09, -0.015)
    }

    fn shifted(s: &Scene, raw_units: i32) -> Scene {
        let mut s = s.clone();
        for v in &mut s.views {
            for r in &mut v.depth_raw {
                if *r != 0 {
                    *r = (i32::from(*r) + raw_units).clamp(1, 65_535) as u16;
                }
            }
        }
        s
    }

    #[test]
    fn the_same_capture_has_not_moved_and_a_shifted_one_has_moved_by_the_shift() {
        let s = scene();
        let (d, views) = surface_shift(&s, &s, &t1(), 0.03).expect("seen");
        assert!(d.abs() < 1e-12, "{d}");
        assert_eq!(views.len(), 2, "both views see T1");
        // 1 mm raw units: 15 mm towards the cameras, 4 mm away.
        for (units, want) in [(-15, 0.015), (4, 0.004)] {
            let (d, _) = surface_shift(&s, &shifted(&s, units), &t1(), 0.03).expect("seen");
            assert!((d - want).abs() < 1e-9, "{units}: {d}");
        }
    }

    #[test]
    fn a_view_without_depth_there_does_not_count_and_none_at_all_is_an_error() {
        let s = scene();
        let mut one = s.clone();
        one.views[0].depth_raw.iter_mut().for_each(|r| *r = 0);
        let (_, views) = surface_shift(&s, &one, &t1(), 0.03).expect("the other view");
        assert_eq!(views.len(), 1);
        let mut none = one.clone();
        none.views[1].depth_raw.iter_mut().for_each(|r| *r = 0);
        let e = surface_shift(&s, &none, &t1(), 0.03).expect_err("nothing seen");
        assert!(e.contains("no view"), "{e}");
        // A point behind every camera is seen by none.
        assert!(surface_shift(&s, &s, &Point3::new(0.0, 0.0, 5.0), 0.03).is_err());
        // Another camera is not a comparison.
        let mut moved = s.clone();
        moved.views[1].base_from_color[(0, 3)] += 0.1;
        assert!(surface_shift(&s, &moved, &t1(), 0.03).is_err());
    }
}
