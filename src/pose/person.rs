//! The person's box from depth, with no detector: the subject is the
//! largest connected surface standing above the support plane (the
//! stretcher top: of the large planes in view with something on them, the
//! nearest to the camera).
//! This cell frames the torso from above, so a face (what `BlazePose`'s
//! detector keys on) cannot be assumed; depth always sees the body.

use nalgebra::{Point2, Point3, Vector3};

use super::PoseError;
use crate::geometry::camera::PinholeCamera;
use crate::synth::rng::Rng;

/// Settings of [`person_box_from_depth`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthBoxOptions {
    /// Sample every `stride`-th pixel in both directions.
    pub stride: usize,
    /// A point this far above the support plane belongs to the subject (m).
    pub min_height_m: f64,
    /// RANSAC inlier distance (m) and iterations per plane.
    pub inlier_m: f64,
    pub iterations: usize,
    /// A plane must hold this share of the samples to be a support candidate.
    pub min_plane_share: f64,
    /// The subject must cover this share of the samples.
    pub min_subject_share: f64,
}

impl Default for DepthBoxOptions {
    fn default() -> Self {
        Self {
            stride: 4,
            min_height_m: 0.03,
            inlier_m: 0.01,
            iterations: 300,
            min_plane_share: 0.05,
            min_subject_share: 0.02,
        }
    }
}

/// A plane `n·p + d = 0` with `n` pointing at the camera.
#[derive(Debug, Clone, Copy)]
struct Plane {
    n: Vector3<f64>,
    d: f64,
}

fn ransac(
    points: &[Point3<f64>],
    active: &[bool],
    opts: &DepthBoxOptions,
    seed: u64,
) -> Option<(Plane, usize)> {
    let idx: Vec<usize> = (0..points.len()).filter(|&i| active[i]).collect();
    if idx.len() < 3 {
        return None;
    }
    let mut rng = Rng::new(&[seed, 0x9A7E]);
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..opts.iterations {
        let pick = |r: &mut Rng| idx[(r.next_u64() % idx.len() as u64) as usize];
        let (a, b, c) = (
            points[pick(&mut rng)],
            points[pick(&mut rng)],
            points[pick(&mut rng)],
        );
        let n = (b - a).cross(&(c - a));
        if n.norm() < 1e-9 {
            continue;
        }
        let mut n = n.normalize();
        // Towards the camera (the origin).
        if n.dot(&(-a.coords)) < 0.0 {
            n = -n;
        }
        let d = -n.dot(&a.coords);
        let count = idx
            .iter()
            .filter(|&&i| (n.dot(&points[i].coords) + d).abs() < opts.inlier_m)
            .count();
        if best.is_none_or(|(_, k)| count > k) {
            best = Some((Plane { n, d }, count));
        }
    }
    best
}

/// The subject's box `[x, y, w, h]` in pixels of the image `depth` is
/// registered to (metres along the optical axis, 0 = none).
pub fn person_box_from_depth(
    depth: &[f32],
    camera: &PinholeCamera,
    opts: &DepthBoxOptions,
) -> Result<[f64; 4], PoseError> {
    person_region_from_depth(depth, camera, opts).map(|r| r.bbox)
}

/// The subject as seen in depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonRegion {
    /// `[x, y, w, h]` in pixels.
    pub bbox: [f64; 4],
    /// Centroid of the subject's pixels.
    pub centroid: [f64; 2],
    /// Median depth of the subject's pixels (m).
    pub median_depth_m: f64,
    /// Share of the sampled pixels that are the subject.
    pub share: f64,
}

/// The subject's region: box, centroid and median depth (see the module).
pub fn person_region_from_depth(
    depth: &[f32],
    camera: &PinholeCamera,
    opts: &DepthBoxOptions,
) -> Result<PersonRegion, PoseError> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if depth.len() != w * h {
        return Err(PoseError::NoPerson(format!(
            "depth has {} values for a {w}×{h} image",
            depth.len()
        )));
    }
    let s = opts.stride.max(1);
    let (gw, gh) = (w.div_ceil(s), h.div_ceil(s));
    let mut points = Vec::new();
    let mut cell = Vec::new();
    for gy in 0..gh {
        for gx in 0..gw {
            let (u, v) = (gx * s, gy * s);
            let z = f64::from(depth[v * w + u]);
            if z > 0.0 && z.is_finite() {
                points.push(camera.deproject(&Point2::new(u as f64, v as f64), z));
                cell.push(gy * gw + gx);
            }
        }
    }
    if points.len() < 100 {
        return Err(PoseError::NoPerson("too little depth in view".into()));
    }
    // The large planes in view, then the nearest of them: the support.
    let mut active = vec![true; points.len()];
    let mut candidates: Vec<(Plane, usize)> = Vec::new();
    for k in 0..3 {
        let Some((plane, count)) = ransac(&points, &active, opts, k) else {
            break;
        };
        if (count as f64) < opts.min_plane_share * points.len() as f64 {
            break;
        }
        for (i, p) in points.iter().enumerate() {
            if (plane.n.dot(&p.coords) + plane.d).abs() < opts.inlier_m {
                active[i] = false;
            }
        }
        let above = points
            .iter()
            .filter(|p| plane.n.dot(&p.coords) + plane.d > opts.min_height_m)
            .count();
        candidates.push((plane, above));
    }
    // The support carries the subject: of the planes with at least half as
    // much above them as the most-loaded one (the floor carries stretcher
    // and subject, the stretcher the subject, a flat patch of chest only the
    // arms), the nearest to the camera.
    let most = candidates.iter().map(|c| c.1).max().unwrap_or(0);
    let floor = (opts.min_subject_share * points.len() as f64).max(0.5 * most as f64);
    let support = candidates
        .iter()
        .filter(|c| c.1 as f64 >= floor)
        .map(|c| c.0)
        .min_by(|a, b| a.d.total_cmp(&b.d));
    let Some(plane) = support else {
        return Err(PoseError::NoPerson(
            "no support plane (stretcher) in view".into(),
        ));
    };
    let mut mask = vec![false; gw * gh];
    for (p, &c) in points.iter().zip(&cell) {
        if plane.n.dot(&p.coords) + plane.d > opts.min_height_m {
            mask[c] = true;
        }
    }
    // Largest 4-connected component.
    let mut label = vec![usize::MAX; gw * gh];
    let (mut best, mut best_size) = (usize::MAX, 0usize);
    for start in 0..gw * gh {
        if !mask[start] || label[start] != usize::MAX {
            continue;
        }
        let (mut stack, mut size) = (vec![start], 0usize);
        label[start] = start;
        while let Some(i) = stack.pop() {
            size += 1;
            let (x, y) = (i % gw, i / gw);
            let mut visit = |j: usize| {
                if mask[j] && label[j] == usize::MAX {
                    label[j] = start;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < gw {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - gw);
            }
            if y + 1 < gh {
                visit(i + gw);
            }
        }
        if size > best_size {
            (best, best_size) = (start, size);
        }
    }
    if (best_size as f64) < opts.min_subject_share * points.len() as f64 {
        return Err(PoseError::NoPerson(format!(
            "nothing stands {:.0} mm above the support plane over {:.0} % of the view",
            opts.min_height_m * 1e3,
            opts.min_subject_share * 100.0
        )));
    }
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    let (mut sx, mut sy) = (0.0, 0.0);
    let mut zs = Vec::with_capacity(best_size);
    for (p, &c) in points.iter().zip(&cell) {
        if label[c] == best {
            let (x, y) = (c % gw, c / gw);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            sx += (x * s) as f64;
            sy += (y * s) as f64;
            zs.push(p.z);
        }
    }
    zs.sort_by(f64::total_cmp);
    let n = zs.len().max(1) as f64;
    let (bx, by) = ((x0 * s) as f64, (y0 * s) as f64);
    let bw = (((x1 + 1) * s).min(w) - x0 * s) as f64;
    let bh = (((y1 + 1) * s).min(h) - y0 * s) as f64;
    Ok(PersonRegion {
        bbox: [bx, by, bw, bh],
        centroid: [sx / n, sy / n],
        median_depth_m: zs.get(zs.len() / 2).copied().unwrap_or(0.0),
        share: best_size as f64 / points.len() as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera 1 m above a table plane with a box-shaped "subject".
    fn scene(with_subject: bool) -> (Vec<f32>, PinholeCamera) {
        let cam = PinholeCamera::ideal(160, 120, 150.0, 150.0, 80.0, 60.0);
        let mut d = vec![1.0f32; 160 * 120];
        if with_subject {
            for v in 30..90 {
                for u in 50..110 {
                    d[v * 160 + u] = 0.8;
                }
            }
        }
        (d, cam)
    }

    #[test]
    fn finds_the_box_above_the_plane() {
        let (d, cam) = scene(true);
        let r = person_region_from_depth(&d, &cam, &DepthBoxOptions::default()).expect("found");
        assert!((r.median_depth_m - 0.8).abs() < 1e-6, "{r:?}");
        assert!(
            (r.centroid[0] - 80.0).abs() <= 4.0 && (r.centroid[1] - 60.0).abs() <= 4.0,
            "{r:?}"
        );
        let b = r.bbox;
        // The 60 × 60 block at (50, 30), to the 4-px sampling grid.
        assert!(
            (b[0] - 52.0).abs() <= 4.0 && (b[1] - 32.0).abs() <= 4.0,
            "{b:?}"
        );
        assert!(
            (b[2] - 60.0).abs() <= 8.0 && (b[3] - 60.0).abs() <= 8.0,
            "{b:?}"
        );
    }

    #[test]
    fn an_empty_table_has_no_person() {
        let (d, cam) = scene(false);
        let e = person_box_from_depth(&d, &cam, &DepthBoxOptions::default()).expect_err("none");
        assert!(matches!(e, PoseError::NoPerson(_)), "{e}");
    }
}
