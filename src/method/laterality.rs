//! Laterality you can trust: every labelled side is checked against
//! evidence that does not depend on the labels. The shoulders' labels fix
//! the caudal direction (patient's left × anterior); each cue votes on
//! whether that direction is right:
//!
//! - the cell's head direction (configured, or recorded with the capture);
//! - the hips' midpoint (triangulated), which lies caudal of the shoulders
//!   whichever hip is which;
//! - per view, the nose in the image (cranial of the shoulder line), the
//!   hips' midpoint (caudal) and, in a known posture, the elbows (caudal
//!   with the arms along the torso, cranial with the hands behind the
//!   head).
//!
//! Unanimous agreement: the labels are consistent; unanimous disagreement:
//! the shoulders' labels are swapped (said so in the refusal); a split, or
//! no cue at all: nothing is placed on them. With the direction settled,
//! each hip must lie on its labelled side of the midline.

use nalgebra::{Point2, Point3};
use serde::Serialize;

use super::keypoints::{point, Joint, KeypointResult};
use crate::geometry::transform::transform_point;
use crate::scene::{Posture, Scene};

/// One cue's vote on the shoulders' labels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Vote {
    pub cue: String,
    /// The labels' caudal direction agrees with the cue.
    pub agrees: bool,
}

/// What the votes say about the shoulders' left/right labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelVerdict {
    Consistent,
    /// Every cue says the labels are the wrong way round.
    Swapped,
    /// The cues disagree.
    Conflicting,
    /// No cue could vote (or the shoulders are missing).
    Unverified,
}

/// Whether a hip lies on its labelled side of the midline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SideVerdict {
    OnItsSide,
    OtherSide,
    Unknown,
}

/// The laterality of one scene.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Laterality {
    pub votes: Vec<Vote>,
    pub shoulders: LabelVerdict,
    pub left_hip: SideVerdict,
    pub right_hip: SideVerdict,
}

impl Laterality {
    /// The cues, for a message.
    #[must_use]
    pub fn summary(&self) -> String {
        self.votes
            .iter()
            .map(|v| {
                format!(
                    "{} {}",
                    v.cue,
                    if v.agrees { "agrees" } else { "disagrees" }
                )
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// A cue must clear these to vote: the head direction within 60° of the
/// caudal axis (cos), a 3D offset of 5 cm, an image offset of 10 px.
const HEAD_COS: f64 = 0.5;
const OFFSET_M: f64 = 0.05;
const OFFSET_PX: f64 = 10.0;
/// A hip this far (m) from the midline is on a side.
const SIDE_M: f64 = 0.03;

fn ok3(
    keypoints: &std::collections::BTreeMap<&'static str, KeypointResult>,
    j: Joint,
) -> Option<Point3<f64>> {
    keypoints
        .get(j.name())
        .filter(|k| k.ok)
        .and_then(|k| point(k.after_nn_in_base))
}

/// Assess the labels. `anterior` is the unit direction towards the cameras
/// at the shoulders; `min_conf` the keypoint confidence a 2D cue needs.
#[must_use]
pub fn assess(
    keypoints: &std::collections::BTreeMap<&'static str, KeypointResult>,
    scene: &Scene,
    viewpoints: &[Point3<f64>],
    min_conf: f64,
) -> Laterality {
    let unverified = Laterality {
        votes: Vec::new(),
        shoulders: LabelVerdict::Unverified,
        left_hip: SideVerdict::Unknown,
        right_hip: SideVerdict::Unknown,
    };
    let (Some(l), Some(r)) = (
        ok3(keypoints, Joint::LeftShoulder),
        ok3(keypoints, Joint::RightShoulder),
    ) else {
        return unverified;
    };
    let mid = Point3::from((l.coords + r.coords) / 2.0);
    let Some(a) = super::localize::anterior(&mid, viewpoints) else {
        return unverified;
    };
    let Some(caudal) = (l - r).cross(&a).try_normalize(1e-9) else {
        return unverified;
    };
    let mut votes = Vec::new();
    let mut vote = |cue: String, s: f64, margin: f64| {
        if s.abs() > margin {
            votes.push(Vote {
                cue,
                agrees: s > 0.0,
            });
        }
    };
    // The cell's head direction.
    if let Some(h) = scene.head_direction_in_base {
        let along = h - a * a.dot(&h);
        if let (Some(u), true) = (
            along.try_normalize(1e-9),
            along.norm() > HEAD_COS * h.norm(),
        ) {
            vote(
                "the cell's head direction".into(),
                -u.dot(&caudal),
                HEAD_COS,
            );
        }
    }
    // The hips' midpoint, in 3D.
    if let (Some(lh), Some(rh)) = (
        ok3(keypoints, Joint::LeftHip),
        ok3(keypoints, Joint::RightHip),
    ) {
        let hm = Point3::from((lh.coords + rh.coords) / 2.0);
        vote("the hips (3D)".into(), (hm - mid).dot(&caudal), OFFSET_M);
    }
    // Each view's image.
    for v in &scene.views {
        let Some(kp) = &v.keypoints else { continue };
        let Some(cam_from_base) = v.base_from_color.try_inverse() else {
            continue;
        };
        let px = |p: &Point3<f64>| v.color_camera.project(&transform_point(&cam_from_base, p));
        let (Some(m0), Some(m1)) = (px(&mid), px(&(mid + caudal * 0.05))) else {
            continue;
        };
        let Some(dir) = (m1 - m0).try_normalize(3.0) else {
            continue;
        };
        let seen = |i: usize| {
            kp.get(i).filter(|k| {
                k.confidence >= min_conf && v.color_camera.contains(&Point2::new(k.x, k.y))
            })
        };
        let along = |p: Point2<f64>| (p - m0).dot(&dir);
        if let Some(n) = seen(0) {
            vote(
                format!("{}'s nose", v.name),
                -along(Point2::new(n.x, n.y)),
                OFFSET_PX,
            );
        }
        let pair = |i: usize, j: usize| {
            seen(i)
                .zip(seen(j))
                .map(|(p, q)| Point2::new(f64::midpoint(p.x, q.x), f64::midpoint(p.y, q.y)))
        };
        if let Some(h) = pair(11, 12) {
            vote(format!("{}'s hips", v.name), along(h), OFFSET_PX);
        }
        let elbows = match scene.posture {
            Posture::Front => Some(1.0),
            Posture::Side => Some(-1.0),
            Posture::Unknown => None,
        };
        if let (Some(sign), Some(e)) = (elbows, pair(7, 8)) {
            vote(format!("{}'s elbows", v.name), sign * along(e), OFFSET_PX);
        }
    }
    let shoulders = match (
        votes.iter().any(|v| v.agrees),
        votes.iter().any(|v| !v.agrees),
    ) {
        (false, false) => LabelVerdict::Unverified,
        (true, false) => LabelVerdict::Consistent,
        (false, true) => LabelVerdict::Swapped,
        (true, true) => LabelVerdict::Conflicting,
    };
    // The patient's left, once the direction is settled: along the
    // shoulder line (in the body's coronal plane; the direction towards
    // the cameras may be tilted well out of it).
    let line = (l - r).normalize();
    let left = match shoulders {
        LabelVerdict::Consistent => Some(line),
        LabelVerdict::Swapped => Some(-line),
        LabelVerdict::Conflicting | LabelVerdict::Unverified => None,
    };
    let side = |j: Joint, sign: f64| match (left, ok3(keypoints, j)) {
        (Some(left), Some(p)) => {
            let s = sign * (p - mid).dot(&left);
            if s > SIDE_M {
                SideVerdict::OnItsSide
            } else if s < -SIDE_M {
                SideVerdict::OtherSide
            } else {
                SideVerdict::Unknown
            }
        }
        _ => SideVerdict::Unknown,
    };
    Laterality {
        votes,
        shoulders,
        left_hip: side(Joint::LeftHip, 1.0),
        right_hip: side(Joint::RightHip, -1.0),
    }
}
