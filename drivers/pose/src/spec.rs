//! A model's description, from configuration: which decoder, the input
//! tensor (size, normalisation, channel order, layout), the keypoint order
//! and the decoder's settings. Nothing about a model is hard-coded.

use serde::{Deserialize, Serialize};

use crate::crop::{ChannelOrder, Layout, Normalisation};
use crate::heatmap::Refine;
use crate::PoseError;

/// The model family, which fixes how outputs are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decoder {
    /// Top-down heatmaps `N×K×h×w` (`ViTPose`, `HRNet`, `SimpleBaseline`).
    Heatmap,
    /// Top-down `SimCC` vectors `N×K×(W·r)` and `N×K×(H·r)` (`RTMPose`).
    Simcc,
    /// Single-stage YOLO-pose `1×(5+3K)×A` on a letterboxed image.
    Yolo,
    /// `BlazePose` landmarks `1×195` + presence flag on a body-aligned crop.
    Blazepose,
}

/// The order of the model's keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KeypointOrder {
    /// COCO-17 as is.
    Coco17,
    /// `BlazePose`'s 33 landmarks (+ 6 auxiliary), mapped to COCO-17.
    Blazepose33,
}

/// `BlazePose` landmark index of each COCO-17 joint.
pub const BLAZEPOSE_TO_COCO: [usize; 17] = [
    0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28,
];

fn padding() -> f64 {
    1.25
}
fn split_ratio() -> f64 {
    2.0
}
fn score_threshold() -> f64 {
    0.25
}
fn nms_iou() -> f64 {
    0.65
}
fn body_radius_m() -> f64 {
    0.85
}
fn hip_offset_m() -> f64 {
    0.15
}
fn roi_iterations() -> usize {
    0
}
fn box_scale() -> f64 {
    3.4
}
fn refine() -> Refine {
    Refine::Dark
}

/// Which execution provider to ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    #[default]
    Cpu,
    Cuda,
}

/// One configured pose model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Name used by `--model` and `pose.model`.
    pub name: String,
    /// ONNX file: absolute, or relative to the model directory.
    pub path: String,
    pub decoder: Decoder,
    /// Input width and height (pixels).
    pub input: [usize; 2],
    /// Per-channel mean and std (RGB, on values scaled to [0, 1]).
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub channel_order: ChannelOrder,
    pub layout: Layout,
    pub keypoints: KeypointOrder,
    /// Person-box padding of top-down crops.
    #[serde(default = "padding")]
    pub padding: f64,
    /// Average with the mirrored input (heatmap and `SimCC` decoders).
    #[serde(default)]
    pub flip_test: bool,
    /// Heatmap sub-pixel refinement.
    #[serde(default = "refine")]
    pub refine: Refine,
    /// `SimCC` bins per input pixel.
    #[serde(default = "split_ratio")]
    pub simcc_split_ratio: f64,
    /// YOLO: minimum person score, and the IoU above which NMS suppresses.
    #[serde(default = "score_threshold")]
    pub score_threshold: f64,
    #[serde(default = "nms_iou")]
    pub nms_iou: f64,
    /// `BlazePose`: radius of the circle about the mid-hip that holds the
    /// whole body (m), used with the depth's pixels-per-metre to size the
    /// first crop.
    #[serde(default = "body_radius_m")]
    pub body_radius_m: f64,
    /// `BlazePose`: how far the mid-hip lies footward of the visible
    /// person's centre (m) in the first crop.
    #[serde(default = "hip_offset_m")]
    pub hip_offset_m: f64,
    /// `BlazePose`: passes that re-centre the crop on the model's own
    /// alignment landmarks, after the first.
    #[serde(default = "roi_iterations")]
    pub roi_iterations: usize,
    /// `BlazePose` without depth: crop side per long side of the box.
    #[serde(default = "box_scale")]
    pub box_scale: f64,
}

impl ModelSpec {
    /// A `BlazePose` landmark model (`scripts/build_models.py` output):
    /// 256 × 256 NHWC RGB in [0, 1].
    #[must_use]
    pub fn blazepose(name: &str, path: &str) -> Self {
        Self {
            decoder: Decoder::Blazepose,
            input: [256, 256],
            mean: [0.0; 3],
            std: [1.0; 3],
            layout: Layout::Nhwc,
            keypoints: KeypointOrder::Blazepose33,
            ..Self::heatmap(name, path)
        }
    }

    /// A top-down heatmap model as `ViTPose`/`HRNet` exports come:
    /// 192 × 256 NCHW RGB, `ImageNet` mean/std, COCO-17, DARK, no flip test.
    #[must_use]
    pub fn heatmap(name: &str, path: &str) -> Self {
        Self {
            name: name.into(),
            path: path.into(),
            decoder: Decoder::Heatmap,
            input: [192, 256],
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            channel_order: ChannelOrder::Rgb,
            layout: Layout::Nchw,
            keypoints: KeypointOrder::Coco17,
            padding: padding(),
            flip_test: false,
            refine: refine(),
            simcc_split_ratio: split_ratio(),
            score_threshold: score_threshold(),
            nms_iou: nms_iou(),
            body_radius_m: body_radius_m(),
            hip_offset_m: hip_offset_m(),
            roi_iterations: roi_iterations(),
            box_scale: box_scale(),
        }
    }

    /// The input tensor's normalisation.
    #[must_use]
    pub fn normalisation(&self) -> Normalisation {
        Normalisation {
            mean: self.mean,
            std: self.std,
            order: self.channel_order,
            layout: self.layout,
        }
    }

    /// The input tensor's shape (batch 1).
    #[must_use]
    pub fn input_shape(&self) -> Vec<i64> {
        let [w, h] = self.input;
        match self.layout {
            Layout::Nchw => vec![1, 3, h as i64, w as i64],
            Layout::Nhwc => vec![1, h as i64, w as i64, 3],
        }
    }

    /// Reject settings no model can have.
    pub fn validate(&self) -> Result<(), PoseError> {
        let bad = |m: String| Err(PoseError::Config(format!("model {:?}: {m}", self.name)));
        if self.name.is_empty() {
            return bad("empty name".into());
        }
        if !self.input.iter().all(|s| (1..=4096).contains(s)) {
            return bad(format!(
                "input size {:?} must be 1 to 4096 px a side",
                self.input
            ));
        }
        // On values scaled to [0, 1]: a mean outside [-1, 2] or a std
        // outside [0.001, 10] is a typo, and NaN poisons every output.
        if !self.mean.iter().all(|m| (-1.0..=2.0).contains(m)) {
            return bad(format!("mean {:?} must be 3 numbers in [-1, 2]", self.mean));
        }
        if !self.std.iter().all(|s| (0.001..=10.0).contains(s)) {
            return bad(format!(
                "std {:?} must be 3 numbers in [0.001, 10]",
                self.std
            ));
        }
        let ranges = [
            ("padding", self.padding, 1.0, 10.0),
            ("simcc_split_ratio", self.simcc_split_ratio, 0.1, 16.0),
            ("score_threshold", self.score_threshold, 0.0, 1.0),
            ("nms_iou", self.nms_iou, 0.0, 1.0),
            ("body_radius_m", self.body_radius_m, 0.05, 3.0),
            ("hip_offset_m", self.hip_offset_m, -1.0, 1.0),
            ("box_scale", self.box_scale, 0.1, 10.0),
        ];
        for (key, v, lo, hi) in ranges {
            if !(lo..=hi).contains(&v) {
                return bad(format!("{key} = {v} must be in [{lo}, {hi}]"));
            }
        }
        if self.roi_iterations > 10 {
            return bad(format!(
                "roi_iterations = {} must be at most 10",
                self.roi_iterations
            ));
        }
        if self.decoder == Decoder::Blazepose && self.keypoints != KeypointOrder::Blazepose33 {
            return bad("the blazepose decoder reads keypoints = \"blazepose33\"".into());
        }
        Ok(())
    }
}

/// One output tensor of a model run.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Output {
    /// Fail on NaN or infinity.
    pub fn check_finite(&self, model: &str) -> Result<(), PoseError> {
        if self.data.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(PoseError::NonFinite {
                model: model.into(),
                name: self.name.clone(),
            })
        }
    }

    pub(crate) fn bad_shape(&self, model: &str, want: &str) -> PoseError {
        PoseError::BadOutput {
            model: model.into(),
            name: self.name.clone(),
            got: self.shape.clone(),
            want: want.into(),
        }
    }
}

/// Model keypoints (in model order) → COCO-17.
#[must_use]
pub fn to_coco(order: KeypointOrder, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    match order {
        KeypointOrder::Coco17 => (0..17)
            .map(|j| points.get(j).copied().unwrap_or([0.0; 3]))
            .collect(),
        KeypointOrder::Blazepose33 => BLAZEPOSE_TO_COCO
            .iter()
            .map(|&i| points.get(i).copied().unwrap_or([0.0; 3]))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blazepose_landmarks_map_to_coco_by_name() {
        // BlazePose 11/12 are the left/right shoulders, 23/24 the hips.
        let pts: Vec<[f64; 3]> = (0..39).map(|i| [f64::from(i), 0.0, 1.0]).collect();
        let c = to_coco(KeypointOrder::Blazepose33, &pts);
        let idx: Vec<i64> = c.iter().map(|p| p[0] as i64).collect();
        assert_eq!(
            idx,
            [0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]
        );
        let short = to_coco(KeypointOrder::Coco17, &pts[..3]);
        assert!(short[5].iter().all(|v| *v == 0.0) && (short[2][0] - 2.0).abs() < 1e-12);
    }
}
