//! The fused surface: TSDF over all depth views → zero-crossing points →
//! voxel down-sampling → normals, with a planar (XY) k-d tree for the
//! nearest-neighbour depth/normal update of METHOD.md step 6.

use nalgebra::{Matrix4, Point3, Vector3};
use serde::Serialize;

use std::sync::Mutex;

use super::options::{Mode, SurfaceOptions};
use super::patches::{PatchStats, Patches};
use crate::clock::Stopwatch;
use crate::geometry::cloud::{
    estimate_normals, neighbourhood, orient_towards_nearest, point_tree, voxel_down_sample,
    GridAnchor, LocalQuadric, NormalFit,
};
use crate::geometry::kdtree::KdTree;
use crate::geometry::transform::origin;
use crate::geometry::tsdf::{DepthFrame, PreparedFrame, RoiBox, Tsdf, TsdfError};
use crate::scene::Scene;

/// The surface the targets are placed on.
pub struct Surface {
    /// The cloud (empty when `patches` holds it).
    pub points: Vec<Point3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    /// Default mode with `surface.patches`: fused where it is queried
    /// ([`super::patches`]), behind a lock because queries grow it.
    patches: Option<Mutex<Patches>>,
    xy: KdTree<2>,
    xyz: KdTree<3>,
    opts: SurfaceOptions,
    /// Default mode: evaluate height and normal at the query (see [`NnHit`]).
    interpolate: bool,
    pub stats: SurfaceStats,
}

/// What was built, for the report and the benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct SurfaceStats {
    pub blocks: usize,
    pub tsdf_memory_bytes: usize,
    pub raw_points: usize,
    pub points: usize,
    /// The region fused, if restricted: `[min_x, min_y, min_z, max_x, max_y, max_z]`.
    pub roi: Option<[f64; 6]>,
    /// Stage durations, when the caller injected a clock.
    pub timing_ms: Vec<(String, f64)>,
    /// What each view's depth gave.
    pub views: Vec<super::coverage::ViewDepth>,
    /// Fused by patches: what they hold after the keypoints' queries
    /// (`blocks`, `raw_points`, `points` above are the same numbers).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub patches: Option<PatchStats>,
}

/// Result of a planar nearest-neighbour lookup.
#[derive(Debug, Clone, Copy)]
pub struct NnHit {
    pub index: usize,
    /// The nearest cloud point itself.
    pub point: Point3<f64>,
    /// Its (oriented) normal.
    pub normal: Vector3<f64>,
    pub xy_distance_m: f64,
    /// Surface height under the query XY: the nearest point's z (paper), or
    /// the local quadric through its neighbours evaluated at the query
    /// (default), which removes the error of a sample up to 7 mm away on a
    /// sloped chest.
    pub z: f64,
    /// Normal at the query (same rule as `z`), oriented like `normal`.
    pub query_normal: Vector3<f64>,
}

/// The depth sensors' poses in the base frame for a mode, and a warning per
/// view whose depth-to-colour extrinsic is unknown.
#[must_use]
pub fn depth_poses(scene: &Scene, mode: Mode) -> (Vec<Matrix4<f64>>, Vec<String>) {
    let mut warnings = Vec::new();
    let poses = scene
        .views
        .iter()
        .map(|v| match (mode, v.color_from_depth) {
            // The reference integrates depth with the colour sensor's pose.
            (Mode::Paper, _) => v.base_from_color,
            (Mode::Default, Some(c)) => v.base_from_color * c,
            (Mode::Default, None) => {
                warnings.push(format!(
                    "{}: color_from_depth unknown, depth treated as co-located with colour (about 15 mm misregistration on a D415)",
                    v.name
                ));
                v.base_from_color
            }
        })
        .collect();
    (poses, warnings)
}

/// Fuse the scene's depth maps and build the down-sampled, normal-bearing
/// cloud. `roi` restricts fusion to an XY box.
pub fn build_surface(
    scene: &Scene,
    base_from_depth: &[Matrix4<f64>],
    mode: Mode,
    opts: &SurfaceOptions,
    roi: Option<RoiBox>,
    threads: usize,
    watch: Stopwatch<'_>,
) -> Result<Surface, TsdfError> {
    let mut timing = Vec::new();
    let lap = |timing: &mut Vec<(String, f64)>, name: &str, t: f64| {
        if let Some(ms) = watch.since_ms(t) {
            timing.push((name.to_owned(), ms));
        }
    };
    if let (Mode::Default, Some(b), true) = (mode, roi, opts.patches) {
        return build_patches(scene, base_from_depth, opts, &b, threads, watch);
    }
    let t0 = watch.mark();
    let mut tsdf = Tsdf::new(opts.tsdf)?;
    let mut viewpoints = Vec::new();
    for (view, pose) in scene.views.iter().zip(base_from_depth) {
        let camera_from_base = pose.try_inverse().ok_or(TsdfError::SingularExtrinsic)?;
        viewpoints.push(origin(pose));
        tsdf.integrate(
            &DepthFrame {
                camera: view.depth_camera,
                camera_from_base,
                raw: &view.depth_raw,
                scale_m: view.depth_scale_m,
            },
            roi.as_ref(),
            threads,
        )?;
    }
    lap(&mut timing, "tsdf_integrate", t0);
    let t1 = watch.mark();
    let raw = tsdf.extract_points(threads);
    lap(&mut timing, "tsdf_extract", t1);
    let t2 = watch.mark();
    let anchor = match mode {
        Mode::Paper => GridAnchor::MinBound,
        Mode::Default => GridAnchor::Lattice,
    };
    let points = voxel_down_sample(&raw, opts.downsample_m, anchor);
    lap(&mut timing, "downsample", t2);
    let t3 = watch.mark();
    // Paper: Open3D's plane fit. Default: the quadric fit (no curvature bias).
    let fit = match mode {
        Mode::Paper => NormalFit::Plane,
        Mode::Default => NormalFit::Quadric,
    };
    let xyz = point_tree(&points);
    let pca = estimate_normals(
        &points,
        &xyz,
        opts.normal_radius_m,
        opts.normal_max_nn,
        fit,
        threads,
    );
    // Each point's orientation reads the volume only: split over the
    // threads, in order.
    let orient = |(p, n): (&Point3<f64>, Option<Vector3<f64>>)| match mode {
        // Open3D leaves PCA normals unoriented but flips each to agree
        // with the TSDF-gradient normal it inherited; we evaluate that
        // gradient at the down-sampled point.
        Mode::Paper => {
            let g = tsdf.gradient_normal_at(p);
            match (n, g) {
                (Some(n), Some(g)) if n.dot(&g) < 0.0 => -n,
                (Some(n), _) => n,
                (None, Some(g)) => g,
                (None, None) => Vector3::z(),
            }
        }
        Mode::Default => {
            let n = n
                .or_else(|| tsdf.gradient_normal_at(p))
                .unwrap_or_else(Vector3::z);
            orient_towards_nearest(p, &n, &viewpoints)
        }
    };
    let chunk = points.len().div_ceil(threads.max(1)).max(1);
    let normals: Vec<Vector3<f64>> = std::thread::scope(|s| {
        let handles: Vec<_> = points
            .chunks(chunk)
            .zip(pca.chunks(chunk))
            .map(|(ps, ns)| {
                let orient = &orient;
                std::thread::Builder::new()
                    .name("normals".into())
                    .spawn_scoped(s, move || {
                        ps.iter()
                            .zip(ns.iter().copied())
                            .map(orient)
                            .collect::<Vec<_>>()
                    })
                    .expect("spawning a scoped thread")
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a normals thread panicked"))
            .collect()
    });
    lap(&mut timing, "normals", t3);
    let xy = KdTree::new(points.iter().map(|p| [p.x, p.y]).collect());
    let stats = SurfaceStats {
        blocks: tsdf.block_count(),
        tsdf_memory_bytes: tsdf.memory_bytes(),
        raw_points: raw.len(),
        points: points.len(),
        roi: roi.map(|b| [b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]]),
        timing_ms: timing,
        views: Vec::new(),
        patches: None,
    };
    Ok(Surface {
        points,
        normals,
        patches: None,
        xy,
        xyz,
        opts: *opts,
        interpolate: mode == Mode::Default,
        stats,
    })
}

/// A view's depth ready for the kernel and the blocks it touches.
type ViewFusion = (PreparedFrame, Vec<[i32; 3]>);

/// Default mode's surface by patches: the region's block rule, nothing
/// fused until queried.
fn build_patches(
    scene: &Scene,
    base_from_depth: &[Matrix4<f64>],
    opts: &SurfaceOptions,
    roi: &RoiBox,
    threads: usize,
    watch: Stopwatch<'_>,
) -> Result<Surface, TsdfError> {
    let t0 = watch.mark();
    let tsdf = Tsdf::new(opts.tsdf)?;
    let mut frames = Vec::new();
    let mut touched = Vec::new();
    let mut viewpoints = Vec::new();
    let mut union = std::collections::HashSet::new();
    // Each view's depth prepared and its blocks found, views in parallel.
    let per_view: Vec<Result<ViewFusion, TsdfError>> = std::thread::scope(|s| {
        let handles: Vec<_> = scene
            .views
            .iter()
            .zip(base_from_depth)
            .map(|(view, pose)| {
                let tsdf = &tsdf;
                s.spawn(move || {
                    let frame = DepthFrame {
                        camera: view.depth_camera,
                        camera_from_base: pose.try_inverse().ok_or(TsdfError::SingularExtrinsic)?,
                        raw: &view.depth_raw,
                        scale_m: view.depth_scale_m,
                    };
                    Ok((
                        tsdf.prepare_frame(&frame)?,
                        tsdf.touched_blocks(&frame, Some(roi))?,
                    ))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    for (r, pose) in per_view.into_iter().zip(base_from_depth) {
        let (frame, keys) = r?;
        viewpoints.push(origin(pose));
        frames.push(frame);
        union.extend(keys.iter().copied());
        // The region fused whole would hold them all: the same budget.
        if union.len() > tsdf.max_blocks() {
            return Err(TsdfError::TooLarge {
                blocks: tsdf.max_blocks(),
            });
        }
        touched.push(keys);
    }
    let patches = Patches::new(tsdf, frames, touched, roi, viewpoints, *opts, threads);
    let mut timing = Vec::new();
    if let Some(ms) = watch.since_ms(t0) {
        timing.push(("tsdf_prepare".to_owned(), ms));
    }
    Ok(Surface {
        points: Vec::new(),
        normals: Vec::new(),
        patches: Some(Mutex::new(patches)),
        xy: KdTree::new(Vec::new()),
        xyz: KdTree::new(Vec::new()),
        opts: *opts,
        interpolate: true,
        stats: SurfaceStats {
            blocks: 0,
            tsdf_memory_bytes: 0,
            raw_points: 0,
            points: 0,
            roi: Some([
                roi.min[0], roi.min[1], roi.min[2], roi.max[0], roi.max[1], roi.max[2],
            ]),
            timing_ms: timing,
            views: Vec::new(),
            patches: Some(PatchStats::default()),
        },
    })
}

impl Surface {
    /// Fuse first cylinders around these planar positions (the keypoints,
    /// before the emptiness check); a no-op without patches.
    pub fn cover(&self, at: &[[f64; 2]]) -> Result<(), TsdfError> {
        if let Some(p) = &self.patches {
            let mut p = p.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let disks: Vec<([f64; 2], f64)> = at
                .iter()
                .map(|q| (*q, super::patches::FIRST_RADIUS_M))
                .collect();
            p.cover_many(&disks)?;
        }
        Ok(())
    }

    /// Whether the surface has no point (patches: the region's surface).
    pub fn is_empty(&self) -> Result<bool, TsdfError> {
        match &self.patches {
            Some(p) => p
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .is_empty(),
            None => Ok(self.points.is_empty()),
        }
    }

    /// What the patches hold now (`None` without patches).
    #[must_use]
    pub fn patch_stats(&self) -> Option<(PatchStats, usize)> {
        self.patches.as_ref().map(|p| {
            let p = p.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            (p.stats(), p.tsdf_memory_bytes())
        })
    }

    /// The surface point nearest to `p` in base XY (METHOD.md step 6).
    #[must_use]
    pub fn nearest_xy(&self, p: &Point3<f64>) -> Option<NnHit> {
        if let Some(patches) = &self.patches {
            let mut g = patches
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            return match g.nearest_xy(p) {
                Ok(hit) => hit,
                Err(e) => {
                    // Cannot happen within the region's budget (checked
                    // when the patches were set up); no answer rather than
                    // a wrong one.
                    tracing::warn!("surface patch fusion failed: {e}");
                    None
                }
            };
        }
        let n = self.xy.nearest(&[p.x, p.y])?;
        let point = self.points[n.index];
        let normal = self.normals[n.index];
        let mut hit = NnHit {
            index: n.index,
            point,
            normal,
            xy_distance_m: n.dist2.sqrt(),
            z: point.z,
            query_normal: normal,
        };
        if self.interpolate {
            let nb = neighbourhood(
                &self.points,
                &self.xyz,
                &point,
                self.opts.normal_max_nn,
                self.opts.normal_radius_m,
            );
            if let Some(q) = LocalQuadric::fit(&point, &nb) {
                if let Some(on) = q.on_vertical(p.x, p.y, point.z) {
                    // Trust the fit only near the sample it was centred on.
                    if (on.z - point.z).abs() <= 2.0 * self.opts.downsample_m {
                        let qn = q.normal_at(&on);
                        hit.z = on.z;
                        hit.query_normal = if qn.dot(&normal) < 0.0 { -qn } else { qn };
                    }
                }
            }
        }
        Some(hit)
    }
}
