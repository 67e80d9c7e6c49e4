//! The ONNX Runtime path end to end, on graphs `scripts/build_models.py`
//! generates (run by `scripts/setup_models.sh`, which the README's set-up
//! command runs): crop → ONNX Runtime → decode → un-crop recovers the
//! image coordinates of coloured dots, with and without the flip test; and
//! every failure is a typed error that leaves the worker serving.

use std::path::PathBuf;
use std::time::Duration;

use pleura_pose::crop::Layout;
use pleura_pose::onnx::{
    default_model_dir, library_from_manifest, OnnxEstimator, Provider, RuntimeOptions,
};
use pleura_pose::spec::ModelSpec;
use pleura_pose::worker::{OwnedImage, PoseWorker};
use pleura_pose::{PersonHint, PoseError, PoseEstimator};

/// Long enough for any estimate here.
const T: Duration = Duration::from_secs(30);

fn setup() -> (PathBuf, RuntimeOptions) {
    let dir = default_model_dir();
    let library = library_from_manifest(&dir).unwrap_or_else(|e| {
        panic!("the pose models are not built ({e}); run scripts/setup_models.sh (the README's set-up does)")
    });
    (
        dir,
        RuntimeOptions {
            library,
            provider: Provider::Cpu,
            threads: 2,
            cuda_device: 0,
        },
    )
}

fn dots_spec(flip: bool) -> ModelSpec {
    ModelSpec {
        flip_test: flip,
        ..ModelSpec::heatmap("dots", "test/dots_heatmap.onnx")
    }
}

fn colours(dir: &std::path::Path) -> Vec<[f64; 3]> {
    let text =
        std::fs::read_to_string(dir.join("test/dot_colours.json")).expect("dot_colours.json");
    serde_json::from_str(&text).expect("colours")
}

/// A grey image with a Gaussian dot (σ = 4 px) of colour `c_k` at each
/// `points[k]` and a white compass dot right of the box centre.
fn dots_image(
    w: u32,
    h: u32,
    points: &[[f64; 2]],
    cols: &[[f64; 3]],
    compass: [f64; 2],
) -> OwnedImage {
    let mut img = vec![0.5f64; (w * h * 3) as usize];
    let mut paint = |p: [f64; 2], c: [f64; 3]| {
        let (x0, y0) = (p[0].floor() as i64, p[1].floor() as i64);
        for y in (y0 - 16).max(0)..(y0 + 17).min(i64::from(h)) {
            for x in (x0 - 16).max(0)..(x0 + 17).min(i64::from(w)) {
                let r2 = (x as f64 - p[0]).powi(2) + (y as f64 - p[1]).powi(2);
                let g = (-r2 / (2.0 * 16.0)).exp();
                let i = ((y * i64::from(w) + x) * 3) as usize;
                for k in 0..3 {
                    img[i + k] += g * (c[k] - img[i + k]);
                }
            }
        }
    };
    for (p, c) in points.iter().zip(cols) {
        paint(*p, *c);
    }
    paint(compass, [1.0; 3]);
    OwnedImage {
        width: w,
        height: h,
        rgb: img
            .iter()
            .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect(),
    }
}

/// 17 points on a jittered 5 × 4 grid inside the box (rows 0.25 … 0.9).
fn points_in(b: [f64; 4]) -> Vec<[f64; 2]> {
    (0..17u8)
        .map(|k| {
            let (i, j, k) = (f64::from(k % 5), f64::from(k / 5), f64::from(k));
            let fx = 0.12 + 0.19 * i + 0.013 * (k * 1.7).sin();
            let fy = 0.25 + 0.2 * j + 0.011 * (k * 2.3).cos();
            [b[0] + fx * b[2] + 0.37, b[1] + fy * b[3] + 0.61]
        })
        .collect()
}

#[test]
fn dots_are_recovered_through_crop_infer_decode_uncrop() {
    let (dir, opts) = setup();
    let cols = colours(&dir);
    let boxes = [
        [140.0, 40.0, 180.0, 300.0],  // tall
        [150.0, 150.0, 300.0, 190.0], // wide
        [330.0, 60.0, 160.0, 160.0],  // square, off-centre
    ];
    let mut worst: f64 = 0.0;
    for flip in [false, true] {
        let mut est = OnnxEstimator::load(&dots_spec(flip), &dir, &opts).expect("dots model loads");
        for b in boxes {
            let pts = points_in(b);
            let compass = [b[0] + 0.8 * b[2], b[1] + 0.08 * b[3]];
            let img = dots_image(640, 480, &pts, &cols, compass);
            let hint = PersonHint {
                bbox: Some(b),
                ..PersonHint::default()
            };
            let r = est.estimate(img.view(), &hint).expect("estimate");
            for (k, (got, want)) in r.keypoints.iter().zip(&pts).enumerate() {
                let e = (got[0] - want[0]).hypot(got[1] - want[1]);
                worst = worst.max(e);
                assert!(
                    e < 0.5,
                    "box {b:?} flip {flip}: joint {k} at ({:.2}, {:.2}), drawn at ({:.2}, {:.2}): {e:.2} px",
                    got[0],
                    got[1],
                    want[0],
                    want[1]
                );
            }
            assert_eq!(r.provider, "CPU");
            assert!(r.timing_ms.contains_key("infer"));
        }
    }
    eprintln!("dots: worst error {worst:.3} px over 3 boxes × flip on/off × 17 joints");
}

#[test]
fn a_model_that_outputs_nan_is_refused_by_name() {
    let (dir, opts) = setup();
    let mut spec = dots_spec(false);
    spec.name = "nan".into();
    spec.path = "test/nan_heatmap.onnx".into();
    let mut est = OnnxEstimator::load(&spec, &dir, &opts).expect("loads");
    let img = dots_image(320, 240, &[], &[], [200.0, 100.0]);
    let e = est
        .estimate(img.view(), &PersonHint::default())
        .expect_err("NaN");
    assert!(
        matches!(&e, PoseError::NonFinite { model, .. } if model == "nan"),
        "{e}"
    );
}

#[test]
fn wrong_input_shape_and_missing_files_are_refused_at_load() {
    let (dir, opts) = setup();
    // The dots graph takes 192 × 256; configured as 256 × 256 it must not load.
    let mut spec = dots_spec(false);
    spec.input = [256, 256];
    let e = OnnxEstimator::load(&spec, &dir, &opts)
        .err()
        .expect("shape refused");
    assert!(
        matches!(&e, PoseError::InputShape { got, want, .. } if got[2..] == [256, 192] && want[2..] == [256, 256]),
        "{e}"
    );
    // NHWC configured for an NCHW model.
    let mut spec = dots_spec(false);
    spec.layout = Layout::Nhwc;
    assert!(matches!(
        OnnxEstimator::load(&spec, &dir, &opts),
        Err(PoseError::InputShape { .. })
    ));
    let mut spec = dots_spec(false);
    spec.path = "no/such/model.onnx".into();
    let e = OnnxEstimator::load(&spec, &dir, &opts)
        .err()
        .expect("missing");
    assert!(
        matches!(&e, PoseError::ModelFile { path, .. } if path.ends_with("no/such/model.onnx")),
        "{e}"
    );
    // A file that is not ONNX.
    let junk = std::env::temp_dir().join(format!("pleura-junk-{}.onnx", std::process::id()));
    std::fs::write(&junk, b"not a model").expect("write");
    let mut spec = dots_spec(false);
    spec.path = junk.display().to_string();
    let e = OnnxEstimator::load(&spec, &dir, &opts).err().expect("junk");
    assert!(matches!(e, PoseError::ModelFile { .. }), "{e}");
    let _ = std::fs::remove_file(junk);
}

#[test]
fn the_worker_reports_failures_and_keeps_serving() {
    let (dir, opts) = setup();
    let mut missing = dots_spec(false);
    missing.name = "missing".into();
    missing.path = "no/such.onnx".into();
    let mut nan = dots_spec(false);
    nan.name = "nan".into();
    nan.path = "test/nan_heatmap.onnx".into();
    let worker = PoseWorker::start(
        vec![dots_spec(false), missing, nan],
        "dots",
        dir.clone(),
        opts,
    )
    .expect("starts");
    let status = worker.status().expect("status");
    assert!(status["dots"].is_ok() && status["nan"].is_ok());
    assert!(matches!(
        status["missing"],
        Err(PoseError::ModelFile { .. })
    ));
    let cols = colours(&dir);
    let b = [140.0, 40.0, 180.0, 300.0];
    let pts = points_in(b);
    let img = dots_image(
        640,
        480,
        &pts,
        &cols,
        [b[0] + 0.8 * b[2], b[1] + 0.08 * b[3]],
    );
    let hint = PersonHint {
        bbox: Some(b),
        ..PersonHint::default()
    };
    let bad = OwnedImage {
        width: 10,
        height: 10,
        rgb: vec![0; 5],
    };
    assert!(matches!(
        worker.estimate(None, bad, hint, T),
        Err(PoseError::BadImage { .. })
    ));
    assert!(matches!(
        worker.estimate(Some("nan"), img.clone(), hint, T),
        Err(PoseError::NonFinite { .. })
    ));
    assert!(matches!(
        worker.estimate(Some("missing"), img.clone(), hint, T),
        Err(PoseError::ModelFile { .. })
    ));
    assert!(matches!(
        worker.estimate(Some("nosuch"), img.clone(), hint, T),
        Err(PoseError::UnknownModel(_))
    ));
    // Still serving, on its own named thread's results.
    let r = worker
        .estimate(None, img.clone(), hint, T)
        .expect("still serving");
    let e = (r.keypoints[5][0] - pts[5][0]).hypot(r.keypoints[5][1] - pts[5][1]);
    assert!(e < 0.5, "{e}");
    // An answer later than the caller's bound is a typed, retryable
    // timeout (it used to wait for ever); the late answer is dropped and
    // the worker serves the next request.
    let e = worker
        .estimate(None, img.clone(), hint, Duration::from_nanos(1))
        .expect_err("no model answers in a nanosecond");
    assert!(
        matches!(e, PoseError::Timeout { .. }) && e.is_retryable(),
        "{e}"
    );
    assert!(
        worker.estimate(None, img, hint, T).is_ok(),
        "serving after a timeout"
    );
}
