//! The target model past two ratios (`method::model`) inside `localize`:
//! with no feature it is the two-ratio model; with one, every target's
//! ratios are the model's on the features of the keypoints it used, and
//! its position is the paper's geometry at those ratios (both recomputed
//! here by hand from the localization's own report); a missing feature is
//! said, never silent.

mod common;

use nalgebra::{Point3, Vector3};
use pleura::method::model::LinearTarget;
use pleura::method::{localize, LinearModel, Localization, LocalizeOptions, Mode, RatioSet};

fn scene(name: &str) -> pleura::scene::Scene {
    let cap = pleura_camera::read_capture(&common::sim_fixture(name)).expect("capture");
    pleura::ingest::scene_from_capture(&cap)
}

fn constant(r: RatioSet) -> LinearModel {
    LinearModel {
        t1: LinearTarget::constant(r.t1.r1, r.t1.r2),
        t2: LinearTarget::constant(r.t2.r1, r.t2.r2),
        t4: LinearTarget::constant(r.t4.r1, r.t4.r1 * r.t4.r2),
    }
}

fn with(model: Option<&LinearModel>) -> LocalizeOptions {
    let mut o = LocalizeOptions::new(Mode::Default);
    o.linear = model.copied();
    o.validate().expect("valid");
    o
}

fn p3(a: [f64; 3]) -> Point3<f64> {
    Point3::new(a[0], a[1], a[2])
}

/// The keypoint features by hand from the gated, depth-corrected
/// keypoints (the breadth, the third, is checked in `tests/breadth.rs`).
fn features_by_hand(loc: &Localization) -> [f64; 2] {
    let ([rs, ls, rh, lh], torso) = common::corrected_torso(loc);
    [(rs - ls).norm() / torso, (rh - lh).norm() / torso]
}

#[test]
fn with_no_feature_the_model_is_the_two_ratios() {
    let s = scene("torso-01");
    let ratios = localize(&s, &with(None)).expect("localizes");
    let model = localize(&s, &with(Some(&constant(RatioSet::REFERENCE_DEFAULT)))).expect("ok");
    assert!(!ratios.targets.is_empty());
    for (name, a) in &ratios.targets {
        let b = &model.targets[name];
        assert_eq!(a.usable, b.usable, "{name}");
        let (pa, pb) = (
            a.position_before_nn.expect("a"),
            b.position_before_nn.expect("b"),
        );
        assert!(common::dist(pa, pb) < 1e-12, "{name}: {pa:?} vs {pb:?}");
        for k in 0..2 {
            assert!((a.ratios[k] - b.ratios[k]).abs() < 1e-12, "{name}");
        }
        assert!(
            b.warnings.iter().all(|w| !w.contains("target model")),
            "{name}"
        );
    }
}

#[test]
fn every_target_is_placed_at_the_models_ratios_for_its_features() {
    let s = scene("torso-01");
    let base = localize(&s, &with(None)).expect("localizes");
    let f = features_by_hand(&base);
    // A model leaning on the shoulder feature, centred a little off this
    // body so that the feature moves every ratio.
    let g = |x1: f64, x2: f64| LinearTarget {
        used: [true, false, false],
        mean: [f[0] - 0.05, 0.0, 0.0],
        scale: [0.1, 1.0, 1.0],
        min: [0.0, 0.0, 0.0],
        max: [5.0, 0.0, 0.0],
        x1: [x1, 0.04, 0.0, 0.0],
        x2: [x2, -0.06, 0.0, 0.0],
        lambda: 0.1,
    };
    let m = LinearModel {
        t1: g(0.3, 0.1),
        t2: g(0.3, 0.55),
        t4: g(0.35, 0.035),
    };
    let loc = localize(&s, &with(Some(&m))).expect("localizes");
    let z = 0.5; // (f − mean) / scale
    let mut checked = 0;
    for (name, t) in &loc.targets {
        let Some(im) = &t.intermediate else { continue };
        let got = im.features.map(|v| v.expect("features reported"));
        assert!((got[0] - f[0]).abs() < 1e-12 && (got[1] - f[1]).abs() < 1e-12);
        assert!(
            got[2] > 0.3 && got[2] < 1.5,
            "a breadth over the torso: {got:?}"
        );
        let grp = m.for_target(name).expect("a group");
        let (x1, x2) = (grp.x1[0] + 0.04 * z, grp.x2[0] - 0.06 * z);
        let side = name.starts_with("T4");
        let want = if side { [x1, x2 / x1] } else { [x1, x2] };
        for k in 0..2 {
            assert!(
                (t.ratios[k] - want[k]).abs() < 1e-12,
                "{name}: {:?} vs {want:?}",
                t.ratios
            );
        }
        // The paper's geometry at those ratios, by hand.
        let (f1, f2) = (p3(im.f1), p3(im.f2));
        let d = f2 - f1;
        let t2 = Vector3::from(im.t2);
        let scale = if side { x1 * d.norm() } else { d.norm() };
        let at = f1 + d * want[0] + t2 * (want[1] * scale);
        let p = t.position_before_nn.expect("computed");
        assert!((p3(p) - at).norm() < 1e-12, "{name}");
        // And it moved: the two ratios put it elsewhere.
        let b = base.targets[name].position_before_nn.expect("base");
        assert!(common::dist(p, b) > 1e-3, "{name} did not move");
        checked += 1;
    }
    assert!(checked >= 2, "no target checked");
}

#[test]
fn a_missing_feature_is_the_populations_mean_and_says_so() {
    // The real capture: both hips fail their gates, so no target has its
    // features, and T1/T2 (shoulders only) are still placed.
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let s = pleura::ingest::scene_from_capture(&pleura_camera::read_capture(&dir).expect("reads"));
    let mut m = constant(RatioSet::REFERENCE_DEFAULT);
    m.t1 = LinearTarget {
        used: [true, true, false],
        mean: [0.9, 0.7, 0.0],
        scale: [0.1, 0.1, 1.0],
        min: [0.5, 0.4, 0.0],
        max: [1.3, 1.0, 0.0],
        x1: [0.3, 0.05, 0.05, 0.0],
        x2: [0.1, 0.05, -0.05, 0.0],
        lambda: 0.1,
    };
    let loc = localize(&s, &with(Some(&m))).expect("localizes");
    let t1 = &loc.targets["T1"];
    assert!(t1.usable, "{:?}", t1.refusals);
    assert!(
        (t1.ratios[0] - 0.3).abs() < 1e-15 && (t1.ratios[1] - 0.1).abs() < 1e-15,
        "the intercepts: {:?}",
        t1.ratios
    );
    assert!(
        t1.warnings
            .iter()
            .any(|w| w.contains("target model") && w.contains("hip") && w.contains("mean")),
        "{:?}",
        t1.warnings
    );
    assert!(t1
        .intermediate
        .as_ref()
        .is_some_and(|i| i.features.iter().all(Option::is_none)));
    // T2's model reads no feature: nothing to say.
    assert!(loc.targets["T2"]
        .warnings
        .iter()
        .all(|w| !w.contains("target model")));
}

#[test]
fn paper_mode_refuses_a_target_model() {
    let mut o = LocalizeOptions::new(Mode::Paper);
    o.linear = Some(constant(RatioSet::REFERENCE_DEFAULT));
    let e = o.validate().expect_err("refused");
    assert!(e.contains("paper"), "{e}");
}
