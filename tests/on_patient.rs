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
