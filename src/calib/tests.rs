use super::handeye::{
    difference, leave_one_out, rotation_span_deg, solve, CalibError, Options, Solver,
};
use super::poses::{samples, Truth};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn err(sol: &super::handeye::Solution, t: &Truth) -> (f64, f64, f64, f64) {
    let (a, b) = difference(&sol.base_from_camera, &t.base_from_camera);
    let (c, d) = difference(&sol.gripper_from_tag, &t.gripper_from_tag);
    (a, b, c, d)
}

#[test]
fn every_solver_recovers_exact_truth() {
    let t = Truth::reference_like();
    let s = samples(&t, 30, 35.0, 0.0, 0.0, 1);
    for solver in Solver::ALL {
        let sol = solve(&s, solver, &Options::default()).expect("solves");
        let (a, b, c, d) = err(&sol, &t);
        assert!(
            a < 1e-6 && b < 1e-6 && c < 1e-6 && d < 1e-6,
            "{solver:?}: {a} mm {b}° / {c} mm {d}°"
        );
        assert!(sol.rms_translation_mm < 1e-6, "{solver:?}");
        assert!(sol.warnings.is_empty(), "{:?}", sol.warnings);
        assert!(sol.rotation_span_deg > 30.0);
    }
}

#[test]
fn noise_degrades_gracefully_and_leave_one_out_is_honest() {
    let t = Truth::reference_like();
    for (mm, deg, limit_mm, limit_deg) in [(0.3, 0.05, 1.0, 0.1), (1.0, 0.2, 3.0, 0.4)] {
        let s = samples(&t, 30, 35.0, mm, deg, 7);
        for solver in Solver::ALL {
            let sol = solve(&s, solver, &Options::default()).expect("solves");
            let (a, b, _, _) = err(&sol, &t);
            assert!(
                a < limit_mm && b < limit_deg,
                "{solver:?} at {mm} mm: {a} mm {b}°"
            );
            // Residuals reflect the noise, not zero and not wild.
            assert!(
                sol.rms_translation_mm > 0.2 * mm && sol.rms_translation_mm < 10.0 * mm,
                "{}",
                sol.rms_translation_mm
            );
            let loo = leave_one_out(&s, solver, &Options::default()).expect("loo");
            let mean = loo.iter().map(|r| r.0).sum::<f64>() / loo.len() as f64;
            // A left-out sample is predicted about as well as the noise allows.
            assert!(
                mean > 0.5 * mm && mean < 10.0 * mm,
                "{solver:?}: loo {mean} mm"
            );
        }
    }
}

#[test]
fn an_outlier_sample_is_flagged() {
    let t = Truth::reference_like();
    let mut s = samples(&t, 30, 35.0, 0.2, 0.03, 3);
    s[11].camera_from_tag = Isometry3::from_parts(
        Translation3::new(0.02, 0.0, 0.0),
        UnitQuaternion::identity(),
    ) * s[11].camera_from_tag;
    let sol = solve(&s, Solver::Park, &Options::default()).expect("solves");
    let flagged: Vec<usize> = sol
        .residuals
        .iter()
        .enumerate()
        .filter(|(_, r)| r.outlier)
        .map(|(i, _)| i)
        .collect();
    assert!(flagged.contains(&11), "{flagged:?}");
    assert!(
        sol.warnings.iter().any(|w| w.contains("outlier")),
        "{:?}",
        sol.warnings
    );
}

#[test]
fn degenerate_data_is_refused_or_warned_never_silently_solved() {
    let t = Truth::reference_like();
    // Fewer than three samples.
    let s = samples(&t, 2, 35.0, 0.0, 0.0, 1);
    assert!(matches!(
        solve(&s, Solver::Park, &Options::default()),
        Err(CalibError::TooFewSamples { found: 2 })
    ));
    // One orientation for all: every pair pure translation.
    let mut s = samples(&t, 20, 35.0, 0.0, 0.0, 1);
    let r0 = s[0].base_from_gripper.rotation;
    for x in &mut s {
        x.base_from_gripper.rotation = r0;
        x.camera_from_tag = t.base_from_camera.inverse() * x.base_from_gripper * t.gripper_from_tag;
    }
    for solver in Solver::ALL {
        let e = solve(&s, solver, &Options::default()).expect_err("one orientation");
        assert!(matches!(e, CalibError::Degenerate(_)), "{e}");
        assert!(e.to_string().contains("turn"), "{e}");
    }
    // Rotations about a single axis only.
    let mut s = samples(&t, 20, 35.0, 0.0, 0.0, 1);
    for (k, x) in s.iter_mut().enumerate() {
        x.base_from_gripper.rotation =
            r0 * UnitQuaternion::from_scaled_axis(Vector3::z() * (k as f64 * 0.1));
        x.camera_from_tag = t.base_from_camera.inverse() * x.base_from_gripper * t.gripper_from_tag;
    }
    let e = solve(&s, Solver::Park, &Options::default()).expect_err("one axis");
    assert!(e.to_string().contains("one axis"), "{e}");
    // A small span solves but is warned about: every orientation within
    // 6° of one.
    let mut s = samples(&t, 20, 35.0, 0.0, 0.0, 5);
    let axes = [
        Vector3::x(),
        Vector3::y(),
        Vector3::z(),
        Vector3::new(1.0, 1.0, 0.0).normalize(),
    ];
    for (k, x) in s.iter_mut().enumerate() {
        let tilt = UnitQuaternion::from_scaled_axis(
            axes[k % 4] * (((k % 5) as f64 + 1.0) * 1.2).to_radians(),
        );
        x.base_from_gripper.rotation = r0 * tilt;
        x.camera_from_tag = t.base_from_camera.inverse() * x.base_from_gripper * t.gripper_from_tag;
    }
    assert!(rotation_span_deg(&s) < 30.0);
    let sol = solve(
        &s,
        Solver::Park,
        &Options {
            min_pair_rotation_deg: 1.0,
            ..Options::default()
        },
    )
    .expect("solves");
    assert!(
        sol.warnings.iter().any(|w| w.contains("span")),
        "{:?}",
        sol.warnings
    );
    // Not finite.
    let mut s = samples(&t, 10, 35.0, 0.0, 0.0, 1);
    s[4].camera_from_tag.translation.vector.x = f64::NAN;
    assert!(matches!(
        solve(&s, Solver::Tsai, &Options::default()),
        Err(CalibError::NotFinite { index: 4, .. })
    ));
}

#[test]
fn the_square_pose_recovers_a_tag_through_distortion() {
    use super::pnp::square_pose;
    use super::tag::{Family, TagSpec};
    use crate::geometry::camera::{Distortion, PinholeCamera};
    use nalgebra::Point2;
    let mut cam = PinholeCamera::ideal(640, 480, 613.2, 612.1, 318.2, 235.9);
    let tag = TagSpec {
        family: Family::TagStandard41h12,
        id: 0,
        size_m: 0.072,
    };
    for (k, distortion) in [
        Distortion::None,
        Distortion::BrownConrady([0.08, -0.2, 0.001, -0.0008, 0.05]),
    ]
    .into_iter()
    .enumerate()
    {
        cam.distortion = distortion;
        let truth = Isometry3::from_parts(
            Translation3::new(0.03, -0.02, 0.45),
            UnitQuaternion::from_euler_angles(0.5, -0.3, 0.2 + k as f64),
        );
        let obj = tag.corners();
        let px: [Point2<f64>; 4] =
            std::array::from_fn(|i| cam.project(&(truth * obj[i])).expect("in view"));
        let got = square_pose(&cam, &obj, &px).expect("pose");
        let (t, r) = difference(&got.camera_from_tag, &truth);
        assert!(
            t < 1e-6 && r < 1e-6 && got.rms_px < 1e-6,
            "{k}: {t} mm {r}° {} px",
            got.rms_px
        );
    }
}

#[test]
fn a_rendered_tag_shows_its_cells_where_the_corners_put_them() {
    use super::render::{render, Look};
    use super::tag::{bitmap, Family, TagSpec};
    use nalgebra::Point2;
    let tag = TagSpec {
        family: Family::Tag36h11,
        id: 3,
        size_m: 0.08,
    };
    let b = bitmap(tag.family, tag.id).expect("bitmap");
    // An axis-aligned tag: border square 80 px wide centred at (100, 80).
    let c = [
        Point2::new(60.0, 120.0),
        Point2::new(140.0, 120.0),
        Point2::new(140.0, 40.0),
        Point2::new(60.0, 40.0),
    ];
    let img = render(
        200,
        160,
        &tag,
        &b,
        &c,
        &Look {
            blur_px: 0.0,
            noise_grey: 0.0,
            seed: 1,
        },
    )
    .expect("render");
    // 10 px per cell; the border square spans cells 1..9 of 10. The tag
    // frame's y is down like the image's: corner (−s/2, +s/2) is the
    // bottom-left one, so row 0 of the bitmap is the image's top.
    let at = |x: usize, y: usize| img[y * 200 + x];
    for (r, row) in b.white.chunks(10).enumerate() {
        for (col, &w) in row.iter().enumerate() {
            let x = 50 + col * 10 + 5;
            let y = 30 + r * 10 + 5;
            assert_eq!(at(x, y) > 128, w, "cell ({col}, {r})");
        }
    }
}

/// The planning tests' cell: the default envelope, a D415-like colour
/// camera, the reference-like truth, the 72 mm tagStandard41h12 and the
/// simulator's start pose.
fn reference_planning() -> (
    pleura_envelope::Envelope,
    crate::geometry::camera::PinholeCamera,
    Truth,
    super::tag::TagSpec,
    Isometry3<f64>,
) {
    use super::tag::{Family, TagSpec};
    let env = pleura_envelope::Envelope::new(pleura_envelope::EnvelopeConfig::default())
        .expect("envelope");
    let cam = crate::geometry::camera::PinholeCamera::ideal(640, 480, 613.2, 612.1, 318.2, 235.9);
    let tag = TagSpec {
        family: Family::TagStandard41h12,
        id: 0,
        size_m: 0.072,
    };
    let start = Isometry3::from_parts(
        Translation3::new(0.3, 0.0, 0.3),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    );
    (env, cam, Truth::reference_like(), tag, start)
}

#[test]
fn a_plan_is_reachable_in_view_spread_and_solvable() {
    use super::plan::{in_view, plan, PlanSpec};
    let (env, cam, t, tag, start) = reference_planning();
    let p = plan(
        &env,
        &cam,
        &t.base_from_camera,
        &t.gripper_from_tag,
        &tag,
        &PlanSpec::default(),
        &start,
    )
    .expect("plans");
    assert_eq!(p.base_from_gripper.len(), 30);
    assert!(p.rotation_span_deg > 40.0, "{}", p.rotation_span_deg);
    for g in &p.base_from_gripper {
        let at = nalgebra::Point3::from(g.translation.vector);
        assert!(env.check_position(&at).is_ok(), "{at}");
        assert!(in_view(
            &cam,
            &t.base_from_camera,
            &t.gripper_from_tag,
            &tag,
            g,
            25.0
        ));
    }
    // Spread: no two poses closer than 1 cm and 2° at once.
    for (i, a) in p.base_from_gripper.iter().enumerate() {
        for b in &p.base_from_gripper[i + 1..] {
            let far = (a.translation.vector - b.translation.vector).norm() > 0.01
                || a.rotation.angle_to(&b.rotation).to_degrees() > 2.0;
            assert!(far);
        }
    }
    // The data it yields solves.
    let s: Vec<super::handeye::Sample> = p
        .base_from_gripper
        .iter()
        .map(|g| super::handeye::Sample {
            base_from_gripper: *g,
            camera_from_tag: t.base_from_camera.inverse() * g * t.gripper_from_tag,
        })
        .collect();
    let sol = solve(&s, Solver::Park, &Options::default()).expect("solves");
    assert!(difference(&sol.base_from_camera, &t.base_from_camera).0 < 1e-6);
    // A camera looking up at the ceiling sees nothing reachable.
    let away = Isometry3::from_parts(t.base_from_camera.translation, UnitQuaternion::identity());
    let e = plan(
        &env,
        &cam,
        &away,
        &t.gripper_from_tag,
        &tag,
        &PlanSpec::default(),
        &start,
    )
    .expect_err("nothing in view");
    assert!(e.contains("reachable poses"), "{e}");
}

/// Every leg `calibrate run` moves by between planned poses (the park
/// route: up, across, down) passes the envelope the run validates it with,
/// from the start on; and with a floor, every gripper stays above it.
/// Found by the calibration floor (2026-12-22): the planner checked the
/// legs' joints, not the envelope, and a rise left the reach sphere.
#[test]
fn every_leg_between_planned_poses_passes_the_envelope_and_the_floor() {
    use super::plan::{plan, PlanSpec};
    use crate::motion::plan::{plan_park, ApproachConfig};
    use pleura_envelope::ToolPose;
    let (env, cam, t, tag, start) = reference_planning();
    let tool = |g: &Isometry3<f64>| ToolPose {
        position_in_base: nalgebra::Point3::from(g.translation.vector),
        base_from_tool: g.rotation.to_rotation_matrix().into_inner(),
    };
    let mut legs = 0;
    for (seed, min_z) in [(1, f64::NEG_INFINITY), (2, 0.0), (3, 0.02), (4, 0.05)] {
        let spec = PlanSpec {
            samples: 10,
            seed,
            min_gripper_z_m: min_z,
            ..PlanSpec::default()
        };
        let p = plan(
            &env,
            &cam,
            &t.base_from_camera,
            &t.gripper_from_tag,
            &tag,
            &spec,
            &start,
        )
        .unwrap_or_else(|e| panic!("seed {seed}, floor {min_z}: {e}"));
        let mut at = start;
        for g in &p.base_from_gripper {
            assert!(
                g.translation.z >= min_z,
                "seed {seed}: {} below {min_z}",
                g.translation.z
            );
            plan_park(&tool(&at), &tool(g), &env, &ApproachConfig::default())
                .unwrap_or_else(|e| panic!("seed {seed}: a leg the run would be refused: {e}"));
            legs += 1;
            at = *g;
        }
    }
    assert_eq!(legs, 40);
}
