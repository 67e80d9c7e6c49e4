//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

pub mod isolate;

/// The real captures in `../shared/fixtures` (or `$PLEURA_SHARED_FIXTURES`).
/// `None`, with a line saying so, where they are absent: they are not ours to
/// redistribute, so a user's checkout does not have them. Under CI (`CI`
/// set, as CI services and `.ci/run` do) an absent fixture fails the test
/// instead: there a skip would hide that the real-data checks never ran.
/// `CI` is set (`.ci/run` sets it): a check that cannot run here must fail
/// instead of skipping.
pub fn under_ci() -> bool {
    std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "0" && v != "false")
}

pub fn shared_fixture(name: &str) -> Option<PathBuf> {
    let base = std::env::var_os("PLEURA_SHARED_FIXTURES").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures"),
        PathBuf::from,
    );
    let dir = base.join(name);
    if dir.join("capture.json").is_file() {
        Some(dir)
    } else {
        assert!(
            !under_ci(),
            "shared fixture {} not found and CI is set: the real-capture checks must run in CI",
            dir.display()
        );
        eprintln!(
            "SKIPPED: shared fixture {} not found (set PLEURA_SHARED_FIXTURES to the folder holding it)",
            dir.display()
        );
        None
    }
}

/// The project's own generated capture.
pub fn sim_fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("sim-fixtures")
        .join(name)
}

pub fn v3(v: &serde_json::Value) -> [f64; 3] {
    let a = v.as_array().expect("array");
    [
        a[0].as_f64().expect("f64"),
        a[1].as_f64().expect("f64"),
        a[2].as_f64().expect("f64"),
    ]
}

pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Angle between two directions in degrees, optionally ignoring sign.
pub fn angle_deg(a: [f64; 3], b: [f64; 3], up_to_sign: bool) -> f64 {
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let nb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    let c = (dot / (na * nb)).clamp(-1.0, 1.0);
    let c = if up_to_sign { c.abs() } else { c };
    c.acos().to_degrees()
}

/// The chest surface height of the motion tests (m, base frame).
pub const MOTION_SURFACE_Z: f64 = 0.05;

/// Wall time of the motion tests (s since the Unix epoch).
pub const MOTION_NOW_S: f64 = 1.8e9;

/// A usable scan target on a horizontal chest at (0.3, 0.1, 0.05), probe
/// straight down, captured 2 s ago.
pub fn motion_target() -> pleura::motion::plan::TargetFix {
    use nalgebra::{Point3, Vector3};
    pleura::motion::plan::TargetFix {
        name: "T1".into(),
        position_in_base: Point3::new(0.3, 0.1, MOTION_SURFACE_Z),
        normal_in_base: Vector3::z(),
        base_from_tool: pleura::geometry::rotation::frame_from_z_and_x_hint(
            &-Vector3::z(),
            &Vector3::y(),
        )
        .expect("frame"),
        captured_at_s: MOTION_NOW_S - 2.0,
        single_view_inputs: Vec::new(),
    }
}

/// The executor with the default envelope and approach, a 0.2 s hold.
pub fn motion_executor() -> pleura::motion::executor::Executor {
    pleura::motion::executor::Executor::new(
        pleura::motion::envelope::Envelope::new(pleura::motion::envelope::EnvelopeConfig::default())
            .expect("envelope"),
        pleura::motion::plan::ApproachConfig {
            hold_s: 0.2,
            ..pleura::motion::plan::ApproachConfig::default()
        },
        pleura_robot::checks::MotionChecks::default().stop_decel_mps2,
    )
    .expect("executor")
}

/// What one run did.
pub struct Run {
    pub outcome: pleura::motion::events::Outcome,
    pub events: Vec<pleura::motion::events::Event>,
    /// Operator polls made (one per cycle, before each read).
    pub polls: usize,
}

impl Run {
    /// The phases entered, in order.
    pub fn phases(&self) -> Vec<pleura::motion::events::Phase> {
        self.events
            .iter()
            .filter_map(|e| match e {
                pleura::motion::events::Event::Phase { phase, .. } => Some(*phase),
                _ => None,
            })
            .collect()
    }
}

/// Run an approach with the runner: `input(poll, events so far)` is the
/// operator; `pace` waits for the next cycle.
pub fn run_motion(
    ex: &mut pleura::motion::executor::Executor,
    robot: &mut dyn pleura_robot::Robot,
    fix: &pleura::motion::plan::TargetFix,
    input: &mut dyn FnMut(
        usize,
        &[pleura::motion::events::Event],
    ) -> pleura::motion::events::OperatorInput,
    pace: &mut dyn FnMut(),
) -> Result<Run, pleura::motion::events::MotionError> {
    use std::cell::RefCell;
    let events = RefCell::new(Vec::new());
    let mut polls = 0usize;
    let outcome = {
        let mut inp = || {
            polls += 1;
            let ev = events.borrow();
            input(polls, &ev)
        };
        let mut ev = |e: &pleura::motion::events::Event| events.borrow_mut().push(e.clone());
        let mut hooks = pleura::motion::runner::Hooks {
            input: &mut inp,
            pace,
            event: &mut ev,
        };
        pleura::motion::runner::run_approach(ex, robot, fix, MOTION_NOW_S, &mut hooks)?
    };
    Ok(Run {
        outcome,
        events: events.into_inner(),
        polls,
    })
}

/// The phase the last event put the approach in.
pub fn current_phase(events: &[pleura::motion::events::Event]) -> pleura::motion::events::Phase {
    events
        .iter()
        .rev()
        .find_map(|e| match e {
            pleura::motion::events::Event::Phase { phase, .. } => Some(*phase),
            _ => None,
        })
        .unwrap_or(pleura::motion::events::Phase::Idle)
}

/// The loop owner's pacing on the real arm: sleep to the next 2 ms boundary.
pub fn pacer() -> impl FnMut() {
    use std::time::{Duration, Instant};
    let period = Duration::from_millis(2);
    let mut next = Instant::now() + period;
    move || {
        let now = Instant::now();
        if let Some(w) = next.checked_duration_since(now) {
            std::thread::sleep(w);
            next += period;
        } else {
            next = now + period;
        }
    }
}

/// A synthetic subject rendered (depth only: no test of these reads
/// colour) with the simulated keypoint set `keypoints` as its keypoints.
pub fn synthetic_capture(
    seed: u64,
    index: u64,
    posture: pleura::synth::anatomy::SynthPosture,
    keypoints: &str,
) -> pleura_camera::Capture {
    let cfg = pleura::synth::SynthConfig {
        render_color: false,
        ..pleura::synth::SynthConfig::default()
    };
    let sc = pleura::synth::render_subject(&cfg, seed, index, posture);
    let mut cap = sc.capture;
    cap.keypoints = sc
        .keypoint_sets
        .iter()
        .find(|(k, _)| k == keypoints)
        .map(|(_, f)| f.clone());
    assert!(cap.keypoints.is_some(), "no keypoint set {keypoints:?}");
    cap
}

/// The four torso joints a localization's targets used (gated,
/// depth-corrected: right and left shoulder, right and left hip) and the
/// torso length the target model divides by (the mean of the two sides'
/// shoulder → hip distances), worked out here from the report.
pub fn corrected_torso(loc: &pleura::method::Localization) -> ([nalgebra::Point3<f64>; 4], f64) {
    let k = |n: &str| {
        let r = &loc.keypoints[n];
        assert!(r.ok, "{n} not usable");
        nalgebra::Point3::from(r.after_nn_in_base.expect("depth-corrected"))
    };
    let j = [
        k("right_shoulder"),
        k("left_shoulder"),
        k("right_hip"),
        k("left_hip"),
    ];
    let torso = f64::midpoint((j[0] - j[2]).norm(), (j[1] - j[3]).norm());
    (j, torso)
}
