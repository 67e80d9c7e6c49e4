//! One view is sometimes all there is (issue 17): a torso keypoint usable
//! in one view only is placed from that view's depth, flagged, gated, and
//! the targets that need it proceed, saying so. Checked against the
//! generated capture's truth, not against the code's own output.

mod common;

use common::{dist, sim_fixture, v3};
use pleura::method::single_view::DepthSource;
use pleura::method::{localize, LocalizeOptions, Mode, TargetRefusal};
use pleura::scene::{Keypoint2d, Scene};

fn scene() -> Scene {
    let capture = pleura_camera::read_capture(&sim_fixture("torso-01")).expect("reads");
    pleura::ingest::scene_from_capture(&capture)
}

fn truth() -> serde_json::Value {
    let text = std::fs::read_to_string(sim_fixture("torso-01").join("truth.json")).expect("truth");
    serde_json::from_str(&text).expect("json")
}

fn hidden() -> Keypoint2d {
    Keypoint2d {
        x: 0.0,
        y: 0.0,
        confidence: 0.0,
    }
}

fn planar(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The right hip (COCO 12) hidden from cam1: placed from cam0's depth at
/// the left hip's measured depth under the skin, as near the true joint in
/// the plane as the triangulated one is, and T4 placed on it, flagged,
/// near both the two-view T4 and the truth.
#[test]
fn a_hip_seen_by_one_view_is_placed_from_its_depth_and_t4_says_so() {
    let truth = truth();
    let opts = LocalizeOptions::new(Mode::Default);
    let two = localize(&scene(), &opts).expect("localizes");
    let mut s = scene();
    s.views[1].keypoints.as_mut().expect("kp")[12] = hidden();
    let one = localize(&s, &opts).expect("localizes");

    let hip = &one.keypoints["right_hip"];
    assert!(hip.ok, "{:?}", hip.problems);
    let sv = hip.single_view.as_ref().expect("flagged single-view");
    assert_eq!(sv.view, "cam0");
    assert_eq!(
        sv.depth_source,
        DepthSource::Mirror { joint: "left_hip" },
        "the left hip was triangulated: its depth under the skin is measured"
    );
    assert!(
        (sv.depth_below_surface_m
            - two.keypoints["left_hip"]
                .depth_correction_m
                .expect("measured"))
        .abs()
            < 1e-12
    );
    // The placement's planar error against the true joint, beside the
    // triangulation's.
    let true_hip = v3(&truth["keypoints_in_base"]["right_hip"]);
    let placed = hip.after_nn_in_base.expect("depth-corrected");
    let triangulated = two.keypoints["right_hip"]
        .after_nn_in_base
        .expect("depth-corrected");
    let (e1, e2) = (planar(placed, true_hip), planar(triangulated, true_hip));
    assert!(
        e1 <= e2 + 0.01,
        "single view {:.1} mm vs two views {:.1} mm from the true hip",
        e1 * 1e3,
        e2 * 1e3
    );

    let t4 = &one.targets["T4"];
    assert!(t4.usable, "{:?}", t4.refusals);
    assert_eq!(t4.single_view_inputs, ["right_hip"]);
    assert!(
        t4.warnings
            .iter()
            .any(|w| w.contains("right_hip is single-view") && w.contains("cam0")),
        "{:?}",
        t4.warnings
    );
    let p1 = t4.position_in_base.expect("placed");
    let p2 = two.targets["T4"].position_in_base.expect("placed");
    let true_t4 = v3(&truth["targets"]["T4"]["position_in_base"]);
    assert!(
        dist(p1, p2) < 0.015,
        "{:.1} mm from the two-view T4",
        dist(p1, p2) * 1e3
    );
    assert!(
        dist(p1, true_t4) < dist(p2, true_t4) + 0.01,
        "{:.1} mm from the truth (two views: {:.1} mm)",
        dist(p1, true_t4) * 1e3,
        dist(p2, true_t4) * 1e3
    );
    // Targets that do not need the hip are untouched and unflagged.
    for name in ["T1", "T1L", "T2", "T2L", "T4L"] {
        assert!(one.targets[name].single_view_inputs.is_empty(), "{name}");
        assert_eq!(
            one.targets[name].position_in_base, two.targets[name].position_in_base,
            "{name}"
        );
    }
}

/// A view without any keypoints: every joint is placed from the other
/// view, at the population's depth (no mirror was triangulated), and the
/// targets that are placed say which inputs were single-view.
#[test]
fn one_view_without_keypoints_still_places_flagged_targets() {
    let truth = truth();
    let mut s = scene();
    s.views[1].keypoints = None;
    let loc = localize(&s, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    for (name, kp) in &loc.keypoints {
        let sv = kp
            .single_view
            .as_ref()
            .unwrap_or_else(|| panic!("{name}: {:?}", kp.problems));
        assert_eq!(
            (sv.view.as_str(), sv.depth_source),
            ("cam0", DepthSource::Assumed),
            "{name}"
        );
        let want = if name.ends_with("hip") { 0.12 } else { 0.06 };
        assert!((sv.depth_below_surface_m - want).abs() < 1e-12);
        let placed = kp.after_nn_in_base.expect("depth-corrected");
        let e = planar(placed, v3(&truth["keypoints_in_base"][name.to_string()]));
        // The population's depth is not this subject's: 6–40 mm here.
        assert!(
            e < 0.05,
            "{name}: {:.1} mm from the true joint in the plane",
            e * 1e3
        );
    }
    let placed: Vec<&str> = loc
        .targets
        .iter()
        .filter(|(_, t)| t.usable)
        .map(|(n, _)| n.as_str())
        .collect();
    assert!(!placed.is_empty(), "{:?}", loc.targets);
    for name in placed {
        let t = &loc.targets[name];
        assert_eq!(t.single_view_inputs.len(), 2, "{name}");
        let p = t.position_in_base.expect("placed");
        let want = v3(&truth["targets"][name]["position_in_base"]);
        assert!(
            dist(p, want) < 0.05,
            "{name}: {:.1} mm from the truth",
            dist(p, want) * 1e3
        );
    }
}

/// Paper mode, and default mode with `gates.single_view` off, refuse a
/// joint seen by one view as before.
#[test]
fn paper_mode_and_the_switch_keep_the_two_view_rule() {
    let mut s = scene();
    s.views[1].keypoints.as_mut().expect("kp")[12] = hidden();
    let mut off = LocalizeOptions::new(Mode::Default);
    off.gates.single_view = false;
    for opts in [off, LocalizeOptions::new(Mode::Paper)] {
        let loc = localize(&s, &opts).expect("localizes");
        let hip = &loc.keypoints["right_hip"];
        assert!(hip.single_view.is_none(), "{:?}", opts.mode);
        if opts.mode == Mode::Default {
            assert!(hip.triangulated_in_base.is_none() && !hip.ok);
            assert!(hip
                .problems
                .iter()
                .any(|p| p.contains("triangulation needs 2")));
            assert!(!loc.targets["T4"].usable);
        }
    }
}

/// A single-view keypoint whose ray meets the stretcher beside the
/// subject is refused, once, saying so (one view cannot cross-check a
/// detection, so its ray must meet the patient in that view); one at the
/// image's edge is refused for that (a pose model's extrapolation).
#[test]
fn a_single_view_hip_off_the_body_or_at_the_edge_is_refused_not_placed() {
    let mut s = scene();
    s.views[1].keypoints.as_mut().expect("kp")[12] = hidden();
    // cam0's right hip moved beyond the subject's side, onto the stretcher.
    let hip_x = s.views[0].keypoints.as_ref().expect("kp")[12].x;
    s.views[0].keypoints.as_mut().expect("kp")[12].x = if hip_x < 320.0 { 15.0 } else { 624.0 };
    let loc = localize(&s, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    let t4 = &loc.targets["T4"];
    assert!(!t4.usable, "T4 placed at {:?}", t4.position_in_base);
    let why = pleura::method::refusal::joined(&t4.refusals);
    assert!(
        matches!(
            t4.refusals[..],
            [TargetRefusal::UnusableKeypoint {
                joint: "right_hip",
                ..
            }]
        ),
        "{why}"
    );
    assert_eq!(
        why.matches("single view: the ray meets cam0's depth off the patient")
            .count(),
        1,
        "{why}"
    );
    assert!(!why.contains("placed from its depth alone"), "{why}");
    assert!(loc.keypoints["right_hip"].single_view.is_none());
    // At the edge: the edge gate, before any depth is read.
    s.views[0].keypoints.as_mut().expect("kp")[12].x = if hip_x < 320.0 { 3.0 } else { 636.0 };
    let loc = localize(&s, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    let why = pleura::method::refusal::joined(&loc.targets["T4"].refusals);
    assert!(
        why.contains("single view: the keypoint is 4 px from cam0's image edge")
            && !why.contains("off the patient"),
        "{why}"
    );
}
