//! Default mode's surface fused only where it is read: around each query
//! (a keypoint's or a target's planar nearest-neighbour lookup), grown until
//! the answer provably equals the one the whole region of interest gives.
//!
//! Why it is the same answer:
//! - **Blocks**: which blocks exist, and which view integrates each, is
//!   decided exactly as for the region (every stride-th depth sample inside
//!   it, [`Tsdf::touched_blocks`]); only the `(x, y)` voxel columns within a
//!   vertical cylinder around the query are integrated, view after view in
//!   the capture's order. A voxel's value depends only on the depth maps and
//!   that order, so every integrated voxel holds the region's value.
//! - **Raw points** inside a cylinder of radius `R` come from voxels within
//!   a voxel of it; the columns integrated reach `R + 3` voxels, so those
//!   points are the region's.
//! - **Down-sampled cells** (the fixed 1 cm lattice) are kept only where the
//!   cell's footprint lies inside one cylinder: all of their raw points are
//!   there, and their average is the region's (up to the order of the sum).
//! - **A query** at `q` is answered only if the nearest kept point `p` lies
//!   at planar distance `d` with the whole disk `d + cell diagonal` around
//!   `q` inside the cylinder, and the ball of `p`'s neighbours (its
//!   `normal_max_nn`-th neighbour's distance, or `normal_radius_m` when it
//!   has fewer) plus a cell diagonal inside it too: then no point of the
//!   region is nearer, and the neighbours — the normal, the local quadric —
//!   are the region's. Otherwise the cylinder grows (×1.6) and, past the
//!   region's size, the whole region is fused: the region's answer by
//!   definition.

use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use nalgebra::{Point3, Vector3};

use super::options::SurfaceOptions;
use super::surface::NnHit;
use crate::geometry::cloud::{neighbourhood, orient_towards_nearest, quadric_normal, LocalQuadric};
use crate::geometry::kdtree::KdTree;
use crate::geometry::tsdf::{
    BlockHasher, BlockMap, BlockSet, PreparedFrame, RoiBox, Tsdf, TsdfError,
};

/// The first cylinder's radius around a query (m): the nearest point a
/// few millimetres away and its 30 neighbours within ~3 cm at 1 cm spacing.
pub const FIRST_RADIUS_M: f64 = 0.05;
/// Each growth multiplies the radius by this.
const GROWTH: f64 = 1.6;

/// The growing surface.
pub struct Patches {
    tsdf: Tsdf,
    frames: Vec<PreparedFrame>,
    /// Per view, the blocks the region's rule gives it.
    touched: Vec<Vec<[i32; 3]>>,
    /// Per block, the `(x, y)` columns integrated (with every view that
    /// touches the block).
    done: BlockMap<Vec<bool>>,
    /// The cylinders fused: centre (x, y) and radius.
    disks: Vec<([f64; 2], f64)>,
    /// The whole region is fused.
    full: bool,
    /// A radius past which the whole region is cheaper and the same.
    full_radius_m: f64,
    viewpoints: Vec<Point3<f64>>,
    opts: SurfaceOptions,
    threads: usize,
    points: Vec<Point3<f64>>,
    xy: KdTree<2>,
    xyz: KdTree<3>,
    raw_points: usize,
    /// Each block's zero-crossing points, re-extracted when it or a block
    /// after it changes.
    raw: BlockMap<Vec<Point3<f64>>>,
}

/// What the patches fused, for the report.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct PatchStats {
    pub cylinders: usize,
    pub whole_region: bool,
    pub blocks: usize,
    pub raw_points: usize,
    pub points: usize,
}

impl Patches {
    /// Ready to fuse `frames` (in the capture's order) on the region `roi`'s
    /// block rule; nothing integrated yet.
    #[must_use]
    pub fn new(
        tsdf: Tsdf,
        frames: Vec<PreparedFrame>,
        touched: Vec<Vec<[i32; 3]>>,
        roi: &RoiBox,
        viewpoints: Vec<Point3<f64>>,
        opts: SurfaceOptions,
        threads: usize,
    ) -> Self {
        let span = (roi.max[0] - roi.min[0]).hypot(roi.max[1] - roi.min[1]);
        Self {
            tsdf,
            frames,
            touched,
            done: BlockMap::default(),
            disks: Vec::new(),
            full: false,
            full_radius_m: if span.is_finite() {
                span
            } else {
                f64::INFINITY
            },
            viewpoints,
            opts,
            threads: threads.max(1),
            points: Vec::new(),
            xy: KdTree::new(Vec::new()),
            xyz: KdTree::new(Vec::new()),
            raw_points: 0,
            raw: BlockMap::default(),
        }
    }

    #[must_use]
    pub fn stats(&self) -> PatchStats {
        PatchStats {
            cylinders: self.disks.len(),
            whole_region: self.full,
            blocks: self.tsdf.block_count(),
            raw_points: self.raw_points,
            points: self.points.len(),
        }
    }

    #[must_use]
    pub fn tsdf_memory_bytes(&self) -> usize {
        self.tsdf.memory_bytes()
    }

    /// Whether the region's surface has no point at all (fusing it whole
    /// when the patches so far hold none).
    pub fn is_empty(&mut self) -> Result<bool, TsdfError> {
        if self.points.is_empty() && !self.full {
            self.fuse_all()?;
        }
        Ok(self.points.is_empty())
    }

    /// Fuse a cylinder of radius `r` around `q` (columns not yet fused).
    pub fn cover(&mut self, q: [f64; 2], r: f64) -> Result<(), TsdfError> {
        self.cover_many(&[(q, r)])
    }

    /// Fuse several cylinders (centre, radius) at once: one integration
    /// pass per view and one rebuild of the cloud for all of them.
    pub fn cover_many(&mut self, disks: &[([f64; 2], f64)]) -> Result<(), TsdfError> {
        if self.full || disks.is_empty() {
            return Ok(());
        }
        if disks.iter().any(|(_, r)| *r >= self.full_radius_m) {
            return self.fuse_all();
        }
        let p = self.tsdf.params();
        let (res, vl) = (p.block_resolution, p.voxel_m);
        let block = self.tsdf.block_m();
        // Columns whose centre lies within `reach` of a centre: the
        // cylinder, three voxels beyond it (a raw point's voxels are within
        // one of it, a column's centre within a half-diagonal of its voxels).
        let reach: Vec<([f64; 2], f64)> = disks.iter().map(|(q, r)| (*q, r + 3.0 * vl)).collect();
        let mut wanted: BlockMap<Vec<bool>> = BlockMap::default();
        let mut near: Vec<([f64; 2], f64)> = Vec::with_capacity(reach.len());
        for keys in &self.touched {
            for k in keys {
                if wanted.contains_key(k) {
                    continue;
                }
                near_disks(k, block, &reach, &mut near);
                if near.is_empty() {
                    continue;
                }
                if let Some(mask) = column_mask(k, block, vl, res, self.done.get(k), &near) {
                    wanted.insert(*k, mask);
                }
            }
        }
        // View after view, as the region is fused.
        for (frame, keys) in self.frames.iter().zip(&self.touched) {
            let list: Vec<([i32; 3], Option<Vec<bool>>)> = keys
                .iter()
                .filter_map(|k| wanted.get(k).map(|m| (*k, Some(m.clone()))))
                .collect();
            self.tsdf.integrate_prepared(frame, &list, self.threads)?;
        }
        let changed: Vec<[i32; 3]> = wanted.keys().copied().collect();
        for (k, m) in wanted {
            let d = self.done.entry(k).or_insert_with(|| vec![false; res * res]);
            for (a, b) in d.iter_mut().zip(m) {
                *a |= b;
            }
        }
        self.disks.extend_from_slice(disks);
        self.refresh(&changed);
        self.rebuild();
        Ok(())
    }

    /// Fuse the whole region (every remaining column of every block).
    fn fuse_all(&mut self) -> Result<(), TsdfError> {
        let res = self.tsdf.params().block_resolution;
        for (frame, keys) in self.frames.iter().zip(&self.touched) {
            let list: Vec<([i32; 3], Option<Vec<bool>>)> = keys
                .iter()
                .filter_map(|k| match self.done.get(k) {
                    None => Some((*k, None)),
                    Some(d) if d.iter().all(|&b| b) => None,
                    Some(d) => Some((*k, Some(d.iter().map(|b| !b).collect()))),
                })
                .collect();
            self.tsdf.integrate_prepared(frame, &list, self.threads)?;
        }
        for keys in &self.touched {
            for k in keys {
                self.done.insert(*k, vec![true; res * res]);
            }
        }
        self.full = true;
        let all: Vec<[i32; 3]> = self.done.keys().copied().collect();
        self.refresh(&all);
        self.rebuild();
        Ok(())
    }

    /// Re-extract the blocks whose points `changed` blocks affect: each
    /// of them and the blocks before it along x, y and z.
    fn refresh(&mut self, changed: &[[i32; 3]]) {
        let mut again = BlockSet::default();
        for k in changed {
            again.insert(*k);
            for a in 0..3 {
                let mut b = *k;
                b[a] -= 1;
                again.insert(b);
            }
        }
        // Blocks extract independently: split over the threads (the map is
        // keyed, so the order they come back in does not matter).
        let again: Vec<[i32; 3]> = again.into_iter().collect();
        let chunk = again.len().div_ceil(self.threads).max(1);
        let tsdf = &self.tsdf;
        let parts: Vec<Vec<BlockPoints>> = std::thread::scope(|s| {
            let handles: Vec<_> = again
                .chunks(chunk)
                .map(|part| {
                    std::thread::Builder::new()
                        .name("tsdf-extract".into())
                        .spawn_scoped(s, move || {
                            part.iter()
                                .map(|k| (*k, tsdf.extract_block_points(k)))
                                .collect()
                        })
                        .expect("spawning a scoped thread")
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("an extraction thread panicked"))
                .collect()
        });
        for (k, pts) in parts.into_iter().flatten() {
            if pts.is_empty() {
                self.raw.remove(&k);
            } else {
                self.raw.insert(k, pts);
            }
        }
    }

    /// The kept cloud: cells wholly inside a cylinder (every cell once the
    /// region is fused whole), on the fixed lattice, in lattice order.
    fn rebuild(&mut self) {
        // Blocks in key order, so the sums do not depend on hash order.
        let mut keys: Vec<&[i32; 3]> = self.raw.keys().collect();
        keys.sort_unstable();
        self.raw_points = self.raw.values().map(Vec::len).sum();
        let s = self.opts.downsample_m;
        let mut acc: HashMap<[i64; 3], (Vector3<f64>, u32), BuildHasherDefault<BlockHasher>> =
            HashMap::default();
        for p in keys.into_iter().flat_map(|k| &self.raw[k]) {
            // As `voxel_down_sample` with `GridAnchor::Lattice`.
            let r = (p.coords - Vector3::zeros()) / s;
            let key = [r.x.floor() as i64, r.y.floor() as i64, r.z.floor() as i64];
            let e = acc.entry(key).or_insert((Vector3::zeros(), 0));
            e.0 += p.coords;
            e.1 += 1;
        }
        let inside = |k: &[i64; 3]| {
            let (x0, y0) = (k[0] as f64 * s, k[1] as f64 * s);
            self.disks.iter().any(|(c, r)| {
                [(x0, y0), (x0 + s, y0), (x0, y0 + s), (x0 + s, y0 + s)]
                    .iter()
                    .all(|(x, y)| within(x - c[0], y - c[1], *r))
            })
        };
        let mut cells: Vec<([i64; 3], Vector3<f64>, u32)> = acc
            .into_iter()
            .filter(|(k, _)| self.full || inside(k))
            .map(|(k, (sum, n))| (k, sum, n))
            .collect();
        cells.sort_unstable_by_key(|c| c.0);
        self.points = cells
            .into_iter()
            .map(|(_, sum, n)| Point3::from(sum / f64::from(n)))
            .collect();
        self.xy = KdTree::new(self.points.iter().map(|p| [p.x, p.y]).collect());
        self.xyz = KdTree::new(self.points.iter().map(|p| [p.x, p.y, p.z]).collect());
    }

    /// Whether the answer at `q` (nearest point `p` at planar distance `d`,
    /// its neighbours within `ball`) is the region's.
    fn exact(&self, q: [f64; 2], p: &Point3<f64>, d: f64, ball: f64) -> bool {
        if self.full {
            return true;
        }
        let cell = self.opts.downsample_m * std::f64::consts::SQRT_2;
        self.disks.iter().any(|(c, r)| {
            (q[0] - c[0]).hypot(q[1] - c[1]) + d + cell <= *r
                && (p.x - c[0]).hypot(p.y - c[1]) + ball + cell <= *r
        })
    }

    /// The planar nearest neighbour of `q` with default mode's height and
    /// normal (as [`super::surface::Surface::nearest_xy`] gives them on the
    /// region's cloud), fusing until the answer is the region's.
    pub fn nearest_xy(&mut self, q: &Point3<f64>) -> Result<Option<NnHit>, TsdfError> {
        let at = [q.x, q.y];
        let mut r = self
            .disks
            .iter()
            .filter(|(c, _)| c[0].to_bits() == at[0].to_bits() && c[1].to_bits() == at[1].to_bits())
            .map(|(_, r)| *r)
            .fold(0.0, f64::max);
        loop {
            if let Some(hit) = self.try_hit(q) {
                return Ok(Some(hit));
            }
            if self.full {
                return Ok(None);
            }
            r = if r == 0.0 { FIRST_RADIUS_M } else { r * GROWTH };
            self.cover(at, r)?;
        }
    }

    fn try_hit(&self, q: &Point3<f64>) -> Option<NnHit> {
        let n = self.xy.nearest(&[q.x, q.y])?;
        let point = self.points[n.index];
        let o = &self.opts;
        let found = self.xyz.knn_within(
            &[point.x, point.y, point.z],
            o.normal_max_nn,
            o.normal_radius_m,
        );
        let ball = if found.len() >= o.normal_max_nn {
            found.last().map_or(o.normal_radius_m, |f| f.dist2.sqrt())
        } else {
            o.normal_radius_m
        };
        let d = n.dist2.sqrt();
        if !self.exact([q.x, q.y], &point, d, ball) {
            return None;
        }
        let nb = neighbourhood(
            &self.points,
            &self.xyz,
            &point,
            o.normal_max_nn,
            o.normal_radius_m,
        );
        // The normal as the region's cloud estimates it for this point.
        let est = quadric_normal(&point, &nb)
            .or_else(|| self.tsdf.gradient_normal_at(&point))
            .unwrap_or_else(Vector3::z);
        let normal = orient_towards_nearest(&point, &est, &self.viewpoints);
        let mut hit = NnHit {
            index: n.index,
            point,
            normal,
            xy_distance_m: d,
            z: point.z,
            query_normal: normal,
        };
        if let Some(fit) = LocalQuadric::fit(&point, &nb) {
            if let Some(on) = fit.on_vertical(q.x, q.y, point.z) {
                if (on.z - point.z).abs() <= 2.0 * o.downsample_m {
                    let qn = fit.normal_at(&on);
                    hit.z = on.z;
                    hit.query_normal = if qn.dot(&normal) < 0.0 { -qn } else { qn };
                }
            }
        }
        Some(hit)
    }
}

/// A block's key and its zero-crossing points.
type BlockPoints = ([i32; 3], Vec<Point3<f64>>);

/// The disks (centre, radius) that reach block `k`'s footprint (a square
/// of side `block`), into `out`. A column centre lies inside the footprint,
/// at least half a voxel from its edges, so a disk that misses the
/// footprint contains none of the block's columns: testing only these gives
/// the mask all the disks give ([`column_mask`]; unit test).
fn near_disks(k: &[i32; 3], block: f64, disks: &[([f64; 2], f64)], out: &mut Vec<([f64; 2], f64)>) {
    let lo = [f64::from(k[0]) * block, f64::from(k[1]) * block];
    out.clear();
    out.extend(disks.iter().copied().filter(|(q, r)| {
        // Distance from a centre to the block's footprint.
        let dx = (lo[0] - q[0]).max(q[0] - (lo[0] + block)).max(0.0);
        let dy = (lo[1] - q[1]).max(q[1] - (lo[1] + block)).max(0.0);
        within(dx, dy, *r)
    }));
}

/// Block `k`'s `(x, y)` columns (index `x·res + y`) whose centre lies in
/// one of `disks` and that are not `done`; `None` when there are none.
fn column_mask(
    k: &[i32; 3],
    block: f64,
    vl: f64,
    res: usize,
    done: Option<&Vec<bool>>,
    disks: &[([f64; 2], f64)],
) -> Option<Vec<bool>> {
    let ox = f64::from(k[0]) * block + 0.5 * vl;
    let oy = f64::from(k[1]) * block + 0.5 * vl;
    let mut mask = vec![false; res * res];
    let mut any = false;
    for x in 0..res {
        for y in 0..res {
            let c = [ox + vl * x as f64, oy + vl * y as f64];
            let i = x * res + y;
            if !done.is_some_and(|d| d[i])
                && disks
                    .iter()
                    .any(|(q, r)| within(c[0] - q[0], c[1] - q[1], *r))
            {
                mask[i] = true;
                any = true;
            }
        }
    }
    any.then_some(mask)
}

/// `dx.hypot(dy) <= r`, decided by the squares where they are far enough
/// from the boundary that rounding cannot flip it (both are within a few
/// ulps of the exact distance), by `hypot` itself within 1e-12 of it.
fn within(dx: f64, dy: f64, r: f64) -> bool {
    let (d2, r2) = (dx * dx + dy * dy, r * r);
    if r >= 0.0 && d2 < r2 * (1.0 - 1e-12) {
        true
    } else if r >= 0.0 && d2 > r2 * (1.0 + 1e-12) {
        false
    } else {
        dx.hypot(dy) <= r
    }
}

#[cfg(test)]
mod tests {
    use super::{column_mask, near_disks, within};

    /// A block's mask from the disks that reach it is the mask of all the
    /// disks, and a block no disk reaches has no column in any: disks
    /// beside, across and just off the blocks' edges and corners.
    #[test]
    fn near_disks_give_every_disks_mask() {
        let (block, vl, res) = (16.0 / 512.0, 1.0 / 512.0, 16);
        let mut rng = crate::synth::rng::Rng::new(&[0x51]);
        let mut next = || rng.unit();
        let mut near = Vec::new();
        let (mut tested, mut skipped, mut partial) = (0, 0, 0);
        for _ in 0..300 {
            let disks: Vec<([f64; 2], f64)> = (0..=((next() * 6.0) as usize))
                .map(|_| {
                    let snap = |v: f64| (v / block).round() * block;
                    // Centres anywhere, or exactly on a block edge.
                    let q = if next() < 0.3 {
                        [snap(next() * 0.3 - 0.15), snap(next() * 0.3 - 0.15)]
                    } else {
                        [next() * 0.3 - 0.15, next() * 0.3 - 0.15]
                    };
                    (q, 0.005 + next() * 0.08)
                })
                .collect();
            let done: Vec<bool> = (0..res * res).map(|_| next() < 0.2).collect();
            for bx in -6..6 {
                for by in -6..6 {
                    let k = [bx, by, 0];
                    let all = column_mask(&k, block, vl, res, Some(&done), &disks);
                    near_disks(&k, block, &disks, &mut near);
                    if near.is_empty() {
                        assert_eq!(column_mask(&k, block, vl, res, None, &disks), None, "{k:?}");
                        skipped += 1;
                    } else {
                        assert_eq!(
                            column_mask(&k, block, vl, res, Some(&done), &near),
                            all,
                            "{k:?}"
                        );
                        tested += 1;
                        partial += usize::from(near.len() < disks.len());
                    }
                }
            }
        }
        assert!(
            tested > 1000 && skipped > 1000 && partial > 1000,
            "{tested} {skipped} {partial}"
        );
    }

    /// The squares' shortcut decides as `hypot` does, at the boundary too.
    #[test]
    fn within_is_hypot_at_and_away_from_the_boundary() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut on_boundary = 0;
        for _ in 0..200_000 {
            let (dx, dy) = (next() * 0.4, next() * 0.4);
            let h = dx.hypot(dy);
            // Far from, near and exactly at the radius.
            for r in [
                next().abs() * 0.3,
                h,
                h * (1.0 + 1e-15),
                h * (1.0 - 1e-15),
                f64::from_bits(h.to_bits() + 1),
                f64::from_bits(h.to_bits() - 1),
                -h,
            ] {
                assert_eq!(within(dx, dy, r), h <= r, "dx {dx:e}, dy {dy:e}, r {r:e}");
                on_boundary += usize::from(r.to_bits() == h.to_bits());
            }
        }
        assert!(on_boundary > 0);
        assert!(!within(f64::NAN, 0.0, 1.0) && !within(0.0, 0.0, f64::NAN));
        assert!(within(0.0, 0.0, 0.0) && within(1.0, 1.0, f64::INFINITY));
    }
}
