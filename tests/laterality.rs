//! Zero wrong-side placements: every swap of left/right labels — the
//! shoulders, the hips, every pair, in both views or in one — on the
//! project's synthetic torso, on the real capture with keypoints (the
//! published `ViTPose` keypoints of atp-vitpose-01; on atp-openpose-02 the
//! embedded models find no usable shoulders in cam1, see `pose_model.rs`)
//! and on synthetic subjects in both postures, is refused or placed where
//! the unswapped labels place it, never on the other side.

mod common;

use std::collections::BTreeMap;

use pleura::method::{localize, LocalizeOptions, Mode, TargetRefusal};
use pleura::scene::{Keypoint2d, Scene};

/// COCO-17 left/right pairs.
const PAIRS: [(usize, usize); 8] = [
    (1, 2),
    (3, 4),
    (5, 6),
    (7, 8),
    (9, 10),
    (11, 12),
    (13, 14),
    (15, 16),
];

fn swap(kp: &mut [Keypoint2d], pairs: &[(usize, usize)]) {
    for &(a, b) in pairs {
        kp.swap(a, b);
    }
}

/// Every variant: (name, pairs, views swapped: None = all); one view at a
/// time only with `per_view`.
/// A swap variant: its name, the pairs swapped, the one view (None: all).
type Variant = (String, Vec<(usize, usize)>, Option<usize>);

fn variants(views: usize, per_view: bool) -> Vec<Variant> {
    let mut v = Vec::new();
    for (what, pairs) in [
        ("shoulders", vec![(5, 6)]),
        ("hips", vec![(11, 12)]),
        ("shoulders and hips", vec![(5, 6), (11, 12)]),
        ("every pair", PAIRS.to_vec()),
    ] {
        v.push((format!("{what}, every view"), pairs.clone(), None));
        for i in (0..views).filter(|_| per_view) {
            v.push((format!("{what}, view {i} only"), pairs.clone(), Some(i)));
        }
    }
    v
}

fn placed(scene: &Scene) -> BTreeMap<String, Option<[f64; 3]>> {
    let loc = localize(scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    loc.targets
        .iter()
        .map(|(n, t)| (n.clone(), t.usable.then_some(t.position_in_base).flatten()))
        .collect()
}

/// Check every variant against the unswapped placement; returns how many
/// placements were checked and how many were refused. `per_view`: the
/// swaps in one view at a time too.
fn check(label: &str, scene: &Scene, per_view: bool) -> (usize, usize) {
    let base = placed(scene);
    assert!(
        base.values().any(Option::is_some),
        "{label}: nothing placed without a swap"
    );
    let (mut placed_n, mut refused_n) = (0, 0);
    for (what, pairs, only) in variants(scene.views.len(), per_view) {
        let mut s = scene.clone();
        for (i, v) in s.views.iter_mut().enumerate() {
            if only.is_none_or(|o| o == i) {
                if let Some(kp) = v.keypoints.as_mut() {
                    swap(kp, &pairs);
                }
            }
        }
        let loc = localize(&s, &LocalizeOptions::new(Mode::Default)).expect("localizes");
        for (name, t) in &loc.targets {
            if !t.usable {
                // A target the true labels place, refused under the swap:
                // refused for what the swap did — its laterality, or a
                // swapped joint the views no longer agree on — not for
                // some other reason a localizer that refuses everything
                // would give.
                if base[name].is_some() {
                    refused_n += 1;
                    assert!(
                        t.refusals.iter().any(|r| match r {
                            TargetRefusal::InconsistentLaterality { .. } => true,
                            TargetRefusal::UnusableKeypoint { joint, .. } =>
                                ["left_shoulder", "right_shoulder", "left_hip", "right_hip"]
                                    .contains(joint),
                            _ => false,
                        }),
                        "{label}, {what}: {name} refused, not for the swap: {:?}",
                        t.refusals
                    );
                }
                continue;
            }
            placed_n += 1;
            let p = t.position_in_base.expect("placed");
            let b = base[name].unwrap_or_else(|| {
                panic!("{label}, {what}: {name} placed at {p:?}, refused without the swap")
            });
            let d = common::dist(p, b);
            assert!(
                d < 0.03,
                "{label}, {what}: {name} placed {:.0} mm from where the true labels put it",
                d * 1e3
            );
        }
        // A swap of the shoulders in every view is refused as such.
        if what == "shoulders, every view" || what == "every pair, every view" {
            for n in ["T1", "T2", "T1L", "T2L"] {
                if let Some(t) = loc.targets.get(n) {
                    assert!(
                        t.refusals.iter().any(|r| matches!(
                            r,
                            TargetRefusal::InconsistentLaterality { swapped: true, .. }
                        )),
                        "{label}, {what}: {n}: {:?}",
                        t.refusals
                    );
                }
            }
        }
    }
    // Not vacuous: swapped variants were judged — placed where the true
    // labels put them, or refused for their laterality.
    assert!(
        placed_n + refused_n > 0,
        "{label}: {placed_n} placements checked, {refused_n} refused"
    );
    eprintln!("{label}: {placed_n} swapped placements checked, {refused_n} refused");
    (placed_n, refused_n)
}

#[test]
fn the_synthetic_torso_never_gets_a_wrong_side_placement() {
    let capture = pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    let (placed, refused) = check("torso-01", &scene, true);
    // The hips-only swap leaves the front targets placed, correctly.
    assert!(
        placed > 0 && refused > 0,
        "{placed} placed, {refused} refused"
    );
    // Without the recorded head direction the image cues still decide
    // (exact keypoints: the hips are in view).
    let mut s = scene.clone();
    s.head_direction_in_base = None;
    check("torso-01 without the head direction", &s, true);
}

#[test]
fn the_real_capture_never_gets_a_wrong_side_placement() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let capture = pleura_camera::read_capture(&dir).expect("reads");
    let mut scene = pleura::ingest::scene_from_capture(&capture);
    // From the image cues alone (cam1's nose, cam0's hips) …
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    assert_eq!(
        loc.laterality.shoulders,
        pleura::method::laterality::LabelVerdict::Consistent,
        "{:?}",
        loc.laterality
    );
    check("atp-vitpose-01", &scene, true);
    // … and with the reference cell's head direction (+y).
    scene.head_direction_in_base = Some(nalgebra::Vector3::y());
    check("atp-vitpose-01 with the head direction", &scene, false);
    // The case: the shoulder labels swapped in both views placed T1
    // and T1L each on the other side, ≈ 67 mm towards the head.
    let mut s = scene.clone();
    for v in &mut s.views {
        swap(v.keypoints.as_mut().expect("kp"), &[(5, 6)]);
    }
    let loc = localize(&s, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    for n in ["T1", "T1L", "T2", "T2L"] {
        assert!(!loc.targets[n].usable, "{n}");
    }
}

#[test]
fn synthetic_subjects_in_both_postures_never_get_a_wrong_side_placement() {
    use pleura::synth::anatomy::SynthPosture;
    for (i, posture) in [
        (0, SynthPosture::Front),
        (1, SynthPosture::Side),
        (2, SynthPosture::Side),
    ] {
        let cap = common::synthetic_capture(21, i, posture, "vitpose-l");
        let scene = pleura::ingest::scene_from_capture(&cap);
        check(&format!("subject {i} {posture:?}"), &scene, false);
    }
}
