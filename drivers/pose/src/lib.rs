//! Human-pose estimation for pleura: an RGB image in, the 17 COCO keypoints
//! with confidences out.
//!
//! The pre- and post-processing are pure functions, tested on exact inputs:
//! the person crop and its inverse ([`crop`]), and the decoders of the model
//! families pleura runs — heatmaps (`ViTPose`, `HRNet`, [`heatmap`]), `SimCC`
//! (`RTMPose`, [`simcc`]), single-stage YOLO-pose ([`yolo`]) and `BlazePose`
//! ([`blazepose`]). What a model needs (input size, normalisation, channel
//! order, layout, keypoint order) comes from its [`spec::ModelSpec`], never
//! from code. The ONNX Runtime estimator ([`onnx`]) and the worker thread
//! that owns it ([`worker`]) sit behind the default `onnx` feature.

#![allow(clippy::doc_markdown)] // model names (BlazePose, ViTPose, …) are prose here

pub mod blazepose;
pub mod crop;
pub mod heatmap;
#[cfg(feature = "onnx")]
pub mod onnx;
pub mod pipeline;
pub mod simcc;
pub mod spec;
#[cfg(feature = "onnx")]
pub mod worker;
pub mod yolo;

use std::collections::BTreeMap;

/// COCO-17 keypoint names, in order.
pub const COCO_NAMES: [&str; 17] = [
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
];

/// An RGB image borrowed from a frame (row-major, 3 bytes per pixel).
#[derive(Debug, Clone, Copy)]
pub struct RgbImage<'a> {
    pub width: u32,
    pub height: u32,
    pub rgb: &'a [u8],
}

impl RgbImage<'_> {
    /// Check the buffer size.
    pub fn validate(&self) -> Result<(), PoseError> {
        let want = self.width as usize * self.height as usize * 3;
        if self.rgb.len() == want && want > 0 {
            Ok(())
        } else {
            Err(PoseError::BadImage {
                width: self.width,
                height: self.height,
                got: self.rgb.len(),
                want,
            })
        }
    }
}

/// An image the pose service owns (sent to its thread).
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedImage {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl OwnedImage {
    #[must_use]
    pub fn view(&self) -> RgbImage<'_> {
        RgbImage {
            width: self.width,
            height: self.height,
            rgb: &self.rgb,
        }
    }
}

/// Pose estimation as a service shared between threads (the worker, or a
/// stand-in in tests): one estimate per call, answered within `timeout` or
/// [`PoseError::Timeout`]. `model` `None` is the service's default.
pub trait PoseService: Send + Sync {
    fn estimate(
        &self,
        model: Option<&str>,
        image: OwnedImage,
        hint: PersonHint,
        timeout: std::time::Duration,
    ) -> Result<PoseResult, PoseError>;
}

/// What is known of the person before the model runs (all optional).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PersonHint {
    /// The person's box `[x, y, w, h]` in image pixels (from depth or a
    /// detector).
    pub bbox: Option<[f64; 4]>,
    /// Image pixels per metre at the person's distance (focal length over
    /// depth): lets a full-body model size its crop from body dimensions.
    pub pixels_per_metre: Option<f64>,
    /// Unit vector in the image pointing from the feet to the head.
    pub head_direction: Option<[f64; 2]>,
}

/// What an estimator returns for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseResult {
    /// The model's name as configured.
    pub model: String,
    /// 17 COCO keypoints `[x, y, confidence]` in image pixels; `[0, 0, 0]`
    /// when not found.
    pub keypoints: Vec<[f64; 3]>,
    /// Stage times (ms): `preprocess`, `infer`, `decode`, `total`.
    pub timing_ms: BTreeMap<String, f64>,
    /// The execution provider that really ran the model.
    pub provider: String,
    /// The crop(s) the model saw, for the overlay: `[cx, cy, w, h, rotation]`.
    pub crops: Vec<[f64; 5]>,
    /// The person's box `[x, y, w, h]` when the model detects one
    /// (single-stage models), for use as a detector.
    pub person_box: Option<[f64; 4]>,
}

/// Why an estimate failed (each names its cause).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("image is {got} bytes, expected {want} for {width}×{height} RGB")]
    BadImage {
        width: u32,
        height: u32,
        got: usize,
        want: usize,
    },
    #[error("model {model}: file {path} cannot be used: {reason}")]
    ModelFile {
        model: String,
        path: String,
        reason: String,
    },
    #[error("ONNX Runtime cannot be loaded from {path}: {reason}")]
    Runtime { path: String, reason: String },
    #[error("model {model}: input {name} has shape {got:?}, the configuration says {want:?}")]
    InputShape {
        model: String,
        name: String,
        got: Vec<i64>,
        want: Vec<i64>,
    },
    #[error("model {model}: output {name} has shape {got:?}, expected {want}")]
    BadOutput {
        model: String,
        name: String,
        got: Vec<usize>,
        want: String,
    },
    #[error("model {model}: output {name} contains non-finite values (NaN or infinity)")]
    NonFinite { model: String, name: String },
    #[error("no person found: {0}")]
    NoPerson(String),
    #[error("{joint} seen with confidence {confidence:.2}, below the {threshold:.2} required")]
    LowConfidence {
        joint: &'static str,
        confidence: f64,
        threshold: f64,
    },
    #[error("model {model}: inference failed: {reason}")]
    Inference { model: String, reason: String },
    #[error("bad pose-model configuration: {0}")]
    Config(String),
    #[error("no model named {0:?} is configured")]
    UnknownModel(String),
    #[error("the pose worker has stopped: {0}")]
    WorkerGone(String),
    #[error("the pose worker did not answer within {after_s} s")]
    Timeout { after_s: f64 },
}

impl PoseError {
    /// Whether the next frame may succeed where this one failed (the
    /// person moved, the view was poor); `false` for set-up faults that
    /// need an operator.
    #[must_use]
    pub fn is_retryable(&self) -> bool {
        match self {
            Self::BadImage { .. }
            | Self::NoPerson(_)
            | Self::LowConfidence { .. }
            | Self::Inference { .. }
            | Self::Timeout { .. } => true,
            Self::ModelFile { .. }
            | Self::Runtime { .. }
            | Self::InputShape { .. }
            | Self::BadOutput { .. }
            | Self::NonFinite { .. }
            | Self::Config(_)
            | Self::UnknownModel(_)
            | Self::WorkerGone(_) => false,
        }
    }
}

/// A pose model: one image (and what is known of the person) in, COCO-17
/// keypoints out.
pub trait PoseEstimator {
    /// Configured name.
    fn name(&self) -> &str;
    /// Estimate the keypoints of the person.
    fn estimate(&mut self, image: RgbImage<'_>, hint: &PersonHint)
        -> Result<PoseResult, PoseError>;
}

/// Refuse a result whose shoulders (COCO 5, 6) are below `threshold`: the
/// localizer cannot place a target without both.
pub fn require_shoulders(result: &PoseResult, threshold: f64) -> Result<(), PoseError> {
    for j in [5usize, 6] {
        let c = result.keypoints.get(j).map_or(0.0, |k| k[2]);
        if c.is_nan() || c < threshold {
            return Err(PoseError::LowConfidence {
                joint: COCO_NAMES[j],
                confidence: c,
                threshold,
            });
        }
    }
    Ok(())
}

/// Logistic function (model logits → probabilities).
#[must_use]
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn low_confidence_shoulders_are_refused_by_name() {
        let mut r = PoseResult {
            model: "m".into(),
            keypoints: vec![[1.0, 1.0, 0.9]; 17],
            timing_ms: BTreeMap::new(),
            provider: "cpu".into(),
            crops: vec![],
            person_box: None,
        };
        assert!(require_shoulders(&r, 0.3).is_ok());
        r.keypoints[6][2] = 0.1;
        let e = require_shoulders(&r, 0.3).expect_err("refused");
        assert!(
            matches!(
                e,
                PoseError::LowConfidence {
                    joint: "right_shoulder",
                    ..
                }
            ),
            "{e}"
        );
        r.keypoints[6][2] = f64::NAN;
        assert!(require_shoulders(&r, 0.3).is_err());
    }

    #[test]
    fn image_size_is_checked() {
        let px = [0u8; 11];
        let img = RgbImage {
            width: 2,
            height: 2,
            rgb: &px,
        };
        assert!(matches!(
            img.validate(),
            Err(PoseError::BadImage { want: 12, .. })
        ));
    }
}
