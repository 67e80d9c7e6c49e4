//! The calibration folder (docs/calibration.md), parsed from the text its
//! files hold (the binary reads them):
//!
//! ```text
//! DIR/camera.json   {"serial": "...", "intrinsics": <as in pleura-capture/1>}
//! DIR/tag.json      {"family": "tag36h11" | "tagStandard41h12", "id": 0, "size_m": 0.072}
//! DIR/samples.json  {"samples": [{"image": "000.png", "base_from_gripper": [[4x4 row-major]], "tag_depth_m": 0.52}, ...]}
//! DIR/000.png ...   colour images (PNG or JPEG)
//! DIR/truth.json    optional: {"base_from_camera": [[4x4]], "gripper_from_tag": [[4x4]]}
//! ```

use std::path::Path;

use pleura_camera::format::{validate_intrinsics, validate_rigid};
use pleura_camera::IntrinsicsMeta;
use serde::{Deserialize, Serialize};

use super::tag::TagSpec;

/// `camera.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFile {
    #[serde(default)]
    pub serial: Option<String>,
    pub intrinsics: IntrinsicsMeta,
}

/// One entry of `samples.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleEntry {
    /// The image file, relative to the folder.
    pub image: String,
    pub base_from_gripper: [[f64; 4]; 4],
    /// The tag centre's distance along the camera's optical axis in the
    /// depth image (m): `calibrate run` measures it (the median of the
    /// depth registered to colour inside the tag's inner half), `calibrate
    /// synth` writes the truth's. Checks the tag's size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag_depth_m: Option<f64>,
}

/// `samples.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplesFile {
    pub samples: Vec<SampleEntry>,
}

/// `truth.json` (synthetic folders).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthFile {
    pub base_from_camera: [[f64; 4]; 4],
    pub gripper_from_tag: [[f64; 4]; 4],
}

fn json<T: for<'de> Deserialize<'de>>(text: &str, file: &str) -> Result<T, String> {
    serde_json::from_str(text).map_err(|e| format!("{file}: {e}"))
}

pub fn parse_camera(text: &str) -> Result<CameraFile, String> {
    let c: CameraFile = json(text, "camera.json")?;
    validate_intrinsics(&c.intrinsics, Path::new("camera.json"), "intrinsics")
        .map_err(|e| e.to_string())?;
    Ok(c)
}

pub fn parse_tag(text: &str) -> Result<TagSpec, String> {
    let t: TagSpec = json(text, "tag.json")?;
    t.validate().map_err(|e| format!("tag.json: {e}"))?;
    if super::tag::bitmap(t.family, t.id).is_none() {
        // Detection takes any id; only rendering needs the bitmap.
    }
    Ok(t)
}

pub fn parse_samples(text: &str) -> Result<SamplesFile, String> {
    let s: SamplesFile = json(text, "samples.json")?;
    for (i, e) in s.samples.iter().enumerate() {
        if e.image.is_empty()
            || e.image.contains('/')
            || e.image.contains('\\')
            || e.image.starts_with('.')
        {
            return Err(format!(
                "samples.json: samples[{i}].image {:?}: a plain file name in the folder",
                e.image
            ));
        }
        validate_rigid(
            &e.base_from_gripper,
            Path::new("samples.json"),
            &format!("samples[{i}].base_from_gripper"),
        )
        .map_err(|e| e.to_string())?;
        if let Some(z) = e.tag_depth_m {
            if !(0.05..=10.0).contains(&z) {
                return Err(format!(
                    "samples.json: samples[{i}].tag_depth_m = {z}: not a distance in [0.05, 10] m"
                ));
            }
        }
    }
    Ok(s)
}

pub fn parse_truth(text: &str) -> Result<TruthFile, String> {
    let t: TruthFile = json(text, "truth.json")?;
    validate_rigid(
        &t.base_from_camera,
        Path::new("truth.json"),
        "base_from_camera",
    )
    .map_err(|e| e.to_string())?;
    validate_rigid(
        &t.gripper_from_tag,
        Path::new("truth.json"),
        "gripper_from_tag",
    )
    .map_err(|e| e.to_string())?;
    Ok(t)
}
