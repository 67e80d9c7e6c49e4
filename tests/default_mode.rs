//! Default mode on the real capture does not repeat the paper mode's
//! mistakes: the base-frame sign test sends T1/T2 towards the head, and T4
//! rests on a right hip seen with confidence 0.20 that triangulates ~0.5 m
//! below the skin.

mod common;

use common::shared_fixture;
use pleura::method::{localize, LocalizeOptions, Mode};

fn run(mode: Mode) -> Option<pleura::method::Localization> {
    let dir = shared_fixture("atp-vitpose-01")?;
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    Some(localize(&scene, &LocalizeOptions::new(mode)).expect("localizes"))
}

#[test]
fn default_mode_places_t1_t2_caudal_on_the_chest_and_refuses_t4() {
    let (Some(def), Some(paper)) = (run(Mode::Default), run(Mode::Paper)) else {
        return;
    };
    // The capture's source says the head is towards base +y (cam1 shows
    // the face): caudal is -y. Independent of our direction estimate.
    let sh_y = f64::midpoint(
        def.keypoints_in_base["left_shoulder"][1],
        def.keypoints_in_base["right_shoulder"][1],
    );
    for name in ["T1", "T2"] {
        let d = &def.targets[name];
        assert!(d.usable, "{name} refused: {:?}", d.refusals);
        let p = d.position_in_base.expect("placed");
        assert!(
            p[1] < sh_y - 0.02,
            "{name} at y {} is not caudal of the shoulder line {sh_y}",
            p[1]
        );
        assert!(
            d.nn_xy_distance_m.expect("nn") <= 0.01,
            "{name} is off the cloud"
        );
        assert!(d
            .pixels
            .values()
            .any(|px| px[0] >= 0.0 && px[1] >= 0.0 && px[0] < 640.0 && px[1] < 480.0));
        let n = d.normal_in_base.expect("normal");
        assert!(n[2] > 0.5, "{name}: normal {n:?} does not face the cameras");
        // Paper mode made exactly the mistake the issue describes.
        let pp = paper.targets[name].position_before_nn.expect("computed");
        assert!(pp[1] > sh_y, "paper {name} expected cranial");
    }
    let t4 = &def.targets["T4"];
    assert!(!t4.usable);
    let why = pleura::method::refusal::joined(&t4.refusals);
    // In the JSON: a stable kind plus the message.
    let json = serde_json::to_value(&t4.refusals).expect("json");
    assert_eq!(json[0]["kind"], "unusable_keypoint", "{json}");
    assert_eq!(json[0]["message"], why.as_str());
    assert!(
        why.contains("right_hip") && why.contains("cam1") && why.contains("confidence"),
        "{why}"
    );
    // Paper mode computes it anyway, on the bad hip.
    assert!(paper.targets["T4"].usable);
    assert!(paper.targets["T4"]
        .warnings
        .iter()
        .any(|w| w.contains("right_hip")));
}

#[test]
fn gates_refuse_the_hidden_hips_for_every_reason_they_fail() {
    let Some(def) = run(Mode::Default) else {
        return;
    };
    for hip in ["left_hip", "right_hip"] {
        let k = &def.keypoints[hip];
        assert!(!k.ok);
        assert!(
            k.problems.iter().any(|p| p.contains("cam1")),
            "{:?}",
            k.problems
        );
    }
    // Relax the confidence gate: the depth gate must catch the hip 0.5 m
    // below the skin instead.
    let dir = shared_fixture("atp-vitpose-01").expect("present");
    let scene =
        pleura::ingest::scene_from_capture(&pleura_camera::read_capture(&dir).expect("reads"));
    let mut opts = LocalizeOptions::new(Mode::Default);
    opts.gates.min_confidence = 0.1;
    opts.gates.max_reprojection_px = 50.0;
    let loc = localize(&scene, &opts).expect("localizes");
    let k = &loc.keypoints["right_hip"];
    assert!(!k.ok);
    assert!(
        k.problems.iter().any(|p| p.contains("below the surface")),
        "{:?}",
        k.problems
    );
    assert!(!loc.targets["T4"].usable);
}
