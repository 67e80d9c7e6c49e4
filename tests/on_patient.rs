//! Targets on the patient, or refused. The oracle is independent of the
//! localizer: the synthetic body each capture was rendered from, rebuilt
//! from its `truth.json` record, and the distance from a placement to its
//! skin.

mod common;

use nalgebra::Point3;
use pleura::method::{localize, LocalizeOptions, Mode, RatioSet, Ratios, TargetRefusal};
use pleura::synth::anatomy::SynthPosture;
use pleura::synth::truth_body::TruthBody;

fn subject(
    seed: u64,
    index: u64,
    posture: SynthPosture,
    keypoints: &str,
) -> (pleura::scene::Scene, TruthBody) {
    let cap = common::synthetic_capture(seed, index, posture, keypoints);
    let body = TruthBody::from_truth(&cap.truth.as_ref().expect("truth").subject)
        .expect("rebuilds")
        .expect("synthetic");
    (pleura::ingest::scene_from_capture(&cap), body)
}

/// Every usable target within 10 mm of the true skin; returns the kinds
/// of the refusals seen.
fn check(
    label: &str,
    scene: &pleura::scene::Scene,
    body: &TruthBody,
    ratios: RatioSet,
) -> Vec<&'static str> {
    let mut opts = LocalizeOptions::new(Mode::Default);
    opts.ratios = ratios;
    let loc = localize(scene, &opts).expect("localizes");
    let mut kinds = Vec::new();
    for (name, t) in &loc.targets {
        kinds.extend(t.refusals.iter().map(TargetRefusal::kind));
        if !t.usable {
            continue;
        }
        let p = Point3::from(t.position_in_base.expect("placed"));
        let d = body.skin_distance_m(&p);
        assert!(
            d <= 0.010,
            "{label}: {name} placed {:.1} mm from the true skin ({:?})",
            d * 1e3,
            t.on_patient
        );
    }
    kinds
}

#[test]
fn the_interpolated_edge_of_a_held_out_subject_is_refused() {
    // Regression: held-out subject 11 of seed 2, side posture, OpenPose-like
    // keypoints, ratios fitted on seed 1's 30 subjects: T4L was placed
    // 11 mm off the true skin, on surface the fusion interpolated where no
    // view's depth saw it.
    let (scene, body) = subject(2, 11, SynthPosture::Side, "openpose");
    let fitted = RatioSet {
        t1: Ratios {
            r1: 0.247_690_07,
            r2: 0.169_802_67,
        },
        t2: Ratios {
            r1: 0.247_768_81,
            r2: 0.454_216_60,
        },
        t4: Ratios {
            r1: 0.430_312_81,
            r2: 0.123_465_16,
        },
    };
    let kinds = check("seed 2 subject 11 side", &scene, &body, fitted);
    assert!(kinds.contains(&"unobserved"), "{kinds:?}");
}

#[test]
fn ratios_that_push_targets_off_the_body_are_refused_by_the_patients_surface() {
    // Sweep the side and front models' lateral ratio past the body's edge
    // and onto the stretcher: every placement stays on the skin, and the
    // patient's segmentation is what refuses the others (the stretcher, or
    // the body's edge) — not only the older drop-below-the-skin gate.
    let mut kinds = Vec::new();
    for (seed, index, posture) in [
        (2, 1, SynthPosture::Side),
        (2, 5, SynthPosture::Side),
        (2, 6, SynthPosture::Front),
    ] {
        let (scene, body) = subject(seed, index, posture, "vitpose-l");
        for r2 in [0.1, 0.3, 0.5, 0.7, 0.9, 1.1] {
            let mut ratios = RatioSet::REFERENCE_DEFAULT;
            ratios.t4.r2 = r2;
            ratios.t1.r2 = r2;
            kinds.extend(check(
                &format!("seed {seed} subject {index} {posture:?}, r2 {r2}"),
                &scene,
                &body,
                ratios,
            ));
        }
    }
    for k in ["on_support", "at_silhouette_edge"] {
        assert!(kinds.contains(&k), "no {k} refusal in the sweep: {kinds:?}");
    }
}

/// A capture with no patient in it (each view's depth a flat plane 0.6 m
/// from its camera; the keypoints file unchanged) places no target anyone
/// could move on: nothing segmented a patient, and the joints lie deeper
/// under that "surface" than a shoulder lies under the skin. Before, T1,
/// T1L, T2 and T2L were usable, T1L 0.21 m above the triangulated left
/// shoulder on a surface that is no body, with a capture-level warning
/// only.
#[test]
fn targets_nobody_could_check_are_refused() {
    let cap = pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("capture");
    let mut scene = pleura::ingest::scene_from_capture(&cap);
    for v in &mut scene.views {
        let z = (0.6 / v.depth_scale_m).round() as u16;
        v.depth_raw.iter_mut().for_each(|d| *d = z);
    }
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    assert!(
        loc.warnings.iter().any(|w| w.contains("not segmented")),
        "{:?}",
        loc.warnings
    );
    for (name, t) in &loc.targets {
        assert!(!t.usable, "{name} is usable on a flat plane: {t:?}");
    }
    // Those that were usable before are refused for these reasons now.
    for name in ["T1", "T1L", "T2", "T2L"] {
        let kinds: Vec<&str> = loc.targets[name]
            .refusals
            .iter()
            .map(TargetRefusal::kind)
            .collect();
        assert!(
            kinds.contains(&"patient_not_segmented") || kinds.contains(&"unusable_keypoint"),
            "{name}: {kinds:?}"
        );
    }
    // Nearer the cameras (0.5 m) the plane lies farther above the
    // triangulated shoulders than a shoulder lies under the skin: the
    // joints are out by the anatomical bound too.
    let mut near = pleura::ingest::scene_from_capture(&cap);
    for v in &mut near.views {
        let z = (0.5 / v.depth_scale_m).round() as u16;
        v.depth_raw.iter_mut().for_each(|d| *d = z);
    }
    let loc = localize(&near, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    // (The planes face the tilted cameras: the left shoulder lies deepest.)
    let k = &loc.keypoints["left_shoulder"];
    assert!(!k.ok, "{k:?}");
    assert!(
        k.problems
            .iter()
            .any(|p| p.contains("deeper than a shoulder lies")),
        "{:?}",
        k.problems
    );
    assert!(loc.targets.values().all(|t| !t.usable));
    // The same capture with its patient: the front targets are usable, no
    // joint out by the bound.
    let real = pleura::ingest::scene_from_capture(&cap);
    let loc = localize(&real, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    for t in ["T1", "T2", "T4"] {
        assert!(loc.targets[t].usable, "{t}: {:?}", loc.targets[t].refusals);
    }
}
