//! The core's input: what the cameras saw at one instant, in the core's own
//! types (no file formats). Built from a replay capture by [`crate::ingest`]
//! or, later, from live frames.

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

use crate::geometry::camera::PinholeCamera;

/// Scan posture (METHOD.md "Cell").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Posture {
    Front,
    Side,
    Unknown,
}

/// One 2D keypoint as a pose model reported it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint2d {
    pub x: f64,
    pub y: f64,
    pub confidence: f64,
}

impl Keypoint2d {
    /// `[0, 0, 0]` is how pose models report "not found".
    #[must_use]
    pub fn is_missing(&self) -> bool {
        self.x == 0.0 && self.y == 0.0 && self.confidence == 0.0
    }
}

/// One camera's view.
#[derive(Debug, Clone)]
pub struct SceneView {
    pub name: String,
    pub color_camera: PinholeCamera,
    pub depth_camera: PinholeCamera,
    /// Colour sensor to base (eye-to-hand calibration).
    pub base_from_color: Matrix4<f64>,
    /// Depth sensor to colour sensor; `None` when not recorded.
    pub color_from_depth: Option<Matrix4<f64>>,
    /// Raw depth, row-major, depth-camera size; 0 = no data.
    pub depth_raw: Vec<u16>,
    pub depth_scale_m: f64,
    /// COCO-17 keypoints in this view's colour image, if a model ran.
    pub keypoints: Option<Vec<Keypoint2d>>,
}

/// All views at one instant.
#[derive(Debug, Clone)]
pub struct Scene {
    pub posture: Posture,
    pub views: Vec<SceneView>,
    /// Name of the pose model that produced the keypoints.
    pub keypoint_model: Option<String>,
    /// When the views were captured (s since the Unix epoch), injected by
    /// whoever captured them; `None` for a capture of unknown time (a
    /// replay folder), whose targets are then never moved on.
    pub captured_at_s: Option<f64>,
    /// Where the patient's head lies (base frame, feet → head), when the
    /// cell knows it (`[cell] head_direction_in_base`, or the capture's
    /// own record): the strongest laterality evidence.
    pub head_direction_in_base: Option<nalgebra::Vector3<f64>>,
}
