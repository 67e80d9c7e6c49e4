//! One estimate, from image to COCO keypoints, for any model family: the
//! crop, the model run(s), the decoding. The model itself is an [`Engine`]
//! (ONNX Runtime in production, a plain function in tests), so everything
//! here is pure and tested without a runtime.

use std::collections::BTreeMap;
use std::time::Instant;

use crate::crop::Crop;
use crate::heatmap::{Heatmaps, COCO_FLIP_PAIRS};
use crate::spec::{to_coco, Decoder, ModelSpec, Output};
use crate::{blazepose, simcc, yolo, PersonHint, PoseError, PoseResult, RgbImage};

/// Something that runs a model on one input tensor.
pub trait Engine {
    /// Run on `input` (the spec's input shape, batch 1).
    fn run(&mut self, input: Vec<f32>) -> Result<Vec<Output>, PoseError>;
    /// The execution provider that runs it.
    fn provider(&self) -> &str;
}

#[derive(Default)]
struct Clock {
    ms: BTreeMap<String, f64>,
}

impl Clock {
    fn add(&mut self, stage: &str, since: Instant) -> Instant {
        *self.ms.entry(stage.into()).or_default() += since.elapsed().as_secs_f64() * 1e3;
        Instant::now()
    }
}

fn crop_of(c: &Crop) -> [f64; 5] {
    [
        c.centre[0] - 0.5,
        c.centre[1] - 0.5,
        c.size[0],
        c.size[1],
        c.rotation,
    ]
}

/// Estimate the keypoints of the person in `image` with `engine`.
pub fn estimate(
    engine: &mut dyn Engine,
    spec: &ModelSpec,
    image: RgbImage<'_>,
    hint: &PersonHint,
) -> Result<PoseResult, PoseError> {
    image.validate()?;
    let start = Instant::now();
    let mut clock = Clock::default();
    let mut t = start;
    let norm = spec.normalisation();
    let name = spec.name.as_str();
    let whole = [0.0, 0.0, f64::from(image.width), f64::from(image.height)];
    let mut crops = Vec::new();
    let mut person_box = None;
    let model_points: Vec<[f64; 3]> = match spec.decoder {
        Decoder::Heatmap | Decoder::Simcc => {
            let crop = Crop::from_box(hint.bbox.unwrap_or(whole), spec.input, spec.padding);
            crops.push(crop_of(&crop));
            let tensor = crop.tensor(image, &norm, false);
            let flipped = spec.flip_test.then(|| crop.tensor(image, &norm, true));
            t = clock.add("preprocess", t);
            let outs = engine.run(tensor)?;
            let fouts = flipped.map(|f| engine.run(f)).transpose()?;
            t = clock.add("infer", t);
            for o in outs.iter().chain(fouts.iter().flatten()) {
                o.check_finite(name)?;
            }
            let points = if spec.decoder == Decoder::Heatmap {
                let first = outs.first().ok_or_else(|| PoseError::BadOutput {
                    model: name.into(),
                    name: String::new(),
                    got: vec![],
                    want: "a heatmap output".into(),
                })?;
                let mut hm = Heatmaps::from_output(name, first)?;
                if let Some(f) = &fouts {
                    let fh = Heatmaps::from_output(name, &f[0])?;
                    hm = hm.averaged_with_flipped(&fh, &COCO_FLIP_PAIRS);
                }
                hm.decode(&crop, spec.refine)
            } else {
                let [x, y] = outs.as_slice() else {
                    return Err(PoseError::BadOutput {
                        model: name.into(),
                        name: outs.first().map(|o| o.name.clone()).unwrap_or_default(),
                        got: outs.first().map(|o| o.shape.clone()).unwrap_or_default(),
                        want: "two outputs, simcc_x and simcc_y".into(),
                    });
                };
                let (mut x, mut y) = (x.clone(), y.clone());
                if let Some(f) = &fouts {
                    simcc::average_flipped(&mut x, &mut y, &f[0], &f[1], &COCO_FLIP_PAIRS);
                }
                simcc::decode(name, &x, &y, &crop, spec.simcc_split_ratio)?
            };
            t = clock.add("decode", t);
            points
        }
        Decoder::Yolo => {
            let crop = yolo::letterbox(image.width, image.height, spec.input[0]);
            crops.push(crop_of(&crop));
            let tensor = crop.tensor(image, &norm, false);
            t = clock.add("preprocess", t);
            let outs = engine.run(tensor)?;
            t = clock.add("infer", t);
            let out = outs.first().ok_or_else(|| PoseError::BadOutput {
                model: name.into(),
                name: String::new(),
                got: vec![],
                want: "one output".into(),
            })?;
            out.check_finite(name)?;
            let people = yolo::decode(name, out, &crop, 17, spec.score_threshold, spec.nms_iou)?;
            let person = yolo::choose(&people, hint.bbox).ok_or_else(|| {
                PoseError::NoPerson(format!(
                    "{name}: no person scored ≥ {} {}",
                    spec.score_threshold,
                    if hint.bbox.is_some() {
                        "over the person's box"
                    } else {
                        "in the image"
                    }
                ))
            })?;
            t = clock.add("decode", t);
            person_box = Some(person.bbox);
            person.keypoints.clone()
        }
        Decoder::Blazepose => {
            let mut crop = blazepose::seed_roi(spec, image.width, image.height, hint);
            let mut last = None;
            for _ in 0..=spec.roi_iterations {
                crops.push(crop_of(&crop));
                let tensor = crop.tensor(image, &norm, false);
                t = clock.add("preprocess", t);
                let outs = engine.run(tensor)?;
                t = clock.add("infer", t);
                let l = blazepose::decode(name, &outs, &crop)?;
                t = clock.add("decode", t);
                let next = blazepose::roi_from_landmarks(&l.points, spec.input);
                last = Some(l);
                match next {
                    Some(c) => crop = c,
                    None => break,
                }
            }
            let l = last.ok_or_else(|| PoseError::NoPerson(format!("{name}: no pass ran")))?;
            if l.presence < 0.05 {
                return Err(PoseError::NoPerson(format!(
                    "{name}: pose presence {:.2} in the body-aligned crop",
                    l.presence
                )));
            }
            l.points
        }
    };
    let _ = t;
    let keypoints = outside_unseen(to_coco(spec.keypoints, &model_points), &image);
    clock
        .ms
        .insert("total".into(), start.elapsed().as_secs_f64() * 1e3);
    Ok(PoseResult {
        model: spec.name.clone(),
        keypoints,
        timing_ms: clock.ms,
        provider: engine.provider().to_string(),
        crops,
        person_box,
    })
}

/// A keypoint the model places outside the image was not seen, whatever
/// confidence it gives it (BlazePose extrapolates off-image joints with
/// high visibility; on a blank image with a box it "found" shoulders above
/// the top edge at 0.7): its confidence becomes 0, its position is kept
/// for diagnostics.
fn outside_unseen(mut kp: Vec<[f64; 3]>, image: &RgbImage<'_>) -> Vec<[f64; 3]> {
    let (w, h) = (f64::from(image.width), f64::from(image.height));
    for p in &mut kp {
        if !(p[0] >= 0.0 && p[0] < w && p[1] >= 0.0 && p[1] < h) {
            p[2] = 0.0;
        }
    }
    kp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keypoints_outside_the_image_are_not_seen() {
        let rgb = vec![0u8; 4 * 3 * 3];
        let img = RgbImage {
            width: 4,
            height: 3,
            rgb: &rgb,
        };
        let kp = outside_unseen(
            vec![
                [1.0, 1.0, 0.9],
                [-0.5, 1.0, 0.9],
                [1.0, 3.0, 0.8],
                [f64::NAN, 1.0, 0.7],
                [3.9, 2.9, 0.6],
            ],
            &img,
        );
        let conf: Vec<f64> = kp.iter().map(|p| p[2]).collect();
        assert_eq!(conf, [0.9, 0.0, 0.0, 0.0, 0.6]);
        assert!((kp[1][0] + 0.5).abs() < 1e-12, "position kept");
    }

    /// An engine that answers with fixed outputs and counts its runs.
    struct Fixed(Vec<Output>, usize);
    impl Engine for Fixed {
        fn run(&mut self, _: Vec<f32>) -> Result<Vec<Output>, PoseError> {
            self.1 += 1;
            Ok(self.0.clone())
        }
        fn provider(&self) -> &'static str {
            "test"
        }
    }

    fn heatmap_spec() -> ModelSpec {
        ModelSpec {
            flip_test: true,
            ..ModelSpec::heatmap("hm", "x.onnx")
        }
    }

    #[test]
    fn nan_and_wrong_shapes_are_typed_errors() {
        let px = vec![0u8; 64 * 48 * 3];
        let img = RgbImage {
            width: 64,
            height: 48,
            rgb: &px,
        };
        let spec = heatmap_spec();
        let nan = Output {
            name: "heatmaps".into(),
            shape: vec![1, 17, 64, 48],
            data: vec![f32::NAN; 17 * 64 * 48],
        };
        let mut e = Fixed(vec![nan], 0);
        let r = estimate(&mut e, &spec, img, &PersonHint::default());
        assert!(matches!(r, Err(PoseError::NonFinite { .. })), "{r:?}");
        assert_eq!(e.1, 2, "flip test runs twice");
        let flat = Output {
            name: "heatmaps".into(),
            shape: vec![1, 17 * 64 * 48],
            data: vec![0.5; 17 * 64 * 48],
        };
        let r = estimate(
            &mut Fixed(vec![flat], 0),
            &spec,
            img,
            &PersonHint::default(),
        );
        assert!(matches!(r, Err(PoseError::BadOutput { .. })), "{r:?}");
        let short = RgbImage {
            width: 64,
            height: 48,
            rgb: &px[1..],
        };
        let r = estimate(&mut Fixed(vec![], 0), &spec, short, &PersonHint::default());
        assert!(matches!(r, Err(PoseError::BadImage { .. })), "{r:?}");
    }

    #[test]
    fn yolo_reports_the_person_box_and_no_person_is_an_error() {
        let mut spec = heatmap_spec();
        spec.decoder = Decoder::Yolo;
        spec.input = [64, 64];
        // One anchor: a person box centred in the 64 × 64 letterbox of a
        // 64 × 48 image (8 px bars above and below).
        let fields = 5 + 3 * 17;
        let mut data = vec![0f32; fields];
        data[..5].copy_from_slice(&[32.0, 32.0, 20.0, 30.0, 0.9]);
        for j in 0..17 {
            data[5 + 3 * j..8 + 3 * j].copy_from_slice(&[30.0, 20.0 + j as f32, 0.8]);
        }
        let out = Output {
            name: "output0".into(),
            shape: vec![1, fields, 1],
            data,
        };
        let px = vec![0u8; 64 * 48 * 3];
        let img = RgbImage {
            width: 64,
            height: 48,
            rgb: &px,
        };
        let r = estimate(
            &mut Fixed(vec![out.clone()], 0),
            &spec,
            img,
            &PersonHint::default(),
        )
        .expect("ok");
        let b = r.person_box.expect("box");
        assert!(
            (b[0] - 22.0).abs() < 0.51 && (b[1] - 9.0).abs() < 0.51 && (b[2] - 20.0).abs() < 1e-9,
            "{b:?}"
        );
        assert!(
            (r.keypoints[3][1] - 15.0).abs() < 0.51,
            "{:?}",
            r.keypoints[3]
        );
        let mut low = out;
        low.data[4] = 0.1;
        let r = estimate(&mut Fixed(vec![low], 0), &spec, img, &PersonHint::default());
        assert!(matches!(r, Err(PoseError::NoPerson(_))), "{r:?}");
    }

    #[test]
    fn blazepose_passes_follow_the_alignment_landmarks() {
        let mut spec = crate::blazepose::tests::spec();
        spec.roi_iterations = 2;
        // The model always puts the mid-hip at the crop centre and the
        // circle point 64 input px above it: the crop keeps its centre and
        // its side (2 · 1.25 · 64/256 · side) shrinks by 0.625 per pass.
        let mut data = vec![0f32; 195];
        data[33 * 5] = 128.0;
        data[33 * 5 + 1] = 128.0;
        data[34 * 5] = 128.0;
        data[34 * 5 + 1] = 64.0;
        // The left shoulder at the crop's centre (inside the image).
        data[11 * 5] = 128.0;
        data[11 * 5 + 1] = 128.0;
        data[11 * 5 + 3] = 10.0;
        let outs = vec![
            Output {
                name: "Identity".into(),
                shape: vec![1, 195],
                data,
            },
            Output {
                name: "Identity_1".into(),
                shape: vec![1, 1],
                data: vec![0.9],
            },
        ];
        let px = vec![0u8; 64 * 48 * 3];
        let img = RgbImage {
            width: 64,
            height: 48,
            rgb: &px,
        };
        let mut e = Fixed(outs, 0);
        let r = estimate(&mut e, &spec, img, &PersonHint::default()).expect("ok");
        assert_eq!(e.1, 3);
        assert_eq!(r.crops.len(), 3);
        assert!(
            (r.crops[1][2] / r.crops[0][2] - 0.625).abs() < 1e-9,
            "{:?}",
            r.crops
        );
        assert!(
            (r.keypoints[5][2] - 0.9 * crate::sigmoid(10.0)).abs() < 1e-6,
            "{:?}",
            r.keypoints[5]
        );
        // A model that sees nobody.
        let mut none = e.0.clone();
        none[1].data[0] = 0.01;
        let r = estimate(&mut Fixed(none, 0), &spec, img, &PersonHint::default());
        assert!(matches!(r, Err(PoseError::NoPerson(_))), "{r:?}");
    }
}
