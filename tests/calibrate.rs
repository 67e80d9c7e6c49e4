//! `pleura calibrate` end to end on rendered folders (feature `apriltag`):
//! the real tag bitmap rendered through a known cell, detected by the real
//! AprilTag library, posed, solved, refined — against the folder's truth.
#![cfg(feature = "apriltag")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn pleura(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .output()
        .expect("run pleura")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pleura-calib-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn synth(dir: &Path, extra: &[&str]) {
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "calibrate".as_ref(),
        "synth".as_ref(),
        "--out".as_ref(),
        dir.as_os_str(),
    ];
    args.extend(extra.iter().map(std::ffi::OsStr::new));
    let out = pleura(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn solve(dir: &Path, extra: &[&str]) -> (Output, serde_json::Value) {
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "calibrate".as_ref(),
        "solve".as_ref(),
        dir.as_os_str(),
        "--json".as_ref(),
    ];
    args.extend(extra.iter().map(std::ffi::OsStr::new));
    let out = pleura(&args);
    let v = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (out, v)
}

#[test]
fn every_solver_recovers_the_rendered_truth_and_writes_the_calibration_file() {
    let dir = tmp("exact");
    synth(&dir, &["--samples", "30"]);
    for solver in ["park", "tsai", "daniilidis"] {
        let file = dir.join(format!("calibration-{solver}.json"));
        let (out, v) = solve(
            &dir,
            &["--solver", solver, "--out", file.to_str().expect("utf-8")],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let t = &v["truth_error"];
        let (mm, deg) = (
            t["base_from_camera_mm"].as_f64().expect("mm"),
            t["base_from_camera_deg"].as_f64().expect("deg"),
        );
        assert!(mm < 1.0 && deg < 0.1, "{solver}: {mm} mm {deg}°");
        assert!(v["reprojection_px"].as_f64().expect("px") < 0.3, "{v}");
        assert_eq!(v["refined"], true);
        for k in [
            "base_from_camera",
            "residual_translation_mm",
            "residual_rotation_deg",
            "loo_translation_mm",
        ] {
            assert!(!v[k].is_null(), "{k}");
        }
        // The camera config reads the file it writes.
        let mut cam = pleura_camera::RealSenseConfig::playback("cam0", "x.bag");
        cam.calibration = Some(file.clone());
        let m = cam
            .base_from_color(Path::new("/"))
            .expect("the calibration file reads");
        assert_eq!(serde_json::json!(m), v["base_from_camera"]);
    }
}

#[test]
fn noise_degrades_the_refined_solution_gracefully() {
    let dir = tmp("noisy");
    synth(
        &dir,
        &["--samples", "30", "--noise-px", "1.0", "--seed", "4"],
    );
    let (out, v) = solve(&dir, &[]);
    assert!(out.status.success());
    let mm = v["truth_error"]["base_from_camera_mm"]
        .as_f64()
        .expect("mm");
    let deg = v["truth_error"]["base_from_camera_deg"]
        .as_f64()
        .expect("deg");
    assert!(mm < 2.0 && deg < 0.5, "{mm} mm {deg}°");
    // The residuals tell of the noise: the corners are about 1 px off.
    let px = v["reprojection_px"].as_f64().expect("px");
    assert!((0.5..3.0).contains(&px), "{px}");
}

#[test]
fn degenerate_folders_are_refused_or_warned_never_silently_solved() {
    // Fewer than three samples.
    let dir = tmp("few");
    synth(&dir, &["--samples", "3"]);
    let samples = dir.join("samples.json");
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&samples).expect("read")).expect("json");
    s["samples"].as_array_mut().expect("array").truncate(2);
    std::fs::write(&samples, s.to_string()).expect("write");
    let (out, _) = solve(&dir, &[]);
    assert_eq!(out.status.code(), Some(65));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("at least 3"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The tag missing from some images: skipped, named, the rest solved.
    let dir = tmp("missing");
    synth(&dir, &["--samples", "20"]);
    for i in [3, 7] {
        let p = dir.join(format!("{i:03}.png"));
        let blank = image::RgbImage::from_pixel(640, 480, image::Rgb([120, 120, 120]));
        blank.save(&p).expect("blank");
    }
    let (out, v) = solve(&dir, &[]);
    assert!(out.status.success());
    let skipped: Vec<String> = v["skipped"]
        .as_array()
        .expect("skipped")
        .iter()
        .map(|s| s[0].as_str().expect("name").to_owned())
        .collect();
    assert!(
        skipped.contains(&"003.png".to_owned()) && skipped.contains(&"007.png".to_owned()),
        "{skipped:?}"
    );
    assert!(v["warnings"].to_string().contains("skipped"));
    // A wrong tag size: the poses scale, the samples disagree, and it says so.
    let dir = tmp("size");
    synth(&dir, &["--samples", "20"]);
    std::fs::write(
        dir.join("tag.json"),
        r#"{"family": "tagStandard41h12", "id": 0, "size_m": 0.06}"#,
    )
    .expect("write");
    let (out, v) = solve(&dir, &[]);
    assert!(out.status.success());
    assert!(
        v["warnings"].to_string().contains("check the tag's size"),
        "{}",
        v["warnings"]
    );
    // One orientation for every pose: refused, saying why.
    let dir = tmp("one-orientation");
    synth(&dir, &["--samples", "10"]);
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("samples.json")).expect("read"))
            .expect("json");
    let first = s["samples"][0]["base_from_gripper"].clone();
    for e in s["samples"].as_array_mut().expect("array") {
        for r in 0..3 {
            for c in 0..3 {
                e["base_from_gripper"][r][c] = first[r][c].clone();
            }
        }
    }
    std::fs::write(dir.join("samples.json"), s.to_string()).expect("write");
    let (out, _) = solve(&dir, &[]);
    assert_eq!(out.status.code(), Some(65));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("degenerate"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn check_draws_the_corners_and_catches_a_drifted_calibration() {
    let dir = tmp("check");
    synth(&dir, &["--samples", "15"]);
    let cal = dir.join("cal.json");
    let (out, v) = solve(&dir, &["--out", cal.to_str().expect("utf-8")]);
    assert!(out.status.success());
    let overlays = dir.join("overlays");
    let run = |cal: &Path| {
        pleura(&[
            "calibrate".as_ref(),
            "check".as_ref(),
            dir.as_os_str(),
            "--calibration".as_ref(),
            cal.as_os_str(),
            "--out".as_ref(),
            overlays.as_os_str(),
        ])
    };
    let ok = run(&cal);
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stdout)
    );
    assert!(overlays.join("000_check.png").is_file());
    // The camera moved 8 mm since: the corners no longer meet.
    let mut drifted = v.clone();
    let x = drifted["base_from_camera"][0][3].as_f64().expect("x");
    drifted["base_from_camera"][0][3] = serde_json::json!(x + 0.008);
    let bad = dir.join("drifted.json");
    std::fs::write(&bad, drifted.to_string()).expect("write");
    let out = run(&bad);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("drifted"));
}

/// `calibrate run` on the simulated cell: the in-process arm driven
/// through a plan by validated moves, the tag rendered from where the arm
/// says it is through the true calibration of sim-fixtures/torso-01's
/// cameras; the calibration it solves, put into the capture, places the
/// same targets as the true one.
#[test]
fn calibrate_run_on_the_simulated_cell_gives_a_calibration_that_places_the_same_targets() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let torso = repo.join("sim-fixtures/torso-01");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(torso.join("capture.json")).expect("read"))
            .expect("json");
    let work = tmp("run");
    std::fs::create_dir_all(&work).expect("dir");
    // The tag's true mounting differs from the nominal one (3°, a few mm).
    let (c, s) = (3f64.to_radians().cos(), 3f64.to_radians().sin());
    let y = serde_json::json!([
        [c, -s, 0.0, 0.062],
        [s, c, 0.0, -0.003],
        [0.0, 0.0, 1.0, 0.004],
        [0.0, 0.0, 0.0, 1.0]
    ]);
    // cam0 through the fake UR controller and the real ur_rtde when built
    // with them (its ports are fixed: one run at a time), cam1 on the
    // in-process simulator beside it.
    let driver_for = |cam: &str| {
        if cfg!(feature = "ur-rtde") && cam == "cam0" {
            "fake-ur"
        } else {
            "sim"
        }
    };
    let runs: Vec<_> = ["cam0", "cam1"]
        .iter()
        .enumerate()
        .map(|(i, cam)| {
            let truth = work.join(format!("{cam}-truth.json"));
            let x = meta["cameras"][i]["base_from_color"].clone();
            std::fs::write(
                &truth,
                serde_json::json!({"base_from_camera": x, "gripper_from_tag": y}).to_string(),
            )
            .expect("truth");
            let out = work.join(*cam);
            let driver = driver_for(cam);
            let child = Command::new(env!("CARGO_BIN_EXE_pleura"))
                .current_dir(&repo)
                .env("PLEURA__CALIBRATION__SAMPLES", "10")
                .env("PLEURA__MOTION__ENVELOPE__TRANSIT_SPEED_MPS", "0.25")
                .env("PLEURA__MOTION__ENVELOPE__MAX_SPEED_MPS", "0.25")
                .env("PLEURA__MOTION__APPROACH__TRANSIT_ACCEL_MPS2", "0.5")
                .env("PLEURA__ROBOT__DRIVER", driver)
                .args(["calibrate", "run", "--camera", cam, "--out"])
                .arg(&out)
                .arg("--render-truth")
                .arg(&truth)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("run");
            (out, child)
        })
        .collect();
    let mut solved = Vec::new();
    for (out, child) in runs {
        let o = child.wait_with_output().expect("wait");
        assert!(
            o.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(String::from_utf8_lossy(&o.stdout).contains("pose 9: reached"));
        let cal: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("calibration.json")).expect("calibration"),
        )
        .expect("json");
        let e = &cal["truth_error"];
        assert!(
            e["base_from_camera_mm"].as_f64().expect("mm") < 1.0
                && e["base_from_camera_deg"].as_f64().expect("deg") < 0.1,
            "{e}"
        );
        solved.push(cal["base_from_color"].clone());
    }
    // The capture with the solved calibrations in place of the true ones.
    let calibrated = work.join("calibrated");
    std::fs::create_dir_all(&calibrated).expect("dir");
    for f in std::fs::read_dir(&torso).expect("torso") {
        let f = f.expect("entry").path();
        std::fs::copy(&f, calibrated.join(f.file_name().expect("name"))).expect("copy");
    }
    let mut m = meta.clone();
    for (i, x) in solved.iter().enumerate() {
        m["cameras"][i]["base_from_color"] = x.clone();
    }
    std::fs::write(calibrated.join("capture.json"), m.to_string()).expect("write");
    let loc = |dir: &Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .arg("localize")
            .arg("--json")
            .arg(dir)
            .output()
            .expect("localize");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("json")["targets"].clone()
    };
    let (a, b) = (loc(&torso), loc(&calibrated));
    for t in ["T1", "T2", "T4", "T1L", "T2L", "T4L"] {
        assert_eq!(b[t]["usable"], true, "{t}: {}", b[t]);
        let p = |v: &serde_json::Value| -> Vec<f64> {
            v["position_in_base"]
                .as_array()
                .expect("p")
                .iter()
                .map(|x| x.as_f64().expect("f"))
                .collect()
        };
        let d = p(&a[t])
            .iter()
            .zip(p(&b[t]))
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        // The solved cameras are within 0.05 mm / 0.07° of the truth: at
        // 0.6 m that moves a surface point by under 1 mm, and the fused
        // surface's 2 mm voxels then pick neighbouring points.
        assert!(
            d < 2e-3,
            "{t}: {d} m from the target placed with the true calibration"
        );
    }
}
