//! `pleura capture` through the real librealsense playing recordings of
//! sim-fixtures/torso-01 (`scripts/make_recordings.py`): the folder it writes
//! reproduces the fixture, and `pleura localize` on it places the fixture's
//! targets (within the fixture's own truth tolerance, and as on the
//! original). `cargo test --features realsense -- realsense playback
//! recording` selects these.
#![cfg(feature = "realsense")]

#[allow(dead_code)]
#[path = "../drivers/camera/tests/common/recordings.rs"]
mod recordings;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The live calibration test runs alone (write); the others share (read).
static ALONE: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn pleura(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .env_remove("PLEURA_LOG")
        .output()
        .expect("run pleura")
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pleura-rscap-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn matrix(m: &[[f64; 4]; 4]) -> String {
    let rows: Vec<String> = m
        .iter()
        .map(|r| {
            format!(
                "[{}]",
                r.iter()
                    .map(|v| format!("{v:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
        .collect();
    format!("[{}]", rows.join(", "))
}

/// A config whose [[cameras]] play `rec`, calibrated as the fixture.
fn config(
    dir: &Path,
    rec: &recordings::Recordings,
    fixture: &pleura_camera::Capture,
    extra: &str,
) -> PathBuf {
    use std::fmt::Write as _;
    let mut text = String::from("[daemon]\nmax_camera_skew_ms = 200.0\n");
    for v in &fixture.views {
        let (serial, file) = &rec.cameras[&v.meta.name];
        let _ = write!(
            text,
            "\n[[cameras]]\nname = \"{}\"\nserial = \"{serial}\"\nplayback = \"{}\"\nloop_playback = true\nsettle_frames = 2\nframe_timeout_ms = 2000\nbase_from_color = {}\n{extra}",
            v.meta.name,
            file.display(),
            matrix(&v.meta.base_from_color)
        );
    }
    let p = dir.join("cameras.toml");
    std::fs::write(&p, text).expect("write config");
    p
}

fn targets(out: &Output) -> serde_json::Value {
    ok(out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    v["targets"].clone()
}

fn v3(v: &serde_json::Value) -> [f64; 3] {
    let a = v.as_array().expect("array");
    [0, 1, 2].map(|i| a[i].as_f64().expect("number"))
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

#[test]
fn playback_capture_command_reproduces_the_fixture_and_its_targets() {
    let _shared = ALONE
        .read()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let torso = recordings::torso();
    let Some(rec) = recordings::make("capture", &torso, &["--frames", "20"]) else {
        return;
    };
    let fixture = pleura_camera::read_capture(&torso).expect("fixture");
    let dir = tmp("cmd");
    let cfg = config(&dir, &rec, &fixture, "");
    let out_dir = dir.join("captured");
    ok(&pleura(&[
        "--config".as_ref(),
        cfg.as_os_str(),
        "capture".as_ref(),
        "--out".as_ref(),
        out_dir.as_os_str(),
        "--posture".as_ref(),
        "unknown".as_ref(),
    ]));
    let got = pleura_camera::read_capture(&out_dir).expect("the written capture reads");
    assert_eq!(got.views.len(), 2);
    for (g, w) in got.views.iter().zip(&fixture.views) {
        assert_eq!(g.meta.name, w.meta.name);
        assert_eq!(g.depth.raw, w.depth.raw, "{} depth", w.meta.name);
        assert!(g.color.is_some(), "{} colour decoded", w.meta.name);
        assert_eq!(g.color, w.color, "{} colour", w.meta.name);
        assert_eq!(g.meta.base_from_color, w.meta.base_from_color);
        assert!((g.meta.color_intrinsics.fx - w.meta.color_intrinsics.fx).abs() < 1e-3);
        assert_eq!(
            g.meta.serial.as_deref(),
            Some(rec.cameras[&w.meta.name].0.as_str())
        );
        let d = g.meta.device.as_ref().expect("device record written");
        assert_eq!(d.firmware, "5.16.0.1");
    }
    // A second capture into the same folder is refused (nothing lost).
    let again = pleura(&[
        "--config".as_ref(),
        cfg.as_os_str(),
        "capture".as_ref(),
        "--out".as_ref(),
        out_dir.as_os_str(),
    ]);
    assert_eq!(
        again.status.code(),
        Some(64),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    // The keypoints belong to the images, which are the fixture's.
    std::fs::copy(torso.join("keypoints.json"), out_dir.join("keypoints.json")).expect("keypoints");
    let ours = targets(&pleura(&[
        "localize".as_ref(),
        "--json".as_ref(),
        out_dir.as_os_str(),
    ]));
    let theirs = targets(&pleura(&[
        "localize".as_ref(),
        "--json".as_ref(),
        torso.as_os_str(),
    ]));
    let truth = fixture.truth.expect("truth.json");
    for (name, t) in &truth.targets {
        let a = &ours[name];
        assert_eq!(a["usable"], true, "{name}: {a}");
        let p = v3(&a["position_in_base"]);
        // The fixture's own tolerance (tests/sim_fixture.rs): 0.5 mm.
        assert!(
            dist(p, t.position_in_base) < 0.5e-3,
            "{name}: {:?} vs truth {:?}",
            p,
            t.position_in_base
        );
        // Through librealsense the intrinsics are f32: the targets move by
        // far less than a micrometre.
        let q = v3(&theirs[name]["position_in_base"]);
        assert!(
            dist(p, q) < 1e-5,
            "{name}: {p:?} vs {q:?} from the original"
        );
    }
}

#[test]
fn realsense_capture_refuses_a_missing_device_and_an_empty_config() {
    let _shared = ALONE
        .read()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = tmp("missing");
    let cfg = dir.join("c.toml");
    std::fs::write(
        &cfg,
        "[[cameras]]\nname = \"cam0\"\nserial = \"000000000000\"\nbase_from_color = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n",
    )
    .expect("write");
    let out = pleura(&[
        "--config".as_ref(),
        cfg.as_os_str(),
        "capture".as_ref(),
        "--out".as_ref(),
        dir.join("o").as_os_str(),
    ]);
    assert_eq!(
        out.status.code(),
        Some(69),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not_found") && err.contains("000000000000"),
        "{err}"
    );
    assert!(!dir.join("o").exists(), "nothing written on failure");
    let none = dir.join("none.toml");
    std::fs::write(&none, "").expect("write");
    let out = pleura(&[
        "--config".as_ref(),
        none.as_os_str(),
        "capture".as_ref(),
        "--out".as_ref(),
        dir.join("o").as_os_str(),
    ]);
    assert_eq!(out.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no [[cameras]]"));
    let out = pleura(&["cameras".as_ref(), "--json".as_ref()]);
    ok(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(v.is_array(), "{v}");
}

/// `calibrate check` and `calibrate run` on a live camera: the real
/// librealsense playing a recording whose colour frames show the tag where
/// a known cell puts it with the arm at one pose (rendered by `calibrate
/// run --render-truth`), the in-process arm.
#[cfg(feature = "apriltag")]
mod calibrate_live {
    use super::{matrix, ok, recordings, tmp};
    use std::path::Path;
    use std::process::{Command, Output};

    fn read(p: &Path) -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
    }

    fn arm_cmd(cfg: Option<&Path>) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_pleura"));
        c.current_dir(recordings::repo())
            .env_remove("PLEURA_LOG")
            .env("PLEURA__ROBOT__DRIVER", "sim")
            .env("PLEURA__SERVER__LISTEN", "127.0.0.1:0")
            .env("PLEURA__MOTION__ENVELOPE__TRANSIT_SPEED_MPS", "0.25")
            .env("PLEURA__MOTION__ENVELOPE__MAX_SPEED_MPS", "0.25")
            .env("PLEURA__MOTION__APPROACH__TRANSIT_ACCEL_MPS2", "0.5");
        if let Some(cfg) = cfg {
            c.arg("--config").arg(cfg);
        }
        c
    }

    fn m4(v: &serde_json::Value) -> [[f64; 4]; 4] {
        serde_json::from_value(v.clone()).expect("4x4")
    }

    fn pose6(m: &[[f64; 4]; 4]) -> String {
        let r = nalgebra::Rotation3::from_matrix(&nalgebra::Matrix3::from_fn(|i, j| m[i][j]));
        let v = r.scaled_axis();
        format!(
            "[{:?}, {:?}, {:?}, {:?}, {:?}, {:?}]",
            m[0][3], m[1][3], m[2][3], v.x, v.y, v.z
        )
    }

    fn gap(o: &Output) -> f64 {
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
    }

    #[test]
    fn live_check_and_run_read_the_camera_through_librealsense() {
        // Alone in this binary: its run holds the fake controller's 10 Hz
        // watchdog through 300 ms settles, which a starved host would trip.
        let _alone = super::ALONE
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let torso = recordings::torso();
        if recordings::python().is_none() {
            return; // (it said why)
        }
        let dir = tmp("calib-live");
        let meta = read(&torso.join("capture.json"));
        let bfc = m4(&meta["cameras"][0]["base_from_color"]);
        // A three-pose plan for cam0's placement, and the tag rendered at
        // its first pose through the true cell.
        let plan = dir.join("plan.json");
        ok(&arm_cmd(None)
            .args(["calibrate", "plan", "--camera", "cam0", "--out"])
            .arg(&plan)
            .output()
            .expect("plan"));
        let mut p = read(&plan);
        p["poses"].as_array_mut().expect("poses").truncate(3);
        std::fs::write(&plan, p.to_string()).expect("write");
        // The nominal mount ([calibration] gripper_from_tag) and the true
        // one, 3° and a few mm off it: what a calibration solves for.
        let nominal = [
            [1.0, 0.0, 0.0, 0.06],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let (c, s) = (3f64.to_radians().cos(), 3f64.to_radians().sin());
        let y = [
            [c, -s, 0.0, 0.064],
            [s, c, 0.0, -0.004],
            [0.0, 0.0, 1.0, 0.003],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let truth = dir.join("truth.json");
        std::fs::write(
            &truth,
            serde_json::json!({"base_from_camera": bfc, "gripper_from_tag": y}).to_string(),
        )
        .expect("truth");
        let rendered = dir.join("rendered");
        let _ = arm_cmd(None)
            .args([
                "calibrate",
                "run",
                "--no-patient",
                "--camera",
                "cam0",
                "--settle-ms",
                "0",
                "--plan",
            ])
            .arg(&plan)
            .arg("--render-truth")
            .arg(&truth)
            .arg("--out")
            .arg(&rendered)
            .output()
            .expect("render");
        let first = read(&rendered.join("samples.json"))["samples"][0].clone();
        let at = m4(&first["base_from_gripper"]);
        // A capture showing it, recorded as a D415 would stream it.
        let cap = dir.join("capture");
        std::fs::create_dir_all(&cap).expect("dir");
        for f in std::fs::read_dir(&torso).expect("torso") {
            let f = f.expect("entry").path();
            std::fs::copy(&f, cap.join(f.file_name().expect("name"))).expect("copy");
        }
        std::fs::copy(
            rendered.join(first["image"].as_str().expect("image")),
            cap.join("cam0_color.png"),
        )
        .expect("copy");
        let rec = recordings::make("calib-tag", &cap, &["--frames", "10"]).expect("recordings");
        let (serial, file) = &rec.cameras["cam0"];
        // The camera's calibration file, as `solve --out` writes it: the
        // solved mount beside base_from_color; the configuration keeps the
        // nominal one.
        let solved = dir.join("cam0-calibration.json");
        std::fs::write(
            &solved,
            serde_json::json!({"base_from_color": bfc, "base_from_camera": bfc, "gripper_from_tag": y, "camera_serial": serial}).to_string(),
        )
        .expect("calibration");
        let camera = format!(
            "[calibration]\ngripper_from_tag = {}\n\n[[cameras]]\nname = \"cam0\"\nserial = \"{serial}\"\nplayback = \"{}\"\nloop_playback = true\nsettle_frames = 2\nframe_timeout_ms = 2000\ncalibration = \"{}\"\n",
            matrix(&nominal),
            file.display(),
            solved.display()
        );
        // The arm held where the tag was rendered: the live check sees the
        // corners where the calibration puts them.
        let held = dir.join("held.toml");
        std::fs::write(
            &held,
            format!("[robot.sim]\nstart_pose = {}\n\n{camera}", pose6(&at)),
        )
        .expect("config");
        let overlays = dir.join("overlays");
        let out = arm_cmd(Some(&held))
            .args(["calibrate", "check", "--camera", "cam0", "--out"])
            .arg(&overlays)
            .output()
            .expect("check");
        assert_eq!(
            out.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(gap(&out) < 0.5, "{}", String::from_utf8_lossy(&out.stdout));
        assert!(overlays.join("cam0_check.png").is_file());
        // The same view against a calibration 1 cm off: drift, exit 3.
        let mut off = bfc;
        off[1][3] += 0.01;
        let drifted = dir.join("drifted.json");
        std::fs::write(
            &drifted,
            serde_json::json!({"base_from_camera": off, "gripper_from_tag": y}).to_string(),
        )
        .expect("write");
        let out = arm_cmd(Some(&held))
            .args(["calibrate", "check", "--camera", "cam0", "--calibration"])
            .arg(&drifted)
            .arg("--out")
            .arg(&overlays)
            .output()
            .expect("check");
        assert_eq!(
            out.status.code(),
            Some(3),
            "{}",
            String::from_utf8_lossy(&out.stdout)
        );
        assert!(gap(&out) > 5.0);
        // The arm moves through the plan while the camera's view never
        // changes (a tag that does not ride on the gripper): every image
        // is taken from the stream, and the solve refuses the motion.
        let moving = dir.join("moving.toml");
        std::fs::write(&moving, &camera).expect("config");
        // Through the fake UR controller and the real ur_rtde when built
        // with them: its watchdog (10 Hz) stops the program unless the arm
        // is read while each view is taken (300 ms of settling, then the
        // view) — a run that paused the reads failed at pose 1.
        let run = dir.join("run");
        let driver = if cfg!(feature = "ur-rtde") {
            "fake-ur"
        } else {
            "sim"
        };
        let out = arm_cmd(Some(&moving))
            .env("PLEURA__ROBOT__DRIVER", driver)
            .args([
                "calibrate",
                "run",
                "--no-patient",
                "--camera",
                "cam0",
                "--settle-ms",
                "300",
                "--plan",
            ])
            .arg(&plan)
            .arg("--out")
            .arg(&run)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(65), "{err}");
        assert!(err.contains("the gripper must turn"), "{err}");
        for i in 0..3 {
            assert!(run.join(format!("{i:03}.png")).is_file());
        }
        assert!(!run.join("truth.json").exists(), "a live run has no truth");
        let cam = read(&run.join("camera.json"));
        assert_eq!(cam["serial"].as_str(), Some(serial.as_str()));
        // The device's own intrinsics (librealsense carries them as f32).
        let (got, want) = (&cam["intrinsics"], &meta["cameras"][0]["color_intrinsics"]);
        for k in ["fx", "fy", "cx", "cy"] {
            let (g, w) = (got[k].as_f64().expect(k), want[k].as_f64().expect(k));
            assert!((g - w).abs() < 1e-4, "{k}: {g} vs {w}");
        }
        assert_eq!(
            (&got["width"], &got["height"]),
            (&want["width"], &want["height"])
        );
        // A camera the configuration does not have cannot be read live.
        let out = arm_cmd(Some(&moving))
            .args([
                "calibrate",
                "run",
                "--no-patient",
                "--camera",
                "cam1",
                "--out",
            ])
            .arg(dir.join("none"))
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(64));
    }
}
