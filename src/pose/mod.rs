//! Human-pose estimation in the core's terms. The estimator trait, crops
//! and decoders live in the `pleura-pose` crate (pure; its ONNX Runtime
//! worker is behind the `onnx` feature); this module adds what needs the
//! core's geometry: the person's region from depth ([`person`]) and the
//! conversion of model keypoints into the localizer's.

pub mod hint;
pub mod person;

pub use pleura_pose::{PersonHint, PoseError, PoseEstimator, PoseResult, RgbImage};

use crate::scene::Keypoint2d;

/// Model keypoints `[x, y, confidence]` → the localizer's.
#[must_use]
pub fn to_keypoints(points: &[[f64; 3]]) -> Vec<Keypoint2d> {
    points
        .iter()
        .map(|p| Keypoint2d {
            x: p[0],
            y: p[1],
            confidence: p[2],
        })
        .collect()
}
