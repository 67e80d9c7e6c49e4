#![allow(clippy::doc_markdown)]
#![cfg(feature = "onnx")]
//! The embedded pose model through the `pleura` binary: on the two real
//! photos of `atp-vitpose-01` (read in place from ../shared; skipped when
//! absent) its shoulders land near the ViTPose keypoints published with
//! the capture, `localize --keypoints model` uses it, and bad set-ups or
//! images fail with typed, named errors. Needs the models that the
//! README's set-up builds (scripts/setup_models.sh).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn pleura(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .output()
        .expect("pleura runs")
}

fn text(out: &Output) -> String {
    format!(
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pleura-pose-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn write(path: &Path, s: &str) {
    std::fs::write(path, s).expect("write");
}

/// Shoulder distance (px) between model and reference, per view.
fn shoulder_errors(
    views: &serde_json::Value,
    reference: &serde_json::Value,
) -> Vec<(String, usize, f64)> {
    let mut out = Vec::new();
    for cam in ["cam0", "cam1"] {
        let k = &views[cam]["keypoints"];
        let r = &reference["views"][cam];
        for j in [5usize, 6] {
            let (x, y) = (k[j][0].as_f64().expect("x"), k[j][1].as_f64().expect("y"));
            let (rx, ry) = (r[j][0].as_f64().expect("x"), r[j][1].as_f64().expect("y"));
            out.push((cam.to_string(), j, (x - rx).hypot(y - ry)));
        }
    }
    out
}

/// Measured with blazepose-heavy, one depth-seeded pass: 13, 30 px (cam0)
/// and 44, 18 px (cam1) from ViTPose. A crop of the person box as a
/// top-down model takes it (85–100 px), the full model (200–380 px) or a
/// broken map back to the image all land far outside this bound.
const SHOULDER_BOUND_PX: f64 = 60.0;

#[test]
fn real_photos_shoulders_land_near_vitpose() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let overlay = tmp("overlay");
    let out = pleura(&[
        "pose",
        dir.to_str().expect("utf-8"),
        "--json",
        "--overlay",
        overlay.to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["model"], "blazepose-heavy");
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("keypoints.json")).expect("keypoints.json"),
    )
    .expect("json");
    for cam in ["cam0", "cam1"] {
        let view = &v["views"][cam];
        assert_eq!(
            view["keypoints"].as_array().map(Vec::len),
            Some(17),
            "{view}"
        );
        assert_eq!(view["provider"], "CPU");
        assert!(view["timing_ms"]["infer"].as_f64().is_some_and(|t| t > 0.0));
        let png = overlay.join(format!("{cam}_pose.png"));
        let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert_eq!((img.width(), img.height()), (640, 480));
    }
    let errors = shoulder_errors(&v["views"], &reference);
    for (cam, j, e) in &errors {
        eprintln!("{cam} joint {j}: {e:.1} px from ViTPose");
        assert!(
            *e < SHOULDER_BOUND_PX,
            "{cam} joint {j}: {e:.1} px from ViTPose"
        );
    }
}

#[test]
fn localize_runs_the_model_instead_of_keypoints_json() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let out = pleura(&[
        "localize",
        dir.to_str().expect("utf-8"),
        "--keypoints",
        "model",
        "--json",
    ]);
    // Targets may be refused (the gates judge the model's keypoints), but
    // the run itself succeeds.
    assert!(matches!(out.status.code(), Some(0 | 3)), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("keypoints.json")).expect("read"))
            .expect("json");
    let ls = &v["keypoints"]["left_shoulder"];
    // The model's pixel, not the file's: they differ by more than rounding.
    let px = &ls["pixels"]["cam0"];
    let (x, y) = (px[0].as_f64().expect("x"), px[1].as_f64().expect("y"));
    let (fx, fy) = (
        file["views"]["cam0"][5][0].as_f64().expect("x"),
        file["views"]["cam0"][5][1].as_f64().expect("y"),
    );
    let d = (x - fx).hypot(y - fy);
    assert!(
        d > 1.0 && d < SHOULDER_BOUND_PX,
        "left shoulder {d:.1} px from the file's: {ls}"
    );
    assert!(
        v["timing_ms"]["pose"].as_f64().is_some_and(|t| t > 0.0),
        "{}",
        v["timing_ms"]
    );
    // The model's left shoulder triangulates consistently in both views.
    assert_eq!(ls["ok"], true, "{ls}");
}

#[test]
fn shoulders_below_the_threshold_are_refused_by_name() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let d = tmp("strict");
    let cfg = d.join("strict.toml");
    write(&cfg, "[pose]\nmin_shoulder_confidence = 1.0\n");
    let out = pleura(&[
        "--config",
        cfg.to_str().expect("utf-8"),
        "pose",
        dir.join("cam1_color.jpg").to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("shoulder seen with confidence"), "{err}");
}

#[test]
fn a_view_the_model_fails_on_is_named_when_localization_fails() {
    // Regression: on atp-openpose-02 the model places cam1's shoulders
    // above the image; localize failed with "no keypoints" alone, the
    // model's reason (logged after a successful run only) lost.
    let Some(dir) = common::shared_fixture("atp-openpose-02") else {
        return;
    };
    // Since single-view placement (issue 17) the shoulders cam0 sees are
    // placed from its depth and localization goes on (exit 3: targets
    // refused), still naming cam1's failure.
    let out = pleura(&[
        "localize",
        dir.to_str().expect("utf-8"),
        "--keypoints",
        "model",
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cam1: pose model") && err.contains("shoulder"),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(v["warnings"]
        .as_array()
        .expect("warnings")
        .iter()
        .any(|w| w.as_str().is_some_and(|w| w.contains("cam1: pose model"))));
    for j in ["left_shoulder", "right_shoulder"] {
        assert_eq!(v["keypoints"][j]["single_view"]["view"], "cam0", "{j}");
    }
    // Nothing independent of the labels says where the head is in one
    // oblique view: the front targets are refused for that, by kind.
    for t in ["T1", "T2", "T1L", "T2L"] {
        assert_eq!(v["targets"][t]["usable"], false, "{t}");
        assert_eq!(
            v["targets"][t]["refusals"][0]["kind"], "laterality_unverified",
            "{t}: {}",
            v["targets"][t]["refusals"]
        );
    }
}

#[test]
fn an_image_without_a_person_is_reported_not_guessed() {
    let d = tmp("blank");
    let png = d.join("blank.png");
    image::RgbImage::from_pixel(320, 240, image::Rgb([128, 128, 128]))
        .save(&png)
        .expect("png");
    let out = pleura(&["pose", png.to_str().expect("utf-8"), "--json"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no person found"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(v["error"].as_str().is_some(), "{v}");
    // `--box x,y,w,h` as the help writes it (it used not to parse) …
    let p = png.to_str().expect("utf-8");
    let out = pleura(&["pose", p, "--box", "10,20,200,150"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    // … and a box that is not one is a usage error.
    // Regression (fuzz): a box reaching past the 320 × 240 image was
    // clamped silently; it is a usage error naming the image's size.
    for bad in [
        "NaN,1,2,3",
        "1,2,3",
        "1,2,-3,4",
        "-1,0,10,10",
        "0,0,321,10",
        "300,230,20,20",
    ] {
        let out = pleura(&["pose", p, "--box", bad]);
        assert_eq!(out.status.code(), Some(64), "{bad}: {}", text(&out));
    }
    let out = pleura(&["pose", p, "--box", "0,0,320,240"]);
    assert_eq!(
        out.status.code(),
        Some(3),
        "the whole image: {}",
        text(&out)
    );
    // A capture's region comes from depth: --box with one is refused, not ignored.
    let cap = concat!(env!("CARGO_MANIFEST_DIR"), "/sim-fixtures/torso-01");
    let out = pleura(&["pose", cap, "--box", "10,20,200,150"]);
    assert_eq!(out.status.code(), Some(64), "{}", text(&out));
    assert!(
        text(&out).contains("--box applies to an image"),
        "{}",
        text(&out)
    );
}

#[test]
fn a_truncated_or_special_image_file_is_an_error_not_keypoints() {
    // Regression: a JPEG cut in half was decoded leniently (grey fill) and
    // `pleura pose` returned keypoints for it with exit 0.
    let d = tmp("half");
    let jpg = d.join("half.jpg");
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode_image(&image::RgbImage::from_fn(320, 240, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, 90])
        }))
        .expect("jpeg");
    std::fs::write(&jpg, &bytes[..bytes.len() / 2]).expect("write");
    let out = pleura(&["pose", jpg.to_str().expect("utf-8"), "--json"]);
    assert_eq!(out.status.code(), Some(65), "{}", text(&out));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("end-of-image"),
        "{}",
        text(&out)
    );
    let out = pleura(&["pose", "/dev/zero"]);
    assert_eq!(out.status.code(), Some(65), "{}", text(&out));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a regular file"));
}

#[test]
fn missing_model_and_wrong_input_shape_exit_64_naming_the_cause() {
    let d = tmp("badmodel");
    let png = d.join("img.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([0, 0, 0]))
        .save(&png)
        .expect("png");
    let model = |path: &str, input: &str| {
        format!(
            "[pose]\nmodel = \"m\"\n[[pose.models]]\nname = \"m\"\npath = \"{path}\"\ndecoder = \"blazepose\"\ninput = {input}\nmean = [0.0, 0.0, 0.0]\nstd = [1.0, 1.0, 1.0]\nchannel_order = \"rgb\"\nlayout = \"nhwc\"\nkeypoints = \"blazepose33\"\n"
        )
    };
    let cfg = d.join("missing.toml");
    write(&cfg, &model("no_such_model.onnx", "[256, 256]"));
    let out = pleura(&[
        "--config",
        cfg.to_str().expect("utf-8"),
        "pose",
        png.to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(64), "{}", text(&out));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no_such_model.onnx"),
        "{}",
        text(&out)
    );
    let cfg = d.join("shape.toml");
    write(&cfg, &model("blazepose_full.onnx", "[224, 224]"));
    let out = pleura(&[
        "--config",
        cfg.to_str().expect("utf-8"),
        "pose",
        png.to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(64), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("has shape") && err.contains("224"), "{err}");
    // A configured model that does not exist by name.
    let out = pleura(&["pose", png.to_str().expect("utf-8"), "--model", "nosuch"]);
    assert_eq!(out.status.code(), Some(64), "{}", text(&out));
    // Regression (fuzz): a NaN mean or an infinite box_scale passed the
    // checks, every output came out NaN and the exit was an undocumented 1;
    // each is refused at start, naming the key.
    let good = model("blazepose_full.onnx", "[256, 256]");
    for (bad, key) in [
        (
            good.replace("mean = [0.0, 0.0, 0.0]", "mean = [0.0, nan, 0.0]"),
            "mean",
        ),
        (format!("{good}box_scale = inf\n"), "box_scale"),
        (format!("{good}padding = 1e9\n"), "padding"),
        (
            good.replace("std = [1.0, 1.0, 1.0]", "std = [1.0, 1e-9, 1.0]"),
            "std",
        ),
    ] {
        let cfg = d.join("range.toml");
        write(&cfg, &bad);
        let out = pleura(&[
            "--config",
            cfg.to_str().expect("utf-8"),
            "pose",
            png.to_str().expect("utf-8"),
        ]);
        assert_eq!(out.status.code(), Some(64), "{key}: {}", text(&out));
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(key),
            "{key}: {}",
            text(&out)
        );
    }
}

#[test]
fn cuda_asked_for_on_a_cpu_runtime_says_so_loudly_and_runs_on_the_cpu() {
    let d = tmp("cuda");
    let png = d.join("blank.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([128, 128, 128]))
        .save(&png)
        .expect("png");
    let cfg = d.join("cuda.toml");
    write(&cfg, "[pose]\nprovider = \"cuda\"\n");
    let out = pleura(&[
        "--config",
        cfg.to_str().expect("utf-8"),
        "pose",
        png.to_str().expect("utf-8"),
    ]);
    // No person in a blank image (exit 3), but the model ran: on the CPU.
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("RUNNING ON CPU") && err.contains("no CUDA provider"),
        "{err}"
    );
}

#[test]
fn an_unloadable_runtime_library_exits_64_naming_it() {
    let d = tmp("runtime");
    let png = d.join("img.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([0, 0, 0]))
        .save(&png)
        .expect("png");
    let fake = d.join("libonnxruntime.so.1.22.1");
    write(&fake, "not a shared library");
    for lib in [
        fake.display().to_string(),
        d.join("missing.so").display().to_string(),
    ] {
        let cfg = d.join("rt.toml");
        write(&cfg, &format!("[pose]\nonnxruntime = \"{lib}\"\n"));
        let out = pleura(&[
            "--config",
            cfg.to_str().expect("utf-8"),
            "pose",
            png.to_str().expect("utf-8"),
        ]);
        assert_eq!(out.status.code(), Some(64), "{}", text(&out));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("ONNX Runtime cannot be loaded") && err.contains(&lib),
            "{err}"
        );
    }
}
