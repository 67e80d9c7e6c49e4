//! What each view's depth gave, and which views see the surface where a
//! target lands: degraded input is reported, never fused in silence. A
//! view whose depth is all zero, or whose scale is absurd (every sample
//! outside the sensor's range), contributes nothing; the report says so,
//! and a target whose surface only one view saw says so too.

use nalgebra::{Matrix4, Point3};
use serde::Serialize;

use crate::geometry::transform::transform_point;
use crate::scene::Scene;

/// One view's depth, counted.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewDepth {
    pub view: String,
    pub pixels: usize,
    /// Non-zero samples.
    pub valid: usize,
    /// Valid samples outside the sensor's range (`depth_range_m`).
    pub out_of_range: usize,
    /// Valid samples beyond the fusion's `depth_trunc_m` (not fused).
    pub beyond_trunc: usize,
    /// Samples fused: valid, in range, within the truncation.
    pub used: usize,
    /// `used / pixels`.
    pub used_fraction: f64,
}

/// Count every view's depth samples.
#[must_use]
pub fn view_depth(scene: &Scene, range_m: [f64; 2], trunc_m: f64) -> Vec<ViewDepth> {
    scene
        .views
        .iter()
        .map(|v| count_depth(&v.name, &v.depth_raw, v.depth_scale_m, range_m, trunc_m))
        .collect()
}

/// One view's counts. A sample's class depends on its raw value alone, so
/// the raw values are counted first and each distinct value classified
/// once (the same counts as classifying every sample, `count_depth_is_per_sample`;
/// a 640×480 image has a few thousand distinct values).
fn count_depth(
    name: &str,
    raw: &[u16],
    scale_m: f64,
    range_m: [f64; 2],
    trunc_m: f64,
) -> ViewDepth {
    let mut hist = vec![0usize; usize::from(u16::MAX) + 1];
    for &r in raw {
        hist[usize::from(r)] += 1;
    }
    let (mut valid, mut out, mut beyond, mut used) = (0, 0, 0, 0);
    for (r, &n) in hist.iter().enumerate().skip(1) {
        if n == 0 {
            continue;
        }
        let r = r as u16;
        valid += n;
        let d = f64::from(r) * scale_m;
        if !(range_m[0]..=range_m[1]).contains(&d) {
            out += n;
        } else if crate::geometry::tsdf::fused_depth_m(r, scale_m, trunc_m).is_none() {
            beyond += n;
        } else {
            used += n;
        }
    }
    let pixels = raw.len();
    ViewDepth {
        view: name.to_owned(),
        pixels,
        valid,
        out_of_range: out,
        beyond_trunc: beyond,
        used,
        used_fraction: if pixels == 0 {
            0.0
        } else {
            used as f64 / pixels as f64
        },
    }
}

/// The warnings of the counts: a view below `min_fraction` of its pixels.
#[must_use]
pub fn depth_warnings(views: &[ViewDepth], min_fraction: f64) -> Vec<String> {
    views
        .iter()
        .filter(|v| v.used_fraction < min_fraction)
        .map(|v| {
            format!(
                "{}: only {:.1} % of its depth pixels were fused ({} valid, {} outside the sensor's range, {} beyond the truncation; limit {:.0} %): the surface comes from the other views",
                v.view,
                v.used_fraction * 100.0,
                v.valid,
                v.out_of_range,
                v.beyond_trunc,
                min_fraction * 100.0
            )
        })
        .collect()
}

/// The views whose depth sees `p` (base frame): a valid sample within two
/// pixels of its projection, within `tol_m` of its depth. `None` when the
/// scene carries no depth images (the evaluation drops them once fused).
#[must_use]
pub fn views_seeing(
    p: &Point3<f64>,
    scene: &Scene,
    base_from_depth: &[Matrix4<f64>],
    tol_m: f64,
) -> Option<Vec<String>> {
    let mut out = Vec::new();
    let mut any_depth = false;
    for (v, pose) in scene.views.iter().zip(base_from_depth) {
        let (w, h) = (
            i64::from(v.depth_camera.width),
            i64::from(v.depth_camera.height),
        );
        if v.depth_raw.len() as i64 != w * h {
            continue;
        }
        any_depth = true;
        let Some(cam_from_base) = pose.try_inverse() else {
            continue;
        };
        let q = transform_point(&cam_from_base, p);
        if q.z <= 0.0 {
            continue;
        }
        let Some(px) = v.depth_camera.project(&q) else {
            continue;
        };
        let (cx, cy) = (px.x.round() as i64, px.y.round() as i64);
        let seen = (-2..=2).any(|dy| {
            (-2..=2).any(|dx| {
                let (x, y) = (cx + dx, cy + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    return false;
                }
                let r = v.depth_raw[(y * w + x) as usize];
                r != 0 && (f64::from(r) * v.depth_scale_m - q.z).abs() <= tol_m
            })
        });
        if seen {
            out.push(v.name.clone());
        }
    }
    any_depth.then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition: every sample classified on its own.
    fn per_sample(raw: &[u16], scale_m: f64, range_m: [f64; 2], trunc_m: f64) -> [usize; 4] {
        let mut c = [0; 4];
        for &r in raw.iter().filter(|r| **r != 0) {
            c[0] += 1;
            let d = f64::from(r) * scale_m;
            if !(range_m[0]..=range_m[1]).contains(&d) {
                c[1] += 1;
            } else if crate::geometry::tsdf::fused_depth_m(r, scale_m, trunc_m).is_none() {
                c[2] += 1;
            } else {
                c[3] += 1;
            }
        }
        c
    }

    #[test]
    fn count_depth_is_per_sample() {
        // Every class, values at the range's and the truncation's edges,
        // the largest raw value, and zeros.
        let mut raw: Vec<u16> = vec![
            0,
            0,
            1,
            199,
            200,
            201,
            1149,
            1150,
            1151,
            3000,
            9999,
            10001,
            u16::MAX,
        ];
        let mut x = 12345u32;
        for _ in 0..5000 {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
            raw.push((x >> 16) as u16 % 12_000);
        }
        for (scale, range, trunc) in [
            (0.001, [0.2, 10.0], 1.15),
            (0.000_125, [0.1, 3.0], 1.0),
            (0.001, [0.3, 2.0], 0.5),
        ] {
            let v = count_depth("cam", &raw, scale, range, trunc);
            let want = per_sample(&raw, scale, range, trunc);
            assert_eq!([v.valid, v.out_of_range, v.beyond_trunc, v.used], want);
            assert!(
                want.iter().skip(1).all(|n| *n > 0),
                "every class occurs: {want:?}"
            );
            assert_eq!(v.pixels, raw.len());
        }
        let empty = count_depth("cam", &[], 0.001, [0.2, 10.0], 1.0);
        assert_eq!(
            (empty.pixels, empty.valid, empty.used_fraction),
            (0, 0, 0.0)
        );
    }
}
