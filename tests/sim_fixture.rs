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

/// The targets on the synthetic torso, computed from its analytic
/// definition by a plain transcription of ../shared/METHOD.md step 5 that
/// shares nothing with `method::targets` or `TorsoSpec::truth_targets`:
/// the torso is the half-ellipse z = stretcher + depth·√(1 − u²),
/// u = (x − centre)/half-width, below the shoulder line; the joints sit at
/// the spec's offsets and are lifted to the skin above them; the ratios are
/// the reference defaults as METHOD.md prints them; `t2` points caudally
/// (front models) or towards the midline (side models); normals are the
/// ellipse's analytic gradient. Positions (m) and unit normals by name.
fn independent_truth(spec: &TorsoSpec) -> Vec<(&'static str, [f64; 3], [f64; 3])> {
    let cx = spec.center_x_m;
    let skin = |x: f64, y: f64| {
        let u = (x - cx) / spec.half_width_m;
        assert!(u.abs() < 1.0 && y <= spec.shoulder_y_m && y > spec.hip_y_m - 0.15);
        [
            x,
            y,
            spec.stretcher_z_m + spec.depth_m * (1.0 - u * u).sqrt(),
        ]
    };
    let normal = |x: f64| {
        let u = (x - cx) / spec.half_width_m;
        // dz/dx of the ellipse; nothing varies along y below the shoulders.
        let dzdx = -spec.depth_m * u / (spec.half_width_m * (1.0 - u * u).sqrt());
        let n = (dzdx * dzdx + 1.0).sqrt();
        [-dzdx / n, 0.0, 1.0 / n]
    };
    let (sy, hy) = (spec.shoulder_y_m, spec.hip_y_m);
    let right_shoulder = skin(cx - spec.shoulder_offset_m, sy);
    let left_shoulder = skin(cx + spec.shoulder_offset_m, sy);
    let right_hip = skin(cx - spec.hip_offset_m, hy);
    let left_hip = skin(cx + spec.hip_offset_m, hy);
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |a: [f64; 3]| (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    // The horizontal unit perpendicular to `d`, the one whose dot with
    // `towards` (a horizontal direction) is positive.
    let perp = |d: [f64; 3], towards: [f64; 2]| {
        let h = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let p = [-d[1] / h, d[0] / h];
        if p[0] * towards[0] + p[1] * towards[1] > 0.0 {
            p
        } else {
            [-p[0], -p[1]]
        }
    };
    // Front: F3 = F1 + r1·(F2 − F1), T = F3 + r2·‖F2 − F1‖·t2 (caudal: −y).
    let front = |f1: [f64; 3], f2: [f64; 3], r1: f64, r2: f64| {
        let d = sub(f2, f1);
        let t2 = perp(d, [0.0, -1.0]);
        let l = norm(d);
        [
            f1[0] + r1 * d[0] + r2 * l * t2[0],
            f1[1] + r1 * d[1] + r2 * l * t2[1],
        ]
    };
    // Side: S3 = S1 + r1·(S2 − S1), T4 = S3 + r2·‖S3 − S1‖·t2 (medial).
    let side = |s1: [f64; 3], s2: [f64; 3], r1: f64, r2: f64| {
        let d = sub(s2, s1);
        let medial = [cx - s1[0], 0.0];
        let t2 = perp(d, medial);
        let l13 = r1 * norm(d);
        [
            s1[0] + r1 * d[0] + r2 * l13 * t2[0],
            s1[1] + r1 * d[1] + r2 * l13 * t2[1],
        ]
    };
    let xy = [
        ("T1", front(right_shoulder, left_shoulder, 0.3, 0.1)),
        ("T2", front(right_shoulder, left_shoulder, 0.3, 0.55)),
        ("T1L", front(left_shoulder, right_shoulder, 0.3, 0.1)),
        ("T2L", front(left_shoulder, right_shoulder, 0.3, 0.55)),
        ("T4", side(right_shoulder, right_hip, 0.35, 0.1)),
        ("T4L", side(left_shoulder, left_hip, 0.35, 0.1)),
    ];
    xy.iter()
        .map(|(n, [x, y])| (*n, skin(*x, *y), normal(*x)))
        .collect()
}

#[test]
fn the_committed_truth_is_the_independent_transcriptions() {
    // truth.json (written by the generator through the method's own target
    // code) against the transcription: the same targets to 1e-9 m, the
    // central-difference normals to 1e-4°.
    let (_, capture) = scene();
    let truth = capture.truth.expect("truth.json");
    let ours = independent_truth(&TorsoSpec::default());
    assert_eq!(truth.targets.len(), ours.len());
    for (name, p, n) in ours {
        let t = &truth.targets[name];
        let e = dist(p, t.position_in_base);
        assert!(e < 1e-9, "{name}: truth.json {e} m from the transcription");
        let a = angle_deg(n, t.normal_in_base, false);
        assert!(a < 1e-4, "{name}: truth.json's normal {a} deg off");
    }
}

#[test]
fn default_mode_recovers_analytic_truth() {
    // The README's figures, at the precision it prints them: every target
    // within 0.07 mm and 0.21° of the independent truth (noise-free depth:
    // what is left is fusion and 1 mm quantisation).
    let (scene, _) = scene();
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    assert_eq!(loc.targets.len(), 6);
    let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
    for (name, p, n) in independent_truth(&TorsoSpec::default()) {
        let got = &loc.targets[name];
        assert!(got.usable, "{name}: {:?}", got.refusals);
        let e = dist(got.position_in_base.expect("placed"), p) * 1e3;
        let a = angle_deg(got.normal_in_base.expect("normal"), n, false);
        eprintln!("{name}: {e:.4} mm, {a:.4} deg");
        worst_mm = worst_mm.max(e);
        worst_deg = worst_deg.max(a);
    }
    assert!(worst_mm < 0.075, "worst {worst_mm} mm (README: 0.07 mm)");
    assert!(worst_deg < 0.215, "worst {worst_deg} deg (README: 0.21°)");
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
