//! Black-box tests of the `pleura` binary: JSON contract, exit codes,
//! overlays, bad input.

mod common;

use std::ffi::{OsStr, OsString};
use std::path::PathBuf;
use std::process::{Command, Output};

/// Run `pleura` with these arguments.
fn pleura<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .output()
        .expect("pleura runs")
}

fn assert_exit(out: &Output, code: i32) {
    assert_eq!(
        out.status.code(),
        Some(code),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn sim() -> PathBuf {
    common::sim_fixture("torso-01")
}

/// Copy these files of one capture folder into another.
fn copy_files(src: &std::path::Path, dst: &std::path::Path, files: &[&str]) {
    for f in files {
        std::fs::copy(src.join(f), dst.join(f)).expect("copy");
    }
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
    let out = pleura([
        OsStr::new("localize"),
        OsStr::new("--json"),
        OsStr::new("--overlay"),
        out_dir.as_os_str(),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 0);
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
    assert_eq!(t1["usable"], true);
    assert_eq!(t1["refusals"], serde_json::json!([]));
    assert_eq!(t1["name"], "T1");
    // A replay folder has no capture time: nothing may move on it.
    assert!(t1["captured_at_s"].is_null());
    for f in ["position_before_nn", "position_in_base", "normal_in_base"] {
        assert_eq!(t1[f].as_array().map(Vec::len), Some(3), "{f}");
    }
    assert_eq!(t1["probe_pose"].as_array().map(Vec::len), Some(6));
    assert!(t1["nn_xy_distance_m"].is_f64() && t1["warnings"].is_array());
    assert!(v["timing_ms"]["total"].as_f64().expect("total") > 0.0);
    for cam in ["cam0", "cam1"] {
        assert!(out_dir.join(format!("{cam}_overlay.png")).is_file());
        assert!(out_dir.join(format!("{cam}_depth_on_color.png")).is_file());
    }
}

#[test]
fn paper_mode_from_the_command_line() {
    let out = pleura([
        OsStr::new("localize"),
        OsStr::new("--json"),
        OsStr::new("--mode"),
        OsStr::new("paper"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 0);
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
    let out = pleura([OsStr::new("localize"), dir.as_os_str()]);
    assert_exit(&out, 3);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("T4   REFUSED") && text.contains("right_hip"),
        "{text}"
    );
}

#[test]
fn bad_config_exits_64() {
    let cfg = tmp("cfg").join("bad.toml");
    std::fs::write(&cfg, "[localize.gates]\nmin_confidence = 7\n").expect("write");
    let out = pleura([
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("localize"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 64);
    assert!(String::from_utf8_lossy(&out.stderr).contains("min_confidence"));
    // The arm's section too: refused with the key named, never a panic.
    for (bad, key) in [
        ("[robot.ur_rtde]\nfrequency_hz = 0.0\n", "frequency_hz"),
        ("[robot.sim]\ncycle_s = nan\n", "cycle_s"),
        ("[robot]\ndriver = \"ur10\"\n", "driver"),
    ] {
        std::fs::write(&cfg, bad).expect("write");
        let out = pleura([
            OsStr::new("--config"),
            cfg.as_os_str(),
            OsStr::new("localize"),
            sim().as_os_str(),
        ]);
        assert_exit(&out, 64);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(key) && !err.contains("panicked"),
            "{bad}: {err}"
        );
    }
    let out = pleura([
        OsStr::new("localize"),
        OsStr::new("--ratios"),
        OsStr::new("/nonexistent/ratios.json"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 64);
}

#[test]
fn shipped_config_and_ratios_file_are_used() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let out = pleura([
        OsStr::new("--config"),
        root.join("config/pleura.toml").as_os_str(),
        OsStr::new("localize"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 0);
    // A ratios file changes where the targets go.
    let ratios = tmp("ratios").join("r.toml");
    std::fs::write(
        &ratios,
        "T1 = [0.25, 0.2]\nT2 = [0.3, 0.55]\nT4 = [0.35, 0.1]\n",
    )
    .expect("write");
    let sim_dir = sim();
    let json = |extra: &[&OsStr]| -> serde_json::Value {
        let mut args = vec![OsStr::new("localize"), OsStr::new("--json")];
        args.extend_from_slice(extra);
        args.push(sim_dir.as_os_str());
        serde_json::from_slice(&pleura(args).stdout).expect("json")
    };
    let base = json(&[]);
    let moved = json(&[OsStr::new("--ratios"), ratios.as_os_str()]);
    assert_eq!(
        moved["targets"]["T1"]["ratios"],
        serde_json::json!([0.25, 0.2])
    );
    assert_ne!(
        base["targets"]["T1"]["position_in_base"],
        moved["targets"]["T1"]["position_in_base"]
    );
    assert_eq!(
        base["targets"]["T2"]["position_in_base"],
        moved["targets"]["T2"]["position_in_base"]
    );
}

#[test]
fn malformed_capture_exits_65_naming_file_and_field() {
    let d = tmp("badcap");
    let src = sim();
    copy_files(
        &src,
        &d,
        &[
            "cam0_color.png",
            "cam0_depth.png",
            "cam1_color.png",
            "cam1_depth.png",
            "keypoints.json",
        ],
    );
    let text = std::fs::read_to_string(src.join("capture.json")).expect("read");
    std::fs::write(
        d.join("capture.json"),
        text.replace("\"fx\": 613.", "\"fx\": -613."),
    )
    .expect("write");
    let out = pleura([OsStr::new("localize"), d.as_os_str()]);
    assert_exit(&out, 65);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("capture.json") && err.contains("cameras[0].color_intrinsics.fx"),
        "{err}"
    );
    // A folder that is not a capture at all.
    let out = pleura([OsStr::new("localize"), tmp("empty").as_os_str()]);
    assert_exit(&out, 65);
    assert!(String::from_utf8_lossy(&out.stderr).contains("capture.json"));
}

/// Localizing with the capture's keypoints and no overlay reads no colour
/// pixel, but still checks every colour file's integrity as far as its
/// format carries one: a PNG with a byte changed is refused by name (its
/// CRC), as decoding it for an overlay refuses it; a JPEG whose pixel
/// stream is cut (its end marker kept: JPEG has no checksum, and the
/// strict decoder accepts this one too) is not read, and the answer is
/// the intact capture's.
#[test]
fn localize_without_colour_pixels_and_with_them() {
    let d = tmp("cutcolour");
    let src = sim();
    copy_files(
        &src,
        &d,
        &[
            "capture.json",
            "cam0_color.png",
            "cam0_depth.png",
            "cam1_depth.png",
            "keypoints.json",
        ],
    );
    let mut png = std::fs::read(src.join("cam1_color.png")).expect("read");
    let i = png.len() / 2;
    png[i] ^= 0x01;
    std::fs::write(d.join("cam1_color.png"), &png).expect("write");
    let out = pleura([OsStr::new("localize"), d.as_os_str()]);
    assert_exit(&out, 65);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cam1_color.png") && err.contains("CRC"),
        "{err}"
    );
    // The same image as a JPEG, its pixel stream cut to 60 %.
    let rgb = image::open(src.join("cam1_color.png"))
        .expect("decodes")
        .to_rgb8();
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 90)
        .encode_image(&rgb)
        .expect("jpeg");
    let cut = [&jpg[..jpg.len() * 6 / 10], &[0xFF, 0xD9][..]].concat();
    std::fs::write(d.join("cam1_color.png"), &cut).expect("write");
    let targets = |dir: &std::path::Path| {
        let out = pleura([
            OsStr::new("localize"),
            dir.as_os_str(),
            OsStr::new("--json"),
        ]);
        assert!(matches!(out.status.code(), Some(0 | 3)), "{out:?}");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        v["targets"].clone()
    };
    assert_eq!(targets(&d), targets(&src));
    // With an overlay the colour is decoded: the changed PNG is refused
    // there too, by name.
    std::fs::write(d.join("cam1_color.png"), &png).expect("write");
    let out = pleura([
        OsStr::new("localize"),
        d.as_os_str(),
        OsStr::new("--overlay"),
        tmp("cutcolour-overlay").as_os_str(),
    ]);
    assert_exit(&out, 65);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("cam1_color.png"),
        "{out:?}"
    );
}

#[test]
fn bench_prints_median_and_memory() {
    let out = pleura([
        OsStr::new("bench"),
        OsStr::new("--runs"),
        OsStr::new("2"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 0);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("median") && text.contains("peak RSS"),
        "{text}"
    );
}

#[test]
fn synth_fit_eval_round_trip_with_bad_captures_skipped() {
    let d = tmp("synth");
    let set = d.join("set");
    let out = pleura(
        ["synth", "--subjects", "2", "--seed", "5", "--out"]
            .map(OsStr::new)
            .into_iter()
            .chain([set.as_os_str()]),
    );
    assert_exit(&out, 0);
    for case in ["s000-front", "s000-side", "s001-front", "s001-side"] {
        for f in [
            "capture.json",
            "truth.json",
            "keypoints.json",
            "keypoints-vitpose-l.json",
            "keypoints-openpose.json",
            "keypoints-exact.json",
        ] {
            assert!(set.join(case).join(f).is_file(), "{case}/{f} missing");
        }
    }
    // The replay format reads it unchanged.
    let loc = pleura([
        OsStr::new("localize"),
        set.join("s000-front").as_os_str(),
        OsStr::new("--json"),
    ]);
    assert!(
        matches!(loc.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&loc.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&loc.stdout).expect("json");
    assert_eq!(j["posture"], "front");

    // A malformed capture and a truth-less one.
    std::fs::create_dir_all(set.join("broken")).expect("dir");
    std::fs::write(set.join("broken/capture.json"), "{not json").expect("write");
    let nt = set.join("no-truth");
    std::fs::create_dir_all(&nt).expect("dir");
    for f in std::fs::read_dir(set.join("s001-front")).expect("ls") {
        let f = f.expect("entry").path();
        if f.file_name().is_some_and(|n| n != "truth.json") {
            std::fs::copy(&f, nt.join(f.file_name().expect("name"))).expect("copy");
        }
    }
    // Default output goes inside the set (`eval-default-keypoints`); a
    // later run must not take it for a capture.
    let e = set.join("eval-default-keypoints");
    let ev = pleura([OsStr::new("eval"), set.as_os_str()]);
    assert_exit(&ev, 0);
    let stdout = String::from_utf8_lossy(&ev.stdout);
    assert!(stdout.contains("skipped 2 capture(s)"), "{stdout}");
    assert!(
        stdout.contains("broken") && stdout.contains("no truth.json"),
        "{stdout}"
    );
    assert!(
        stdout.contains("leave-one-out over 2 subjects (4 captures, 2 skipped)"),
        "{stdout}"
    );
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(e.join("eval.json")).expect("eval.json"))
            .expect("json");
    assert_eq!(rep["skipped"].as_array().map(Vec::len), Some(2));
    assert_eq!(rep["report"]["folds"].as_array().map(Vec::len), Some(2));
    // Every placed target's distance to the true skin is measured, and
    // default mode places none off the body or on the other side.
    let overall = &rep["report"]["overall"];
    assert_eq!(
        (overall["off_body"].as_u64(), overall["wrong_side"].as_u64()),
        (Some(0), Some(0)),
        "{overall}"
    );
    let scores = rep["report"]["scores"].as_array().expect("scores");
    assert!(
        scores
            .iter()
            .filter(|s| s["ok"] == true)
            .all(|s| s["skin_distance_mm"].as_f64().is_some_and(|d| d <= 10.0)),
        "{scores:?}"
    );
    // The orientation error decomposed: angles on the sphere obey the
    // triangle inequality, so the error (estimate vs truth) lies between
    // the difference and the sum of its two parts (estimate vs the true
    // skin at the placement, the true skin's change from truth to
    // placement) — a check that the parts are measured in one frame.
    for s in scores.iter().filter(|s| s["ok"] == true) {
        let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k}: {s}"));
        let (e, a, b) = (
            f("orientation_error_deg"),
            f("normal_at_placement_deg"),
            f("normal_shift_deg"),
        );
        assert!(e <= a + b + 1e-6 && e >= (a - b).abs() - 1e-6, "{s}");
        assert!(f("normal_at_truth_deg") < 90.0, "{s}");
    }
    // The floor: the oracle's scores on the same targets, every one placed.
    let floor = &rep["report"]["floor"];
    assert_eq!(
        floor["overall"]["cases"], rep["report"]["overall"]["cases"],
        "{floor}"
    );
    assert_eq!(floor["overall"]["placed"], floor["overall"]["cases"]);
    // The oracle misses along the body by at most half a space (~25–30
    // mm), more in 3D where the skin slopes (T4 on the flank): never a
    // whole space (50–60 mm).
    assert!(
        floor["overall"]["position_mm"]["max"]
            .as_f64()
            .is_some_and(|m| m > 0.0 && m < 60.0),
        "{floor}"
    );
    assert!(stdout.contains("the generator's floor"), "{stdout}");
    assert!(stdout.contains("orientation decomposed"), "{stdout}");
    // Given ratios, no fit: one subject is enough.
    let one = pleura([
        OsStr::new("eval"),
        set.join("s000-side").as_os_str(),
        OsStr::new("--no-fit"),
        OsStr::new("--out"),
        d.join("one").as_os_str(),
    ]);
    assert_exit(&one, 0);
    assert!(
        String::from_utf8_lossy(&one.stdout).contains("the given ratios (no fit) over 1 subjects"),
        "{}",
        String::from_utf8_lossy(&one.stdout)
    );
    for png in [
        "success_heatmap.png",
        "position_error.png",
        "orientation_error.png",
        "gt_pixel_error.png",
        "orientation_decomposed.png",
        "position_vs_floor.png",
    ] {
        let img = image::open(e.join(png)).expect("png decodes");
        assert!(img.width() > 100 && img.height() > 100);
        // The same figure as SVG, its text as text.
        let svg = std::fs::read_to_string(e.join(png).with_extension("svg")).expect("svg");
        assert!(svg.starts_with("<svg") && svg.contains("<text"), "{png}");
    }
    // Fit writes a ratios file that localize reads.
    let r = d.join("ratios.json");
    let fit = pleura([
        OsStr::new("fit"),
        set.as_os_str(),
        OsStr::new("--out"),
        r.as_os_str(),
    ]);
    assert_exit(&fit, 0);
    // Still the same two skips: the eval output folder is not a capture.
    assert!(
        String::from_utf8_lossy(&fit.stdout).contains("skipped 2 capture(s)"),
        "{}",
        String::from_utf8_lossy(&fit.stdout)
    );
    let text = std::fs::read_to_string(&r).expect("ratios");
    assert!(pleura::method::RatioSet::parse(&text).is_ok(), "{text}");
    let loc = pleura([
        OsStr::new("localize"),
        set.join("s000-front").as_os_str(),
        OsStr::new("--ratios"),
        r.as_os_str(),
    ]);
    assert!(matches!(loc.status.code(), Some(0 | 3)));
    // An unknown keypoint set: every capture skipped, a data error.
    let none = pleura([
        OsStr::new("eval"),
        set.as_os_str(),
        OsStr::new("--keypoints"),
        OsStr::new("nosuch"),
        OsStr::new("--out"),
        e.as_os_str(),
    ]);
    assert_exit(&none, 65);
    assert!(String::from_utf8_lossy(&none.stdout).contains("keypoints-nosuch.json"));

    // Regressions of the documented exit codes.
    // fit with every truth.json corrupt: 65, and no ratios written.
    let bad = d.join("all-corrupt");
    for case in ["s000-front", "s001-front"] {
        let to = bad.join(case);
        std::fs::create_dir_all(&to).expect("dir");
        for f in std::fs::read_dir(set.join(case)).expect("ls") {
            let f = f.expect("entry").path();
            std::fs::copy(&f, to.join(f.file_name().expect("name"))).expect("copy");
        }
        std::fs::write(to.join("truth.json"), "{corrupt").expect("write");
    }
    let r2 = d.join("ratios-from-nothing.json");
    let fit = pleura([
        OsStr::new("fit"),
        bad.as_os_str(),
        OsStr::new("--out"),
        r2.as_os_str(),
    ]);
    assert_exit(&fit, 65);
    assert!(!r2.exists(), "starting ratios written as if fitted");
    // eval of one subject: leave-one-out would train on nothing.
    let one = d.join("one-subject");
    for case in ["s000-front", "s000-side"] {
        let to = one.join(case);
        std::fs::create_dir_all(&to).expect("dir");
        for f in std::fs::read_dir(set.join(case)).expect("ls") {
            let f = f.expect("entry").path();
            std::fs::copy(&f, to.join(f.file_name().expect("name"))).expect("copy");
        }
    }
    let ev = pleura([OsStr::new("eval"), one.as_os_str()]);
    assert_exit(&ev, 65);
    assert!(String::from_utf8_lossy(&ev.stderr).contains("at least two subjects"));
    // eval --out onto a file: refused before any work.
    let file = d.join("a-file");
    std::fs::write(&file, "x").expect("write");
    let t = std::time::Instant::now();
    let ev = pleura([
        OsStr::new("eval"),
        set.as_os_str(),
        OsStr::new("--out"),
        file.as_os_str(),
    ]);
    assert_exit(&ev, 64);
    assert!(
        t.elapsed() < std::time::Duration::from_secs(5),
        "checked before the work"
    );
}

#[test]
fn the_target_model_is_fitted_scored_and_read_by_localize() {
    let d = tmp("target-model");
    let set = d.join("set");
    let out = pleura(
        ["synth", "--subjects", "3", "--seed", "8", "--out"]
            .map(OsStr::new)
            .into_iter()
            .chain([set.as_os_str()]),
    );
    assert_exit(&out, 0);
    // Fit: a model file that parses, and a report naming every candidate.
    let m = d.join("model.json");
    let fit = pleura([
        OsStr::new("fit"),
        set.as_os_str(),
        OsStr::new("--model-kind"),
        OsStr::new("linear"),
        OsStr::new("--out"),
        m.as_os_str(),
    ]);
    assert_exit(&fit, 0);
    let stdout = String::from_utf8_lossy(&fit.stdout);
    assert!(stdout.contains("target model: linear"), "{stdout}");
    let text = std::fs::read_to_string(&m).expect("model");
    let model = pleura::method::LinearModel::parse(&text).expect("parses");
    let rep: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(m.with_extension("report.json")).expect("report"),
    )
    .expect("json");
    for g in ["T1", "T2", "T4"] {
        // Every subset of the three features: eight feature sets scored.
        let c = rep["fit"]["groups"][g]["candidates"]
            .as_array()
            .expect("candidates");
        let sets: std::collections::BTreeSet<String> =
            c.iter().map(|x| x["features"].to_string()).collect();
        assert_eq!(sets.len(), 8, "{g}: {sets:?}");
    }
    // Localize reads it: every placed target's ratios are the model's on
    // its reported features.
    let loc = pleura([
        OsStr::new("localize"),
        set.join("s001-front").as_os_str(),
        OsStr::new("--json"),
        OsStr::new("--target-model"),
        m.as_os_str(),
    ]);
    assert!(
        matches!(loc.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&loc.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&loc.stdout).expect("json");
    let mut seen = 0;
    for (name, t) in j["targets"].as_object().expect("targets") {
        let Some(f) = t["intermediate"]["features"].as_array() else {
            continue;
        };
        let f: pleura::method::model::Features =
            std::array::from_fn(|k| f[k].as_f64().ok_or_else(|| "missing".to_owned()));
        let g = model.for_target(name).expect("group");
        let e = g.ratios(name.starts_with("T4"), &f).expect("defined");
        let r = [
            t["ratios"][0].as_f64().expect("r1"),
            t["ratios"][1].as_f64().expect("r2"),
        ];
        assert!(
            (r[0] - e.ratios.r1).abs() < 1e-12 && (r[1] - e.ratios.r2).abs() < 1e-12,
            "{name}: {r:?} vs {:?}",
            e.ratios
        );
        seen += 1;
    }
    assert!(seen > 0, "no target reported its features: {j}");
    // Eval by leave-one-out: every fold carries its own model.
    let ev = pleura([
        OsStr::new("eval"),
        set.as_os_str(),
        OsStr::new("--model-kind"),
        OsStr::new("linear"),
    ]);
    assert_exit(&ev, 0);
    assert!(String::from_utf8_lossy(&ev.stdout).contains("target model past two ratios"));
    let e: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(set.join("eval-default-linear-keypoints/eval.json"))
            .expect("eval.json"),
    )
    .expect("json");
    let folds = e["report"]["folds"].as_array().expect("folds");
    assert_eq!(folds.len(), 3);
    assert!(
        folds.iter().all(|f| f["linear"]["T1"]["x1"].is_array()),
        "{folds:?}"
    );
    // And the fitted file scored as given.
    let nf = pleura([
        OsStr::new("eval"),
        set.as_os_str(),
        OsStr::new("--no-fit"),
        OsStr::new("--target-model"),
        m.as_os_str(),
        OsStr::new("--out"),
        d.join("given").as_os_str(),
    ]);
    assert_exit(&nf, 0);
    // Refused: paper mode with the model, a model without --no-fit, a
    // corrupt file (named).
    for args in [
        vec!["fit", "SET", "--model-kind", "linear", "--mode", "paper"],
        vec!["eval", "SET", "--model-kind", "linear", "--mode", "paper"],
        vec!["eval", "SET", "--target-model", "MODEL"],
        vec![
            "localize",
            "CASE",
            "--mode",
            "paper",
            "--target-model",
            "MODEL",
        ],
    ] {
        let args: Vec<OsString> = args
            .iter()
            .map(|a| match *a {
                "SET" => set.clone().into_os_string(),
                "CASE" => set.join("s001-front").into_os_string(),
                "MODEL" => m.clone().into_os_string(),
                x => OsString::from(x),
            })
            .collect();
        let o = pleura(&args);
        assert_exit(&o, 64);
    }
    // The configured file is default mode's: paper mode does not read it
    // (a missing one is no error there), default mode does (and names it).
    let cfg = d.join("c.toml");
    std::fs::write(
        &cfg,
        format!(
            "[localize]\ntarget_model_file = {:?}\n",
            d.join("no-such-model.json").to_string_lossy()
        ),
    )
    .expect("write");
    let case = set.join("s001-front");
    let paper = pleura([
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("localize"),
        case.as_os_str(),
        OsStr::new("--mode"),
        OsStr::new("paper"),
    ]);
    assert!(
        matches!(paper.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&paper.stderr)
    );
    let default = pleura([
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("localize"),
        case.as_os_str(),
    ]);
    assert_exit(&default, 64);
    assert!(String::from_utf8_lossy(&default.stderr).contains("no-such-model.json"));
    let bad = d.join("bad-model.json");
    std::fs::write(&bad, text.replace("\"linear\"", "\"quadratic\"")).expect("write");
    let o = pleura([
        OsStr::new("localize"),
        set.join("s001-front").as_os_str(),
        OsStr::new("--target-model"),
        bad.as_os_str(),
    ]);
    assert_exit(&o, 64);
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad-model.json"));
}

#[test]
fn numbers_out_of_range_are_usage_errors_exit_64() {
    for args in [
        vec![
            "synth",
            "--subjects",
            "2",
            "--first",
            "18446744073709551615",
            "--out",
            "/tmp/x",
        ],
        vec!["synth", "--subjects", "0", "--out", "/tmp/x"],
        vec!["sim-ur", "--seconds", "NaN"],
        vec!["sim-ur", "--seconds", "-1"],
        vec!["bench", "--runs", "0"],
        vec!["eval", "/tmp", "--click-noise-px", "NaN"],
        vec!["bench-eval", "--subjects", "1"],
        vec!["localize", "--no-such-flag"],
    ] {
        let out = pleura(&args);
        assert_exit(&out, 64);
        assert!(
            !String::from_utf8_lossy(&out.stderr).contains("panicked"),
            "{args:?}"
        );
    }
    // The fake controller listens on loopback only unless asked.
    let out = pleura(["sim-ur", "--host", "0.0.0.0", "--seconds", "1"]);
    assert_exit(&out, 64);
    assert!(String::from_utf8_lossy(&out.stderr).contains("loopback"));
    // A fault plan whose time would never fire is refused, naming the key.
    let plan = std::env::temp_dir().join(format!("pleura-cli-{}-plan.toml", std::process::id()));
    std::fs::write(&plan, "protective_stop_at_s = nan\n").expect("write");
    let out = pleura([
        OsStr::new("sim-ur"),
        OsStr::new("--fault-plan"),
        plan.as_os_str(),
        OsStr::new("--seconds"),
        OsStr::new("1"),
    ]);
    assert_exit(&out, 64);
    assert!(String::from_utf8_lossy(&out.stderr).contains("protective_stop_at_s"));
    // Help is not an error.
    assert_exit(&pleura(["--help"]), 0);
}

#[test]
fn bench_eval_reports_stages_and_the_goal() {
    let out = pleura(["bench-eval", "--subjects", "2"]);
    assert_exit(&out, 0);
    let s = String::from_utf8_lossy(&out.stdout);
    for want in [
        "4 captures, 4 usable",
        "render",
        "prepare",
        "fit + LOO",
        "goal 60 s",
    ] {
        assert!(s.contains(want), "{want} missing in:\n{s}");
    }
}

/// The codes a list documents: `  - `N` …` bullets after "**Exit codes**"
/// in the README, `  N   …` lines after "Exit codes:" in the help.
fn documented_codes(text: &str, start: &str, readme: bool) -> Vec<i32> {
    let mut out = Vec::new();
    let mut on = false;
    for line in text.lines() {
        if line.contains(start) {
            on = true;
            continue;
        }
        if !on {
            continue;
        }
        let t = line.trim_start();
        let code = if readme {
            t.strip_prefix("- `")
                .and_then(|r| r.split('`').next())
                .and_then(|c| c.parse().ok())
        } else {
            t.split_whitespace().next().and_then(|c| c.parse().ok())
        };
        match code {
            Some(c) => out.push(c),
            // Continuation lines of an entry; a line that is neither ends it.
            None if line.starts_with("    ") && !t.is_empty() => {}
            None => break,
        }
    }
    out
}

#[test]
fn every_documented_exit_code_is_returned_and_help_and_readme_agree() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).expect("README");
    let help = pleura(["--help"]);
    assert_exit(&help, 0);
    let help = String::from_utf8_lossy(&help.stdout).into_owned();
    let from_readme = documented_codes(&readme, "**Exit codes**", true);
    let from_help = documented_codes(&help, "Exit codes:", false);
    assert_eq!(from_readme, [0, 1, 3, 64, 65, 69], "README:\n{readme}");
    assert_eq!(from_help, from_readme, "help:\n{help}");
    // Each one, produced.
    let d = tmp("codes");
    let s = sim();
    assert_exit(&pleura([OsStr::new("localize"), s.as_os_str()]), 0);
    let file = d.join("a-file");
    std::fs::write(&file, "x").expect("write");
    assert_exit(
        &pleura([
            OsStr::new("localize"),
            s.as_os_str(),
            OsStr::new("--overlay"),
            file.as_os_str(),
        ]),
        1,
    );
    let strict = d.join("strict.toml");
    std::fs::write(&strict, "[localize.gates]\nmin_confidence = 1.0\n").expect("write");
    assert_exit(
        &pleura([
            OsStr::new("--config"),
            strict.as_os_str(),
            OsStr::new("localize"),
            s.as_os_str(),
        ]),
        3,
    );
    assert_exit(
        &pleura([
            OsStr::new("localize"),
            s.as_os_str(),
            OsStr::new("--mode"),
            OsStr::new("nonsense"),
        ]),
        64,
    );
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).expect("mkdir");
    assert_exit(&pleura([OsStr::new("localize"), empty.as_os_str()]), 65);
    // Nothing listens on port 1: the daemon cannot be reached.
    assert_exit(&pleura(["ctl", "--connect", "127.0.0.1:1", "status"]), 69);
}

#[test]
fn an_environment_override_is_applied_and_a_bad_one_exits_64_naming_it() {
    let s = sim();
    let run = |k: &str, v: &str| {
        Command::new(env!("CARGO_BIN_EXE_pleura"))
            .env(k, v)
            .arg("localize")
            .arg(&s)
            .output()
            .expect("runs")
    };
    // min_confidence = 1.0 refuses every target: the override took effect.
    assert_exit(&run("PLEURA__LOCALIZE__GATES__MIN_CONFIDENCE", "1.0"), 3);
    let out = run("PLEURA__LOCALIZE__SURFACE__USE_ROI", "yes");
    assert_exit(&out, 64);
    assert!(String::from_utf8_lossy(&out.stderr).contains("PLEURA__LOCALIZE__SURFACE__USE_ROI"));
}

#[test]
fn bench_daemon_times_the_daemon_against_the_in_process_pipeline() {
    let out = pleura([
        OsStr::new("bench-daemon"),
        sim().as_os_str(),
        OsStr::new("--runs"),
        OsStr::new("2"),
    ]);
    assert_exit(&out, 0);
    let s = String::from_utf8_lossy(&out.stdout);
    for want in [
        "2 triggers",
        "daemon   trigger -> targets",
        "baseline",
        "ratio daemon / baseline",
        "tsdf_integrate",
    ] {
        assert!(s.contains(want), "{want}: {s}");
    }
}

/// STOP through the whole daemon with pages streaming: every trial stopped
/// the arm (the fake controller executed the stopL: the command fails
/// otherwise), both paths and both page counts are reported, and the pages
/// really streamed.
#[cfg(feature = "ur-rtde")]
#[test]
fn bench_stop_through_the_daemon_with_pages_streaming() {
    let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/replay.toml");
    let out = pleura([
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("bench-stop"),
        OsStr::new("--daemon"),
        OsStr::new("--runs"),
        OsStr::new("4"),
        OsStr::new("--pages"),
        OsStr::new("3"),
        OsStr::new("--host"),
        OsStr::new("127.0.0.170"),
        OsStr::new("--capture"),
        sim().as_os_str(),
    ]);
    assert_exit(&out, 0);
    let s = String::from_utf8_lossy(&out.stdout);
    for via in ["TCP {\"cmd\":\"stop\"}", "page POST /api/stop"] {
        for pages in [" 0 pages", " 3 pages"] {
            let row = s
                .lines()
                .find(|l| l.contains(via) && l.contains(pages) && l.contains("to the arm"))
                .unwrap_or_else(|| panic!("no row for {via},{pages}: {s}"));
            assert!(row.contains("(n = 2)"), "{row}");
        }
        assert!(
            s.contains(&format!("ratio 3 pages / 0 pages, {via}")),
            "{s}"
        );
    }
    let least: u64 = s
        .lines()
        .find_map(|l| l.split("saw ≥ ").nth(1))
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no streaming line: {s}"));
    // Each loaded block saw at least its status snapshot and the motion's
    // state, phase and tcp events.
    assert!(least >= 5, "{s}");
}

#[test]
fn the_log_speaks_journalds_stream_under_systemd_and_has_no_colour_on_a_file() {
    use std::os::unix::fs::MetadataExt;
    let dir = tmp("journal-stream");
    let run = |name: &str, journal: bool| {
        let path = dir.join(name);
        let f = std::fs::File::create(&path).expect("stderr file");
        let m = f.metadata().expect("meta");
        let mut c = Command::new(env!("CARGO_BIN_EXE_pleura"));
        c.args(["localize".as_ref(), sim().as_os_str()])
            .env_remove("PLEURA_LOG")
            .env_remove("JOURNAL_STREAM")
            .stdout(std::process::Stdio::null())
            .stderr(f);
        if journal {
            // What systemd sets when stderr is the journal's stream.
            c.env("JOURNAL_STREAM", format!("{}:{}", m.dev(), m.ino()));
        }
        let st = c.status().expect("runs");
        assert_eq!(st.code(), Some(0));
        std::fs::read_to_string(&path).expect("log")
    };
    // The replayed capture's posture is unknown: a warning is logged.
    let plain = run("plain.log", false);
    assert!(
        plain.contains("WARN") && plain.contains("posture unknown"),
        "{plain}"
    );
    assert!(
        !plain.contains('\u{1b}'),
        "colour codes on a file: {plain:?}"
    );
    let j = run("journal.log", true);
    let line = j
        .lines()
        .find(|l| l.contains("posture unknown"))
        .unwrap_or_else(|| panic!("{j}"));
    assert!(line.starts_with("<4>pleura::cmd::localize: "), "{line:?}");
    assert!(!j.contains('\u{1b}') && !j.contains("WARN"), "{j:?}");
    // A JOURNAL_STREAM that is not stderr (inherited from elsewhere) is ignored.
    let path = dir.join("other.log");
    let f = std::fs::File::create(&path).expect("stderr file");
    let st = Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(["localize".as_ref(), sim().as_os_str()])
        .env_remove("PLEURA_LOG")
        .env("JOURNAL_STREAM", "1:1")
        .stdout(std::process::Stdio::null())
        .stderr(f)
        .status()
        .expect("runs");
    assert_eq!(st.code(), Some(0));
    let other = std::fs::read_to_string(&path).expect("log");
    assert!(other.contains("WARN") && !other.starts_with('<'), "{other}");
}
