//! Human-pose estimation in the core's terms: an RGB image in, COCO-17
//! keypoints with confidences out. This module holds the pure parts —
//! the estimator trait, the person crop and its inverse, and the heatmap
//! decoder — that an ONNX Runtime worker (issue 4) wraps; they are tested
//! here on exact synthetic inputs.

pub mod crop;
pub mod heatmap;
pub mod person;

use std::collections::BTreeMap;

use crate::scene::Keypoint2d;

/// An RGB image borrowed from a frame (row-major, 3 bytes per pixel).
#[derive(Debug, Clone, Copy)]
pub struct RgbImage<'a> {
    pub width: u32,
    pub height: u32,
    pub rgb: &'a [u8],
}

/// What an estimator returns for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseResult {
    /// The model's name as configured.
    pub model: String,
    /// 17 COCO keypoints in image pixels; `[0, 0, 0]` when not found.
    pub keypoints: Vec<Keypoint2d>,
    /// Stage times (ms): preprocess, infer, decode, ….
    pub timing_ms: BTreeMap<String, f64>,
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
    #[error("no person found: {0}")]
    NoPerson(String),
    #[error("model output {name} has shape {got:?}, expected {want}")]
    BadOutput {
        name: String,
        got: Vec<usize>,
        want: String,
    },
    #[error("model output contains non-finite values")]
    NonFinite,
    #[error("model failed: {0}")]
    Model(String),
}

/// A pose model: one image (and optionally the person's box) in, COCO-17
/// keypoints out.
pub trait PoseEstimator {
    /// Configured name.
    fn name(&self) -> &str;
    /// Estimate the keypoints of the person in `person` (image pixels,
    /// `[x, y, w, h]`), or of the most prominent person when `None`.
    fn estimate(
        &mut self,
        image: RgbImage<'_>,
        person: Option<[f64; 4]>,
    ) -> Result<PoseResult, PoseError>;
}

impl RgbImage<'_> {
    /// Check the buffer size.
    pub fn validate(&self) -> Result<(), PoseError> {
        let want = self.width as usize * self.height as usize * 3;
        if self.rgb.len() == want {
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
