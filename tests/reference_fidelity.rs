//! Paper mode reproduces the reference's outputs on the real capture
//! `atp-vitpose-01` (`reference.json`, Open3D-based).

mod common;

use common::{angle_deg, dist, shared_fixture, v3};
use pleura::method::{localize, LocalizeOptions, Mode, RatioSet};

#[test]
fn paper_mode_matches_reference_json() {
    let Some(dir) = shared_fixture("atp-vitpose-01") else {
        return;
    };
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("reference.json")).expect("reference.json"),
    )
    .expect("json");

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
                d < 1e-4,
                "{name}: triangulated {got:?} vs reference {want:?}"
            );
        }
        for (name, t) in reference["targets"][set_name].as_object().expect("targets") {
            let got = &loc.targets[name.as_str()];
            let before = got.position_before_nn.expect("computed");
            let d = dist(before, v3(&t["position_before_nn_in_base"]));
            let after = dist(
                got.position_in_base.expect("placed"),
                v3(&t["position_after_nn_in_base"]),
            );
            let ang = angle_deg(
                got.normal_in_base.expect("normal"),
                v3(&t["normal_in_base"]),
                true,
            );
            eprintln!(
                "{set_name} {name}: before-NN {d:.3e} m, after-NN {after:.4} m, normal {ang:.2} deg"
            );
            assert!(
                d < 1e-4,
                "{set_name} {name}: before-NN position off by {d} m"
            );
            if t["well_defined"].as_bool() == Some(true) {
                assert!(
                    after < 3e-3,
                    "{set_name} {name}: after-NN position off by {after} m"
                );
                assert!(ang < 5.0, "{set_name} {name}: normal off by {ang} deg");
            }
        }
    }
}
