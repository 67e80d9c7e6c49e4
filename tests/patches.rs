//! Default mode fused by patches (`surface.patches`, on by default) gives
//! the answer of the region of interest fused whole: every target's
//! usability and refusals, position, nearest cloud point, normal and probe
//! pose, every keypoint's depth update — on the real capture, the
//! project's synthetic torso and rendered subjects of both postures with
//! every pose model's keypoints. The two differ only in the order of the
//! floating-point sums inside a 1 cm cell.

mod common;

use pleura::method::{localize, Localization, LocalizeOptions, Mode};
use pleura::synth::anatomy::SynthPosture;
use pleura::synth::{render_subject, SynthConfig};

const POSITION_M: f64 = 1e-9;
const NORMAL_DEG: f64 = 1e-6;

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (a, b) = (nalgebra::Vector3::from(a), nalgebra::Vector3::from(b));
    a.cross(&b).norm().atan2(a.dot(&b)).to_degrees()
}

fn close(what: &str, a: Option<[f64; 3]>, b: Option<[f64; 3]>) {
    match (a, b) {
        (None, None) => {}
        (Some(a), Some(b)) => {
            let d = common::dist(a, b);
            assert!(d <= POSITION_M, "{what}: {a:?} vs {b:?} ({d:e} m)");
        }
        _ => panic!("{what}: {a:?} vs {b:?}"),
    }
}

/// Equal, numbers within 1e-9 (the refusals' measured values).
fn json_close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            (x.as_f64().unwrap_or(f64::NAN) - y.as_f64().unwrap_or(f64::NAN)).abs() <= 1e-9
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(u, v)| json_close(u, v))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, u)| y.get(k).is_some_and(|v| json_close(u, v)))
        }
        _ => a == b,
    }
}

/// Both ways; the number of targets compared.
fn compare(label: &str, scene: &pleura::scene::Scene) -> usize {
    let patched = LocalizeOptions::new(Mode::Default);
    let mut whole = patched;
    whole.surface.patches = false;
    let run = |o: &LocalizeOptions| -> Option<Localization> { localize(scene, o).ok() };
    let (a, b) = match (run(&patched), run(&whole)) {
        (Some(a), Some(b)) => (a, b),
        (None, None) => return 0,
        (a, b) => panic!(
            "{label}: patches {} / whole region {}",
            a.is_some(),
            b.is_some()
        ),
    };
    assert!(a.surface.patches.is_some() && b.surface.patches.is_none());
    for (name, k) in &b.keypoints {
        close(
            &format!("{label} {name} depth update"),
            a.keypoints[name].after_nn_in_base,
            k.after_nn_in_base,
        );
        assert_eq!(a.keypoints[name].ok, k.ok, "{label} {name}");
    }
    assert_eq!(
        a.targets.keys().collect::<Vec<_>>(),
        b.targets.keys().collect::<Vec<_>>()
    );
    for (name, t) in &b.targets {
        let p = &a.targets[name];
        let what = format!("{label} {name}");
        assert_eq!(
            p.usable, t.usable,
            "{what}: {:?} vs {:?}",
            p.refusals, t.refusals
        );
        assert!(
            json_close(
                &serde_json::to_value(&p.refusals).expect("json"),
                &serde_json::to_value(&t.refusals).expect("json"),
            ),
            "{what}: {:?} vs {:?}",
            p.refusals,
            t.refusals
        );
        close(
            &format!("{what} position"),
            p.position_in_base,
            t.position_in_base,
        );
        close(
            &format!("{what} NN point"),
            p.nn_point_in_base,
            t.nn_point_in_base,
        );
        match (p.normal_in_base, t.normal_in_base) {
            (Some(x), Some(y)) => {
                let ang = angle(x, y);
                assert!(ang <= NORMAL_DEG, "{what} normal {ang:e}°");
            }
            (x, y) => assert_eq!(x.is_some(), y.is_some(), "{what} normal"),
        }
        match (p.probe_pose, t.probe_pose) {
            (Some(x), Some(y)) => {
                let d = x
                    .iter()
                    .zip(&y)
                    .map(|(u, v)| (u - v).abs())
                    .fold(0.0, f64::max);
                assert!(d <= POSITION_M, "{what} probe pose {x:?} vs {y:?}");
            }
            (x, y) => assert_eq!(x.is_some(), y.is_some(), "{what} probe pose"),
        }
    }
    // Fewer blocks: the point of it.
    assert!(
        a.surface.blocks < b.surface.blocks,
        "{label}: {} blocks against {}",
        a.surface.blocks,
        b.surface.blocks
    );
    b.targets.len()
}

#[test]
fn patches_place_the_whole_regions_targets_on_the_real_capture() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    assert!(
        compare(
            "atp-vitpose-01",
            &pleura::ingest::scene_from_capture(&capture)
        ) > 0
    );
}

#[test]
fn patches_place_the_whole_regions_targets_on_the_synthetic_torso() {
    let capture =
        pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("fixture reads");
    assert!(compare("torso-01", &pleura::ingest::scene_from_capture(&capture)) > 0);
}

#[test]
fn patches_place_the_whole_regions_targets_on_rendered_subjects() {
    let cfg = SynthConfig::default().resolved();
    let mut compared = 0;
    for index in 0..3 {
        for posture in [SynthPosture::Front, SynthPosture::Side] {
            let sc = render_subject(&cfg, 21, index, posture);
            for (key, set) in &sc.keypoint_sets {
                let mut capture = sc.capture.clone();
                capture.keypoints = Some(set.clone());
                let scene = pleura::ingest::scene_from_capture(&capture);
                compared += compare(&format!("s{index} {posture:?} {key}"), &scene);
            }
        }
    }
    assert!(compared >= 20, "{compared} targets compared");
}
