//! Conversion from the replay capture format (`pleura-camera`) to the core's
//! [`Scene`]. The only place where the core meets the driver's types.

use pleura_camera::format::matrix4;
use pleura_camera::{Capture, DistortionModel, IntrinsicsMeta};

use crate::geometry::camera::{Distortion, PinholeCamera};
use crate::scene::{Keypoint2d, Posture, Scene, SceneView};

#[must_use]
pub fn camera_from_meta(k: &IntrinsicsMeta) -> PinholeCamera {
    PinholeCamera {
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        distortion: match k.model {
            DistortionModel::None => Distortion::None,
            DistortionModel::BrownConrady => Distortion::BrownConrady(k.coeffs),
            DistortionModel::InverseBrownConrady => Distortion::InverseBrownConrady(k.coeffs),
        },
    }
}

/// Build a scene from a capture; keypoints come from its `keypoints.json`.
/// A capture folder carries no capture time: the scene's `captured_at_s`
/// is `None` unless the caller, who knows when it captured, sets it.
#[must_use]
pub fn scene_from_capture(capture: &Capture) -> Scene {
    let views = capture
        .views
        .iter()
        .map(|v| {
            let keypoints = capture
                .keypoints
                .as_ref()
                .and_then(|k| k.views.get(&v.meta.name))
                .map(|rows| {
                    rows.iter()
                        .map(|r| Keypoint2d {
                            x: r[0],
                            y: r[1],
                            confidence: r[2],
                        })
                        .collect()
                });
            SceneView {
                name: v.meta.name.clone(),
                color_camera: camera_from_meta(&v.meta.color_intrinsics),
                depth_camera: camera_from_meta(&v.meta.depth_intrinsics),
                base_from_color: matrix4(&v.meta.base_from_color),
                color_from_depth: if v.meta.depth_registered_to_color {
                    Some(nalgebra::Matrix4::identity())
                } else {
                    v.meta.color_from_depth.as_ref().map(matrix4)
                },
                depth_raw: v.depth.raw.clone(),
                depth_scale_m: v.depth.scale_m,
                keypoints,
            }
        })
        .collect();
    Scene {
        posture: match capture.meta.posture {
            pleura_camera::Posture::Front => Posture::Front,
            pleura_camera::Posture::Side => Posture::Side,
            pleura_camera::Posture::Unknown => Posture::Unknown,
        },
        views,
        keypoint_model: capture.keypoints.as_ref().map(|k| k.model.clone()),
        captured_at_s: None,
        head_direction_in_base: capture
            .meta
            .head_direction_in_base
            .map(nalgebra::Vector3::from),
    }
}
