//! `localize`: one scene in, targets out. See `docs/method.md` for what
//! each mode does and why.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::Serialize;

use super::breadth::chest_breadth;
use super::coverage::{depth_warnings, view_depth, views_seeing};
use super::keypoints::{point, triangulate_joint, Joint, KeypointResult, ViewObservation};
use super::laterality::{assess, LabelVerdict, Laterality, SideVerdict};
use super::model::{body_features, values, Features, FEATURES};
use super::on_patient::{PatientViews, ViewEvidence};
use super::options::{LocalizeOptions, Mode};
use super::refusal::TargetRefusal;
use super::surface::{build_surface, depth_poses, Surface, SurfaceStats};
use super::targets::{front_target, side_target, ModelTrace, Ratios, SignRule};
use crate::clock::{Clock, Stopwatch};
use crate::geometry::rotation::{
    frame_from_z_and_x_hint, matrix_from_rotvec, rotvec_from_matrix, smallest_rotation,
};
use crate::geometry::transform::{origin, transform_point};
use crate::geometry::triangulate::projection_matrix;
use crate::geometry::tsdf::{RoiBox, TsdfError};
use crate::scene::{Posture, Scene};

/// Why nothing could be localized at all (per-target refusals are in
/// [`TargetResult::error`] instead).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocalizeError {
    #[error("need at least 2 camera views, the scene has {0}")]
    TooFewViews(usize),
    #[error(
        "no keypoints: too few views have COCO-17 keypoints (keypoints.json or a pose model): 2 in paper mode or with gates.single_view off, else 1"
    )]
    NoKeypoints,
    #[error("view {view}: {why}")]
    BadView { view: String, why: String },
    #[error("invalid options: {0}")]
    Options(String),
    #[error("surface fusion failed: {0}")]
    Fusion(#[from] TsdfError),
    #[error("the fused surface is empty: no usable depth in any view")]
    EmptySurface,
}

/// The ratio-model intermediates, reported for diagnostics.
#[derive(Debug, Clone, Serialize)]
pub struct Intermediate {
    #[serde(rename = "F1_in_base")]
    pub f1: [f64; 3],
    #[serde(rename = "F2_in_base")]
    pub f2: [f64; 3],
    #[serde(rename = "F3_in_base")]
    pub f3: [f64; 3],
    pub t1: [f64; 3],
    pub t2: [f64; 3],
    /// The body features ([`super::model::FEATURE_NAMES`]) of the
    /// target's keypoints and the patient's outline, what the target model
    /// reads (null where missing: a joint not usable, a breadth not
    /// measured).
    pub features: [Option<f64>; FEATURES],
}

/// One scan target.
#[derive(Debug, Clone, Serialize)]
pub struct TargetResult {
    pub name: String,
    /// The method that placed it (paper mode is for comparison only).
    pub mode: Mode,
    /// When the views it came from were captured (s since the Unix epoch),
    /// as the scene's capturer injected it.
    pub captured_at_s: Option<f64>,
    /// True when the target may be used: nothing refused it and it has a
    /// position, a normal and a probe pose (paper mode reports its gate
    /// findings as warnings, not refusals).
    pub usable: bool,
    /// Why it was refused (empty when usable).
    pub refusals: Vec<TargetRefusal>,
    pub ratios: [f64; 2],
    /// Keypoints the model used.
    pub inputs: [&'static str; 2],
    pub position_before_nn: Option<[f64; 3]>,
    /// Query XY with the z of the nearest surface point.
    pub position_in_base: Option<[f64; 3]>,
    /// The nearest surface point itself.
    pub nn_point_in_base: Option<[f64; 3]>,
    pub normal_in_base: Option<[f64; 3]>,
    /// X Y Z RX RY RZ (metres, rotation vector in radians), base frame.
    pub probe_pose: Option<[f64; 6]>,
    pub nn_xy_distance_m: Option<f64>,
    /// Where the target lands in each colour image (x right, y down).
    pub pixels: BTreeMap<String, [f64; 2]>,
    /// The views whose depth sees the surface at the target.
    pub seen_by: Vec<String>,
    /// What each segmented view says about the target being on the
    /// patient (on the surface, inside the silhouette, above the support).
    pub on_patient: Vec<ViewEvidence>,
    pub intermediate: Option<Intermediate>,
    pub warnings: Vec<String>,
    /// Inputs placed from one view's depth (default mode; their keypoints'
    /// `single_view` says how): usable, but less certain than triangulated.
    pub single_view_inputs: Vec<&'static str>,
}

/// The full result.
#[derive(Debug, Clone, Serialize)]
pub struct Localization {
    pub mode: Mode,
    pub posture: Posture,
    /// Triangulated keypoints (before the surface update).
    pub keypoints_in_base: BTreeMap<&'static str, [f64; 3]>,
    pub keypoints: BTreeMap<&'static str, KeypointResult>,
    pub targets: BTreeMap<String, TargetResult>,
    /// The laterality assessment: each cue's vote and the verdicts.
    pub laterality: Laterality,
    pub surface: SurfaceStats,
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}

/// A view sees a target's surface when its depth there is within this of
/// the target's depth (m): a few D415 noise widths at arm's length.
const SEEN_TOL_M: f64 = 0.02;

fn arr(p: &Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn varr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// Which targets to compute: paper mode always T1, T2, T4 (the reference
/// computed all three from one capture); default mode by posture, mirrors
/// included.
fn target_names(mode: Mode, posture: Posture) -> Vec<&'static str> {
    match (mode, posture) {
        (Mode::Paper, _) => vec!["T1", "T2", "T4"],
        (Mode::Default, Posture::Front) => vec!["T1", "T2", "T1L", "T2L"],
        (Mode::Default, Posture::Side) => vec!["T4", "T4L"],
        (Mode::Default, Posture::Unknown) => vec!["T1", "T2", "T4", "T1L", "T2L", "T4L"],
    }
}

/// The keypoints a target's model uses: (P1, P2).
fn target_inputs(name: &str) -> (Joint, Joint) {
    match name {
        "T1" | "T2" => (Joint::RightShoulder, Joint::LeftShoulder),
        "T1L" | "T2L" => (Joint::LeftShoulder, Joint::RightShoulder),
        "T4" => (Joint::RightShoulder, Joint::RightHip),
        _ => (Joint::LeftShoulder, Joint::LeftHip),
    }
}

fn is_side_model(name: &str) -> bool {
    name.starts_with("T4")
}

fn is_left(name: &str) -> bool {
    name.ends_with('L')
}

/// Localize the scan targets in one scene.
pub fn localize(scene: &Scene, opts: &LocalizeOptions) -> Result<Localization, LocalizeError> {
    localize_timed(scene, opts, None)
}

/// [`localize`], with stage timings measured on the caller's clock.
pub fn localize_timed(
    scene: &Scene,
    opts: &LocalizeOptions,
    clock: Option<&dyn Clock>,
) -> Result<Localization, LocalizeError> {
    let watch = Stopwatch::new(clock);
    let prepared = prepare_timed(scene, opts, watch)?;
    Ok(finish_timed(&prepared, scene, opts, watch))
}

/// Everything of a localization that does not depend on the ratios: the
/// triangulated, depth-corrected keypoints and the fused surface. The
/// evaluation builds this once per capture and places targets with the
/// ratios of each leave-one-out fold ([`finish`]).
pub struct Prepared {
    pub mode: Mode,
    pub posture: Posture,
    pub keypoints: BTreeMap<&'static str, KeypointResult>,
    pub surface: Surface,
    /// Depth-sensor origins in the base frame (anterior = towards them).
    pub viewpoints: Vec<Point3<f64>>,
    /// The depth sensors' poses (base from depth).
    pub base_from_depth: Vec<nalgebra::Matrix4<f64>>,
    /// Whether the left/right labels are the right way round.
    pub laterality: Laterality,
    /// Each view's segmentation of the patient (targets must land on it).
    pub patient: PatientViews,
    pub warnings: Vec<String>,
    /// Stage durations, when the caller injected a clock.
    pub timing_ms: BTreeMap<String, f64>,
}

/// Steps 1–3 of [`localize`]: triangulate, fuse, depth-correct.
pub fn prepare(scene: &Scene, opts: &LocalizeOptions) -> Result<Prepared, LocalizeError> {
    prepare_timed(scene, opts, Stopwatch::off())
}

/// [`prepare`], timed.
pub fn prepare_timed(
    scene: &Scene,
    opts: &LocalizeOptions,
    watch: Stopwatch<'_>,
) -> Result<Prepared, LocalizeError> {
    let t_start = watch.mark();
    opts.validate().map_err(LocalizeError::Options)?;
    if scene.views.len() < 2 {
        return Err(LocalizeError::TooFewViews(scene.views.len()));
    }
    // One view's keypoints can be placed from its depth alone (default mode).
    let single_view = opts.mode == Mode::Default && opts.gates.single_view;
    let needed = if single_view { 1 } else { 2 };
    if scene.views.iter().filter(|v| v.keypoints.is_some()).count() < needed {
        return Err(LocalizeError::NoKeypoints);
    }
    let mut warnings = Vec::new();
    let mut timing = BTreeMap::new();
    let paper = opts.mode == Mode::Paper;

    // 1. Triangulate the four torso keypoints.
    let t0 = watch.mark();
    let mut obs = Vec::new();
    for v in &scene.views {
        if v.keypoints.as_ref().is_some_and(|k| k.len() != 17) {
            return Err(LocalizeError::BadView {
                view: v.name.clone(),
                why: "keypoints must have the 17 COCO rows".into(),
            });
        }
        let camera_from_base =
            v.base_from_color
                .try_inverse()
                .ok_or_else(|| LocalizeError::BadView {
                    view: v.name.clone(),
                    why: "base_from_color is singular".into(),
                })?;
        obs.push(ViewObservation {
            view: v,
            projection: projection_matrix(&v.color_camera, &camera_from_base),
        });
    }
    let gate = (!paper).then_some((opts.gates.min_confidence, opts.gates.max_reprojection_px));
    let mut keypoints: BTreeMap<&'static str, KeypointResult> = Joint::ALL
        .iter()
        .map(|&j| (j.name(), triangulate_joint(j, &obs, gate, !paper)))
        .collect();
    watch.record(&mut timing, "triangulate", t0);

    // 2. Fuse the surface (default mode: only the region of interest).
    let names = target_names(opts.mode, scene.posture);
    if !paper && scene.posture == Posture::Unknown {
        warnings
            .push("posture unknown: computing front and side targets from one capture".to_owned());
    }
    let (poses, pose_warnings) = depth_poses(scene, opts.mode);
    warnings.extend(pose_warnings);
    // Keypoints usable in one view only: placed at the population's depth
    // under the skin for now, so that the region of interest covers them.
    if single_view {
        place_single_views(&mut keypoints, scene, &poses, &opts.gates, None);
    }
    let viewpoints: Vec<Point3<f64>> = poses.iter().map(origin).collect();
    // Each view's patient, segmented before the region of interest: the
    // target model's breadth is measured on it.
    let t_seg = watch.mark();
    let patient = PatientViews::segment(scene, &poses);
    watch.record(&mut timing, "segment", t_seg);
    warnings.extend(patient.failures());
    let roi = if paper || !opts.surface.use_roi {
        None
    } else {
        let roi = region_of_interest(&keypoints, &names, opts, &viewpoints, (&patient, scene));
        if roi.is_none() {
            warnings.push(
                "no reliable keypoint to bound the region of interest: fusing the whole scene"
                    .to_owned(),
            );
        }
        roi
    };
    let mut surface = build_surface(
        scene,
        &poses,
        opts.mode,
        &opts.surface,
        roi,
        opts.threads,
        watch,
    )?;
    surface.stats.views = view_depth(
        scene,
        opts.gates.depth_range_m,
        opts.surface.tsdf.depth_trunc_m,
    );
    let depth_problems = depth_warnings(&surface.stats.views, opts.gates.min_view_depth_fraction);
    for w in &depth_problems {
        tracing::warn!("{w}");
    }
    warnings.extend(depth_problems);
    for (k, v) in &surface.stats.timing_ms {
        timing.insert(k.clone(), *v);
    }
    // Patches: the keypoints' cylinders first (what their depth updates
    // read), so that the emptiness check does not fuse the whole region.
    let at: Vec<[f64; 2]> = keypoints
        .values()
        .filter_map(|k| point(k.triangulated_in_base))
        .map(|p| [p.x, p.y])
        .collect();
    let t_cover = watch.mark();
    surface.cover(&at)?;
    if surface.patch_stats().is_some() {
        // Patches: fusing the keypoints' cylinders (integration,
        // extraction, down-sampling); the targets' fusion is in `targets`.
        watch.record(&mut timing, "tsdf_integrate", t_cover);
    }
    if surface.is_empty()? {
        return Err(LocalizeError::EmptySurface);
    }
    // 3. Depth-correct the keypoints (planar NN): the triangulated ones,
    // then the single-view ones at their mirror's measured depth.
    for (name, kp) in keypoints
        .iter_mut()
        .filter(|(_, k)| k.single_view.is_none())
    {
        update_keypoint(kp, Some(name), &surface, opts);
    }
    if single_view {
        place_single_views(&mut keypoints, scene, &poses, &opts.gates, Some(&patient));
        for kp in keypoints.values_mut().filter(|k| k.single_view.is_some()) {
            // Placed at an anatomical depth by construction: no joint gate.
            update_keypoint(kp, None, &surface, opts);
        }
    }
    if let Some((p, bytes)) = surface.patch_stats() {
        surface.stats.blocks = p.blocks;
        surface.stats.tsdf_memory_bytes = bytes;
        surface.stats.raw_points = p.raw_points;
        surface.stats.points = p.points;
        surface.stats.patches = Some(p);
    }
    watch.record(&mut timing, "prepare", t_start);
    let laterality = assess(&keypoints, scene, &viewpoints, opts.gates.min_confidence);
    Ok(Prepared {
        laterality,
        patient,
        mode: opts.mode,
        posture: scene.posture,
        keypoints,
        surface,
        viewpoints,
        base_from_depth: poses,
        warnings,
        timing_ms: timing,
    })
}

/// Step 4 of [`localize`]: the targets from prepared keypoints and surface
/// with `opts.ratios`. `scene` is only used for its cameras (projections);
/// its depth images are not read.
#[must_use]
pub fn finish(prepared: &Prepared, scene: &Scene, opts: &LocalizeOptions) -> Localization {
    finish_timed(prepared, scene, opts, Stopwatch::off())
}

/// [`finish`], timed.
#[must_use]
pub fn finish_timed(
    prepared: &Prepared,
    scene: &Scene,
    opts: &LocalizeOptions,
    watch: Stopwatch<'_>,
) -> Localization {
    let t4 = watch.mark();
    let mut timing = prepared.timing_ms.clone();
    let mut targets = BTreeMap::new();
    // Patches: the targets' first cylinders fused in one pass where their
    // models put them (only a head start: each query still proves its
    // answer and grows its cylinder if it must).
    // The target model's features: one measurement for every target.
    let features = features_of(|j| corrected(prepared, j), &prepared.patient, scene);
    if prepared.surface.patch_stats().is_some() {
        let at = predicted_targets(prepared, &features, opts);
        if let Err(e) = prepared.surface.cover(&at) {
            tracing::warn!("surface patches for the targets: {e}");
        }
    }
    for name in target_names(prepared.mode, prepared.posture) {
        let t = compute_target(name, prepared, scene, &features, opts).sealed(
            name,
            prepared.mode,
            scene.captured_at_s,
        );
        targets.insert(name.to_owned(), t);
    }
    if let Some(t_targets) = watch.since_ms(t4) {
        timing.insert("targets".to_owned(), t_targets);
        let total = timing.get("prepare").copied().unwrap_or(0.0) + t_targets;
        timing.insert("total".to_owned(), total);
    }
    timing.remove("prepare");

    let keypoints_in_base = prepared
        .keypoints
        .iter()
        .filter_map(|(n, k)| k.triangulated_in_base.map(|p| (*n, p)))
        .collect();
    Localization {
        mode: prepared.mode,
        posture: prepared.posture,
        keypoints_in_base,
        keypoints: prepared.keypoints.clone(),
        targets,
        laterality: prepared.laterality.clone(),
        surface: {
            // Patches: what they hold once the targets were queried too.
            let mut s = prepared.surface.stats.clone();
            if let Some((p, bytes)) = prepared.surface.patch_stats() {
                s.blocks = p.blocks;
                s.tsdf_memory_bytes = bytes;
                s.raw_points = p.raw_points;
                s.points = p.points;
                s.patches = Some(p);
            }
            s
        },
        warnings: prepared.warnings.clone(),
        timing_ms: timing,
    }
}

/// Where each target's model puts it (planar), from the depth-corrected
/// keypoints that passed the gates — what [`compute_target`] will query,
/// for fusing ahead of it.
fn predicted_targets(
    prepared: &Prepared,
    features: &Features,
    opts: &LocalizeOptions,
) -> Vec<[f64; 2]> {
    model_targets(
        &target_names(prepared.mode, prepared.posture),
        |j| corrected(prepared, j),
        features,
        opts,
        &prepared.viewpoints,
    )
}

/// A keypoint that passed its gates, depth-corrected: what targets use.
fn corrected(prepared: &Prepared, j: Joint) -> Option<Point3<f64>> {
    prepared
        .keypoints
        .get(j.name())
        .filter(|k| k.ok)
        .and_then(|k| point(k.after_nn_in_base))
}

/// Where the ratio model puts each of `names` (planar) from the keypoints
/// `good` gives, with the anatomical direction the target will use; a
/// target whose inputs or direction are missing is left out.
fn model_targets(
    names: &[&str],
    good: impl Fn(Joint) -> Option<Point3<f64>>,
    features: &Features,
    opts: &LocalizeOptions,
    viewpoints: &[Point3<f64>],
) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    for name in names {
        let (a, b) = target_inputs(name);
        let (Some(pa), Some(pb), Ok(r)) = (good(a), good(b), target_ratios(name, opts, features))
        else {
            continue;
        };
        let r = r.ratios;
        let Ok((rule, _)) = anatomical_rule(name, &pa, &pb, viewpoints) else {
            continue;
        };
        let m = if is_side_model(name) {
            side_target(&pa, &pb, r, rule)
        } else {
            front_target(&pa, &pb, r, rule)
        };
        if let Some(m) = m {
            out.push([m.target.x, m.target.y]);
        }
    }
    out
}

/// One target's ratios: the options' two ratios, or the target model's
/// on the body features of the keypoints `good` gives.
struct ModelRatios {
    ratios: Ratios,
    features: [Option<f64>; FEATURES],
    warnings: Vec<String>,
}

/// The target model's features from the keypoints `good` gives and the
/// patient's segmented depth (the chest's breadth, [`chest_breadth`]).
fn features_of(
    good: impl Fn(Joint) -> Option<Point3<f64>>,
    patient: &PatientViews,
    scene: &Scene,
) -> Features {
    body_features(good, |s, h| {
        chest_breadth(patient.subject_samples(scene), s, h)
    })
}

fn target_ratios(
    name: &str,
    opts: &LocalizeOptions,
    features: &Features,
) -> Result<ModelRatios, TargetRefusal> {
    // Paper mode keeps the paper's two ratios whatever the options hold.
    let linear = opts.linear.filter(|_| opts.mode == Mode::Default);
    let Some(m) = &linear else {
        let ratios = opts.ratios.for_target(name).unwrap_or(opts.ratios.t1);
        return Ok(ModelRatios {
            ratios,
            features: values(features),
            warnings: Vec::new(),
        });
    };
    let undefined = |why: String| TargetRefusal::ModelUndefined { why };
    let g = m
        .for_target(name)
        .ok_or_else(|| undefined(format!("no model for {name}")))?;
    let e = g.ratios(is_side_model(name), features).ok_or_else(|| {
        undefined(if is_side_model(name) {
            "its fraction along the shoulder→hip segment is not positive".to_owned()
        } else {
            "its ratios are not finite".to_owned()
        })
    })?;
    Ok(ModelRatios {
        ratios: e.ratios,
        features: values(features),
        warnings: e.warnings,
    })
}

/// Region of interest (default mode): in XY, the box around the reliable
/// keypoints and the targets they predict (from the triangulated, not yet
/// depth-corrected keypoints), grown by `roi_margin_m`; the margin covers
/// the normal-estimation radius, so every query and every neighbour of its
/// nearest point lies inside. In z, a band from `roi_below_m` under the
/// lowest reliable keypoint to `roi_above_m` over the highest: the joints
/// lie inside the torso and the scan targets on its upper surface, so the
/// stretcher and the floor beside the patient are left out.
fn region_of_interest(
    keypoints: &BTreeMap<&'static str, KeypointResult>,
    names: &[&str],
    opts: &LocalizeOptions,
    viewpoints: &[Point3<f64>],
    (patient, scene): (&PatientViews, &Scene),
) -> Option<RoiBox> {
    let good = |j: Joint| {
        keypoints
            .get(j.name())
            .filter(|k| k.ok)
            .and_then(|k| point(k.triangulated_in_base))
    };
    // Measured only for a model that reads them (what targets report is
    // measured in `finish`).
    let features = if opts.linear.is_some_and(|m| m.uses_features()) {
        features_of(good, patient, scene)
    } else {
        std::array::from_fn(|_| Err("not read by the ratios".to_owned()))
    };
    let joints: Vec<Point3<f64>> = Joint::ALL.iter().filter_map(|&j| good(j)).collect();
    if joints.is_empty() {
        return None;
    }
    let z_lo = joints.iter().map(|p| p.z).fold(f64::INFINITY, f64::min) - opts.surface.roi_below_m;
    let z_hi =
        joints.iter().map(|p| p.z).fold(f64::NEG_INFINITY, f64::max) + opts.surface.roi_above_m;
    let mut xy: Vec<[f64; 2]> = joints.iter().map(|p| [p.x, p.y]).collect();
    // The same anatomical direction the targets will use (hips are not
    // yet depth-corrected, so their consistency check waits for later).
    xy.extend(model_targets(names, good, &features, opts, viewpoints));
    let m = opts.surface.roi_margin_m;
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &xy {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    Some(RoiBox {
        min: [lo[0] - m, lo[1] - m, z_lo],
        max: [hi[0] + m, hi[1] + m, z_hi],
    })
}

/// Place every keypoint usable in one view only (or re-place one placed
/// so) from that view's depth (`method::single_view`): at the population's
/// depth under the skin, or, once the patient is segmented (`patient`),
/// at the mirror joint's measured one, the ray's hit checked to be on the
/// patient in its view. A keypoint the single-view gates refuse keeps its
/// problems, and says why.
fn place_single_views(
    keypoints: &mut BTreeMap<&'static str, KeypointResult>,
    scene: &Scene,
    base_from_depth: &[nalgebra::Matrix4<f64>],
    gates: &super::options::Gates,
    patient: Option<&PatientViews>,
) {
    use super::single_view::{depth_below, inside_edge, mirror, place, ray_hit};
    let mirrors = patient.is_some();
    for j in Joint::ALL {
        let Some(kp) = keypoints.get(j.name()) else {
            continue;
        };
        // First pass: the joints usable in one view; second: those placed.
        let view = match &kp.single_view {
            Some(sv) if mirrors => sv.view.clone(),
            None if !mirrors
                && !kp.ok
                && kp.triangulated_in_base.is_none()
                && kp.views_used.len() == 1 =>
            {
                kp.views_used[0].clone()
            }
            _ => continue,
        };
        let depth = if mirrors {
            depth_below(j, keypoints.get(mirror(j).name()), gates)
        } else {
            depth_below(j, None, gates)
        };
        let Some(kp) = keypoints.get_mut(j.name()) else {
            continue;
        };
        let Some(vi) = scene.views.iter().position(|v| v.name == view) else {
            continue;
        };
        let Some(&[x, y]) = kp.pixels.get(&view) else {
            continue;
        };
        let px = Point2::new(x, y);
        let placed = inside_edge(&scene.views[vi], &px, gates)
            .and_then(|()| {
                ray_hit(
                    &scene.views[vi],
                    &base_from_depth[vi],
                    &px,
                    gates.depth_range_m,
                    gates.single_view_max_depth_step_m,
                )
            })
            .and_then(|hit| match patient {
                Some(p) => ray_on_patient(p, scene, &view, &hit.hit).map(|()| hit),
                None => Ok(hit),
            })
            .and_then(|hit| place(kp, &view, &hit, depth, gates));
        match placed {
            Ok(()) => {
                if !mirrors {
                    kp.problems.retain(|p| !p.contains("triangulation needs 2"));
                    kp.problems.push(format!(
                        "usable in {view} only: placed from its depth alone (single view)"
                    ));
                }
            }
            Err(why) => {
                kp.ok = false;
                kp.triangulated_in_base = None;
                kp.single_view = None;
                kp.problems
                    .retain(|p| !p.contains("placed from its depth alone"));
                kp.problems.push(format!("single view: {why}"));
            }
        }
    }
}

/// A single-view ray must meet the patient in its own view: a detection
/// that one view alone vouches for is refused where it lands on the
/// stretcher or beyond, or where that view's segmentation cannot say.
fn ray_on_patient(
    patient: &PatientViews,
    scene: &Scene,
    view: &str,
    hit: &Point3<f64>,
) -> Result<(), String> {
    let e = patient.evidence(hit, scene);
    match e.iter().find(|e| e.view == view) {
        Some(e) if e.sees && e.on_patient => Ok(()),
        Some(e) => Err(format!(
            "the ray meets {view}'s depth off the patient ({:.0} mm above the support): the stretcher or beyond",
            e.height_above_support_m * 1e3
        )),
        None => Err(format!(
            "{view} has no segmentation of the patient here to check the ray's hit against"
        )),
    }
}

/// Depth-correct one keypoint; `joint`, its name, where the joint-depth
/// gates apply (a triangulated shoulder or hip).
fn update_keypoint(
    kp: &mut KeypointResult,
    joint: Option<&str>,
    surface: &Surface,
    opts: &LocalizeOptions,
) {
    let Some(p) = point(kp.triangulated_in_base) else {
        return;
    };
    let Some(hit) = surface.nearest_xy(&p) else {
        return;
    };
    kp.after_nn_in_base = Some([p.x, p.y, hit.z]);
    kp.nn_xy_distance_m = Some(hit.xy_distance_m);
    let dz = hit.z - p.z;
    kp.depth_correction_m = Some(dz);
    let g = &opts.gates;
    let mut problems = Vec::new();
    if hit.xy_distance_m > g.max_nn_xy_m {
        problems.push(format!(
            "nearest surface point is {:.0} mm away in XY (limit {:.0} mm): not on the observed surface",
            hit.xy_distance_m * 1e3,
            g.max_nn_xy_m * 1e3
        ));
    }
    if dz.abs() > g.max_depth_correction_m {
        problems.push(format!(
            "triangulated point lies {:.0} mm {} the surface (limit {:.0} mm): a faulty detection",
            dz.abs() * 1e3,
            if dz > 0.0 { "below" } else { "above" },
            g.max_depth_correction_m * 1e3
        ));
    } else {
        // The skin over a joint lies above it by an anatomical depth: the
        // surface there must be the body's around that joint.
        let deepest = match joint {
            Some(n) if n.ends_with("shoulder") => Some(("a shoulder", g.max_joint_depth_m[0])),
            Some(n) if n.ends_with("hip") => Some(("a hip", g.max_joint_depth_m[1])),
            _ => None,
        };
        if let Some((what, limit)) = deepest {
            if dz > limit {
                problems.push(format!(
                    "the surface lies {:.0} mm above the triangulated joint, deeper than {what} lies under the skin (at most {:.0} mm): the surface there is not the body around it",
                    dz * 1e3,
                    limit * 1e3
                ));
            } else if -dz > g.max_joint_height_m {
                problems.push(format!(
                    "the triangulated joint lies {:.0} mm above the surface (at most {:.0} mm): a joint lies inside the body, not over it",
                    -dz * 1e3,
                    g.max_joint_height_m * 1e3
                ));
            }
        }
    }
    if opts.mode == Mode::Default && !problems.is_empty() {
        kp.ok = false;
    }
    kp.problems.extend(problems);
}

/// The direction from the subject towards the cameras: anterior for a
/// supine subject seen from above (the cell's design), independent of how
/// the base frame is oriented.
pub(super) fn anterior(at: &Point3<f64>, viewpoints: &[Point3<f64>]) -> Option<Vector3<f64>> {
    if viewpoints.is_empty() {
        return None;
    }
    let mean = viewpoints
        .iter()
        .fold(Vector3::zeros(), |a, p| a + p.coords)
        / viewpoints.len() as f64;
    let d = mean - at.coords;
    let n = d.norm();
    (n > 1e-6).then(|| d / n)
}

impl TargetResult {
    /// A target not (yet) placed.
    fn unplaced(ratios: [f64; 2], inputs: [&'static str; 2]) -> Self {
        Self {
            name: String::new(),
            mode: Mode::Default,
            captured_at_s: None,
            usable: false,
            refusals: Vec::new(),
            ratios,
            inputs,
            position_before_nn: None,
            position_in_base: None,
            nn_point_in_base: None,
            normal_in_base: None,
            probe_pose: None,
            nn_xy_distance_m: None,
            pixels: BTreeMap::new(),
            seen_by: Vec::new(),
            on_patient: Vec::new(),
            intermediate: None,
            single_view_inputs: Vec::new(),
            warnings: Vec::new(),
        }
    }

    /// A target refused before it could be placed.
    fn refused(ratios: [f64; 2], inputs: [&'static str; 2], why: TargetRefusal) -> Self {
        Self {
            refusals: vec![why],
            ..Self::unplaced(ratios, inputs)
        }
    }

    /// Stamp it with where it came from and settle `usable`: the one place
    /// that decides it.
    fn sealed(mut self, name: &str, mode: Mode, captured_at_s: Option<f64>) -> Self {
        name.clone_into(&mut self.name);
        self.mode = mode;
        self.captured_at_s = captured_at_s;
        self.usable = self.refusals.is_empty()
            && self.position_in_base.is_some()
            && self.normal_in_base.is_some()
            && self.probe_pose.is_some();
        self
    }
}

fn compute_target(
    name: &str,
    prepared: &Prepared,
    scene: &Scene,
    features: &Features,
    opts: &LocalizeOptions,
) -> TargetResult {
    let keypoints = &prepared.keypoints;
    let viewpoints = &prepared.viewpoints;
    let paper = opts.mode == Mode::Paper;
    let (ja, jb) = target_inputs(name);
    let inputs = [ja.name(), jb.name()];
    let chosen = match target_ratios(name, opts, features) {
        Ok(m) => m,
        Err(why) => return TargetResult::refused([f64::NAN; 2], inputs, why),
    };
    let r = chosen.ratios;
    let ratios = [r.r1, r.r2];
    let mut warnings = chosen.warnings;
    // Inputs: depth-corrected keypoints that passed the gates.
    let mut pts = Vec::new();
    for j in [ja, jb] {
        let Some(k) = keypoints.get(j.name()) else {
            return TargetResult::refused(
                ratios,
                inputs,
                TargetRefusal::MissingKeypoint { joint: j.name() },
            );
        };
        match (k.ok, point(k.after_nn_in_base)) {
            (true, Some(p)) => pts.push(p),
            (_, p) => {
                let why = if k.problems.is_empty() {
                    "not triangulated".to_owned()
                } else {
                    k.problems.join("; ")
                };
                if paper {
                    if let Some(p) = p {
                        warnings.push(format!("input {} is unreliable: {why}", j.name()));
                        pts.push(p);
                        continue;
                    }
                }
                return TargetResult::refused(
                    ratios,
                    inputs,
                    TargetRefusal::UnusableKeypoint {
                        joint: j.name(),
                        why,
                    },
                );
            }
        }
    }
    if paper {
        for j in [ja, jb] {
            if let Some(k) = keypoints.get(j.name()) {
                if k.ok && !k.problems.is_empty() {
                    warnings.push(format!(
                        "input {} is doubtful: {}",
                        j.name(),
                        k.problems.join("; ")
                    ));
                }
            }
        }
    }
    // Inputs placed from one view's depth: said on the target.
    let mut single_view_inputs = Vec::new();
    for j in [ja, jb] {
        if let Some(sv) = keypoints.get(j.name()).and_then(|k| k.single_view.as_ref()) {
            let source = match sv.depth_source {
                super::single_view::DepthSource::Mirror { joint } => format!("{joint}'s, measured"),
                super::single_view::DepthSource::Assumed => "the population's median".to_owned(),
            };
            warnings.push(format!(
                "input {} is single-view: placed from {}'s depth alone, {:.0} mm under the skin ({source}), its ray {:.0}° from the vertical",
                j.name(),
                sv.view,
                sv.depth_below_surface_m * 1e3,
                sv.ray_from_vertical_deg
            ));
            single_view_inputs.push(j.name());
        }
    }
    let (p1, p2) = (pts[0], pts[1]);

    // Laterality: the labels these inputs carry must be the right way round.
    if let Some(why) = laterality_problem(name, &prepared.laterality) {
        if !paper {
            return TargetResult::refused(ratios, inputs, why);
        }
        warnings.push(why.to_string());
    }

    // Sign of t2 and the cranial direction used for the probe's roll.
    let (rule, cranial) = if paper {
        (SignRule::PaperBaseFrame, None)
    } else {
        match anatomical_rule(name, &p1, &p2, viewpoints) {
            Ok(v) => v,
            Err(why) => return TargetResult::refused(ratios, inputs, why),
        }
    };
    let model = if is_side_model(name) {
        side_target(&p1, &p2, r, rule)
    } else {
        front_target(&p1, &p2, r, rule)
    };
    let Some(m) = model else {
        return TargetResult::refused(
            ratios,
            inputs,
            TargetRefusal::DegenerateInputs {
                a: ja.name(),
                b: jb.name(),
            },
        );
    };
    let mut t = place_on_surface(&m, ratios, inputs, prepared, scene, opts, cranial, warnings);
    t.single_view_inputs = single_view_inputs;
    if let Some(im) = &mut t.intermediate {
        im.features = chosen.features;
    }
    t
}

/// What the laterality assessment says against target `name`'s inputs.
fn laterality_problem(name: &str, lat: &Laterality) -> Option<TargetRefusal> {
    let cues = lat.summary();
    match lat.shoulders {
        LabelVerdict::Consistent => {}
        LabelVerdict::Swapped => {
            return Some(TargetRefusal::InconsistentLaterality {
                what: format!(
                    "the shoulders' left/right labels appear swapped: every cue says so ({cues})"
                ),
                swapped: true,
            })
        }
        LabelVerdict::Conflicting => {
            return Some(TargetRefusal::InconsistentLaterality {
                what: format!("the cues disagree about the shoulders' left/right labels ({cues})"),
                swapped: false,
            })
        }
        LabelVerdict::Unverified => return Some(TargetRefusal::LateralityUnverified),
    }
    if !is_side_model(name) {
        return None;
    }
    let (hip, verdict, other) = if is_left(name) {
        ("left_hip", lat.left_hip, lat.right_hip)
    } else {
        ("right_hip", lat.right_hip, lat.left_hip)
    };
    match verdict {
        SideVerdict::OnItsSide => None,
        SideVerdict::OtherSide => Some(TargetRefusal::InconsistentLaterality {
            what: format!(
                "{hip} lies on the patient's other side{}",
                if other == SideVerdict::OtherSide {
                    ": the hips' left/right labels appear swapped"
                } else {
                    ""
                }
            ),
            swapped: other == SideVerdict::OtherSide,
        }),
        SideVerdict::Unknown => Some(TargetRefusal::InconsistentLaterality {
            what: format!("{hip} lies on the midline: its side cannot be told"),
            swapped: false,
        }),
    }
}

/// Default mode's t2 direction (caudal for T1/T2, medial for T4) and the
/// cranial direction, from the keypoints and the camera side only.
fn anatomical_rule(
    name: &str,
    p1: &Point3<f64>,
    p2: &Point3<f64>,
    viewpoints: &[Point3<f64>],
) -> Result<(SignRule, Option<Vector3<f64>>), TargetRefusal> {
    let mid = Point3::from((p1.coords + p2.coords) / 2.0);
    let a = anterior(&mid, viewpoints).ok_or(TargetRefusal::NoAnterior)?;
    if is_side_model(name) {
        // p1 shoulder → p2 hip is caudal; patient's left = anterior × caudal.
        let caudal = (p2 - p1).normalize();
        let left = a.cross(&caudal);
        let medial = if is_left(name) { -left } else { left };
        Ok((SignRule::Towards(medial), Some(-caudal)))
    } else {
        // Patient's left × anterior = caudal (right-handed LPS).
        let (r_sh, l_sh) = if is_left(name) { (p2, p1) } else { (p1, p2) };
        let caudal = (l_sh - r_sh).cross(&a);
        if caudal.norm() < 1e-9 {
            return Err(TargetRefusal::AmbiguousCaudal);
        }
        let caudal = caudal.normalize();
        // (Whether these labels are the right way round is the laterality
        // check's, before this.)
        Ok((SignRule::Towards(caudal), Some(-caudal)))
    }
}

fn place_on_surface(
    m: &ModelTrace,
    ratios: [f64; 2],
    inputs: [&'static str; 2],
    prepared: &Prepared,
    scene: &Scene,
    opts: &LocalizeOptions,
    cranial: Option<Vector3<f64>>,
    mut warnings: Vec<String>,
) -> TargetResult {
    let surface = &prepared.surface;
    let paper = opts.mode == Mode::Paper;
    let mut t = TargetResult::unplaced(ratios, inputs);
    t.position_before_nn = Some(arr(&m.target));
    t.intermediate = Some(Intermediate {
        f1: arr(&m.p1),
        f2: arr(&m.p2),
        f3: arr(&m.p3),
        t1: varr(&m.t1),
        t2: varr(&m.t2),
        features: [None; FEATURES],
    });
    let Some(hit) = surface.nearest_xy(&m.target) else {
        t.refusals.push(TargetRefusal::NoSurface);
        return t;
    };
    let pos = Point3::new(m.target.x, m.target.y, hit.z);
    t.position_in_base = Some(arr(&pos));
    if let Some(seen) = views_seeing(&pos, scene, &prepared.base_from_depth, SEEN_TOL_M) {
        if !paper {
            match seen.len() {
                0 => warnings
                    .push("no view's depth sees the surface here (it was interpolated)".into()),
                1 => warnings.push(format!(
                    "the surface here was seen by {} only: a single view's depth",
                    seen[0]
                )),
                _ => {}
            }
        }
        t.seen_by = seen;
    }
    t.nn_point_in_base = Some(arr(&hit.point));
    t.normal_in_base = Some(varr(&hit.query_normal));
    t.nn_xy_distance_m = Some(hit.xy_distance_m);
    let mut problems = Vec::new();
    if hit.xy_distance_m > opts.gates.max_nn_xy_m {
        problems.push(TargetRefusal::OutsideSurface {
            distance_m: hit.xy_distance_m,
            limit_m: opts.gates.max_nn_xy_m,
        });
    }
    let skin = m.p1.z.min(m.p2.z);
    if pos.z < skin - opts.gates.max_target_drop_m {
        problems.push(TargetRefusal::OffBody {
            drop_m: skin - pos.z,
            limit_m: opts.gates.max_target_drop_m,
            a: inputs[0],
            b: inputs[1],
        });
    }
    let mut visible = 0;
    for v in &scene.views {
        let Some(cam_from_base) = v.base_from_color.try_inverse() else {
            continue;
        };
        if let Some(px) = v
            .color_camera
            .project(&transform_point(&cam_from_base, &pos))
        {
            t.pixels.insert(v.name.clone(), [px.x, px.y]);
            if v.color_camera.contains(&Point2::new(px.x, px.y)) {
                visible += 1;
            } else {
                warnings.push(format!(
                    "projects outside the {} image at ({:.0}, {:.0})",
                    v.name, px.x, px.y
                ));
            }
        }
    }
    if visible == 0 {
        problems.push(TargetRefusal::NotVisible);
    }
    t.on_patient = prepared.patient.evidence(&pos, scene);
    problems.extend(
        prepared
            .patient
            .judge(&t.on_patient, opts.gates.min_silhouette_margin_m),
    );
    // Movable only where the patient was segmented in the views that
    // placed it: those whose depth sees the surface here, else those whose
    // image holds it. Unsegmented, nothing checked it is the patient.
    let placing: Vec<String> = if t.seen_by.is_empty() {
        t.pixels
            .iter()
            .filter(|(name, px)| {
                scene.views.iter().any(|v| {
                    &v.name == *name && v.color_camera.contains(&Point2::new(px[0], px[1]))
                })
            })
            .map(|(n, _)| n.clone())
            .collect()
    } else {
        t.seen_by.clone()
    };
    let unsegmented = prepared.patient.unsegmented(&placing);
    if !unsegmented.is_empty() {
        problems.push(TargetRefusal::PatientNotSegmented { views: unsegmented });
    }
    // Probe pose: tool Z = −normal.
    let tool_z = -hit.query_normal;
    let rot = if paper {
        let start = matrix_from_rotvec(&Vector3::from(opts.paper_start_rotvec));
        smallest_rotation(&start.column(2).into_owned(), &tool_z).map(|r| r.matrix() * start)
    } else {
        let hint = cranial.unwrap_or_else(Vector3::y);
        frame_from_z_and_x_hint(&tool_z, &hint)
            .or_else(|| frame_from_z_and_x_hint(&tool_z, &Vector3::x()))
    };
    let at = if paper { hit.point } else { pos };
    if let Some(rot) = rot {
        let rv = rotvec_from_matrix(&Matrix3::from(rot));
        t.probe_pose = Some([at.x, at.y, at.z, rv.x, rv.y, rv.z]);
    } else {
        problems.push(TargetRefusal::NoOrientation);
    }
    if paper {
        warnings.extend(problems.iter().map(ToString::to_string));
    } else {
        t.refusals = problems;
    }
    t.warnings = warnings;
    t
}
