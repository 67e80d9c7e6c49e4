//! Property tests of the envelope and the planner: random targets, normals,
//! orientations, start poses and configurations never yield a command
//! outside the envelope. Each accepted command is re-checked here by an
//! independent, deliberately plain implementation of the limits (and by
//! dense sampling of every straight segment), so a bug in the validator
//! cannot hide behind itself.

use nalgebra::{Matrix3, Point3, Vector3};

use super::envelope::{Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose, ValidatedMove};
use super::plan::{plan_approach, ApproachConfig, PlanError, TargetFix};
use crate::geometry::rotation::frame_from_z_and_x_hint;
use crate::synth::rng::Rng;

/// Half the time a point in the arm's working region, half anywhere near.
fn point(rng: &mut Rng) -> Point3<f64> {
    if rng.chance(0.5) {
        let (r, a) = (
            rng.uniform(0.12, 0.45),
            rng.uniform(0.0, std::f64::consts::TAU),
        );
        Point3::new(r * a.cos(), r * a.sin(), rng.uniform(-0.15, 0.3))
    } else {
        Point3::new(
            rng.uniform(-0.6, 0.6),
            rng.uniform(-0.6, 0.6),
            rng.uniform(-0.4, 0.6),
        )
    }
}

fn unit(rng: &mut Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        if let Some(u) = v.try_normalize(1e-6) {
            return u;
        }
    }
}

/// The limits, restated independently.
fn inside(cfg: &EnvelopeConfig, p: &Point3<f64>) -> bool {
    let tol = 1e-12;
    (0..3).all(|i| p[i] >= cfg.workspace_min_m[i] - tol && p[i] <= cfg.workspace_max_m[i] + tol)
        && (p.x * p.x + p.y * p.y + p.z * p.z).sqrt() <= cfg.reach_m + tol
        && (p.x * p.x + p.y * p.y).sqrt() >= cfg.keep_out_m - tol
}

fn segment_inside(cfg: &EnvelopeConfig, a: &Point3<f64>, b: &Point3<f64>) -> bool {
    (0..=400).all(|i| {
        let s = f64::from(i) / 400.0;
        inside(cfg, &Point3::from(a.coords * (1.0 - s) + b.coords * s))
    })
}

fn command_ok(cfg: &EnvelopeConfig, m: &ValidatedMove) -> bool {
    let r = m.request();
    let limit = match r.kind {
        MoveKind::Transit => cfg.transit_speed_mps,
        MoveKind::Approach => cfg.approach_speed_mps,
        MoveKind::Retract => cfg.retract_speed_mps,
    };
    let rot = &r.target.base_from_tool;
    let is_rotation = (rot.determinant() - 1.0).abs() < 1e-6
        && (rot.transpose() * rot - Matrix3::identity()).norm() < 1e-5;
    let cone_ok = match r.normal_in_base {
        Some(n) => {
            let n = n.normalize();
            let z = rot.column(2);
            (z.dot(&-n)).clamp(-1.0, 1.0).acos() <= cfg.cone_half_angle_rad + 1e-9
        }
        None => r.kind == MoveKind::Transit,
    };
    inside(cfg, &r.target.position_in_base)
        && r.speed_mps > 0.0
        && r.speed_mps <= limit
        && r.speed_mps <= cfg.max_speed_mps
        && r.accel_mps2 > 0.0
        && r.accel_mps2 <= cfg.max_accel_mps2
        && is_rotation
        && cone_ok
}

#[test]
fn random_moves_are_accepted_only_inside_the_envelope() {
    let cfg = EnvelopeConfig::default();
    let env = Envelope::new(cfg).expect("valid");
    let mut rng = Rng::new(&[0x5afe, 1]);
    let (mut accepted, mut refused) = (0, 0);
    for _ in 0..20_000 {
        let p = point(&mut rng);
        let n = unit(&mut rng);
        // Tool axis near −n or anywhere.
        let z = if rng.chance(0.5) {
            (-n + unit(&mut rng) * rng.uniform(0.0, 0.4)).normalize()
        } else {
            unit(&mut rng)
        };
        let Some(r) = frame_from_z_and_x_hint(&z, &unit(&mut rng)) else {
            continue;
        };
        let kind = [MoveKind::Transit, MoveKind::Approach, MoveKind::Retract]
            [(rng.next_u64() % 3) as usize];
        let m = MoveRequest {
            kind,
            target: ToolPose {
                position_in_base: p,
                base_from_tool: r,
            },
            speed_mps: rng.uniform(-0.01, 0.15),
            accel_mps2: rng.uniform(-0.1, 0.8),
            normal_in_base: if rng.chance(0.9) { Some(n) } else { None },
        };
        match env.validate(m) {
            Ok(v) => {
                accepted += 1;
                assert!(command_ok(&cfg, &v), "accepted outside the envelope: {m:?}");
            }
            Err(_) => refused += 1,
        }
    }
    // Both outcomes exercised.
    assert!(
        accepted > 500 && refused > 5000,
        "{accepted} accepted, {refused} refused"
    );
}

#[test]
fn random_targets_never_plan_a_command_outside_the_envelope() {
    let mut rng = Rng::new(&[0x5afe, 2]);
    let (mut planned, mut refused) = (0, 0);
    for case in 0..10_000u32 {
        // Random but valid configurations too.
        let cfg = EnvelopeConfig {
            reach_m: rng.uniform(0.3, 0.5),
            keep_out_m: rng.uniform(0.0, 0.15),
            cone_half_angle_rad: rng.uniform(1.0, 30.0).to_radians(),
            ..EnvelopeConfig::default()
        };
        let env = Envelope::new(cfg).expect("valid");
        let acfg = ApproachConfig {
            standoff_m: rng.uniform(0.01, 0.2),
            max_depth_m: rng.uniform(0.001, 0.03),
            ..ApproachConfig::default()
        };
        let p = Point3::new(
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.3, 0.5),
        );
        let n = if rng.chance(0.02) {
            Vector3::zeros()
        } else {
            unit(&mut rng)
        };
        let tilt = rng.uniform(0.0, 0.6);
        let z = (-n + unit(&mut rng) * tilt)
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::z);
        let r = frame_from_z_and_x_hint(&z, &unit(&mut rng));
        let t = TargetFix {
            name: format!("T{case}"),
            position_in_base: Some(p),
            normal_in_base: Some(n),
            base_from_tool: r,
            refusal: None,
            age_s: rng.uniform(-1.0, 40.0),
        };
        let from_p = Point3::new(
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.3, 0.5),
        );
        let from = ToolPose {
            position_in_base: from_p,
            base_from_tool: Matrix3::identity(),
        };
        match plan_approach(&t, &from, &env, &acfg) {
            Ok(plan) => {
                planned += 1;
                for m in [&plan.standoff, &plan.contact.limit, &plan.retract] {
                    assert!(command_ok(&cfg, m), "case {case}: {m:?}");
                }
                let s = plan.standoff.request().target.position_in_base;
                let d = plan.contact.limit.request().target.position_in_base;
                assert!(
                    segment_inside(&cfg, &from_p, &s),
                    "case {case}: transit leaves the envelope"
                );
                assert!(
                    segment_inside(&cfg, &s, &d),
                    "case {case}: approach leaves the envelope"
                );
                // On the normal, at the stand-off, towards −normal.
                let n = n.normalize();
                assert!(((s - p) - n * acfg.standoff_m).norm() < 1e-9);
                assert!((plan.contact.direction_in_base + n).norm() < 1e-12);
                assert!(
                    (plan.contact.max_travel_m - (acfg.standoff_m + acfg.max_depth_m)).abs()
                        < 1e-12
                );
                assert!(plan.contact.force_limit_n < super::plan::ISO_TS_15066_CHEST_N);
                assert_eq!(plan.standoff.request().kind, MoveKind::Transit);
                assert_eq!(plan.contact.limit.request().kind, MoveKind::Approach);
                assert!(t.age_s <= acfg.max_localization_age_s && t.age_s >= 0.0);
            }
            Err(e) => {
                refused += 1;
                // Stale and inconsistent fixes are refused for that reason.
                if t.age_s > acfg.max_localization_age_s {
                    assert!(matches!(e, PlanError::Stale { .. }), "{e}");
                }
                if n.norm() == 0.0 && t.age_s >= 0.0 && t.age_s <= acfg.max_localization_age_s {
                    assert!(matches!(e, PlanError::Inconsistent { .. }), "{e}");
                }
            }
        }
    }
    assert!(
        planned > 200 && refused > 1000,
        "{planned} planned, {refused} refused"
    );
}

#[test]
fn refused_and_incomplete_targets_are_not_planned() {
    let env = Envelope::new(EnvelopeConfig::default()).expect("valid");
    let from = ToolPose {
        position_in_base: Point3::new(0.3, 0.0, 0.3),
        base_from_tool: Matrix3::identity(),
    };
    let good = TargetFix {
        name: "T1".into(),
        position_in_base: Some(Point3::new(0.3, 0.1, 0.05)),
        normal_in_base: Some(Vector3::z()),
        base_from_tool: frame_from_z_and_x_hint(&-Vector3::z(), &Vector3::y()),
        refusal: None,
        age_s: 1.0,
    };
    let cfg = ApproachConfig::default();
    let plan = plan_approach(&good, &from, &env, &cfg).expect("planned");
    assert!((plan.standoff.request().target.position_in_base.z - 0.10).abs() < 1e-12);
    let refused = TargetFix {
        refusal: Some("needs right_shoulder".into()),
        ..good.clone()
    };
    assert!(matches!(
        plan_approach(&refused, &from, &env, &cfg),
        Err(PlanError::Refused { .. })
    ));
    let incomplete = TargetFix {
        normal_in_base: None,
        ..good.clone()
    };
    assert!(matches!(
        plan_approach(&incomplete, &from, &env, &cfg),
        Err(PlanError::Inconsistent { .. })
    ));
    let bad_cfg = ApproachConfig {
        contact_force_n: 100.0,
        ..cfg
    };
    assert!(matches!(
        plan_approach(&good, &from, &env, &bad_cfg),
        Err(PlanError::Config(_))
    ));
    // A transit that would sweep through the base's column is refused.
    let behind = ToolPose {
        position_in_base: Point3::new(-0.3, -0.1, 0.1),
        ..from
    };
    assert!(matches!(
        plan_approach(&good, &behind, &env, &cfg),
        Err(PlanError::Envelope {
            step: "transit to the stand-off",
            ..
        })
    ));
}
