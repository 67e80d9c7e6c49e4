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
        assert_eq!(g.color.rgb, w.color.rgb, "{} colour", w.meta.name);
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
