//! Scenes that cannot be (fully) localized get a typed error or a refusal
//! that says why, never a silent empty result.

mod common;

use pleura::method::{localize, LocalizeError, LocalizeOptions, Mode, TargetRefusal};
use pleura::scene::{Keypoint2d, Scene};

fn scene() -> Scene {
    let capture = pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("reads");
    pleura::ingest::scene_from_capture(&capture)
}

fn run(s: &Scene) -> Result<pleura::method::Localization, LocalizeError> {
    localize(s, &LocalizeOptions::new(Mode::Default))
}

#[test]
fn one_view_is_too_few() {
    let mut s = scene();
    s.views.truncate(1);
    assert_eq!(run(&s).err(), Some(LocalizeError::TooFewViews(1)));
}

/// Default mode without single-view placement (the paper's rule: a joint
/// needs two views).
fn two_views_only() -> LocalizeOptions {
    let mut o = LocalizeOptions::new(Mode::Default);
    o.gates.single_view = false;
    o
}

#[test]
fn no_keypoints_is_an_error() {
    let mut s = scene();
    s.views[1].keypoints = None;
    // One view's keypoints are too few where a joint needs two views...
    assert_eq!(
        localize(&s, &two_views_only()).err(),
        Some(LocalizeError::NoKeypoints)
    );
    assert_eq!(
        localize(&s, &LocalizeOptions::new(Mode::Paper)).err(),
        Some(LocalizeError::NoKeypoints)
    );
    // ...and none at all are too few for anything.
    s.views[0].keypoints = None;
    assert_eq!(run(&s).err(), Some(LocalizeError::NoKeypoints));
}

#[test]
fn wrong_keypoint_count_names_the_view() {
    let mut s = scene();
    s.views[0].keypoints.as_mut().expect("kp").truncate(5);
    assert!(matches!(run(&s), Err(LocalizeError::BadView { view, .. }) if view == "cam0"));
}

#[test]
fn no_depth_anywhere_is_an_empty_surface() {
    let mut s = scene();
    for v in &mut s.views {
        v.depth_raw.iter_mut().for_each(|d| *d = 0);
    }
    assert_eq!(run(&s).err(), Some(LocalizeError::EmptySurface));
}

#[test]
fn depth_buffer_of_the_wrong_size_is_an_error() {
    let mut s = scene();
    s.views[0].depth_raw.truncate(100);
    assert!(matches!(run(&s), Err(LocalizeError::Fusion(_))));
}

#[test]
fn one_camera_without_depth_still_localizes_from_the_other() {
    // A camera whose depth stream died: the surface comes from the other.
    let mut s = scene();
    s.views[1].depth_raw.iter_mut().for_each(|d| *d = 0);
    let loc = run(&s).expect("localizes");
    assert!(loc.targets["T1"].usable, "{:?}", loc.targets["T1"].refusals);
}

#[test]
fn a_missing_keypoint_refuses_only_the_targets_that_need_it() {
    let mut s = scene();
    // Left hip (COCO 11) not detected in cam0.
    s.views[0].keypoints.as_mut().expect("kp")[11] = Keypoint2d {
        x: 0.0,
        y: 0.0,
        confidence: 0.0,
    };
    let loc = localize(&s, &two_views_only()).expect("localizes");
    let hip = &loc.keypoints["left_hip"];
    assert!(
        !hip.ok
            && hip
                .problems
                .iter()
                .any(|p| p.contains("not detected in cam0")),
        "{:?}",
        hip.problems
    );
    let t4l = &loc.targets["T4L"];
    assert!(
        !t4l.usable
            && matches!(
                t4l.refusals[..],
                [TargetRefusal::UnusableKeypoint {
                    joint: "left_hip",
                    ..
                }]
            ),
        "{:?}",
        t4l.refusals
    );
    for name in ["T1", "T2", "T1L", "T2L", "T4"] {
        assert!(
            loc.targets[name].usable,
            "{name}: {:?}",
            loc.targets[name].refusals
        );
        assert!(loc.targets[name].single_view_inputs.is_empty());
    }
    // With single-view placement (the default) the hip seen by cam1 alone
    // is placed from cam1's depth, and T4L says it rests on it.
    let loc = run(&s).expect("localizes");
    let hip = &loc.keypoints["left_hip"];
    assert!(hip.ok, "{:?}", hip.problems);
    assert_eq!(
        hip.single_view.as_ref().map(|v| v.view.as_str()),
        Some("cam1")
    );
    let t4l = &loc.targets["T4L"];
    assert!(t4l.usable, "{:?}", t4l.refusals);
    assert_eq!(t4l.single_view_inputs, ["left_hip"]);
    assert!(
        t4l.warnings
            .iter()
            .any(|w| w.contains("left_hip is single-view")),
        "{:?}",
        t4l.warnings
    );
}

#[test]
fn swapped_left_right_labels_are_refused_as_swapped() {
    // Swap the shoulders' labels in both views: the caudal direction flips,
    // the recorded head direction, the (correct) hips and the image cues
    // all disagree, and the front targets are refused as swapped.
    let mut s = scene();
    for v in &mut s.views {
        let k = v.keypoints.as_mut().expect("kp");
        k.swap(5, 6);
    }
    let loc = run(&s).expect("localizes");
    for name in ["T1", "T2"] {
        let t = &loc.targets[name];
        assert!(!t.usable, "{name} accepted with swapped shoulders");
        assert!(
            matches!(
                t.refusals[..],
                [TargetRefusal::InconsistentLaterality { swapped: true, .. }]
            ),
            "{name}: {:?}",
            t.refusals
        );
    }
}

#[test]
fn a_target_off_the_observed_surface_is_refused() {
    // Ratios that throw T2 far outside the body.
    let s = scene();
    let mut opts = LocalizeOptions::new(Mode::Default);
    opts.ratios.t2.r2 = 1.9;
    let loc = localize(&s, &opts).expect("localizes");
    let t2 = &loc.targets["T2"];
    assert!(!t2.usable);
    assert!(
        t2.refusals
            .iter()
            .any(|r| matches!(r, TargetRefusal::OutsideSurface { .. })),
        "{:?}",
        t2.refusals
    );
    // Paper mode places it anyway and warns.
    let mut paper = LocalizeOptions::new(Mode::Paper);
    paper.ratios = opts.ratios;
    let p = localize(&s, &paper).expect("localizes");
    assert!(p.targets["T2"].usable && !p.targets["T2"].warnings.is_empty());
}

#[test]
fn invalid_options_are_rejected() {
    let mut opts = LocalizeOptions::new(Mode::Default);
    opts.gates.max_nn_xy_m = -1.0;
    assert!(matches!(
        localize(&scene(), &opts),
        Err(LocalizeError::Options(_))
    ));
}

#[test]
fn a_view_without_usable_depth_is_reported_and_targets_say_one_view_saw_them() {
    // Regression: an all-zero or absurdly scaled depth view was fused from
    // the other view alone with no word.
    for (what, spoil) in [
        (
            "zero",
            Box::new(|v: &mut pleura::scene::SceneView| v.depth_raw.fill(0))
                as Box<dyn Fn(&mut pleura::scene::SceneView)>,
        ),
        (
            "scale",
            Box::new(|v: &mut pleura::scene::SceneView| v.depth_scale_m = 1.0),
        ),
    ] {
        let mut s = scene();
        spoil(&mut s.views[1]);
        let loc = run(&s).expect("localizes from the other view");
        let cam1 = loc
            .surface
            .views
            .iter()
            .find(|v| v.view == "cam1")
            .expect("counted");
        assert_eq!(cam1.used, 0, "{what}: {cam1:?}");
        if what == "scale" {
            assert_eq!(cam1.out_of_range, cam1.valid, "{cam1:?}");
            assert!(cam1.valid > 0);
        }
        assert!(
            loc.warnings
                .iter()
                .any(|w| w.starts_with("cam1: only 0.0 % of its depth pixels were fused")),
            "{what}: {:?}",
            loc.warnings
        );
        let cam0 = &loc.surface.views[0];
        assert!(cam0.used_fraction > 0.5, "{cam0:?}");
        for (name, t) in &loc.targets {
            if t.position_in_base.is_some() {
                assert_eq!(t.seen_by, ["cam0"], "{what} {name}");
                assert!(
                    t.warnings.iter().any(|w| w.contains("seen by cam0 only")),
                    "{what} {name}: {:?}",
                    t.warnings
                );
            }
        }
    }
    // Both views healthy: seen by both, no warning.
    let loc = run(&scene()).expect("localizes");
    assert!(loc.targets.values().all(|t| t.seen_by.len() == 2));
    assert!(loc
        .warnings
        .iter()
        .all(|w| !w.contains("depth pixels were fused")));
}
