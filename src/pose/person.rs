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
    /// Planes looked for, and the band (m) around each found plane that is
    /// taken out before the next search.
    pub planes: usize,
    pub plane_removal_m: f64,
    /// A subject standing taller than this above its support stands on
    /// something the support search missed (the floor found under a
    /// covered stretcher): the stretcher's top is looked for inside it.
    pub max_subject_height_m: f64,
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
            planes: 3,
            plane_removal_m: 0.01,
            // The pose model's box may include the stretcher.
            max_subject_height_m: f64::INFINITY,
        }
    }
}

impl DepthBoxOptions {
    /// For telling the patient from the stretcher (targets must land on
    /// the patient): a wider band taken out around each plane, so that the
    /// floor's noisy band is not found twice, and one plane more, so that a
    /// stretcher mostly covered by the patient is still found. (The pose
    /// model's box keeps the defaults it was validated with: its box may
    /// include the stretcher, a target may not.)
    #[must_use]
    pub fn for_patient() -> Self {
        Self {
            planes: 4,
            plane_removal_m: 0.03,
            // A supine adult's chest stands at most ~0.4 m above its
            // support; a stretcher ~0.8 m above the floor.
            max_subject_height_m: 0.6,
            ..Self::default()
        }
    }
}

/// A plane `n·p + d = 0` with `n` pointing at the camera.
#[derive(Debug, Clone, Copy)]
struct Plane {
    n: Vector3<f64>,
    d: f64,
}

/// The `k`-th smallest of `v` (its `k`-th value sorted by `total_cmp`;
/// `v` is reordered), `None` past its end: what sorting and indexing
/// give, without the sort.
fn nth(v: &mut [f64], k: usize) -> Option<f64> {
    (k < v.len()).then(|| *v.select_nth_unstable_by(k, f64::total_cmp).1)
}

/// Points within `inlier_m` of the plane `n·p + d = 0`.
fn inliers<'a>(
    n: &Vector3<f64>,
    d: f64,
    among: impl Iterator<Item = &'a Point3<f64>>,
    inlier_m: f64,
) -> usize {
    among
        .filter(|p| (n.dot(&p.coords) + d).abs() < inlier_m)
        .count()
}

/// Whether more than `beat` of `among` lie within `inlier_m` of the plane,
/// and then how many: counting stops once the points left cannot lift the
/// count past `beat` (the answer is the same as counting all of them and
/// comparing).
fn inliers_beyond(
    n: &Vector3<f64>,
    d: f64,
    among: &[Point3<f64>],
    inlier_m: f64,
    beat: usize,
) -> Option<usize> {
    let mut count = 0;
    // Checked every 64 points: the bound costs less than the test.
    for (k, chunk) in among.chunks(64).enumerate() {
        let left = among.len() - k * 64;
        if count + left <= beat {
            return None;
        }
        count += chunk
            .iter()
            .filter(|p| (n.dot(&p.coords) + d).abs() < inlier_m)
            .count();
    }
    (count > beat).then_some(count)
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
    // Hypotheses are scored on an even subsample (≤ 2000 points), the
    // winner counted on all: the same planes at a fraction of the cost.
    let step = idx.len().div_ceil(2000).max(1);
    // Copied side by side: 300 hypotheses read them, and gathering them
    // from the whole cloud cost a cache miss each.
    let sub: Vec<Point3<f64>> = idx.iter().step_by(step).map(|&i| points[i]).collect();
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
        // The first hypothesis beats nothing (> 0 of them is not required:
        // a count of 0 is kept when nothing better comes).
        match best {
            None => best = Some((Plane { n, d }, inliers(&n, d, sub.iter(), opts.inlier_m))),
            Some((_, k)) => {
                if let Some(count) = inliers_beyond(&n, d, &sub, opts.inlier_m, k) {
                    best = Some((Plane { n, d }, count));
                }
            }
        }
    }
    best.map(|(p, _)| {
        let all = inliers(&p.n, p.d, idx.iter().map(|&i| &points[i]), opts.inlier_m);
        (p, all)
    })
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
    segment_person(depth, camera, opts).map(|s| s.region)
}

/// The subject segmented in one depth image: the sampling grid's cells
/// that are the subject, the support plane under it and each cell's
/// distance to the subject's silhouette.
#[derive(Debug, Clone)]
pub struct PersonSegmentation {
    pub region: PersonRegion,
    /// Pixels per grid cell (both directions) and the grid's size.
    pub stride: usize,
    pub grid: (usize, usize),
    /// Per cell: sampled, and the subject's (largest connected) surface.
    subject: Vec<bool>,
    /// Per cell: had depth.
    sampled: Vec<bool>,
    /// Per cell: the sample's depth along the optical axis (m; 0 = none).
    depth_m: Vec<f32>,
    /// Per cell: distance (cells, chamfer 3-4 / 3) to the nearest sampled
    /// cell that is not the subject: the silhouette. Cells without depth
    /// neither start nor stop it; the image border is not a silhouette.
    edge_cells: Vec<f32>,
    /// The support plane `n·p + d = 0` in the camera's frame, `n` towards
    /// the camera.
    pub support_normal: Vector3<f64>,
    pub support_offset: f64,
}

/// What the segmentation says about one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointVerdict {
    /// The depth there sees the point.
    pub sees: bool,
    /// A sample that sees it is the subject's.
    pub on_subject: bool,
    /// Distance inside the silhouette (pixels, at the nearest sample that
    /// sees the point: its distance to the nearest sample that is not the
    /// subject's, less half a cell; infinite when the subject has no
    /// silhouette in view).
    pub edge_px: f64,
}

impl PersonSegmentation {
    /// What this view's depth says about a point at depth `z` (m, along
    /// the optical axis) seen at pixel `(u, v)`: the samples within one
    /// cell of it that lie within `tol_m` of `z` see it (a hole, or an
    /// occluder in front, does not); the nearest of them says whether it is
    /// the subject's and how far inside the silhouette. `None` outside the
    /// image.
    #[must_use]
    pub fn judge(&self, u: f64, v: f64, z: f64, tol_m: f64) -> Option<PointVerdict> {
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        let s = self.stride as f64;
        let (gw, gh) = self.grid;
        let (cx, cy) = ((u / s).round() as usize, (v / s).round() as usize);
        if cx >= gw || cy >= gh {
            return None;
        }
        // The nearest sample that sees the point speaks for it.
        let mut best: Option<(f64, usize)> = None;
        for y in cy.saturating_sub(1)..=(cy + 1).min(gh - 1) {
            for x in cx.saturating_sub(1)..=(cx + 1).min(gw - 1) {
                let i = y * gw + x;
                let d = f64::from(self.depth_m[i]);
                if !(self.sampled[i] && (d - z).abs() <= tol_m) {
                    continue;
                }
                let r2 = (x as f64 * s - u).powi(2) + (y as f64 * s - v).powi(2);
                if best.is_none_or(|(b, _)| r2 < b) {
                    best = Some((r2, i));
                }
            }
        }
        let out = best.map_or(
            PointVerdict {
                sees: false,
                on_subject: false,
                edge_px: 0.0,
            },
            |(_, i)| PointVerdict {
                sees: true,
                on_subject: self.subject[i],
                // The silhouette lies midway between a subject sample and
                // the nearest sample that is not the subject's.
                edge_px: if self.subject[i] {
                    (f64::from(self.edge_cells[i]) - 0.5).max(0.0) * s
                } else {
                    0.0
                },
            },
        );
        Some(out)
    }

    /// Height (m) of a point (this camera's frame) above the support.
    #[must_use]
    pub fn height_above_support_m(&self, p: &Point3<f64>) -> f64 {
        self.support_normal.dot(&p.coords) + self.support_offset
    }

    /// The subject's samples: each one's point in the camera's frame
    /// (deprojected through `camera`, the depth camera this segmentation
    /// was made with) and its distance to the silhouette in cells
    /// (infinite where the subject has no silhouette in view: it runs out
    /// of the image).
    pub fn subject_samples<'a>(
        &'a self,
        camera: &'a PinholeCamera,
    ) -> impl Iterator<Item = (Point3<f64>, f32)> + 'a {
        let (gw, _) = self.grid;
        let s = self.stride as f64;
        (0..self.subject.len())
            .filter(|&i| self.subject[i])
            .map(move |i| {
                let px = Point2::new((i % gw) as f64 * s, (i / gw) as f64 * s);
                (
                    camera.deproject(&px, f64::from(self.depth_m[i])),
                    self.edge_cells[i],
                )
            })
    }
}

/// Chamfer (3-4) distance in cells from every cell to the nearest seed.
fn chamfer(seed: &[bool], gw: usize, gh: usize) -> Vec<f32> {
    let mut d: Vec<f32> = seed
        .iter()
        .map(|&s| if s { 0.0 } else { f32::INFINITY })
        .collect();
    let relax = |d: &mut [f32], i: usize, j: usize, w: f32| {
        if d[j] + w < d[i] {
            d[i] = d[j] + w;
        }
    };
    for y in 0..gh {
        for x in 0..gw {
            let i = y * gw + x;
            if x > 0 {
                relax(&mut d, i, i - 1, 3.0);
            }
            if y > 0 {
                relax(&mut d, i, i - gw, 3.0);
                if x > 0 {
                    relax(&mut d, i, i - gw - 1, 4.0);
                }
                if x + 1 < gw {
                    relax(&mut d, i, i - gw + 1, 4.0);
                }
            }
        }
    }
    for y in (0..gh).rev() {
        for x in (0..gw).rev() {
            let i = y * gw + x;
            if x + 1 < gw {
                relax(&mut d, i, i + 1, 3.0);
            }
            if y + 1 < gh {
                relax(&mut d, i, i + gw, 3.0);
                if x + 1 < gw {
                    relax(&mut d, i, i + gw + 1, 4.0);
                }
                if x > 0 {
                    relax(&mut d, i, i + gw - 1, 4.0);
                }
            }
        }
    }
    d.iter().map(|v| v / 3.0).collect()
}

/// The largest 4-connected component of the grid's samples standing
/// `min_height_m` above `plane`: every cell's label, the component's label
/// and size.
fn largest_above(
    points: &[Point3<f64>],
    cell: &[usize],
    plane: &Plane,
    min_height_m: f64,
    gw: usize,
    gh: usize,
) -> (Vec<usize>, usize, usize) {
    let mut mask = vec![false; gw * gh];
    for (p, &c) in points.iter().zip(cell) {
        if plane.n.dot(&p.coords) + plane.d > min_height_m {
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
    (label, best, best_size)
}

/// The stretcher's top among the samples `inside` a subject standing on
/// `floor`: of up to three planes found among them, those parallel to the
/// floor (within 15°), at least 0.2 m above it and holding at least 1 % of
/// the view's samples, the farthest from the camera (the stretcher's top
/// is the lowest flat surface the body lies on; a flat patch of chest is
/// higher).
fn stretcher_top(
    points: &[Point3<f64>],
    mut active: Vec<bool>,
    floor: &Plane,
    opts: &DepthBoxOptions,
) -> Option<Plane> {
    let band = opts.plane_removal_m.max(opts.inlier_m);
    let mut best: Option<Plane> = None;
    for k in 0..3u64 {
        // A round that finds nothing ends the search (what was found
        // stands).
        let Some((plane, count)) = ransac(points, &active, opts, 100 + k) else {
            break;
        };
        for (i, p) in points.iter().enumerate() {
            if (plane.n.dot(&p.coords) + plane.d).abs() < band {
                active[i] = false;
            }
        }
        // Parallel to the floor, the difference of the offsets is its
        // height above it.
        let parallel = plane.n.dot(&floor.n) >= 15f64.to_radians().cos();
        let above_floor = floor.d - plane.d;
        if parallel
            && above_floor >= 0.2
            && count as f64 >= 0.01 * points.len() as f64
            && best.is_none_or(|b| plane.d > b.d)
        {
            best = Some(plane);
        }
    }
    best
}

/// Segment the subject (see the module): the support plane, the largest
/// connected surface above it, its silhouette distances.
pub fn segment_person(
    depth: &[f32],
    camera: &PinholeCamera,
    opts: &DepthBoxOptions,
) -> Result<PersonSegmentation, PoseError> {
    segment_person_by(depth.len(), |i| depth[i], camera, opts)
}

/// [`segment_person`] on an image of `len` values read by `depth_at`
/// (metres along the optical axis, 0 = none): only the sampled pixels
/// (every `opts.stride`-th in both directions) are read, so a raw depth
/// image need not be converted whole.
#[allow(clippy::too_many_lines)]
pub fn segment_person_by(
    len: usize,
    depth_at: impl Fn(usize) -> f32,
    camera: &PinholeCamera,
    opts: &DepthBoxOptions,
) -> Result<PersonSegmentation, PoseError> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if len != w * h {
        return Err(PoseError::NoPerson(format!(
            "depth has {len} values for a {w}×{h} image"
        )));
    }
    let s = opts.stride.max(1);
    let (gw, gh) = (w.div_ceil(s), h.div_ceil(s));
    let mut points = Vec::new();
    let mut cell = Vec::new();
    let mut sampled = vec![false; gw * gh];
    let mut depth_m = vec![0f32; gw * gh];
    for gy in 0..gh {
        for gx in 0..gw {
            let (u, v) = (gx * s, gy * s);
            let d = depth_at(v * w + u);
            let z = f64::from(d);
            if z > 0.0 && z.is_finite() {
                points.push(camera.deproject(&Point2::new(u as f64, v as f64), z));
                cell.push(gy * gw + gx);
                sampled[gy * gw + gx] = true;
                depth_m[gy * gw + gx] = d;
            }
        }
    }
    if points.len() < 100 {
        return Err(PoseError::NoPerson("too little depth in view".into()));
    }
    // The large planes in view, then the nearest of them: the support.
    let mut active = vec![true; points.len()];
    let mut candidates: Vec<(Plane, usize)> = Vec::new();
    for k in 0..opts.planes as u64 {
        let Some((plane, count)) = ransac(&points, &active, opts, k) else {
            break;
        };
        if (count as f64) < opts.min_plane_share * points.len() as f64 {
            break;
        }
        for (i, p) in points.iter().enumerate() {
            if (plane.n.dot(&p.coords) + plane.d).abs() < opts.plane_removal_m.max(opts.inlier_m) {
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
    let (mut plane, mut label, mut best, mut best_size) = {
        let (l, b, n) = largest_above(&points, &cell, &plane, opts.min_height_m, gw, gh);
        (plane, l, b, n)
    };
    // A body lying on its support is not this tall: the support found is
    // the floor under a stretcher too covered to be found as a plane of
    // its own (the stretcher is then part of the "subject"). Look for the
    // stretcher's top inside that subject: the lowest large plane there
    // parallel to the floor.
    let tall = |plane: &Plane, label: &[usize], best: usize| {
        let mut h: Vec<f64> = points
            .iter()
            .zip(&cell)
            .filter(|(_, &c)| label[c] == best)
            .map(|(p, _)| plane.n.dot(&p.coords) + plane.d)
            .collect();
        let k = h.len() * 98 / 100;
        nth(&mut h, k).unwrap_or(0.0)
    };
    let height = tall(&plane, &label, best);
    if best_size > 0 && height > opts.max_subject_height_m {
        let inside: Vec<bool> = cell.iter().map(|&c| label[c] == best).collect();
        let Some(top) = stretcher_top(&points, inside, &plane, opts) else {
            return Err(PoseError::NoPerson(format!(
                "the subject stands {height:.2} m above the support found (the floor?) and no stretcher top is found under it"
            )));
        };
        plane = top;
        (label, best, best_size) = largest_above(&points, &cell, &plane, opts.min_height_m, gw, gh);
        let again = tall(&plane, &label, best);
        if again > opts.max_subject_height_m {
            return Err(PoseError::NoPerson(format!(
                "the subject stands {again:.2} m above its support (at most {:.2} m for a body lying on it)",
                opts.max_subject_height_m
            )));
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
    let mid = zs.len() / 2;
    let median_depth_m = nth(&mut zs, mid).unwrap_or(0.0);
    let n = zs.len().max(1) as f64;
    let (bx, by) = ((x0 * s) as f64, (y0 * s) as f64);
    let bw = (((x1 + 1) * s).min(w) - x0 * s) as f64;
    let bh = (((y1 + 1) * s).min(h) - y0 * s) as f64;
    let subject: Vec<bool> = label.iter().map(|&l| l == best).collect();
    let seeds: Vec<bool> = (0..gw * gh).map(|i| sampled[i] && !subject[i]).collect();
    Ok(PersonSegmentation {
        region: PersonRegion {
            bbox: [bx, by, bw, bh],
            centroid: [sx / n, sy / n],
            median_depth_m,
            share: best_size as f64 / points.len() as f64,
        },
        stride: s,
        grid: (gw, gh),
        edge_cells: chamfer(&seeds, gw, gh),
        subject,
        sampled,
        depth_m,
        support_normal: plane.n,
        support_offset: plane.d,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stretcher's top is found inside a "subject" standing on the
    /// floor, and kept when a later round of the search finds nothing (the
    /// search once returned nothing then).
    #[test]
    fn the_stretcher_top_is_the_lowest_plane_parallel_to_the_floor() {
        // Camera frame, looking along +z: the floor at 2.0 m, the
        // stretcher's top at 1.2 m, a chest patch at 0.95 m; three stray
        // samples, so that the third round has too few points to fit.
        let grid = |z: f64, n: usize, x0: f64| {
            (0..n * n)
                .map(move |i| Point3::new(x0 + 0.02 * (i % n) as f64, 0.02 * (i / n) as f64, z))
        };
        let mut points: Vec<Point3<f64>> = grid(2.0, 20, -1.0).collect();
        let floor_n = points.len();
        points.extend(grid(1.2, 10, 0.0));
        points.extend([
            Point3::new(0.1, 0.1, 1.05),
            Point3::new(0.12, 0.3, 1.0),
            Point3::new(0.3, 0.05, 1.1),
        ]);
        let floor = Plane {
            n: -Vector3::z(),
            d: 2.0,
        };
        let inside: Vec<bool> = (0..points.len()).map(|i| i >= floor_n).collect();
        let opts = DepthBoxOptions::for_patient();
        let top = stretcher_top(&points, inside.clone(), &floor, &opts).expect("found");
        assert!(
            (top.d - 1.2).abs() < 1e-9 && top.n.dot(&floor.n) > 1.0 - 1e-6,
            "{top:?}"
        );
        // A higher parallel patch with more samples does not win: the
        // lowest one does.
        let mut more = points.clone();
        more.extend(grid(0.95, 12, 0.5));
        let mut inside_more = inside;
        inside_more.resize(more.len(), true);
        let top = stretcher_top(&more, inside_more, &floor, &opts).expect("found");
        assert!((top.d - 1.2).abs() < 1e-9, "{top:?}");
    }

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

    /// The selected element is the sorted one, ties and signed zeros included.
    #[test]
    fn nth_is_sort_then_index() {
        let mut rng = Rng::new(&[99]);
        for n in [0usize, 1, 2, 7, 100, 1001] {
            let v: Vec<f64> = (0..n)
                .map(|_| match rng.next_u64() % 8 {
                    0 => 0.0,
                    1 => -0.0,
                    2 => 1.5,
                    _ => rng.unit() - 0.5,
                })
                .collect();
            let mut sorted = v.clone();
            sorted.sort_by(f64::total_cmp);
            for k in [0, n / 2, n * 98 / 100, n.saturating_sub(1), n, n + 3] {
                let mut w = v.clone();
                assert_eq!(
                    nth(&mut w, k).map(f64::to_bits),
                    sorted.get(k).map(|f| f.to_bits()),
                    "{n} {k}"
                );
            }
        }
    }

    /// Counting with the bound gives what counting all and comparing gives.
    #[test]
    fn inliers_beyond_is_count_then_compare() {
        let mut rng = Rng::new(&[7]);
        let mut next = || rng.unit();
        for n_points in [0usize, 1, 63, 64, 65, 200, 1000] {
            let pts: Vec<Point3<f64>> = (0..n_points)
                .map(|_| Point3::new(next(), next(), 0.05 * next()))
                .collect();
            for (n, d) in [
                (Vector3::z(), -0.02),
                (Vector3::new(0.0, 0.6, 0.8), -0.3),
                (Vector3::x(), 5.0),
            ] {
                let all = inliers(&n, d, pts.iter(), 0.01);
                for beat in [0, 1, all.saturating_sub(1), all, all + 1, n_points] {
                    let want = (all > beat).then_some(all);
                    assert_eq!(
                        inliers_beyond(&n, d, &pts, 0.01, beat),
                        want,
                        "{n_points} {beat}"
                    );
                }
            }
        }
    }

    /// Read through an accessor, only the stride's pixels are read, and the
    /// segmentation is the whole image's.
    #[test]
    fn segmenting_by_an_accessor_reads_only_the_samples() {
        let (d, cam) = scene(true);
        let opts = DepthBoxOptions::default();
        let read = std::cell::RefCell::new(Vec::new());
        let by = segment_person_by(
            d.len(),
            |i| {
                read.borrow_mut().push(i);
                d[i]
            },
            &cam,
            &opts,
        )
        .expect("found");
        let whole = segment_person(&d, &cam, &opts).expect("found");
        assert_eq!(by.region, whole.region);
        let read = read.into_inner();
        let w = cam.width as usize;
        assert!(read
            .iter()
            .all(|i| (i % w).is_multiple_of(opts.stride) && (i / w).is_multiple_of(opts.stride)));
        assert_eq!(read.len(), d.len() / (opts.stride * opts.stride));
    }

    #[test]
    fn the_segmentation_knows_the_subject_its_edge_and_the_support() {
        let (d, cam) = scene(true);
        let seg = segment_person(&d, &cam, &DepthBoxOptions::default()).expect("found");
        // The block's centre: on the subject, 30 px (± a cell) inside.
        let c = seg.judge(80.0, 60.0, 0.8, 0.02).expect("in view");
        assert!(c.sees && c.on_subject, "{c:?}");
        assert!((c.edge_px - 30.0).abs() <= 4.0, "{c:?}");
        // A point 0.1 m in front of the block is not seen there.
        let f = seg.judge(80.0, 60.0, 0.7, 0.02).expect("in view");
        assert!(!f.sees && !f.on_subject, "{f:?}");
        // Just inside the block's left edge, and on the table beside it.
        let e = seg.judge(54.0, 60.0, 0.8, 0.02).expect("in view");
        assert!(e.on_subject && e.edge_px <= 6.0, "{e:?}");
        let t = seg.judge(20.0, 60.0, 1.0, 0.02).expect("in view");
        assert!(t.sees && !t.on_subject, "{t:?}");
        assert!(seg.judge(-1.0, 0.0, 1.0, 0.02).is_none());
        assert!(seg.judge(161.0, 0.0, 1.0, 0.02).is_none());
        // The table is 1 m away along the optical axis: the block's top is
        // 0.2 m above it, the table itself at 0.
        let top = cam.deproject(&Point2::new(80.0, 60.0), 0.8);
        let table = cam.deproject(&Point2::new(20.0, 60.0), 1.0);
        assert!((seg.height_above_support_m(&top) - 0.2).abs() < 0.01);
        assert!(seg.height_above_support_m(&table).abs() < 0.01);
    }

    #[test]
    fn chamfer_distances_are_near_euclidean_and_ignore_the_border() {
        let (gw, gh) = (41, 41);
        let mut seed = vec![false; gw * gh];
        seed[20 * gw + 20] = true;
        let d = chamfer(&seed, gw, gh);
        for (x, y) in [(40usize, 20usize), (20, 0), (40, 40), (30, 25)] {
            let e = ((x as f64 - 20.0).powi(2) + (y as f64 - 20.0).powi(2)).sqrt();
            let got = f64::from(d[y * gw + x]);
            assert!((got - e).abs() <= 0.09 * e, "({x}, {y}): {got} vs {e}");
        }
        // No seed at all: everything is infinitely far.
        assert!(chamfer(&[false; 9], 3, 3).iter().all(|v| v.is_infinite()));
    }

    #[test]
    fn an_empty_table_has_no_person() {
        let (d, cam) = scene(false);
        let e = person_box_from_depth(&d, &cam, &DepthBoxOptions::default()).expect_err("none");
        assert!(matches!(e, PoseError::NoPerson(_)), "{e}");
    }
}
