//! Paper mode reproduces the reference's outputs on the real capture
//! `atp-vitpose-01` (`reference.json`, Open3D-based), at the precision the
//! README claims: every keypoint, every target (T2 included, well defined
//! or not) before and after the surface update, every normal, the
//! nearest cloud point, the down-sampled cloud's fingerprint, and — with
//! Open3D 0.19 run beside it on the same capture, as the reference fuses
//! it (`scripts/open3d_cloud.py`) — every down-sampled point. A faster
//! kernel that drifts fails here.

#![allow(clippy::doc_markdown)]

mod common;

use common::{dist, shared_fixture, v3};
use pleura::method::{localize, LocalizeOptions, Mode, RatioSet};

/// The README's claims ("Accuracy against the reference"), asserted.
const KEYPOINT_M: f64 = 2e-15;
const BEFORE_NN_M: f64 = 5e-10;
const AFTER_NN_M: f64 = 5e-10;
const NN_POINT_M: f64 = 5e-10;
const NORMAL_DEG: f64 = 1e-5;
/// The down-sampled cloud's bounding box (its corners) and the sum of its
/// sorted coordinates: what `reference.json` holds of the cloud (not its
/// points).
const CLOUD_M: f64 = 5e-10;
const CLOUD_SUM_M: f64 = 1e-8;
/// Each down-sampled point against Open3D's, matched one to one: the
/// bounding box and the sums agree to 5e-10 m, single points less well
/// (2.3e-7 m at worst, median 2.2e-10 m, 2026-12-22) — the zero-crossings
/// interpolated in another order and precision.
const CLOUD_POINT_M: f64 = 5e-7;

/// The angle between two directions (deg), precise near 0 (atan2 of the
/// cross and dot products, where acos loses half the digits).
fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (a, b) = (nalgebra::Vector3::from(a), nalgebra::Vector3::from(b));
    a.cross(&b).norm().atan2(a.dot(&b)).to_degrees()
}

fn reference(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(dir.join("reference.json")).expect("reference.json"),
    )
    .expect("json")
}

#[test]
fn paper_mode_matches_reference_json() {
    let Some(dir) = shared_fixture("atp-vitpose-01") else {
        return;
    };
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    let reference = reference(&dir);
    let mut checked = 0;
    for (set_name, ratios) in [
        ("default", RatioSet::REFERENCE_DEFAULT),
        ("fitted", RatioSet::REFERENCE_FITTED),
    ] {
        let mut opts = LocalizeOptions::new(Mode::Paper);
        opts.ratios = ratios;
        let loc = localize(&scene, &opts).expect("localizes");
        for (name, kp) in reference["keypoints"].as_object().expect("keypoints") {
            let want = v3(&kp["triangulated_in_base"]);
            let got = loc.keypoints_in_base[name.as_str()];
            let d = dist(got, want);
            eprintln!("{set_name} {name}: triangulated off by {d:.3e} m");
            assert!(
                d < KEYPOINT_M,
                "{name}: triangulated {got:?} vs reference {want:?} ({d:e} m)"
            );
        }
        let targets = reference["targets"][set_name].as_object().expect("targets");
        assert_eq!(targets.len(), 3, "T1, T2, T4");
        for (name, t) in targets {
            let got = &loc.targets[name.as_str()];
            let before = dist(
                got.position_before_nn.expect("computed"),
                v3(&t["position_before_nn_in_base"]),
            );
            let after = dist(
                got.position_in_base.expect("placed"),
                v3(&t["position_after_nn_in_base"]),
            );
            let nn = dist(
                got.nn_point_in_base.expect("nn point"),
                v3(&t["nn_point_in_base"]),
            );
            let ang = angle(
                got.normal_in_base.expect("normal"),
                v3(&t["normal_in_base"]),
            );
            let nn_xy = (got.nn_xy_distance_m.expect("nn distance")
                - t["nn_xy_distance_m"].as_f64().expect("nn distance"))
            .abs();
            eprintln!(
                "{set_name} {name}: before-NN {before:.3e} m, after-NN {after:.3e} m, NN point {nn:.3e} m (xy distance {nn_xy:.1e}), normal {ang:.2e}°"
            );
            assert!(
                before < BEFORE_NN_M,
                "{set_name} {name}: before-NN {before:e} m"
            );
            assert!(
                after < AFTER_NN_M,
                "{set_name} {name}: after-NN {after:e} m"
            );
            assert!(nn < NN_POINT_M, "{set_name} {name}: NN point {nn:e} m");
            assert!(
                nn_xy < NN_POINT_M,
                "{set_name} {name}: NN xy distance {nn_xy:e} m"
            );
            // Signed: the reference's orientation quirks are reproduced.
            assert!(ang < NORMAL_DEG, "{set_name} {name}: normal {ang:e}°");
            checked += 1;
        }
    }
    assert_eq!(checked, 6);
}

/// The down-sampled cloud paper mode builds is the reference's: the raw
/// zero-crossing count, the down-sampled count, the bounding box, the sum
/// of the sorted coordinates and of the normals' absolute components.
#[test]
fn paper_mode_cloud_matches_the_reference_fingerprint() {
    let Some(dir) = shared_fixture("atp-vitpose-01") else {
        return;
    };
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    let cloud = &reference(&dir)["cloud"];
    let prep = pleura::method::localize::prepare(&scene, &LocalizeOptions::new(Mode::Paper))
        .expect("prepares");
    let s = &prep.surface;
    let want_raw = cloud["point_count_raw"].as_u64().expect("raw count");
    let fp = cloud["fingerprint(n, sum of sorted coords, sum |normals|)"]
        .as_array()
        .expect("fingerprint");
    let want_n = fp[0].as_u64().expect("n");
    assert_eq!(s.stats.raw_points as u64, want_raw, "raw points");
    assert_eq!(s.points.len() as u64, want_n, "down-sampled points");
    assert_eq!(
        cloud["point_count_downsampled"].as_u64(),
        Some(want_n),
        "the reference agrees with itself"
    );
    let mut coords: Vec<f64> = s.points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    coords.sort_by(f64::total_cmp);
    let sum: f64 = coords.iter().sum();
    let want_sum = fp[1].as_f64().expect("sum");
    let mut abs_n: Vec<f64> = s
        .normals
        .iter()
        .flat_map(|n| [n.x.abs(), n.y.abs(), n.z.abs()])
        .collect();
    abs_n.sort_by(f64::total_cmp);
    let nsum: f64 = abs_n.iter().sum();
    let want_nsum = fp[2].as_f64().expect("normals");
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &s.points {
        for (a, v) in [p.x, p.y, p.z].into_iter().enumerate() {
            lo[a] = lo[a].min(v);
            hi[a] = hi[a].max(v);
        }
    }
    let (bmin, bmax) = (
        v3(&cloud["bbox_downsampled_min_in_base"]),
        v3(&cloud["bbox_downsampled_max_in_base"]),
    );
    eprintln!(
        "cloud: raw {} / {want_raw}, down-sampled {} / {want_n}, coordinate sum off by {:.3e}, |normal| sum off by {:.3e}, bbox off by {:.3e} / {:.3e} m",
        s.stats.raw_points,
        s.points.len(),
        sum - want_sum,
        nsum - want_nsum,
        dist(lo, bmin),
        dist(hi, bmax)
    );
    assert!(
        (sum - want_sum).abs() < CLOUD_SUM_M,
        "coordinate sum {sum} vs {want_sum}"
    );
    assert!(
        (nsum - want_nsum).abs() < 1e-6,
        "|normal| sum {nsum} vs {want_nsum}"
    );
    assert!(
        dist(lo, bmin) < CLOUD_M && dist(hi, bmax) < CLOUD_M,
        "bbox {lo:?} {hi:?}"
    );
}

/// The Open3D 0.19 venv's Python (`scripts/setup_open3d.sh`), or `None`
/// (a skip, said, on a user's machine; a failure under CI).
fn open3d_python() -> Option<std::path::PathBuf> {
    let venv = std::env::var_os("PLEURA_O3D_VENV")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            std::env::var_os("XDG_CACHE_HOME")
                .map(std::path::PathBuf::from)
                .or_else(|| {
                    std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache"))
                })
                .map(|c| c.join("pleura/o3d19-venv"))
        });
    let python = venv.map(|v| v.join("bin/python")).filter(|p| p.is_file());
    if python.is_none() {
        let ci = common::under_ci();
        assert!(
            !ci,
            "the Open3D 0.19 venv is missing and CI is set: run scripts/setup_open3d.sh"
        );
        eprintln!("SKIPPED: no Open3D 0.19 venv (scripts/setup_open3d.sh, or PLEURA_O3D_VENV)");
    }
    python
}

/// Paper mode's down-sampled cloud is Open3D's, point by point: Open3D
/// 0.19 fuses the same capture as the reference does, and every point of
/// ours is matched to one of its points (a bijection) within the README's
/// 5e-7 m. Open3D's cloud is first checked against `reference.json`'s
/// fingerprint: the oracle run here is the reference's.
#[test]
fn paper_mode_cloud_matches_open3d_point_by_point() {
    let Some(dir) = shared_fixture("atp-vitpose-01") else {
        return;
    };
    let Some(python) = open3d_python() else {
        return;
    };
    let out = std::env::temp_dir().join(format!("pleura-o3d-{}.f64", std::process::id()));
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/open3d_cloud.py");
    let run = std::process::Command::new(&python)
        .arg(&script)
        .arg(&dir)
        .args(["-", "4.0", "--downsampled"])
        .arg(&out)
        .output()
        .expect("Open3D runs");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let bytes = std::fs::read(&out).expect("Open3D's points");
    let _ = std::fs::remove_file(&out);
    let theirs: Vec<[f64; 3]> = bytes
        .chunks_exact(24)
        .map(|c| {
            std::array::from_fn(|i| {
                f64::from_le_bytes(c[i * 8..i * 8 + 8].try_into().expect("8 bytes"))
            })
        })
        .collect();
    // The oracle is the reference: its count and bounding box are
    // reference.json's.
    let cloud = &reference(&dir)["cloud"];
    assert_eq!(
        theirs.len() as u64,
        cloud["point_count_downsampled"].as_u64().expect("n"),
        "Open3D here is not the reference's"
    );
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &theirs {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    assert!(
        dist(lo, v3(&cloud["bbox_downsampled_min_in_base"])) < 1e-12
            && dist(hi, v3(&cloud["bbox_downsampled_max_in_base"])) < 1e-12,
        "Open3D here is not the reference's: bbox {lo:?} {hi:?}"
    );
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    let prep = pleura::method::localize::prepare(&scene, &LocalizeOptions::new(Mode::Paper))
        .expect("prepares");
    let ours = &prep.surface.points;
    assert_eq!(ours.len(), theirs.len(), "down-sampled points");
    // Open3D's points in 1 mm cells; each of ours to the nearest of the
    // 27 cells about it (one point per 1 cm voxel: no two within 1e-6 m).
    let cell = |p: [f64; 3]| -> [i64; 3] { std::array::from_fn(|a| (p[a] * 1e3).floor() as i64) };
    let mut grid = std::collections::HashMap::<[i64; 3], Vec<usize>>::new();
    for (i, p) in theirs.iter().enumerate() {
        grid.entry(cell(*p)).or_default().push(i);
    }
    let mut taken = vec![false; theirs.len()];
    let mut worst = 0.0f64;
    let mut all = Vec::with_capacity(ours.len());
    for (k, q) in ours.iter().enumerate() {
        let q = [q.x, q.y, q.z];
        let c = cell(q);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &i in grid
                        .get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                        .into_iter()
                        .flatten()
                    {
                        let d = dist(q, theirs[i]);
                        if best.is_none_or(|(b, _)| d < b) {
                            best = Some((d, i));
                        }
                    }
                }
            }
        }
        let (d, i) =
            best.unwrap_or_else(|| panic!("our point {k} {q:?}: no Open3D point within 1 mm"));
        assert!(
            !taken[i],
            "our point {k} {q:?} matches Open3D's {i}, already matched"
        );
        taken[i] = true;
        worst = worst.max(d);
        all.push(d);
    }
    all.sort_by(f64::total_cmp);
    let q = |f: f64| all[((all.len() - 1) as f64 * f) as usize];
    eprintln!(
        "cloud, point by point against Open3D 0.19: {} points, each within {worst:.3e} m (median {:.1e}, 99.9 % {:.1e}; {} beyond 1e-9 m, {} beyond 1e-8 m)",
        ours.len(),
        q(0.5),
        q(0.999),
        all.iter().filter(|d| **d > 1e-9).count(),
        all.iter().filter(|d| **d > 1e-8).count()
    );
    assert!(
        worst < CLOUD_POINT_M,
        "a down-sampled point {worst:e} m from Open3D's"
    );
}
