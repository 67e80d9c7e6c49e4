//! Pinhole cameras with the `RealSense` distortion models.
//!
//! Conventions (as librealsense): pixel `u = fx·x' + cx`, `v = fy·y' + cy`
//! with `(x', y')` the (distorted) normalised coordinates, origin at the
//! top-left pixel's corner-free centre convention of rs2 (no half-pixel shift).
//! - `BrownConrady`: the coefficients map ideal → distorted coordinates;
//!   `project` applies them, `deproject` inverts them iteratively.
//! - `InverseBrownConrady`: the coefficients map distorted → ideal
//!   coordinates; `deproject` applies them, `project` inverts them.
//!
//! Coefficients are `[k1, k2, p1, p2, k3]`.

use nalgebra::{Matrix3, Point2, Point3};

/// The largest pixel coordinate [`PinholeCamera::project`] returns (px).
pub const MAX_PIXEL: f64 = 1e7;

/// Lens distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    None,
    BrownConrady([f64; 5]),
    InverseBrownConrady([f64; 5]),
}

/// A pinhole camera with optional distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

/// The Brown–Conrady polynomial on normalised coordinates.
fn brown_conrady(x: f64, y: f64, c: &[f64; 5]) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *c;
    let r2 = x * x + y * y;
    let f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    let xd = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
    (xd, yd)
}

/// Invert the Brown–Conrady polynomial by Newton iteration with a numeric
/// Jacobian; converges to machine precision in a handful of steps for the
/// distortion magnitudes of real lenses.
fn brown_conrady_inverse(xd: f64, yd: f64, c: &[f64; 5]) -> (f64, f64) {
    let (mut x, mut y) = (xd, yd);
    for _ in 0..20 {
        let (fx, fy) = brown_conrady(x, y, c);
        let (ex, ey) = (fx - xd, fy - yd);
        if ex.abs() < 1e-15 && ey.abs() < 1e-15 {
            break;
        }
        let h = 1e-7;
        let (ax, ay) = brown_conrady(x + h, y, c);
        let (bx, by) = brown_conrady(x, y + h, c);
        let (j00, j10) = ((ax - fx) / h, (ay - fy) / h);
        let (j01, j11) = ((bx - fx) / h, (by - fy) / h);
        let det = j00 * j11 - j01 * j10;
        if det.abs() < 1e-12 {
            break;
        }
        x -= (j11 * ex - j01 * ey) / det;
        y -= (-j10 * ex + j00 * ey) / det;
    }
    (x, y)
}

impl PinholeCamera {
    /// Camera without distortion.
    #[must_use]
    pub fn ideal(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion: Distortion::None,
        }
    }

    /// The 3×3 intrinsic matrix K.
    #[must_use]
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Project a point in this camera's frame to pixels; `None` behind the
    /// camera, or where the pixel is not finite or further than
    /// [`MAX_PIXEL`] from the origin (no image is that large, and every
    /// integer conversion of a projected pixel downstream stays in range).
    #[must_use]
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 0.0 || !p.z.is_finite() {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        let (xd, yd) = match &self.distortion {
            Distortion::None => (x, y),
            Distortion::BrownConrady(c) => brown_conrady(x, y, c),
            Distortion::InverseBrownConrady(c) => brown_conrady_inverse(x, y, c),
        };
        let px = Point2::new(xd * self.fx + self.cx, yd * self.fy + self.cy);
        (px.x.abs() <= MAX_PIXEL && px.y.abs() <= MAX_PIXEL).then_some(px)
    }

    /// Normalised ideal (undistorted) coordinates of a pixel.
    #[must_use]
    pub fn normalized(&self, px: &Point2<f64>) -> (f64, f64) {
        let (xd, yd) = ((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy);
        match &self.distortion {
            Distortion::None => (xd, yd),
            Distortion::BrownConrady(c) => brown_conrady_inverse(xd, yd, c),
            Distortion::InverseBrownConrady(c) => brown_conrady(xd, yd, c),
        }
    }

    /// The pixel an ideal pinhole camera with the same K would see; used to
    /// feed undistorted pixels to the DLT.
    #[must_use]
    pub fn undistort_pixel(&self, px: &Point2<f64>) -> Point2<f64> {
        let (x, y) = self.normalized(px);
        Point2::new(x * self.fx + self.cx, y * self.fy + self.cy)
    }

    /// The 3D point at `depth_m` along the optical axis behind a pixel.
    #[must_use]
    pub fn deproject(&self, px: &Point2<f64>, depth_m: f64) -> Point3<f64> {
        let (x, y) = self.normalized(px);
        Point3::new(x * depth_m, y * depth_m, depth_m)
    }

    /// Whether a pixel lies inside the image (pixel centres at integers,
    /// so the valid span is [-0.5, w-0.5)).
    #[must_use]
    pub fn contains(&self, px: &Point2<f64>) -> bool {
        px.x >= -0.5
            && px.y >= -0.5
            && px.x < f64::from(self.width) - 0.5
            && px.y < f64::from(self.height) - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<PinholeCamera> {
        let base = PinholeCamera::ideal(640, 480, 613.2, 612.1, 318.2, 235.9);
        let c = [0.12, -0.25, 0.001, -0.002, 0.08];
        vec![
            base,
            PinholeCamera {
                distortion: Distortion::BrownConrady(c),
                ..base
            },
            PinholeCamera {
                distortion: Distortion::InverseBrownConrady(c),
                ..base
            },
        ]
    }

    #[test]
    fn project_deproject_round_trip_all_models() {
        for cam in cams() {
            for &(u, v) in &[(0.0, 0.0), (320.0, 240.0), (639.0, 479.0), (100.5, 400.25)] {
                let px = Point2::new(u, v);
                let p = cam.deproject(&px, 0.8);
                let back = cam.project(&p).expect("in front");
                assert!(
                    (back - px).norm() < 1e-9,
                    "{:?}: {px} -> {back}",
                    cam.distortion
                );
            }
        }
    }

    #[test]
    fn a_point_grazing_the_image_plane_has_no_pixel() {
        // Regression (fuzz): such a pixel was ±inf or 1e300, and rounding it
        // to an integer and stepping to a neighbour overflowed (a panic).
        for cam in cams() {
            for p in [
                Point3::new(0.1, 0.0, 1e-300),
                Point3::new(1e300, 0.0, 1.0),
                Point3::new(0.0, 0.1, 1e-9),
            ] {
                assert_eq!(cam.project(&p), None, "{:?}: {p}", cam.distortion);
            }
            let near = cam
                .project(&Point3::new(1e-3, 0.0, 1e-3))
                .expect("45° off axis, 1 mm away");
            assert!(near.x.abs() <= MAX_PIXEL);
        }
    }

    #[test]
    fn ideal_projection_matches_k() {
        let cam = cams()[0];
        let p = Point3::new(0.1, -0.05, 0.7);
        let h = cam.k_matrix() * p.coords;
        let px = cam.project(&p).expect("in front");
        assert!((px.x - h.x / h.z).abs() < 1e-12 && (px.y - h.y / h.z).abs() < 1e-12);
    }

    #[test]
    fn distortion_actually_moves_off_axis_pixels() {
        let c = cams();
        let p = Point3::new(0.3, 0.2, 0.7);
        let a = c[0].project(&p).expect("front");
        let b = c[1].project(&p).expect("front");
        assert!((a - b).norm() > 1.0);
    }

    #[test]
    fn behind_camera_is_none() {
        assert!(cams()[0].project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }
}
