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
        assert!(got.usable, "{name}: {:?}", got.refusals);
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
    assert!(roi.surface.roi.is_some() && full.surface.roi.is_none());
    assert!(
        roi.surface.blocks < full.surface.blocks,
        "the ROI must fuse less"
    );
    for (name, a) in &roi.targets {
        let b = &full.targets[name];
        assert_eq!(a.usable, b.usable, "{name}");
        if a.usable {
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
    assert!(
        worst_paper > 5e-3,
        "paper mode should be misregistered, worst {worst_paper} m"
    );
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

#[test]
fn depth_registered_to_colour_matches_the_colour_cameras_own_ray_cast() {
    use nalgebra::Point2;
    use pleura::geometry::registration::register_depth_to_color;
    use pleura::geometry::transform::{origin, transform_point};
    let (scene, _) = scene();
    let spec = TorsoSpec::default();
    for view in &scene.views {
        let c_from_d = view.color_from_depth.expect("known offset");
        let reg = |m| {
            register_depth_to_color(
                &view.depth_raw,
                view.depth_scale_m,
                &view.depth_camera,
                &view.color_camera,
                m,
            )
        };
        let (good, naive) = (reg(&c_from_d), reg(&nalgebra::Matrix4::identity()));
        let base_from_color = view.base_from_color;
        let color_from_base = base_from_color.try_inverse().expect("rigid");
        let o = origin(&base_from_color);
        let (mut eg, mut en) = (Vec::new(), Vec::new());
        for v in (0..480).step_by(7) {
            for u in (0..640).step_by(7) {
                let i = v * 640 + u;
                let p = view
                    .color_camera
                    .deproject(&Point2::new(u as f64, v as f64), 1.0);
                let dir = (transform_point(&base_from_color, &p) - o).normalize();
                let Some(hit) = spec.cast(&o, &dir) else {
                    continue;
                };
                let z = transform_point(&color_from_base, &hit).z;
                if good[i] > 0.0 {
                    eg.push((f64::from(good[i]) - z).abs());
                }
                if naive[i] > 0.0 {
                    en.push((f64::from(naive[i]) - z).abs());
                }
            }
        }
        let median = |mut e: Vec<f64>| {
            e.sort_by(f64::total_cmp);
            e[e.len() / 2]
        };
        let (mg, mn) = (median(eg.clone()), median(en));
        let p95 = {
            eg.sort_by(f64::total_cmp);
            eg[eg.len() * 95 / 100]
        };
        eprintln!(
            "{}: registered median {mg:.5} m p95 {p95:.5}, co-located median {mn:.5} m",
            view.name
        );
        assert!(mg < 1e-3, "{}: registration error {mg} m", view.name);
        assert!(
            mn > 2.0 * mg,
            "{}: ignoring the offset should cost accuracy",
            view.name
        );
    }
}
