//! Single-stage YOLO-pose decoding (`YOLOv8`/`YOLO11`-pose exports): the
//! image is letterboxed into a square input; the output holds, per anchor,
//! the box (centre x, centre y, width, height in input pixels), the person
//! score and `K × (x, y, visibility)`, as `1×(5+3K)×A` or `1×A×(5+3K)`.
//! Candidates above the score threshold go through non-maximum suppression;
//! the person returned is the best-scoring one, or — given a person box —
//! the one that overlaps it most.

use crate::crop::Crop;
use crate::spec::Output;
use crate::PoseError;

/// One detected person, in image pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Person {
    /// `[x, y, w, h]`.
    pub bbox: [f64; 4],
    pub score: f64,
    pub keypoints: Vec<[f64; 3]>,
}

/// The letterbox crop of a `width × height` image into a square `side`
/// input: scaled to fit, centred, padding around.
#[must_use]
pub fn letterbox(width: u32, height: u32, side: usize) -> Crop {
    let long = f64::from(width.max(height));
    Crop {
        centre: [f64::from(width) / 2.0, f64::from(height) / 2.0],
        size: [long, long],
        rotation: 0.0,
        input: [side, side],
    }
}

/// Intersection over union of two `[x, y, w, h]` boxes.
#[must_use]
pub fn iou(a: [f64; 4], b: [f64; 4]) -> f64 {
    let ix = (a[0] + a[2]).min(b[0] + b[2]) - a[0].max(b[0]);
    let iy = (a[1] + a[3]).min(b[1] + b[3]) - a[1].max(b[1]);
    if ix <= 0.0 || iy <= 0.0 {
        return 0.0;
    }
    let inter = ix * iy;
    inter / (a[2] * a[3] + b[2] * b[3] - inter)
}

/// Greedy non-maximum suppression: indices of the kept candidates, best first.
#[must_use]
pub fn nms(boxes: &[[f64; 4]], scores: &[f64], iou_threshold: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut kept: Vec<usize> = Vec::new();
    for i in order {
        if kept
            .iter()
            .all(|&k| iou(boxes[k], boxes[i]) <= iou_threshold)
        {
            kept.push(i);
        }
    }
    kept
}

/// Decode all persons (after NMS), best first.
pub fn decode(
    model: &str,
    out: &Output,
    crop: &Crop,
    joints: usize,
    score_threshold: f64,
    iou_threshold: f64,
) -> Result<Vec<Person>, PoseError> {
    let fields = 5 + 3 * joints;
    let want = format!("1×{fields}×A or 1×A×{fields}");
    let (anchors, channels_first) = match out.shape.as_slice() {
        [1, f, a] if *f == fields => (*a, true),
        [1, a, f] if *f == fields => (*a, false),
        _ => return Err(out.bad_shape(model, &want)),
    };
    let at = |a: usize, f: usize| -> f64 {
        f64::from(if channels_first {
            out.data[f * anchors + a]
        } else {
            out.data[a * fields + f]
        })
    };
    let mut boxes = Vec::new();
    let mut scores = Vec::new();
    let mut ids = Vec::new();
    for a in 0..anchors {
        let s = at(a, 4);
        if s >= score_threshold {
            let (cx, cy, w, h) = (at(a, 0), at(a, 1), at(a, 2), at(a, 3));
            let p0 = crop.image_from_input(cx - w / 2.0, cy - h / 2.0);
            let p1 = crop.image_from_input(cx + w / 2.0, cy + h / 2.0);
            boxes.push([p0[0], p0[1], p1[0] - p0[0], p1[1] - p0[1]]);
            scores.push(s);
            ids.push(a);
        }
    }
    Ok(nms(&boxes, &scores, iou_threshold)
        .into_iter()
        .map(|i| {
            let a = ids[i];
            let keypoints = (0..joints)
                .map(|j| {
                    let [x, y] = crop.image_from_input(at(a, 5 + 3 * j), at(a, 6 + 3 * j));
                    [x, y, at(a, 7 + 3 * j)]
                })
                .collect();
            Person {
                bbox: boxes[i],
                score: scores[i],
                keypoints,
            }
        })
        .collect())
}

/// The person to report: the one overlapping `hint` most, else the best.
#[must_use]
pub fn choose(persons: &[Person], hint: Option<[f64; 4]>) -> Option<&Person> {
    match hint {
        Some(h) => persons
            .iter()
            .filter(|p| iou(p.bbox, h) > 0.0)
            .max_by(|a, b| iou(a.bbox, h).total_cmp(&iou(b.bbox, h))),
        None => persons.first(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Anchor = ([f32; 4], f32, Vec<[f32; 3]>);

    /// A `1×(5+3K)×A` output with the given anchors (box, score, keypoints).
    fn output(anchors: &[Anchor], joints: usize, channels_first: bool) -> Output {
        let fields = 5 + 3 * joints;
        let n = anchors.len();
        let mut data = vec![0f32; fields * n];
        for (a, (b, s, k)) in anchors.iter().enumerate() {
            let mut row = b.to_vec();
            row.push(*s);
            for p in k {
                row.extend_from_slice(p);
            }
            for (f, v) in row.into_iter().enumerate() {
                if channels_first {
                    data[f * n + a] = v;
                } else {
                    data[a * fields + f] = v;
                }
            }
        }
        Output {
            name: "output0".into(),
            shape: if channels_first {
                vec![1, fields, n]
            } else {
                vec![1, n, fields]
            },
            data,
        }
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes() {
        let boxes = [
            [0.0, 0.0, 10.0, 10.0],
            [1.0, 1.0, 10.0, 10.0],
            [50.0, 50.0, 5.0, 5.0],
        ];
        assert_eq!(nms(&boxes, &[0.5, 0.9, 0.7], 0.5), vec![1, 2]);
        assert!((iou(boxes[0], boxes[0]) - 1.0).abs() < 1e-12);
        assert!((iou(boxes[0], [5.0, 0.0, 10.0, 10.0]) - 50.0 / 150.0).abs() < 1e-12);
    }

    #[test]
    fn decodes_people_through_the_letterbox_both_layouts() {
        // A 640 × 480 image letterboxed into 640 × 640: scale 1, 80 px bars
        // above and below; image (x, y) = input (u, v − 80).
        let crop = letterbox(640, 480, 640);
        let kp = |x: f32, y: f32| vec![[x, y + 80.0, 0.9]; 2];
        let anchors = vec![
            ([300.0, 280.0, 100.0, 200.0], 0.8, kp(310.0, 250.0)),
            ([302.0, 281.0, 100.0, 200.0], 0.6, kp(0.0, 0.0)), // duplicate
            ([100.0, 200.0, 50.0, 50.0], 0.9, kp(100.0, 120.0)),
            ([500.0, 300.0, 50.0, 50.0], 0.1, kp(0.0, 0.0)), // below threshold
        ];
        for cf in [true, false] {
            let out = output(&anchors, 2, cf);
            let people = decode("m", &out, &crop, 2, 0.25, 0.65).expect("decoded");
            assert_eq!(people.len(), 2, "{people:?}");
            assert!((people[0].score - 0.9).abs() < 1e-6);
            let p = &people[1];
            assert!(
                (p.keypoints[0][0] - 310.0).abs() < 0.51
                    && (p.keypoints[0][1] - 250.0).abs() < 0.51,
                "{p:?}"
            );
            assert!(
                (p.bbox[0] - 250.0).abs() < 0.51 && (p.bbox[1] - 100.0).abs() < 0.51,
                "{p:?}"
            );
            // With the depth box around the big person, that one is chosen.
            let c = choose(&people, Some([240.0, 90.0, 120.0, 220.0])).expect("one");
            assert!((c.score - 0.8).abs() < 1e-6);
        }
        let bad = Output {
            name: "o".into(),
            shape: vec![1, 57, 3],
            data: vec![0.0; 171],
        };
        assert!(matches!(
            decode("m", &bad, &crop, 17, 0.25, 0.65),
            Err(PoseError::BadOutput { .. })
        ));
    }
}
