//! Paper mode reproduces the reference's outputs on the real capture
//! `atp-vitpose-01` (`reference.json`, Open3D-based), at the precision the
//! README claims: every keypoint, every target (T2 included, well defined
//! or not) before and after the surface update, every normal, the
//! nearest cloud point, and the down-sampled cloud's fingerprint. A
//! faster kernel that drifts fails here.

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
