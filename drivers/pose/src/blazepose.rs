//! `BlazePose` (MediaPipe Pose) landmark decoding and its region of interest.
//!
//! The landmark model was trained on square crops aligned with the body:
//! centred on the mid-hip, rotated so that the hip → "body-circle" point
//! points up, and `2 · 1.25 ·` the circle's radius across (the circle holds
//! the whole body). MediaPipe gets the first crop from a face-driven
//! detector; the bedside cameras frame the torso and cannot count on a
//! face, so pleura builds the first crop from depth instead
//! ([`seed_roi`]): the visible person's centre moved footward by a typical
//! hip offset, the body's radius in metres times the depth's pixels per
//! metre, rotated so the head points where the cell's geometry says. Then,
//! as MediaPipe tracks from frame to frame, each pass re-centres the crop on
//! the model's own alignment landmarks (33 = mid-hip, 34 = circle point).
//!
//! Output `1×195`: 39 landmarks × (x, y, z, visibility, presence) in input
//! pixels (continuous, 0 … 256) and logits; a `1×1` presence flag.

use crate::crop::Crop;
use crate::spec::{ModelSpec, Output};
use crate::{sigmoid, PersonHint, PoseError};

/// Landmarks per output row and fields per landmark.
pub const LANDMARKS: usize = 39;
const FIELDS: usize = 5;
/// The crop's margin around the body circle.
pub const ROI_SCALE: f64 = 1.25;

/// Decoded landmarks: model order, image pixels, confidence = visibility ×
/// pose presence; and the presence flag.
#[derive(Debug, Clone, PartialEq)]
pub struct Landmarks {
    pub points: Vec<[f64; 3]>,
    pub presence: f64,
}

/// Rotation of a crop whose up direction (`−v`) is the image vector `up`.
#[must_use]
pub fn rotation_for_up(up: [f64; 2]) -> f64 {
    up[0].atan2(-up[1])
}

/// The first crop, from what is known of the person.
#[must_use]
pub fn seed_roi(spec: &ModelSpec, width: u32, height: u32, hint: &PersonHint) -> Crop {
    let bbox = hint
        .bbox
        .unwrap_or([0.0, 0.0, f64::from(width), f64::from(height)]);
    let up = hint.head_direction.unwrap_or([0.0, -1.0]);
    let n = up[0].hypot(up[1]).max(1e-12);
    let up = [up[0] / n, up[1] / n];
    let centre = [bbox[0] + bbox[2] / 2.0 - 0.5, bbox[1] + bbox[3] / 2.0 - 0.5];
    let (centre, side) = match hint.pixels_per_metre {
        Some(ppm) if ppm > 0.0 && ppm.is_finite() => (
            [
                centre[0] - up[0] * spec.hip_offset_m * ppm,
                centre[1] - up[1] * spec.hip_offset_m * ppm,
            ],
            2.0 * ROI_SCALE * spec.body_radius_m * ppm,
        ),
        _ => (centre, spec.box_scale * bbox[2].max(bbox[3])),
    };
    Crop::rotated_square(centre, side, rotation_for_up(up), spec.input)
}

/// The next crop from landmarks 33 (mid-hip) and 34 (body-circle point),
/// in image pixels; `None` when they coincide.
#[must_use]
pub fn roi_from_landmarks(points: &[[f64; 3]], input: [usize; 2]) -> Option<Crop> {
    let (h, c) = (points.get(33)?, points.get(34)?);
    let (dx, dy) = (c[0] - h[0], c[1] - h[1]);
    let r = dx.hypot(dy);
    if r.is_nan() || r <= 1.0 {
        return None;
    }
    Some(Crop::rotated_square(
        [h[0], h[1]],
        2.0 * ROI_SCALE * r,
        rotation_for_up([dx / r, dy / r]),
        input,
    ))
}

/// Decode the landmark and presence outputs through `crop`.
pub fn decode(model: &str, outputs: &[Output], crop: &Crop) -> Result<Landmarks, PoseError> {
    let lm = outputs
        .iter()
        .find(|o| o.data.len() == LANDMARKS * FIELDS)
        .ok_or_else(|| PoseError::BadOutput {
            model: model.into(),
            name: outputs.first().map(|o| o.name.clone()).unwrap_or_default(),
            got: outputs.first().map(|o| o.shape.clone()).unwrap_or_default(),
            want: "an output of 1×195 landmarks".into(),
        })?;
    let flag = outputs
        .iter()
        .find(|o| o.data.len() == 1)
        .ok_or_else(|| lm.bad_shape(model, "a 1×1 presence flag beside the landmarks"))?;
    lm.check_finite(model)?;
    flag.check_finite(model)?;
    let presence = f64::from(flag.data[0]).clamp(0.0, 1.0);
    let points = lm
        .data
        .chunks_exact(FIELDS)
        .map(|l| {
            // Continuous input coordinates → pixel indices.
            let [x, y] = crop.image_from_input(f64::from(l[0]) - 0.5, f64::from(l[1]) - 0.5);
            [x, y, sigmoid(f64::from(l[3])) * presence]
        })
        .collect();
    Ok(Landmarks { points, presence })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn spec() -> ModelSpec {
        ModelSpec {
            roi_iterations: 1,
            ..ModelSpec::blazepose("bp", "x.onnx")
        }
    }

    #[test]
    fn roi_follows_the_alignment_landmarks() {
        let mut pts = vec![[0.0; 3]; 39];
        // Mid-hip at (300, 400), circle point 200 px towards +x: the body
        // lies along the image x axis with the head to the right.
        pts[33] = [300.0, 400.0, 1.0];
        pts[34] = [500.0, 400.0, 1.0];
        let c = roi_from_landmarks(&pts, [256, 256]).expect("roi");
        assert!((c.size[0] - 500.0).abs() < 1e-9);
        assert!((c.rotation - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // The crop's top-centre lies towards the head.
        let [x, y] = c.image_from_input(127.5, -0.5);
        assert!(
            (x - 550.0).abs() < 1e-6 && (y - 400.0).abs() < 1e-6,
            "{x} {y}"
        );
        pts[34] = pts[33];
        assert!(roi_from_landmarks(&pts, [256, 256]).is_none());
    }

    #[test]
    fn seed_uses_depth_scale_and_head_direction() {
        let s = spec();
        let hint = PersonHint {
            bbox: Some([100.0, 50.0, 400.0, 300.0]),
            pixels_per_metre: Some(1000.0),
            head_direction: Some([0.0, -2.0]),
        };
        let c = seed_roi(&s, 640, 480, &hint);
        // 2 · 1.25 · 0.85 m · 1000 px/m.
        assert!((c.size[0] - 2125.0).abs() < 1e-9);
        // Box centre (299.5, 199.5) moved 150 px footward (+y).
        assert!((c.centre[0] - 300.0).abs() < 1e-9 && (c.centre[1] - 350.0).abs() < 1e-9);
        assert!(c.rotation.abs() < 1e-12);
        let no_depth = seed_roi(&s, 640, 480, &PersonHint::default());
        assert!((no_depth.size[0] - 3.4 * 640.0).abs() < 1e-9);
    }

    #[test]
    fn landmarks_decode_through_the_crop_with_confidences() {
        let crop = Crop::rotated_square([320.0, 240.0], 512.0, 0.0, [256, 256]);
        let mut data = vec![0f32; 195];
        // Landmark 11 at the input centre (128, 128) with visibility logit 0.
        data[11 * 5] = 128.0;
        data[11 * 5 + 1] = 128.0;
        data[11 * 5 + 3] = 0.0;
        let outs = vec![
            Output {
                name: "Identity".into(),
                shape: vec![1, 195],
                data,
            },
            Output {
                name: "Identity_1".into(),
                shape: vec![1, 1],
                data: vec![0.8],
            },
        ];
        let l = decode("bp", &outs, &crop).expect("decoded");
        let p = l.points[11];
        assert!(
            (p[0] - 320.0).abs() < 1e-9 && (p[1] - 240.0).abs() < 1e-9,
            "{p:?}"
        );
        assert!((p[2] - 0.4).abs() < 1e-6);
        let mut nan = outs.clone();
        nan[0].data[3] = f32::NAN;
        assert!(matches!(
            decode("bp", &nan, &crop),
            Err(PoseError::NonFinite { .. })
        ));
        assert!(matches!(
            decode("bp", &outs[1..], &crop),
            Err(PoseError::BadOutput { .. })
        ));
    }
}
