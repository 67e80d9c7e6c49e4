//! The four torso keypoints: per-view gating and multi-view triangulation.

use std::collections::BTreeMap;

use nalgebra::{Matrix3x4, Point2, Point3};
use serde::Serialize;

use crate::geometry::triangulate::{reprojection_error, triangulate};
use crate::scene::{Keypoint2d, SceneView};

/// A torso keypoint used by the ratio models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Joint {
    LeftShoulder,
    RightShoulder,
    LeftHip,
    RightHip,
}

impl Joint {
    pub const ALL: [Self; 4] = [
        Self::LeftShoulder,
        Self::RightShoulder,
        Self::LeftHip,
        Self::RightHip,
    ];

    /// Index in the COCO-17 layout.
    #[must_use]
    pub fn coco_index(self) -> usize {
        match self {
            Self::LeftShoulder => 5,
            Self::RightShoulder => 6,
            Self::LeftHip => 11,
            Self::RightHip => 12,
        }
    }

    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::LeftShoulder => "left_shoulder",
            Self::RightShoulder => "right_shoulder",
            Self::LeftHip => "left_hip",
            Self::RightHip => "right_hip",
        }
    }
}

/// Everything known about one keypoint after triangulation and the
/// surface update.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointResult {
    pub name: &'static str,
    pub coco_index: usize,
    /// Reported pixel per view (x right, y down).
    pub pixels: BTreeMap<String, [f64; 2]>,
    pub confidence: BTreeMap<String, f64>,
    /// Views that passed the gates and were triangulated.
    pub views_used: Vec<String>,
    pub triangulated_in_base: Option<[f64; 3]>,
    pub reprojection_error_px: BTreeMap<String, f64>,
    /// After the planar nearest-neighbour depth update.
    pub after_nn_in_base: Option<[f64; 3]>,
    pub nn_xy_distance_m: Option<f64>,
    /// z of the surface minus z of the triangulated point.
    pub depth_correction_m: Option<f64>,
    /// Usable by the ratio models (default mode: passed every gate).
    pub ok: bool,
    /// Why it is not usable, or (paper mode) what would have refused it.
    pub problems: Vec<String>,
    /// Default mode: usable in one view only, and placed from that view's
    /// depth (`method::single_view`); `triangulated_in_base` is then that
    /// placement, not a triangulation.
    pub single_view: Option<super::single_view::SingleView>,
}

/// A view's keypoint ready for triangulation.
pub struct ViewObservation<'a> {
    pub view: &'a SceneView,
    pub projection: Matrix3x4<f64>,
}

/// Per-view check of one 2D keypoint; `Err` says why the view is not used.
pub fn check_view(kp: &Keypoint2d, view: &SceneView, min_confidence: f64) -> Result<(), String> {
    if kp.is_missing() {
        return Err(format!("not detected in {}", view.name));
    }
    if kp.confidence < min_confidence {
        return Err(format!(
            "confidence {:.2} in {} is below {:.2}",
            kp.confidence, view.name, min_confidence
        ));
    }
    if !view.color_camera.contains(&Point2::new(kp.x, kp.y)) {
        return Err(format!(
            "pixel ({:.0}, {:.0}) in {} is outside the {}x{} image",
            kp.x, kp.y, view.name, view.color_camera.width, view.color_camera.height
        ));
    }
    Ok(())
}

/// Gate, triangulate and measure one joint. `gate` is `Some(min_conf,
/// max_reproj_px)` in default mode, `None` in paper mode (every view with a
/// keypoint is used, confidence ignored, as the reference).
#[must_use]
pub fn triangulate_joint(
    joint: Joint,
    obs: &[ViewObservation<'_>],
    gate: Option<(f64, f64)>,
    undistort: bool,
) -> KeypointResult {
    let mut r = KeypointResult {
        name: joint.name(),
        coco_index: joint.coco_index(),
        pixels: BTreeMap::new(),
        confidence: BTreeMap::new(),
        views_used: Vec::new(),
        triangulated_in_base: None,
        reprojection_error_px: BTreeMap::new(),
        after_nn_in_base: None,
        nn_xy_distance_m: None,
        depth_correction_m: None,
        ok: false,
        problems: Vec::new(),
        single_view: None,
    };
    let mut ps = Vec::new();
    let mut pxs = Vec::new();
    let mut used = Vec::new();
    for o in obs {
        let Some(kps) = o.view.keypoints.as_ref() else {
            continue;
        };
        let Some(kp) = kps.get(joint.coco_index()) else {
            continue;
        };
        r.pixels.insert(o.view.name.clone(), [kp.x, kp.y]);
        r.confidence.insert(o.view.name.clone(), kp.confidence);
        let check = check_view(kp, o.view, gate.map_or(0.0, |g| g.0));
        if let Err(why) = check {
            r.problems.push(why);
            if gate.is_some() {
                continue;
            }
        }
        let px = Point2::new(kp.x, kp.y);
        let px = if undistort {
            o.view.color_camera.undistort_pixel(&px)
        } else {
            px
        };
        ps.push(o.projection);
        pxs.push(px);
        used.push(o);
    }
    if ps.len() < 2 {
        r.problems.push(format!(
            "usable in {} view(s), triangulation needs 2",
            ps.len()
        ));
        // The one view that passed (a single-view placement may use it).
        r.views_used = used.iter().map(|o| o.view.name.clone()).collect();
        return r;
    }
    let x = match triangulate(&ps, &pxs) {
        Ok(x) => x,
        Err(e) => {
            r.problems.push(format!("triangulation failed: {e}"));
            return r;
        }
    };
    r.triangulated_in_base = Some([x.x, x.y, x.z]);
    r.views_used = used.iter().map(|o| o.view.name.clone()).collect();
    let mut reproj_ok = true;
    for ((o, p), px) in used.iter().zip(&ps).zip(&pxs) {
        let e = reprojection_error(p, &x, px);
        r.reprojection_error_px.insert(o.view.name.clone(), e);
        if let Some((_, max)) = gate {
            if e > max {
                reproj_ok = false;
                r.problems.push(format!(
                    "reprojection error {e:.1} px in {} exceeds {max:.1} px: the views disagree",
                    o.view.name
                ));
            }
        }
    }
    // Views dropped by a gate are recorded in `problems` but do not refuse
    // the joint as long as two good views remain.
    r.ok = reproj_ok;
    r
}

/// The triangulated point of a result.
#[must_use]
pub fn point(a: Option<[f64; 3]>) -> Option<Point3<f64>> {
    a.map(|p| Point3::new(p[0], p[1], p[2]))
}
