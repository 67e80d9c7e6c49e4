//! Depth → colour registration: the depth image re-sampled on the colour
//! camera's pixel grid, as librealsense's `align` does. Each depth pixel's
//! footprint (its corners at ±½ pixel) is projected into the colour image
//! at its depth and filled with a z-buffer, so the nearer surface wins and
//! no pinholes appear where the colour image is finer.

use nalgebra::{Matrix4, Point2};

use super::camera::PinholeCamera;
use super::transform::transform_point;

/// Depth along the colour camera's optical axis, metres, row-major on the
/// colour grid; 0 = no depth.
#[must_use]
pub fn register_depth_to_color(
    depth_raw: &[u16],
    scale_m: f64,
    depth_camera: &PinholeCamera,
    color_camera: &PinholeCamera,
    color_from_depth: &Matrix4<f64>,
) -> Vec<f32> {
    let (dw, dh) = (depth_camera.width as usize, depth_camera.height as usize);
    let (cw, ch) = (
        i64::from(color_camera.width),
        i64::from(color_camera.height),
    );
    let mut out = vec![f32::INFINITY; (cw * ch) as usize];
    if depth_raw.len() != dw * dh {
        return vec![0.0; (cw * ch) as usize];
    }
    for v in 0..dh {
        for u in 0..dw {
            let raw = depth_raw[v * dw + u];
            if raw == 0 {
                continue;
            }
            let d = f64::from(raw) * scale_m;
            let corner = |du: f64, dv: f64| {
                let p = depth_camera.deproject(&Point2::new(u as f64 + du, v as f64 + dv), d);
                let q = transform_point(color_from_depth, &p);
                color_camera.project(&q).map(|px| (px, q.z))
            };
            let (Some((a, za)), Some((b, zb))) = (corner(-0.5, -0.5), corner(0.5, 0.5)) else {
                continue;
            };
            let z = (0.5 * (za + zb)) as f32;
            let (x0, x1) = (a.x.min(b.x).round() as i64, a.x.max(b.x).round() as i64);
            let (y0, y1) = (a.y.min(b.y).round() as i64, a.y.max(b.y).round() as i64);
            for y in y0.max(0)..=y1.min(ch - 1) {
                for x in x0.max(0)..=x1.min(cw - 1) {
                    let i = (y * cw + x) as usize;
                    if z < out[i] {
                        out[i] = z;
                    }
                }
            }
        }
    }
    for z in &mut out {
        if !z.is_finite() {
            *z = 0.0;
        }
    }
    out
}
