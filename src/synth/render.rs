//! Rendering a world as two D415s see it: colour by ray casting with
//! Lambert shading, depth by ray casting from the depth sensor with the
//! D415's error model (see `docs/synthetic.md`):
//!
//! - noise: Gaussian, RMS `σz = Z²·subpixel / (fx·B)` (Intel's formula),
//! - stereo occlusion: a pixel the right imager (at +B along the depth
//!   frame's x) cannot see has no data; this also yields the invalid band
//!   at the image's left edge, `fx·B/Z` pixels wide,
//! - grazing angles: no data beyond `grazing_deg[1]` from the line of
//!   sight, a linearly rising drop-out chance from `grazing_deg[0]`,
//! - range limits, and quantisation to the depth unit (1 mm).
//!
//! Every random draw is a hash of (seed, camera, pixel), so an image is the
//! same whatever the thread count.

use nalgebra::{Matrix4, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::rng::{hash_words, normal_from_hash, unit_from_hash};
use super::sdf::{ray_box, Hit, Union};
use crate::geometry::camera::PinholeCamera;
use crate::geometry::transform::{origin, transform_point, transform_vector};

/// Anything rays can be cast against (in its own frame).
pub trait World: Sync {
    /// First hit along `o + t·d`, `d` unit.
    fn cast(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        self.cast_from(o, d, 0.0)
    }
    /// As `cast`, knowing from neighbouring rays that the subject is not
    /// hit before `t_hint` (a world may ignore the hint).
    fn cast_from(&self, o: &Point3<f64>, d: &Vector3<f64>, t_hint: f64) -> Option<Hit>;
    /// As `cast`, with a lower bound of the ray's distance to the subject
    /// when it misses it (0 = unknown).
    fn cast_with_clearance(&self, o: &Point3<f64>, d: &Vector3<f64>) -> (Option<Hit>, f64) {
        (self.cast(o, d), 0.0)
    }
    /// Everything but the subject (for rays known to miss it).
    fn cast_background(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        self.cast(o, d)
    }
    /// Linear RGB albedo of a material.
    fn albedo(&self, material: u8) -> [f64; 3];
    /// Materials that are the subject (for its silhouette area).
    fn is_subject(&self, material: u8) -> bool;
}

/// Materials of the cell.
pub const STRETCHER: u8 = 10;
pub const FLOOR: u8 = 11;

/// The cell around a body, in the body frame: the stretcher (a box whose
/// top is z = 0) and the floor.
pub struct CellWorld<'a> {
    pub body: &'a Union,
    pub stretcher_min: Point3<f64>,
    pub stretcher_max: Point3<f64>,
    pub floor_z: f64,
    pub skin_rgb: [f64; 3],
}

impl CellWorld<'_> {
    fn background(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        if let Some((t0, _)) = ray_box(o, d, &self.stretcher_min, &self.stretcher_max) {
            if t0 > 0.0 {
                let p = o + d * t0;
                let e = 1e-7;
                let n = if (p.z - self.stretcher_max.z).abs() < e {
                    Vector3::z()
                } else if (p.z - self.stretcher_min.z).abs() < e {
                    -Vector3::z()
                } else if (p.y - self.stretcher_max.y).abs() < e {
                    Vector3::y()
                } else if (p.y - self.stretcher_min.y).abs() < e {
                    -Vector3::y()
                } else if (p.x - self.stretcher_max.x).abs() < e {
                    Vector3::x()
                } else {
                    -Vector3::x()
                };
                best = Some(Hit {
                    t: t0,
                    point: p,
                    normal: n,
                    material: STRETCHER,
                });
            }
        }
        if d.z < -1e-12 {
            let t = (self.floor_z - o.z) / d.z;
            if t > 0.0 && best.is_none_or(|b| t < b.t) {
                best = Some(Hit {
                    t,
                    point: o + d * t,
                    normal: Vector3::z(),
                    material: FLOOR,
                });
            }
        }
        best
    }
}

impl World for CellWorld<'_> {
    fn cast_from(&self, o: &Point3<f64>, d: &Vector3<f64>, t_hint: f64) -> Option<Hit> {
        let best = self.background(o, d);
        let t_max = best.map_or(10.0, |b| b.t);
        self.body.cast_from(o, d, t_hint, t_max).or(best)
    }

    fn cast_with_clearance(&self, o: &Point3<f64>, d: &Vector3<f64>) -> (Option<Hit>, f64) {
        let best = self.background(o, d);
        let t_max = best.map_or(10.0, |b| b.t);
        match self.body.cast_with_clearance(o, d, t_max) {
            (Some(h), c) => (Some(h), c),
            (None, c) => (best, c),
        }
    }

    fn cast_background(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        self.background(o, d)
    }

    fn albedo(&self, material: u8) -> [f64; 3] {
        match material {
            super::anatomy::SKIN => self.skin_rgb,
            super::anatomy::SHORTS => [0.05, 0.08, 0.22],
            super::anatomy::HAIR => [0.05, 0.035, 0.025],
            STRETCHER => [0.25, 0.42, 0.45],
            _ => [0.30, 0.30, 0.32],
        }
    }

    fn is_subject(&self, material: u8) -> bool {
        material < STRETCHER
    }
}

/// The D415 depth error model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthNoise {
    /// Stereo matching sub-pixel accuracy (RMS, pixels).
    pub subpixel: f64,
    /// Stereo baseline (m).
    pub baseline_m: f64,
    /// Drop-out starts at the first angle, is total beyond the second
    /// (degrees between the line of sight and the surface normal).
    pub grazing_deg: [f64; 2],
    /// Valid range (m).
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Simulate the right imager's occlusion (and the left-edge band).
    pub stereo_occlusion: bool,
    /// Scale the noise (0 = exact depth, still quantised).
    pub noise_scale: f64,
}

impl Default for DepthNoise {
    fn default() -> Self {
        Self {
            subpixel: 0.08,
            baseline_m: 0.055,
            grazing_deg: [70.0, 82.0],
            min_range_m: 0.16,
            max_range_m: 4.0,
            stereo_occlusion: true,
            noise_scale: 1.0,
        }
    }
}

impl DepthNoise {
    /// RMS depth error at range `z` for focal length `fx` (pixels).
    #[must_use]
    pub fn sigma_m(&self, z: f64, fx: f64) -> f64 {
        self.noise_scale * z * z * self.subpixel / (fx * self.baseline_m)
    }

    pub fn validate(&self) -> Result<(), String> {
        let ok = self.subpixel >= 0.0
            && self.baseline_m > 0.0
            && self.grazing_deg[0] <= self.grazing_deg[1]
            && self.grazing_deg[1] <= 90.0
            && self.min_range_m >= 0.0
            && self.min_range_m < self.max_range_m
            && self.noise_scale >= 0.0;
        if ok {
            Ok(())
        } else {
            Err("depth_noise: subpixel ≥ 0, baseline_m > 0, grazing_deg ascending ≤ 90, 0 ≤ min_range_m < max_range_m, noise_scale ≥ 0".into())
        }
    }
}

fn rows_parallel<T: Send + Copy + Default>(
    width: usize,
    height: usize,
    threads: usize,
    f: &(dyn Fn(usize, usize) -> T + Sync),
) -> Vec<T> {
    let mut out = vec![T::default(); width * height];
    let threads = threads.clamp(1, height.max(1));
    let rows_per = height.div_ceil(threads);
    std::thread::scope(|s| {
        for (k, chunk) in out.chunks_mut(rows_per * width).enumerate() {
            s.spawn(move || {
                for (i, v) in chunk.iter_mut().enumerate() {
                    let idx = k * rows_per * width + i;
                    *v = f(idx % width, idx / width);
                }
            });
        }
    });
    out
}

/// How far before the nearest neighbouring coarse hit a fine ray starts.
const HINT_MARGIN_M: f64 = 0.25;
/// Coarse grid step (pixels).
const COARSE: usize = 4;

/// Cast every pixel's ray: first a coarse grid, then each pixel starting
/// shortly before the nearest hit of the four coarse rays around it when
/// all four hit the subject (anywhere else, the full ray).
fn cast_image(
    world: &dyn World,
    cam: &PinholeCamera,
    world_from_cam: &Matrix4<f64>,
    threads: usize,
) -> Vec<Option<(Hit, Vector3<f64>)>> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (cw, ch) = (w.div_ceil(COARSE) + 1, h.div_ceil(COARSE) + 1);
    // Per coarse ray: the subject's hit distance (NaN if missed), the
    // clearance of a miss, and how far the ray went.
    let coarse: Vec<(f64, f64, f64)> = rows_parallel(cw, ch, threads, &|i, j| {
        let (u, v) = ((i * COARSE).min(w - 1), (j * COARSE).min(h - 1));
        let (o, d) = pixel_ray(cam, world_from_cam, u, v);
        match world.cast_with_clearance(&o, &d) {
            (Some(hit), _) if world.is_subject(hit.material) => (hit.t, 0.0, hit.t),
            (Some(hit), c) => (f64::NAN, c, hit.t),
            (None, c) => (f64::NAN, c, 10.0),
        }
    });
    // Angle between a pixel's ray and a coarse neighbour's, with margin.
    let spread = 1.5 * (COARSE as f64) * std::f64::consts::SQRT_2 / cam.fx.min(cam.fy);
    rows_parallel(w, h, threads, &|u, v| {
        let (i0, j0) = (u / COARSE, v / COARSE);
        let (mut hint, mut all_hit, mut clear, mut reach) =
            (f64::INFINITY, true, f64::INFINITY, 0.0f64);
        for (i, j) in [(i0, j0), (i0 + 1, j0), (i0, j0 + 1), (i0 + 1, j0 + 1)] {
            let (t, c, r) = coarse[j.min(ch - 1) * cw + i.min(cw - 1)];
            if t.is_nan() {
                all_hit = false;
                clear = clear.min(c);
            } else {
                hint = hint.min(t);
                clear = 0.0;
            }
            reach = reach.max(r);
        }
        let (o, d) = pixel_ray(cam, world_from_cam, u, v);
        let hit = if all_hit {
            world.cast_from(&o, &d, (hint - HINT_MARGIN_M).max(0.0))
        } else if clear > spread * (reach + 0.5) {
            // All four neighbours passed the subject with room to spare.
            world.cast_background(&o, &d)
        } else {
            world.cast(&o, &d)
        };
        hit.map(|h| (h, d))
    })
}

fn pixel_ray(
    cam: &PinholeCamera,
    world_from_cam: &Matrix4<f64>,
    u: usize,
    v: usize,
) -> (Point3<f64>, Vector3<f64>) {
    let p = cam.deproject(&Point2::new(u as f64, v as f64), 1.0);
    let d = transform_vector(world_from_cam, &p.coords).normalize();
    (origin(world_from_cam), d)
}

/// Rendered colour: linear RGB → 8-bit sRGB-like, row-major; and the
/// number of pixels that see the subject.
#[must_use]
pub fn render_color(
    world: &dyn World,
    cam: &PinholeCamera,
    world_from_cam: &Matrix4<f64>,
    light_in_world: &Vector3<f64>,
    seed: u64,
    threads: usize,
) -> (Vec<[u8; 3]>, usize) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let light = light_in_world.normalize();
    let hits = cast_image(world, cam, world_from_cam, threads);
    let px = rows_parallel(w, h, threads, &|u, v| {
        let Some((hit, d)) = hits[v * w + u] else {
            return ([8u8, 8, 10], false);
        };
        let a = world.albedo(hit.material);
        let lambert = hit.normal.dot(&light).max(0.0);
        let view = (-d).dot(&hit.normal).max(0.0);
        let shade = 0.30 + 0.70 * lambert + 0.05 * view.powi(8);
        let hsh = hash_words(&[seed, (v * w + u) as u64, 0xC0]);
        let grain = 1.0 + 0.02 * normal_from_hash(hsh);
        let mut c = [0u8; 3];
        for k in 0..3 {
            let lin = (a[k] * shade * grain).clamp(0.0, 1.0);
            c[k] = (lin.powf(1.0 / 2.2) * 255.0).round() as u8;
        }
        (c, world.is_subject(hit.material))
    });
    let subject = px.iter().filter(|p| p.1).count();
    (px.into_iter().map(|p| p.0).collect(), subject)
}

/// Rendered depth (raw units of `scale_m`, 0 = no data), row-major, the
/// exact (noise-free, unquantised) depth in metres for tests, and the
/// number of pixels whose ray meets the subject.
#[must_use]
pub fn render_depth(
    world: &dyn World,
    cam: &PinholeCamera,
    world_from_cam: &Matrix4<f64>,
    noise: &DepthNoise,
    scale_m: f64,
    seed: u64,
    threads: usize,
) -> (Vec<u16>, Vec<f64>, usize) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let cam_from_world = world_from_cam
        .try_inverse()
        .unwrap_or_else(Matrix4::identity);
    let (cos_lo, cos_hi) = (
        noise.grazing_deg[0].to_radians().cos(),
        noise.grazing_deg[1].to_radians().cos(),
    );
    // Exact depth and the grazing-angle drop-out decision per pixel.
    let hits = cast_image(world, cam, world_from_cam, threads);
    let subject = hits
        .iter()
        .filter(|h| h.is_some_and(|(hit, _)| world.is_subject(hit.material)))
        .count();
    let exact: Vec<(f64, bool)> = rows_parallel(w, h, threads, &|u, v| {
        let Some((hit, d)) = hits[v * w + u] else {
            return (0.0, false);
        };
        let z = transform_point(&cam_from_world, &hit.point).z;
        let c = (-d).dot(&hit.normal);
        let hsh = hash_words(&[seed, (v * w + u) as u64, 0xD0]);
        let keep = if c <= cos_hi {
            false
        } else if c >= cos_lo {
            true
        } else {
            unit_from_hash(hsh) < (c - cos_hi) / (cos_lo - cos_hi)
        };
        (z, keep)
    });
    let truth: Vec<f64> = exact.iter().map(|e| e.0).collect();
    let mut valid: Vec<bool> = exact
        .iter()
        .map(|&(z, keep)| keep && z >= noise.min_range_m && z <= noise.max_range_m)
        .collect();
    if noise.stereo_occlusion {
        // Rectified stereo: x_right = u − fx·B/Z. A pixel is hidden from
        // the right imager when a pixel to its right maps at or left of it.
        for v in 0..h {
            let mut min_right = f64::INFINITY;
            for u in (0..w).rev() {
                let z = truth[v * w + u];
                if z <= 0.0 {
                    continue;
                }
                let xr = u as f64 - cam.fx * noise.baseline_m / z;
                if xr < -0.5 || min_right <= xr {
                    valid[v * w + u] = false;
                }
                min_right = min_right.min(xr);
            }
        }
    }
    let raw = (0..w * h)
        .map(|i| {
            if !valid[i] {
                return 0;
            }
            let z = truth[i];
            let n = normal_from_hash(hash_words(&[seed, i as u64, 0xD1]));
            let zn = z + noise.sigma_m(z, cam.fx) * n;
            (zn / scale_m).round().clamp(1.0, 65535.0) as u16
        })
        .collect();
    (raw, truth, subject)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A horizontal plane z = 0 (material 0) for tests.
    struct Plane;
    impl World for Plane {
        fn cast_from(&self, o: &Point3<f64>, d: &Vector3<f64>, _: f64) -> Option<Hit> {
            (d.z < 0.0).then(|| {
                let t = -o.z / d.z;
                Hit {
                    t,
                    point: o + d * t,
                    normal: Vector3::z(),
                    material: 0,
                }
            })
        }
        fn albedo(&self, _: u8) -> [f64; 3] {
            [0.5; 3]
        }
        fn is_subject(&self, _: u8) -> bool {
            true
        }
    }

    fn looking_down(height: f64) -> Matrix4<f64> {
        // Camera z down (−world z), camera y along −world y.
        let mut m = Matrix4::identity();
        m[(1, 1)] = -1.0;
        m[(2, 2)] = -1.0;
        m[(2, 3)] = height;
        m
    }

    #[test]
    fn plane_depth_has_the_d415_noise() {
        let cam = PinholeCamera::ideal(640, 480, 595.0, 595.0, 320.0, 240.0);
        let noise = DepthNoise {
            stereo_occlusion: false,
            ..DepthNoise::default()
        };
        let (raw, truth, _) = render_depth(&Plane, &cam, &looking_down(1.5), &noise, 1e-4, 1, 2);
        let sigma = noise.sigma_m(1.5, 595.0);
        let res: Vec<f64> = raw
            .iter()
            .zip(&truth)
            .filter(|(r, _)| **r > 0)
            .map(|(r, t)| f64::from(*r) * 1e-4 - t)
            .collect();
        assert!(res.len() > 300_000);
        let mean = res.iter().sum::<f64>() / res.len() as f64;
        let rms = (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt();
        // σ ≈ 5.5 mm at 1.5 m; quantisation at 0.1 mm adds nothing visible.
        assert!(mean.abs() < 0.05 * sigma, "bias {mean}");
        assert!((rms / sigma - 1.0).abs() < 0.02, "rms {rms} vs {sigma}");
        // Fronto-parallel at 1.5 m: the exact depth is 1.5 everywhere.
        assert!(truth.iter().all(|t| (t - 1.5).abs() < 1e-9));
    }

    #[test]
    fn left_band_width_follows_the_baseline() {
        let cam = PinholeCamera::ideal(640, 480, 595.0, 595.0, 320.0, 240.0);
        let noise = DepthNoise {
            noise_scale: 0.0,
            ..DepthNoise::default()
        };
        let (raw, _, _) = render_depth(&Plane, &cam, &looking_down(1.0), &noise, 1e-3, 1, 1);
        let row = &raw[240 * 640..241 * 640];
        let band = row.iter().take_while(|r| **r == 0).count();
        // fx·B/Z = 595 · 0.055 / 1.0 = 32.7 px.
        assert!((32..=34).contains(&band), "band {band}");
        assert!(row[band..].iter().all(|r| *r == 1000));
    }
}
