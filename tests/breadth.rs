//! The patient's segmentation stands on the stretcher, and the chest's
//! breadth measured on it is the body's. The oracle is independent of the
//! measurement: the synthetic body each capture was rendered from
//! (rebuilt from its `truth.json` record) and the cell's stretcher top.

use nalgebra::{Point3, Vector3};
use pleura::method::on_patient::PatientViews;
use pleura::method::surface::depth_poses;
use pleura::method::{breadth, localize, LocalizeOptions, Mode};
use pleura::synth::anatomy::SynthPosture;
use pleura::synth::truth_body::TruthBody;

mod common;

/// A rendered subject with exact keypoints, its body and its truth
/// targets.
fn subject(
    seed: u64,
    index: u64,
    posture: SynthPosture,
) -> (pleura::scene::Scene, TruthBody, Vec<Point3<f64>>) {
    let cap = common::synthetic_capture(seed, index, posture, "exact");
    let truth = cap.truth.as_ref().expect("truth");
    let body = TruthBody::from_truth(&truth.subject)
        .expect("rebuilds")
        .expect("synthetic");
    let targets = truth
        .targets
        .values()
        .map(|t| Point3::from(t.position_in_base))
        .collect();
    (pleura::ingest::scene_from_capture(&cap), body, targets)
}

/// Every view's support is the stretcher's top: a truth target's height
/// above it is its height above the stretcher (the cell's body origin is
/// on the stretcher's top). Before the search for a covered stretcher,
/// cam0 of these two subjects (development seed 1) stood the patient on
/// the floor, 0.8 m lower: the stretcher beside a short subject carried
/// less than half of what the floor did, and beside a broad one it was too
/// covered to be found — so the stretcher counted as the patient there.
#[test]
fn the_support_is_the_stretcher_even_when_it_is_hard_to_see() {
    let stretcher_z = pleura::synth::SynthConfig::default()
        .cell
        .patient_origin_in_base[2];
    for (index, posture) in [(10, SynthPosture::Side), (7, SynthPosture::Front)] {
        let (scene, _, truth) = subject(1, index, posture);
        let (poses, _) = depth_poses(&scene, Mode::Default);
        let patient = PatientViews::segment(&scene, &poses);
        assert!(patient.failures().is_empty(), "{:?}", patient.failures());
        let mut checked = 0;
        for p in &truth {
            for e in patient.evidence(p, &scene) {
                let want = p.z - stretcher_z;
                assert!(
                    (e.height_above_support_m - want).abs() < 0.01,
                    "s{index:03} {posture:?} {}: {:.3} m above its support, {want:.3} m above the stretcher",
                    e.view,
                    e.height_above_support_m
                );
                checked += 1;
            }
        }
        assert!(checked >= 4, "s{index:03}: {checked} checks");
    }
}

/// What the views' depth can see of the body's outline at one level of
/// the axis: the cross-section's boundary (found from `at`, inside the
/// body, along 720 rays in the vertical plane across the axis), each
/// boundary point kept when some camera sees it (the segment to the
/// camera does not pass inside the body) at an incidence of at most
/// `max_incidence_deg` from the skin's normal, and the span across the
/// axis from the extreme kept points. Both cameras stand to one side of
/// the stretcher, so the far flank is seen only above its widest point,
/// and a depth camera returns nothing at grazing incidence (the
/// generator's D415: data to 70°, a rising drop-out to none at 82°).
fn visible_span(
    body: &TruthBody,
    at: Point3<f64>,
    across: Vector3<f64>,
    cameras: &[Point3<f64>],
    max_incidence_deg: f64,
) -> f64 {
    let cos_max = max_incidence_deg.to_radians().cos();
    let up = Vector3::z();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for k in 0..720 {
        let phi = f64::from(k) * std::f64::consts::PI / 360.0;
        let dir = across * phi.cos() + up * phi.sin();
        // Out from inside to the first outside step, then bisect.
        let mut r = 0.0;
        while r < 0.6 && body.inside(&(at + dir * (r + 0.002))) {
            r += 0.002;
        }
        let (mut a, mut b) = (r, r + 0.002);
        for _ in 0..20 {
            let m = 0.5 * (a + b);
            if body.inside(&(at + dir * m)) {
                a = m;
            } else {
                b = m;
            }
        }
        let p = at + dir * (b + 0.001);
        let normal = body.skin_normal_in_base(&p);
        let seen = cameras.iter().any(|c| {
            let v = c - p;
            if normal.is_none_or(|n| n.dot(&v.normalize()) < cos_max) {
                return false;
            }
            let steps = (v.norm() / 0.004) as usize;
            (1..steps).all(|s| !body.inside(&(p + v * (s as f64 / steps as f64))))
        });
        if seen {
            let c = (p - at).dot(&across);
            lo = lo.min(c);
            hi = hi.max(c);
        }
    }
    hi - lo
}

/// The measured breadth against the outline the depth sees, slice by
/// slice as the measurement takes it (the median of the band's slices),
/// on the axis the localization's own keypoints give: between the
/// outline seen at up to 70° and at up to 82° incidence, within 8 mm (the
/// segmentation samples every 4th pixel, ≈ 7 mm at the cell's range).
#[test]
fn the_chest_breadth_is_the_outline_the_views_see() {
    for index in [0, 3, 10] {
        let (scene, body, _) = subject(21, index, SynthPosture::Side);
        let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
        let ([rs, ls, rh, lh], torso) = common::corrected_torso(&loc);
        let t = loc.targets.values().find_map(|t| t.intermediate.as_ref());
        let measured = t.expect("a target").features[2].expect("measured") * torso;
        let (sh, hp) = (nalgebra::center(&rs, &ls), nalgebra::center(&rh, &lh));
        let mut axis = hp - sh;
        axis.z = 0.0;
        let across = Vector3::new(-axis.y, axis.x, 0.0).normalize();
        let (poses, _) = depth_poses(&scene, Mode::Default);
        let cameras: Vec<Point3<f64>> = poses
            .iter()
            .map(|m| Point3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]))
            .collect();
        let [lo, hi] = breadth::BAND;
        let outline = |deg: f64| {
            let mut spans: Vec<f64> = (0..breadth::SLICES)
                .map(|s| {
                    let f = lo + (hi - lo) * (s as f64 + 0.5) / breadth::SLICES as f64;
                    visible_span(&body, sh + axis * f, across, &cameras, deg)
                })
                .collect();
            spans.sort_by(f64::total_cmp);
            f64::midpoint(spans[3], spans[4])
        };
        let (inner, outer) = (outline(70.0), outline(82.0));
        assert!(
            measured > inner - 0.008 && measured < outer + 0.008,
            "s{index:03}: measured {:.1} mm, the outline seen at ≤ 70° {:.1} mm, at ≤ 82° {:.1} mm",
            measured * 1e3,
            inner * 1e3,
            outer * 1e3
        );
    }
}
