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

/// A 4×4 transform from its JSON rows.
fn transform(v: &serde_json::Value) -> nalgebra::Matrix4<f64> {
    let rows = v.as_array().unwrap_or_else(|| panic!("a 4×4 matrix: {v}"));
    assert_eq!(rows.len(), 4, "{v}");
    nalgebra::Matrix4::from_fn(|i, j| rows[i][j].as_f64().unwrap_or_else(|| panic!("{v}")))
}

/// How far a solved transform is from the truth, by the test's own
/// arithmetic (not the `truth_error` the binary reports): the distance
/// between the translations (mm) and the angle of the relative rotation
/// (°, from its trace).
fn error_against(truth: &serde_json::Value, solved: &serde_json::Value) -> (f64, f64) {
    let (t, s) = (transform(truth), transform(solved));
    let mm = (t.fixed_view::<3, 1>(0, 3) - s.fixed_view::<3, 1>(0, 3)).norm() * 1e3;
    let r = t.fixed_view::<3, 3>(0, 0).transpose() * s.fixed_view::<3, 3>(0, 0);
    let deg = ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    // A rotation the solver returned, not any matrix.
    let rs = s.fixed_view::<3, 3>(0, 0);
    assert!(
        (rs.transpose() * rs - nalgebra::Matrix3::identity()).norm() < 1e-9
            && rs.determinant() > 0.0,
        "not a rotation: {solved}"
    );
    (mm, deg)
}

/// The truth a synthetic folder was rendered from (what `calibrate synth`
/// drew its images with).
fn rendered_truth(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).expect("truth.json"))
        .expect("json")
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
        // The solved transform against the rendered truth, and the file
        // it wrote, both by the test's arithmetic.
        let truth = rendered_truth(&dir)["base_from_camera"].clone();
        let (mm, deg) = error_against(&truth, &v["base_from_camera"]);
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
    let (mm, deg) = error_against(
        &rendered_truth(&dir)["base_from_camera"],
        &v["base_from_camera"],
    );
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
    // A wrong tag size: the poses scale, the samples disagree — refused
    // (exit 3), written only as calibration.rejected.json. 0.13 m is the
    // tagStandard41h12 trap: the printed edge measured for the border
    // square (9/5 of it: every pose scaled by 1.8).
    let dir = tmp("size");
    synth(&dir, &["--samples", "20"]);
    for size in [0.06, 0.13] {
        std::fs::write(
            dir.join("tag.json"),
            format!(r#"{{"family": "tagStandard41h12", "id": 0, "size_m": {size}}}"#),
        )
        .expect("write");
        let file = dir.join("calibration.json");
        std::fs::write(&file, "{}").expect("a stale accepted file");
        let (out, v) = solve(&dir, &["--out", file.to_str().expect("utf-8")]);
        assert_eq!(
            out.status.code(),
            Some(3),
            "{size}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            v["rejected"].to_string().contains("max_reprojection_px")
                && v["warnings"].to_string().contains("check the tag's size"),
            "{size}: {v}"
        );
        // ... and named for what it is, by the depth at the tag: the
        // poses from the corners scale with the size, the depth does not.
        let ratio = v["tag_depth_ratio"]
            .as_f64()
            .expect("checked against depth");
        assert!((ratio - size / 0.072).abs() < 0.02, "{size}: ratio {ratio}");
        assert!(
            v["rejected"].to_string().contains("max_tag_depth_error"),
            "{size}: {v}"
        );
        assert!(
            !file.exists(),
            "{size}: a refused calibration leaves no calibration.json"
        );
        let rejected: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("calibration.rejected.json")).expect("rejected file"),
        )
        .expect("json");
        assert!(!rejected["rejected"].as_array().expect("reasons").is_empty());
    }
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

/// The folder's `samples.json`, edited by `f`.
fn edit_samples(dir: &Path, f: impl FnOnce(&mut Vec<serde_json::Value>)) {
    let p = dir.join("samples.json");
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json");
    f(s["samples"].as_array_mut().expect("array"));
    std::fs::write(&p, s.to_string()).expect("write");
}

fn skipped_for(v: &serde_json::Value, image: &str) -> String {
    v["skipped"]
        .as_array()
        .expect("skipped")
        .iter()
        .find(|s| s[0] == image)
        .map(|s| s[1].as_str().expect("why").to_owned())
        .unwrap_or_default()
}

/// A planted bad detection does not get in: a washed-out image (glare:
/// the tag still decodes, with a low decision margin) is refused by the
/// margin gate, and a sample whose gripper pose is 15 mm off (a pose read
/// while the arm moved, a false corner) is dropped as an outlier and the
/// rest re-solved — the result still within 0.2 mm of the truth by the
/// test's own arithmetic.
#[test]
fn a_planted_bad_detection_is_refused_and_an_outlier_dropped() {
    let dir = tmp("planted");
    synth(&dir, &["--samples", "20"]);
    let p = dir.join("007.png");
    let mut img = image::open(&p).expect("png").to_rgb8();
    for px in img.pixels_mut() {
        for c in &mut px.0 {
            *c = (128.0 + (f64::from(*c) - 128.0) * 0.15) as u8;
        }
    }
    img.save(&p).expect("save");
    edit_samples(&dir, |s| {
        let x = s[4]["base_from_gripper"][0][3].as_f64().expect("x");
        s[4]["base_from_gripper"][0][3] = (x + 0.015).into();
    });
    let (out, v) = solve(&dir, &[]);
    assert!(
        out.status.success(),
        "{}\n{v}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        skipped_for(&v, "007.png").contains("decision margin"),
        "{}",
        v["skipped"]
    );
    assert!(
        skipped_for(&v, "004.png").contains("outlier"),
        "{}",
        v["skipped"]
    );
    let truth = rendered_truth(&dir);
    let (mm, deg) = error_against(&truth["base_from_camera"], &v["base_from_camera"]);
    assert!(mm < 0.2 && deg < 0.02, "{mm} mm {deg}°");
    assert!((v["tag_depth_ratio"].as_f64().expect("ratio") - 1.0).abs() < 0.01);
    // Without depth the size cannot be checked, and the report says so.
    edit_samples(&dir, |s| {
        for e in s {
            e.as_object_mut().expect("entry").remove("tag_depth_m");
        }
    });
    let (out, v) = solve(&dir, &[]);
    assert!(out.status.success());
    assert!(v["tag_depth_ratio"].is_null(), "{v}");
    assert!(
        v["warnings"]
            .to_string()
            .contains("not checked against depth"),
        "{}",
        v["warnings"]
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
    // Against the truth the detected corners sit where the rendering put
    // them: within a tenth of a pixel on average (the detector's pixel
    // convention is the intrinsics', not half a pixel off).
    let exact = run(&dir.join("truth.json"));
    let text = String::from_utf8_lossy(&exact.stdout).into_owned();
    let mean: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("mean corner gap "))
        .and_then(|l| l.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no mean gap in {text}"));
    assert!(mean < 0.1, "{text}");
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
    // Each check of a calibration is kept beside it: cal.json checked
    // once (good), drifted.json once (drifted); `--history` lists them.
    let history = |cal: &Path| {
        let out = pleura(&[
            "calibrate".as_ref(),
            "check".as_ref(),
            "--calibration".as_ref(),
            cal.as_os_str(),
            "--history".as_ref(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let good = history(&cal);
    let rows: Vec<&str> = good.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{good}");
    assert!(
        rows[0].ends_with(" ok") && rows[0].contains(" 15 "),
        "{good}"
    );
    let bad_rows = history(&bad);
    let rows: Vec<&str> = bad_rows.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{bad_rows}");
    assert!(rows[0].ends_with(" drifted"), "{bad_rows}");
    let line: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(dir.join("drifted.json.history.jsonl"))
            .expect("history file")
            .lines()
            .next()
            .expect("a line"),
    )
    .expect("json");
    assert!(line["mean_px"].as_f64().expect("gap") > 2.0, "{line}");
}

/// `calibrate run` on the simulated cell: the in-process arm driven
/// through a plan by validated moves, the tag rendered from where the arm
/// says it is through the true calibration of sim-fixtures/torso-01's
/// cameras; the calibration it solves, put into the capture, places the
/// same targets as the true one.
#[test]
fn calibrate_run_on_the_simulated_cell_gives_a_calibration_that_places_the_same_targets() {
    let _turn = FAKE_UR
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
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
                // The controller's watchdog at its slowest (2 Hz): this is
                // the calibration end to end, beside five CPU-bound tests
                // and the other camera's run on 2 cores, where a 10 Hz
                // watchdog saw the host pause its reads for 100 ms and
                // stopped the program; the watchdog itself is tested in
                // motion_ur, motion_soak and calibrate_live.
                .env("PLEURA__ROBOT__UR_RTDE__WATCHDOG_HZ", "2.0")
                .env("PLEURA__SERVER__LISTEN", "127.0.0.1:0")
                .args(["calibrate", "run", "--no-patient", "--camera", cam, "--out"])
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
    let truths: Vec<serde_json::Value> = (0..2)
        .map(|i| meta["cameras"][i]["base_from_color"].clone())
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
        // Against the truth this test wrote and rendered from, by its own
        // arithmetic.
        let (mm, deg) = error_against(&truths[solved.len()], &cal["base_from_color"]);
        assert!(mm < 1.0 && deg < 0.1, "{mm} mm {deg}°");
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

/// A 4×4 row-major transform as the UR's pose: x,y,z,rx,ry,rz.
fn pose6(m: &serde_json::Value) -> String {
    let r = |i: usize, j: usize| m[i][j].as_f64().expect("number");
    let rot = nalgebra::Rotation3::from_matrix(&nalgebra::Matrix3::new(
        r(0, 0),
        r(0, 1),
        r(0, 2),
        r(1, 0),
        r(1, 1),
        r(1, 2),
        r(2, 0),
        r(2, 1),
        r(2, 2),
    ));
    let v = rot.scaled_axis();
    format!(
        "{},{},{},{},{},{}",
        r(0, 3),
        r(1, 3),
        r(2, 3),
        v.x,
        v.y,
        v.z
    )
}

/// `calibrate check` on a pleura-capture/1 folder: sim-fixtures/torso-01
/// with cam0's colour image replaced by a rendered view of the tag (a
/// known cell), the arm's pose given as the UR reports it. Checked against
/// the capture's own calibration and the configured mounting, and against
/// a calibration file; a wrong arm pose shows as drift; a capture without
/// the arm's pose is refused.
#[test]
fn check_on_a_capture_reprojects_the_tag_through_its_calibration() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tmp("check-capture");
    let folder = dir.join("folder");
    synth(&folder, &["--samples", "3", "--seed", "4"]);
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
    };
    let truth = read(&folder.join("truth.json"));
    let samples = read(&folder.join("samples.json"));
    let cap = dir.join("capture");
    std::fs::create_dir_all(&cap).expect("dir");
    for f in std::fs::read_dir(repo.join("sim-fixtures/torso-01")).expect("torso") {
        let f = f.expect("entry").path();
        std::fs::copy(&f, cap.join(f.file_name().expect("name"))).expect("copy");
    }
    let image = samples["samples"][0]["image"].as_str().expect("image");
    std::fs::copy(folder.join(image), cap.join("cam0_color.png")).expect("copy");
    let mut meta = read(&cap.join("capture.json"));
    meta["cameras"][0]["base_from_color"] = truth["base_from_camera"].clone();
    meta["cameras"][0]["color_intrinsics"] =
        read(&folder.join("camera.json"))["intrinsics"].clone();
    std::fs::write(cap.join("capture.json"), meta.to_string()).expect("write");
    let y: Vec<String> = (0..4)
        .map(|i| {
            format!(
                "[{}]",
                (0..4)
                    .map(|j| format!("{:?}", truth["gripper_from_tag"][i][j].as_f64().expect("n")))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
        .collect();
    let cfg = dir.join("pleura.toml");
    std::fs::write(
        &cfg,
        format!("[calibration]\ngripper_from_tag = [{}]\n", y.join(", ")),
    )
    .expect("config");
    let g = &samples["samples"][0]["base_from_gripper"];
    let overlays = dir.join("overlays");
    let check = |extra: &[&std::ffi::OsStr]| {
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "--config".as_ref(),
            cfg.as_os_str(),
            "calibrate".as_ref(),
            "check".as_ref(),
            cap.as_os_str(),
            "--camera".as_ref(),
            "cam0".as_ref(),
            "--out".as_ref(),
            overlays.as_os_str(),
        ];
        args.extend_from_slice(extra);
        pleura(&args)
    };
    let gap = |o: &Output| -> f64 {
        let s = String::from_utf8_lossy(&o.stdout).into_owned();
        let line = s
            .lines()
            .find(|l| l.starts_with("cam0: corners "))
            .unwrap_or_else(|| panic!("no gap in {s}\n{}", String::from_utf8_lossy(&o.stderr)));
        line["cam0: corners ".len()..]
            .split(' ')
            .next()
            .and_then(|v| v.parse().ok())
            .expect("gap")
    };
    let at = pose6(g);
    let ok = check(&["--tcp-pose".as_ref(), at.as_ref()]);
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // The rendered corners and the detector agree to a fraction of a pixel.
    assert!(gap(&ok) < 0.5, "{}", String::from_utf8_lossy(&ok.stdout));
    assert!(overlays.join("cam0_check.png").is_file());
    // Against a calibration file (the truth has both transforms).
    let file = folder.join("truth.json");
    let ok = check(&[
        "--tcp-pose".as_ref(),
        at.as_ref(),
        "--calibration".as_ref(),
        file.as_os_str(),
    ]);
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(gap(&ok) < 0.5);
    // The arm was 1 cm elsewhere than said: the corners no longer meet.
    let mut moved: Vec<f64> = at.split(',').map(|v| v.parse().expect("n")).collect();
    moved[0] += 0.01;
    let moved = moved
        .iter()
        .map(|v| format!("{v:?}"))
        .collect::<Vec<_>>()
        .join(",");
    let bad = check(&["--tcp-pose".as_ref(), moved.as_ref()]);
    assert_eq!(
        bad.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&bad.stdout)
    );
    assert!(gap(&bad) > 5.0);
    assert!(String::from_utf8_lossy(&bad.stdout).contains("drifted"));
    // A capture does not say where the arm was: refused, with the fix.
    let none = check(&[]);
    assert_eq!(none.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&none.stderr).contains("--tcp-pose"));
    let garbled = check(&["--tcp-pose".as_ref(), "1,2,nan".as_ref()]);
    assert_eq!(garbled.status.code(), Some(64));
}

/// `calibrate run` moves the tag through the space a patient lies in: it
/// is refused without the operator's `--no-patient`, and a plan with a
/// pose whose tag could reach below `[calibration] floor_z_m` is refused
/// before anything moves; `calibrate plan` keeps every pose's tag
/// assembly above the floor, a higher floor included.
#[test]
fn a_calibration_run_needs_the_confirmation_and_stays_above_the_floor() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let work = tmp("floor");
    std::fs::create_dir_all(&work).expect("dir");
    let run = |extra: &[&str], env: &[(&str, &str)], out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_pleura"));
        c.current_dir(&repo)
            .env("PLEURA__ROBOT__DRIVER", "sim")
            .env("PLEURA__SERVER__LISTEN", "127.0.0.1:0")
            .args(["calibrate", "run", "--camera", "cam0", "--out"])
            .arg(out)
            .args(extra);
        for (k, v) in env {
            c.env(k, v);
        }
        c.output().expect("pleura runs")
    };
    // No confirmation: refused as a usage error, nothing written.
    let out = work.join("unconfirmed");
    let o = run(&[], &[], &out);
    assert_eq!(
        o.status.code(),
        Some(64),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--no-patient"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!out.exists(), "nothing is written");
    // The plan, and its poses against the floor (the test's own
    // arithmetic: the farthest tag corner from the flange).
    let plan_for = |floor: f64| -> serde_json::Value {
        let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .current_dir(&repo)
            .env("PLEURA__CALIBRATION__FLOOR_Z_M", floor.to_string())
            .args(["calibrate", "plan", "--camera", "cam0"])
            .output()
            .expect("plan");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).expect("plan json")
    };
    let reach = 0.06 + 0.072 * std::f64::consts::FRAC_1_SQRT_2;
    for floor in [-0.10, 0.0] {
        let plan = plan_for(floor);
        let poses = plan["poses"].as_array().expect("poses");
        assert_eq!(poses.len(), 30, "floor {floor}");
        let lowest = poses
            .iter()
            .map(|p| p["base_from_gripper"][2][3].as_f64().expect("z"))
            .fold(f64::INFINITY, f64::min);
        assert!(
            lowest >= floor + reach,
            "floor {floor}: a gripper at {lowest} m lets the tag below it"
        );
    }
    // A plan made for a lower floor, run under a higher one: refused,
    // naming the pose and the floor, before the arm or the camera is
    // touched.
    let low = plan_for(-0.10);
    let lowest = low["poses"]
        .as_array()
        .expect("poses")
        .iter()
        .map(|p| p["base_from_gripper"][2][3].as_f64().expect("z"))
        .fold(f64::INFINITY, f64::min);
    let file = work.join("plan.json");
    std::fs::write(&file, low.to_string()).expect("plan");
    let floor = format!("{}", lowest - reach + 0.01);
    let out = work.join("below");
    let o = run(
        &["--no-patient", "--plan", file.to_str().expect("utf-8")],
        &[("PLEURA__CALIBRATION__FLOOR_Z_M", &floor)],
        &out,
    );
    assert_eq!(
        o.status.code(),
        Some(65),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("below the calibration floor") && err.contains("Nothing moved"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written");
}

/// The simulated cell's truth for cam0 (the project capture's camera, the
/// nominal tag mount), written to `work/truth.json`.
fn cam0_truth(work: &Path) -> PathBuf {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo.join("sim-fixtures/torso-01/capture.json")).expect("read"),
    )
    .expect("json");
    let truth = work.join("truth.json");
    std::fs::write(
        &truth,
        serde_json::json!({
            "base_from_camera": meta["cameras"][0]["base_from_color"],
            "gripper_from_tag": [[1.0, 0.0, 0.0, 0.06], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        })
        .to_string(),
    )
    .expect("truth");
    truth
}

/// `calibrate run` on the simulated arm through `truth`, into `out`, its
/// STOP on an ephemeral port.
fn sim_run(out: &Path, truth: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pleura"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("PLEURA__ROBOT__DRIVER", "sim")
        .env("PLEURA__SERVER__LISTEN", "127.0.0.1:0")
        .args([
            "calibrate",
            "run",
            "--no-patient",
            "--camera",
            "cam0",
            "--out",
        ])
        .arg(out)
        .arg("--render-truth")
        .arg(truth);
    c
}

/// Ctrl-C (SIGINT), SIGTERM or the operator's STOP from another terminal
/// (`pleura ctl stop` on the address the run prints) during `calibrate
/// run` stops the arm before the process ends: the run says so and exits
/// 130, mid-run.
#[test]
fn an_interrupted_calibration_stops_the_arm_before_it_exits() {
    use std::io::BufRead;
    let work = tmp("interrupt");
    std::fs::create_dir_all(&work).expect("dir");
    let truth = cam0_truth(&work);
    for signal in ["-INT", "-TERM", "ctl stop"] {
        let mut child = sim_run(
            &work.join(format!("run{}", signal.replace(' ', "-"))),
            &truth,
        )
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run");
        // Mid-run: the second pose reached, the third under way.
        let mut lines = std::io::BufReader::new(child.stdout.take().expect("stdout")).lines();
        let mut seen = Vec::new();
        for l in lines.by_ref() {
            let l = l.expect("line");
            let done = l.starts_with("pose 1: reached");
            seen.push(l);
            if done {
                break;
            }
        }
        assert!(
            seen.last()
                .is_some_and(|l| l.starts_with("pose 1: reached")),
            "{seen:?}"
        );
        let t = std::time::Instant::now();
        if signal == "ctl stop" {
            // Where the run takes its STOP, as it printed it.
            let addr = seen
                .iter()
                .find_map(|l| l.strip_prefix("calibrate run: STOP is taken on "))
                .and_then(|l| l.split_whitespace().next())
                .unwrap_or_else(|| panic!("no STOP address in {seen:?}"))
                .to_owned();
            let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
                .args(["ctl", "--connect", &addr, "stop"])
                .output()
                .expect("ctl");
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        } else {
            assert!(Command::new("kill")
                .args([signal, &child.id().to_string()])
                .status()
                .expect("kill")
                .success());
        }
        let rest: Vec<String> = lines.map_while(Result::ok).collect();
        let o = child.wait_with_output().expect("wait");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            t.elapsed().as_secs_f64() < 5.0,
            "{signal}: took {:?}",
            t.elapsed()
        );
        assert_eq!(o.status.code(), Some(130), "{signal}: {err}");
        assert!(
            err.contains("interrupted: the arm was stopped and is at rest"),
            "{signal}: {err}"
        );
        if signal == "ctl stop" {
            assert!(err.contains("STOP from 127.0.0.1:"), "{err}");
        }
        // It went no further: no pose after the one under way was reached.
        assert!(
            rest.iter().filter(|l| l.contains(": reached")).count() <= 1,
            "{signal}: {rest:?}"
        );
    }
}

/// Samples are written as they are taken: a run stopped mid-way keeps
/// them, and `--resume` goes on at the next pose to a solved calibration.
#[test]
fn an_interrupted_calibration_resumes_where_it_stopped() {
    use std::io::BufRead;
    let work = tmp("resume");
    std::fs::create_dir_all(&work).expect("dir");
    let truth = cam0_truth(&work);
    let out = work.join("run");
    let cmd = |resume: bool| {
        let mut c = sim_run(&out, &truth);
        c.env("PLEURA__CALIBRATION__SAMPLES", "10");
        if resume {
            c.arg("--resume");
        }
        c
    };
    let mut child = cmd(false)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run");
    let lines = std::io::BufReader::new(child.stdout.take().expect("stdout")).lines();
    for l in lines {
        if l.expect("line").starts_with("pose 2: reached") {
            break;
        }
    }
    assert!(Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill")
        .success());
    let o = child.wait_with_output().expect("wait");
    assert_eq!(
        o.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let kept = |f: &str| -> usize {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(f)).expect(f)).expect("json");
        v["samples"].as_array().expect("samples").len()
    };
    let taken = kept("samples.json");
    assert!((3..10).contains(&taken), "{taken} samples kept");
    assert!(!out.join("calibration.json").exists());
    // Without --resume the folder is refused (nothing is overwritten).
    let o = cmd(false).output().expect("run");
    assert_eq!(
        o.status.code(),
        Some(64),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(kept("samples.json"), taken);
    // With it, on from the next pose to the end, solved.
    let o = cmd(true).output().expect("run");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        text.contains(&format!("resuming at pose {taken} of 10")),
        "{text}"
    );
    assert!(!text.contains("pose 0: reached"), "{text}");
    assert_eq!(kept("samples.json"), 10);
    assert!(out.join("calibration.json").is_file());
}

/// The fake UR controller's ports are fixed: its runs in this binary take
/// turns.
static FAKE_UR: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A calibration leg that meets something (a body below a plane the first
/// descending leg crosses, 2 N/mm) is stopped by the controller's own
/// contact detection at its 10 N, well before the host's 30 N force limit,
/// on the in-process simulator and through the real `ur_rtde` on the fake
/// UR controller: the run fails at that pose, saying who detected it, and
/// reaches no pose after.
#[test]
fn a_calibration_leg_that_meets_something_is_stopped_by_the_controller() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let work = tmp("contact");
    std::fs::create_dir_all(&work).expect("dir");
    let truth = cam0_truth(&work);
    let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
        .current_dir(&repo)
        .args(["calibrate", "plan", "--camera", "cam0"])
        .output()
        .expect("plan");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let plan: serde_json::Value = serde_json::from_slice(&o.stdout).expect("plan json");
    let z: Vec<f64> = plan["poses"]
        .as_array()
        .expect("poses")
        .iter()
        .map(|p| p["base_from_gripper"][2][3].as_f64().expect("z"))
        .collect();
    // The simulated arm starts at z = 0.3 m; the legs run at the higher of
    // two poses' heights. The first pose well below everything before it
    // is the first whose descent crosses a plane 15 mm above it.
    let mut above = 0.3_f64;
    let (hit, plane) = z
        .iter()
        .enumerate()
        .find_map(|(i, &zi)| {
            let found = zi + 0.03 < above;
            above = above.min(zi);
            found.then_some((i, zi + 0.015))
        })
        .expect("a descending pose");
    let cfg = work.join("pleura.toml");
    std::fs::write(
        &cfg,
        format!(
            "[robot.sim.faults.contact]\nsurface_point = [0.3, 0.0, {plane}]\nnormal = [0.0, 0.0, 1.0]\nstiffness_n_per_m = 2000.0\n"
        ),
    )
    .expect("config");
    let drivers: &[&str] = if cfg!(feature = "ur-rtde") {
        &["sim", "fake-ur"]
    } else {
        &["sim"]
    };
    for driver in drivers {
        let _turn = (*driver == "fake-ur").then(|| {
            FAKE_UR
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
        });
        let out = work.join(driver);
        let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .current_dir(&repo)
            .arg("--config")
            .arg(&cfg)
            .env("PLEURA__ROBOT__DRIVER", driver)
            .env("PLEURA__ROBOT__UR_RTDE__WATCHDOG_HZ", "2.0")
            .env("PLEURA__SERVER__LISTEN", "127.0.0.1:0")
            .args([
                "calibrate",
                "run",
                "--no-patient",
                "--camera",
                "cam0",
                "--out",
            ])
            .arg(&out)
            .arg("--render-truth")
            .arg(&truth)
            .output()
            .expect("run");
        let (stdout, err) = (
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr),
        );
        assert!(!o.status.success(), "{driver}: {stdout}\n{err}");
        let line = err
            .lines()
            .find(|l| {
                l.contains(&format!(
                    "pose {hit}: contact detected by the controller at "
                ))
            })
            .unwrap_or_else(|| panic!("{driver}: no controller contact at pose {hit}:\n{err}"));
        let force: f64 = line
            .split("controller at ")
            .nth(1)
            .and_then(|s| s.split(" N").next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{driver}: no force in {line}"));
        // The peak the host read along the leg: something was met, and
        // the controller stopped it near its 10 N, before the host's 30 N
        // limit (the host samples the 500 Hz stream, so the peak it saw
        // may be a little under the controller's threshold).
        assert!(
            force > 1.0 && force < 30.0,
            "{driver}: {force} N: the controller's 10 N, not the host's 30 N limit"
        );
        // Nothing after the pose it met something on.
        for l in stdout.lines() {
            if let Some(n) = l
                .strip_prefix("pose ")
                .and_then(|r| r.split(':').next())
                .and_then(|n| n.parse::<usize>().ok())
            {
                assert!(n < hit, "{driver}: {l} after the contact at pose {hit}");
            }
        }
    }
}
