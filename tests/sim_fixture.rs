//! The project's own synthetic capture: default mode recovers the analytic
//! truth, and fusing only the region of interest gives the same targets as
//! fusing the whole scene.

mod common;

use common::{angle_deg, dist, sim_fixture};
use pleura::method::{localize, LocalizeOptions, Mode};
use pleura::synth_simple::TorsoSpec;

fn scene() -> (pleura::scene::Scene, pleura_camera::Capture) {
    let capture = pleura_camera::read_capture(&sim_fixture("torso-01")).expect("sim fixture reads");
    (pleura::ingest::scene_from_capture(&capture), capture)
}

#[test]
fn default_mode_recovers_analytic_truth() {
    let (scene, capture) = scene();
    let truth = capture.truth.expect("truth.json");
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    assert_eq!(loc.targets.len(), 6);
    for (name, t) in &truth.targets {
        let got = &loc.targets[name];
        assert!(got.ok, "{name}: {:?}", got.error);
        let e = dist(got.position_in_base.expect("placed"), t.position_in_base);
        let a = angle_deg(got.normal_in_base.expect("normal"), t.normal_in_base, false);
        // Noise-free depth: what is left is fusion and 1 mm quantisation.
        assert!(e < 0.5e-3, "{name}: {e} m from truth");
        assert!(a < 0.5, "{name}: normal {a} deg from truth");
    }
}

#[test]
fn roi_fusion_gives_the_same_targets_as_the_full_volume() {
    let (scene, _) = scene();
    let roi = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("roi");
    let mut full_opts = LocalizeOptions::new(Mode::Default);
    full_opts.surface.use_roi = false;
    let full = localize(&scene, &full_opts).expect("full");
    assert!(roi.surface.roi_xy.is_some() && full.surface.roi_xy.is_none());
    assert!(
        roi.surface.blocks < full.surface.blocks,
        "the ROI must fuse less"
    );
    for (name, a) in &roi.targets {
        let b = &full.targets[name];
        assert_eq!(a.ok, b.ok, "{name}");
        if a.ok {
            assert!(
                dist(
                    a.position_in_base.expect("p"),
                    b.position_in_base.expect("p")
                ) < 1e-12,
                "{name}"
            );
            assert!(
                angle_deg(
                    a.normal_in_base.expect("n"),
                    b.normal_in_base.expect("n"),
                    false
                ) < 1e-6,
                "{name}"
            );
        }
    }
}

#[test]
fn paper_mode_ignores_the_depth_offset_and_pays_for_it() {
    // The fixture has a known 15 mm depth-to-colour offset; paper mode
    // integrates depth with the colour pose, as the reference does, so its
    // surface is misregistered. Measured against the analytic height.
    let (scene, _) = scene();
    let spec = TorsoSpec::default();
    let d = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("default");
    let p = localize(&scene, &LocalizeOptions::new(Mode::Paper)).expect("paper");
    let mut worst_paper = 0.0f64;
    for joint in ["left_shoulder", "right_shoulder"] {
        let err = |loc: &pleura::method::Localization| {
            let q = loc.keypoints[joint].after_nn_in_base.expect("updated");
            (q[2] - spec.height(q[0], q[1])).abs()
        };
        let (ed, ep) = (err(&d), err(&p));
        eprintln!("{joint}: surface height error default {ed:.4} m, paper {ep:.4} m");
        assert!(ed < 1e-3, "{joint}: default mode surface off by {ed} m");
        worst_paper = worst_paper.max(ep);
    }
    assert!(worst_paper > 5e-3, "paper mode should be misregistered, worst {worst_paper} m");
}

#[test]
fn committed_truth_is_what_the_generator_computes() {
    let (_, capture) = scene();
    let truth = capture.truth.expect("truth");
    let fresh = TorsoSpec::default().truth_targets(&pleura::method::RatioSet::REFERENCE_DEFAULT);
    assert_eq!(truth.targets.len(), fresh.len());
    for (name, (p, n)) in fresh {
        let t = &truth.targets[&name];
        assert!(
            dist(t.position_in_base, [p.x, p.y, p.z]) < 1e-12,
            "{name}: regenerate with `pleura make-fixture`"
        );
        assert!(angle_deg(t.normal_in_base, [n.x, n.y, n.z], false) < 1e-9);
    }
}
