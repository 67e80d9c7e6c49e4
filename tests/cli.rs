//! Black-box tests of the `pleura` binary: JSON contract, exit codes,
//! overlays, bad input.

mod common;

use std::path::PathBuf;
use std::process::Command;

fn pleura() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pleura"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pleura-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

#[test]
fn localize_json_has_the_stable_fields() {
    let out_dir = tmp("overlay");
    let out = pleura()
        .args(["localize", "--json", "--overlay"])
        .arg(&out_dir)
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["mode"], "default");
    for k in ["right_shoulder", "left_shoulder", "right_hip", "left_hip"] {
        assert_eq!(
            v["keypoints_in_base"][k].as_array().map(Vec::len),
            Some(3),
            "{k}"
        );
    }
    let t1 = &v["targets"]["T1"];
    assert_eq!(t1["ok"], true);
    for f in ["position_before_nn", "position_in_base", "normal_in_base"] {
        assert_eq!(t1[f].as_array().map(Vec::len), Some(3), "{f}");
    }
    assert_eq!(t1["probe_pose"].as_array().map(Vec::len), Some(6));
    assert!(t1["nn_xy_distance_m"].is_f64() && t1["warnings"].is_array());
    assert!(v["timing_ms"]["total"].as_f64().expect("total") > 0.0);
    for cam in ["cam0", "cam1"] {
        assert!(out_dir.join(format!("{cam}_overlay.png")).is_file());
    }
}

#[test]
fn paper_mode_from_the_command_line() {
    let out = pleura()
        .args(["localize", "--json", "--mode", "paper"])
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["mode"], "paper");
    assert!(
        v["targets"].get("T1L").is_none(),
        "paper mode computes T1, T2, T4 only"
    );
}

#[test]
fn refused_target_exits_3_with_the_reason() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let out = pleura().arg("localize").arg(dir).output().expect("runs");
    assert_eq!(out.status.code(), Some(3));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("T4   REFUSED") && text.contains("right_hip"),
        "{text}"
    );
}

#[test]
fn bad_config_exits_64() {
    let d = tmp("cfg");
    let cfg = d.join("bad.toml");
    std::fs::write(&cfg, "[localize.gates]\nmin_confidence = 7\n").expect("write");
    let out = pleura()
        .arg("--config")
        .arg(&cfg)
        .arg("localize")
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&out.stderr).contains("min_confidence"));
    let out = pleura()
        .args(["localize", "--ratios", "/nonexistent/ratios.json"])
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(64));
}

#[test]
fn shipped_config_runs() {
    let out = pleura()
        .arg("--config")
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/pleura.toml"))
        .arg("localize")
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn malformed_capture_exits_65_naming_file_and_field() {
    let d = tmp("badcap");
    let src = common::sim_fixture("torso-01");
    for f in [
        "cam0_color.png",
        "cam0_depth.png",
        "cam1_color.png",
        "cam1_depth.png",
        "keypoints.json",
    ] {
        std::fs::copy(src.join(f), d.join(f)).expect("copy");
    }
    let text = std::fs::read_to_string(src.join("capture.json")).expect("read");
    std::fs::write(
        d.join("capture.json"),
        text.replace("\"fx\": 613.", "\"fx\": -613."),
    )
    .expect("write");
    let out = pleura().arg("localize").arg(&d).output().expect("runs");
    assert_eq!(out.status.code(), Some(65));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("capture.json") && err.contains("cameras[0].color_intrinsics.fx"),
        "{err}"
    );
    // A folder that is not a capture at all.
    let out = pleura()
        .arg("localize")
        .arg(tmp("empty"))
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(65));
    assert!(String::from_utf8_lossy(&out.stderr).contains("capture.json"));
}

#[test]
fn bench_prints_median_and_memory() {
    let out = pleura()
        .args(["bench", "--runs", "2"])
        .arg(common::sim_fixture("torso-01"))
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("median") && text.contains("peak RSS"),
        "{text}"
    );
}
