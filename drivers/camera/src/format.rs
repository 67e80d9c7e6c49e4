//! The `pleura-capture/1` file format (see `docs/capture-format.md`): serde
//! types for `capture.json`, `keypoints.json` and `truth.json`, and the
//! validation of every field that can be checked without the images.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Problem};

/// The only format version this build reads and writes.
pub const FORMAT_V1: &str = "pleura-capture/1";

/// Tolerance on ‖`RᵀR` − I‖∞ and |det R − 1| for a matrix to count as rigid.
/// Hand-eye results printed to 8 decimals are orthonormal to ~1e-8; a real
/// error (a scaled or sheared matrix) is orders of magnitude larger.
pub const RIGID_TOLERANCE: f64 = 1e-5;

/// Which scan posture a capture shows (METHOD.md, "Cell").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Posture {
    /// Arms along the torso: targets T1, T2 (and mirrors).
    Front,
    /// Hands behind the head: target T4 (and mirror).
    Side,
    /// Not recorded.
    Unknown,
}

/// Lens distortion models as librealsense names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistortionModel {
    None,
    BrownConrady,
    InverseBrownConrady,
}

/// Pinhole intrinsics of one stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsMeta {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub model: DistortionModel,
    /// k1, k2, p1, p2, k3 in librealsense order.
    pub coeffs: [f64; 5],
}

/// One camera of a capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraMeta {
    pub name: String,
    pub serial: Option<String>,
    /// Colour image file name, relative to the capture folder.
    pub color: String,
    /// Depth image file name, relative to the capture folder.
    pub depth: String,
    pub depth_scale_m: f64,
    /// True when the depth image is already aligned to the colour image.
    pub depth_registered_to_color: bool,
    pub color_intrinsics: IntrinsicsMeta,
    pub depth_intrinsics: IntrinsicsMeta,
    /// Depth-sensor frame to colour-sensor frame; `None` when unknown.
    pub color_from_depth: Option<[[f64; 4]; 4]>,
    /// Colour-sensor frame to robot base frame (eye-to-hand calibration).
    pub base_from_color: [[f64; 4]; 4],
    /// What the device reported for the frames (captures from a camera or a
    /// librealsense recording; absent in synthetic and older captures).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<DeviceRecord>,
}

/// One frame's stamps as librealsense gave them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameStamp {
    /// The device's frame counter.
    pub number: u64,
    /// The frame's timestamp (ms) in `domain`'s clock.
    pub timestamp_ms: f64,
    /// librealsense's timestamp domain: `hardware_clock`, `system_time`,
    /// `global_time`.
    pub domain: String,
    /// When the host received the frame (s since the Unix epoch).
    pub host_s: f64,
}

/// The device side of one camera's view in a capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceRecord {
    /// Product name (e.g. `Intel RealSense D415`).
    pub product: String,
    pub firmware: String,
    /// USB type descriptor (`3.2`, `2.1`; empty when not reported).
    pub usb: String,
    /// The recording played in place of the device, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub playback: Option<String>,
    /// The visual preset in force (`recorded` for a recording).
    pub preset: String,
    pub color: FrameStamp,
    /// The newest depth frame that went into the view.
    pub depth: FrameStamp,
    /// How many depth frames the temporal median combined (1 = none).
    pub depth_frames: u32,
}

/// `capture.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureMeta {
    pub format: String,
    pub posture: Posture,
    #[serde(default)]
    pub source: String,
    pub cameras: Vec<CameraMeta>,
    /// Where the patient's head lies, base frame (feet → head), when the
    /// cell that recorded the capture knew it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_direction_in_base: Option<[f64; 3]>,
}

/// `keypoints.json`: 2D keypoints per camera, `[x, y, confidence]` rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeypointsFile {
    pub model: String,
    pub layout: String,
    pub views: BTreeMap<String, Vec<[f64; 3]>>,
}

/// One ground-truth target of `truth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthTarget {
    pub position_in_base: [f64; 3],
    pub normal_in_base: [f64; 3],
    #[serde(default)]
    pub pixels: BTreeMap<String, [f64; 2]>,
}

/// `truth.json` (synthetic or annotated captures).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthFile {
    pub targets: BTreeMap<String, TruthTarget>,
    #[serde(default)]
    pub keypoints_in_base: BTreeMap<String, [f64; 3]>,
    #[serde(default)]
    pub subject: serde_json::Value,
}

/// Number of COCO-17 keypoints.
pub const COCO17: usize = 17;

/// Parse and validate `capture.json` text. `file` is only used in errors.
pub fn parse_capture_meta(text: &str, file: &Path) -> Result<CaptureMeta, CaptureError> {
    // Read the version first so that a future format gets the right error
    // rather than a confusing field error.
    let raw: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| CaptureError::new(file, "", Problem::Json(e.to_string())))?;
    match raw.get("format").and_then(serde_json::Value::as_str) {
        Some(FORMAT_V1) => {}
        Some(other) => {
            return Err(CaptureError::new(
                file,
                "format",
                Problem::UnknownFormat {
                    found: other.to_owned(),
                    expected: FORMAT_V1.to_owned(),
                },
            ))
        }
        None => {
            return Err(CaptureError::new(
                file,
                "format",
                Problem::Invalid("missing or not a string".into()),
            ))
        }
    }
    let meta: CaptureMeta = serde_json::from_value(raw)
        .map_err(|e| CaptureError::new(file, "", Problem::Json(e.to_string())))?;
    validate_capture_meta(&meta, file)?;
    Ok(meta)
}

fn validate_capture_meta(meta: &CaptureMeta, file: &Path) -> Result<(), CaptureError> {
    if let Some(h) = meta.head_direction_in_base {
        for (i, v) in h.iter().enumerate() {
            check_finite(*v, file, &format!("head_direction_in_base[{i}]"))?;
        }
        if h.iter().all(|v| *v == 0.0) {
            return Err(CaptureError::new(
                file,
                "head_direction_in_base",
                Problem::Invalid("a direction cannot be zero".into()),
            ));
        }
    }
    if meta.cameras.is_empty() {
        return Err(CaptureError::new(
            file,
            "cameras",
            Problem::Invalid("no cameras".into()),
        ));
    }
    for (i, cam) in meta.cameras.iter().enumerate() {
        let at = |f: &str| format!("cameras[{i}].{f}");
        if cam.name.is_empty()
            || !cam
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(CaptureError::new(
                file,
                at("name"),
                Problem::Invalid(format!(
                    "camera name {:?} must be non-empty [A-Za-z0-9_-]",
                    cam.name
                )),
            ));
        }
        if meta.cameras[..i].iter().any(|c| c.name == cam.name) {
            return Err(CaptureError::new(
                file,
                at("name"),
                Problem::Invalid(format!("duplicate camera name {:?}", cam.name)),
            ));
        }
        for (name, f) in [("color", &cam.color), ("depth", &cam.depth)] {
            if f.is_empty() || f.contains('/') || f.contains('\\') || f.starts_with('.') {
                return Err(CaptureError::new(
                    file,
                    at(name),
                    Problem::Invalid(format!(
                        "{f:?} must be a plain file name inside the capture folder"
                    )),
                ));
            }
        }
        check_positive(cam.depth_scale_m, file, &at("depth_scale_m"))?;
        validate_intrinsics(&cam.color_intrinsics, file, &at("color_intrinsics"))?;
        validate_intrinsics(&cam.depth_intrinsics, file, &at("depth_intrinsics"))?;
        if cam.depth_registered_to_color && cam.depth_intrinsics != cam.color_intrinsics {
            return Err(CaptureError::new(
                file,
                at("depth_intrinsics"),
                Problem::Invalid(
                    "depth_registered_to_color is true, so depth_intrinsics must equal color_intrinsics".into(),
                ),
            ));
        }
        validate_rigid(&cam.base_from_color, file, &at("base_from_color"))?;
        if let Some(m) = &cam.color_from_depth {
            validate_rigid(m, file, &at("color_from_depth"))?;
        }
    }
    Ok(())
}

fn check_finite(v: f64, file: &Path, field: &str) -> Result<(), CaptureError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(CaptureError::new(file, field, Problem::NotFinite))
    }
}

fn check_positive(v: f64, file: &Path, field: &str) -> Result<(), CaptureError> {
    check_finite(v, file, field)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(CaptureError::new(
            file,
            field,
            Problem::OutOfRange {
                value: v,
                why: "must be > 0".into(),
            },
        ))
    }
}

/// Check intrinsics are plausible: a size within [`crate::read::MAX_IMAGE_SIDE`]
/// (8192 px), positive focal lengths under 100 × the image size, a
/// principal point on the image, finite coefficients (zero for `none`).
pub fn validate_intrinsics(
    k: &IntrinsicsMeta,
    file: &Path,
    field: &str,
) -> Result<(), CaptureError> {
    if k.width == 0 || k.height == 0 || k.width > 8192 || k.height > 8192 {
        return Err(CaptureError::new(
            file,
            format!("{field}.width"),
            Problem::Invalid(format!(
                "image size {}x{} is not plausible",
                k.width, k.height
            )),
        ));
    }
    check_positive(k.fx, file, &format!("{field}.fx"))?;
    check_positive(k.fy, file, &format!("{field}.fy"))?;
    check_finite(k.cx, file, &format!("{field}.cx"))?;
    check_finite(k.cy, file, &format!("{field}.cy"))?;
    // Plausible optics: the principal point lies on the image and the
    // field of view is not a pinhole's pinhole (a D415 has fx ≈ 0.95·width).
    let side = f64::from(k.width.max(k.height));
    for (name, f) in [("fx", k.fx), ("fy", k.fy)] {
        if f > 100.0 * side {
            return Err(CaptureError::new(
                file,
                format!("{field}.{name}"),
                Problem::Invalid(format!(
                    "focal length {f} px is more than 100 × the image size"
                )),
            ));
        }
    }
    for (name, c, extent) in [("cx", k.cx, k.width), ("cy", k.cy, k.height)] {
        if !(0.0..=f64::from(extent)).contains(&c) {
            return Err(CaptureError::new(
                file,
                format!("{field}.{name}"),
                Problem::Invalid(format!(
                    "principal point {c} px is outside the image (0 to {extent})"
                )),
            ));
        }
    }
    for (j, c) in k.coeffs.iter().enumerate() {
        check_finite(*c, file, &format!("{field}.coeffs[{j}]"))?;
    }
    if k.model == DistortionModel::None && k.coeffs.iter().any(|c| *c != 0.0) {
        return Err(CaptureError::new(
            file,
            format!("{field}.coeffs"),
            Problem::Invalid("model is \"none\" but coefficients are non-zero".into()),
        ));
    }
    Ok(())
}

/// Check a row-major 4×4 matrix is finite, has the last row (0,0,0,1) and an
/// orthonormal, right-handed rotation block.
pub fn validate_rigid(m: &[[f64; 4]; 4], file: &Path, field: &str) -> Result<(), CaptureError> {
    for (r, row) in m.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            check_finite(*v, file, &format!("{field}[{r}][{c}]"))?;
        }
    }
    // Exact comparison on purpose: a homogeneous row is written, not computed.
    #[allow(clippy::float_cmp)]
    let bad_last_row = m[3] != [0.0, 0.0, 0.0, 1.0];
    if bad_last_row {
        return Err(CaptureError::new(
            file,
            field,
            Problem::NotRigid {
                why: format!("last row is {:?}, not [0, 0, 0, 1]", m[3]),
            },
        ));
    }
    let mat = matrix4(m);
    let rot = mat.fixed_view::<3, 3>(0, 0).into_owned();
    let dev = (rot.transpose() * rot - nalgebra::Matrix3::identity()).amax();
    let det = rot.determinant();
    if dev > RIGID_TOLERANCE || (det - 1.0).abs() > RIGID_TOLERANCE {
        return Err(CaptureError::new(
            file,
            field,
            Problem::NotRigid {
                why: format!(
                    "rotation block deviates from orthonormal by {dev:.3e}, determinant {det:.6}"
                ),
            },
        ));
    }
    Ok(())
}

/// Row-major array to nalgebra matrix.
#[must_use]
pub fn matrix4(m: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| m[r][c])
}

/// nalgebra matrix to row-major array.
#[must_use]
pub fn rows4(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// Parse and validate `keypoints.json` against the capture's camera names.
pub fn parse_keypoints(
    text: &str,
    file: &Path,
    cameras: &[String],
) -> Result<KeypointsFile, CaptureError> {
    let kp: KeypointsFile = serde_json::from_str(text)
        .map_err(|e| CaptureError::new(file, "", Problem::Json(e.to_string())))?;
    if kp.layout != "coco17" {
        return Err(CaptureError::new(
            file,
            "layout",
            Problem::Invalid(format!(
                "layout {:?} is not supported (only \"coco17\")",
                kp.layout
            )),
        ));
    }
    for (view, rows) in &kp.views {
        if !cameras.iter().any(|c| c == view) {
            return Err(CaptureError::new(
                file,
                format!("views.{view}"),
                Problem::Invalid(format!("no camera named {view:?} in capture.json")),
            ));
        }
        if rows.len() != COCO17 {
            return Err(CaptureError::new(
                file,
                format!("views.{view}"),
                Problem::Invalid(format!("{} rows, coco17 needs {COCO17}", rows.len())),
            ));
        }
        for (i, row) in rows.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                check_finite(*v, file, &format!("views.{view}[{i}][{j}]"))?;
            }
            if !(0.0..=1.0).contains(&row[2]) {
                return Err(CaptureError::new(
                    file,
                    format!("views.{view}[{i}][2]"),
                    Problem::OutOfRange {
                        value: row[2],
                        why: "confidence must be in [0, 1]".into(),
                    },
                ));
            }
        }
    }
    Ok(kp)
}

/// Parse and validate `truth.json`.
pub fn parse_truth(text: &str, file: &Path) -> Result<TruthFile, CaptureError> {
    let t: TruthFile = serde_json::from_str(text)
        .map_err(|e| CaptureError::new(file, "", Problem::Json(e.to_string())))?;
    for (name, target) in &t.targets {
        for (j, v) in target
            .position_in_base
            .iter()
            .chain(&target.normal_in_base)
            .enumerate()
        {
            check_finite(*v, file, &format!("targets.{name}[{j}]"))?;
        }
        let n = target.normal_in_base;
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(CaptureError::new(
                file,
                format!("targets.{name}.normal_in_base"),
                Problem::Invalid(format!("normal has length {norm:.4}, expected 1")),
            ));
        }
    }
    Ok(t)
}
