//! Property tests of the envelope and the planner: random moves, contact
//! searches, targets, normals, orientations, start poses and
//! configurations never yield a command outside the envelope. Each
//! accepted command is re-checked here by an independent, deliberately
//! plain implementation of the limits (and by dense sampling of every
//! straight path), so a bug in the validator cannot hide behind itself.

use nalgebra::{Matrix3, Point3, Vector3};

use super::envelope::{
    ContactRequest, Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose, ValidatedContact,
    ValidatedMove,
};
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
    let h = p.z - cfg.shoulder_height_m;
    (0..3).all(|i| p[i] >= cfg.workspace_min_m[i] - tol && p[i] <= cfg.workspace_max_m[i] + tol)
        && (p.x * p.x + p.y * p.y + h * h).sqrt() <= cfg.reach_m + tol
        && (p.x * p.x + p.y * p.y).sqrt() >= cfg.keep_out_m - tol
}

fn segment_inside(cfg: &EnvelopeConfig, a: &Point3<f64>, b: &Point3<f64>) -> bool {
    (0..=400).all(|i| {
        let s = f64::from(i) / 400.0;
        inside(cfg, &Point3::from(a.coords * (1.0 - s) + b.coords * s))
    })
}

fn is_rotation(r: &Matrix3<f64>) -> bool {
    (r.determinant() - 1.0).abs() < 1e-6 && (r.transpose() * r - Matrix3::identity()).norm() < 1e-5
}

fn angle_to_minus(z: &Vector3<f64>, n: &Vector3<f64>) -> f64 {
    (z.dot(&-n.normalize())).clamp(-1.0, 1.0).acos()
}

fn command_ok(cfg: &EnvelopeConfig, m: &ValidatedMove) -> bool {
    let limit = match m.kind() {
        MoveKind::Transit => cfg.transit_speed_mps,
        MoveKind::Approach => cfg.approach_speed_mps,
        MoveKind::Retract => cfg.retract_speed_mps,
    };
    let (from, to) = (m.from(), m.target());
    let near_skin = m.kind() != MoveKind::Transit;
    let cone_ok = match m.normal_in_base() {
        Some(n) => angle_to_minus(&to.tool_z_in_base(), &n) <= cfg.cone_half_angle_rad + 1e-9,
        None => !near_skin,
    };
    let still = !near_skin || (from.base_from_tool - to.base_from_tool).amax() < 2e-3;
    // A retract goes only out along +normal.
    let outward = m.kind() != MoveKind::Retract
        || m.normal_in_base().is_some_and(|n| {
            let d = to.position_in_base - from.position_in_base;
            d.norm() > 0.0 && (d.normalize() - n.normalize()).norm() < 2e-3
        });
    segment_inside(cfg, &from.position_in_base, &to.position_in_base)
        && outward
        && m.speed_mps() > 0.0
        && m.speed_mps() <= limit
        && m.speed_mps() <= cfg.max_speed_mps
        && m.accel_mps2() > 0.0
        && m.accel_mps2() <= cfg.max_accel_mps2
        && is_rotation(&to.base_from_tool)
        && cone_ok
        && still
}

fn contact_ok(cfg: &EnvelopeConfig, c: &ValidatedContact) -> bool {
    let (a, b) = (c.from().position_in_base, c.deepest().position_in_base);
    let d = b - a;
    let n = c.normal_in_base();
    segment_inside(cfg, &a, &b)
        && d.norm() <= cfg.max_contact_travel_m + 1e-12
        && (d.normalize() + n.normalize()).norm() < 2e-3
        && c.speed_mps() > 0.0
        && c.speed_mps() <= cfg.approach_speed_mps
        && c.force_limit_n() > 0.0
        && c.force_limit_n() <= cfg.max_contact_force_n
        && angle_to_minus(&c.deepest().tool_z_in_base(), &n) <= cfg.cone_half_angle_rad + 1e-9
        && (c.from().base_from_tool - c.deepest().base_from_tool).amax() < 2e-3
}

fn pose(p: Point3<f64>, r: Matrix3<f64>) -> ToolPose {
    ToolPose {
        position_in_base: p,
        base_from_tool: r,
    }
}

#[test]
fn random_moves_and_contact_searches_are_accepted_only_inside_the_envelope() {
    let cfg = EnvelopeConfig::default();
    let env = Envelope::new(cfg).expect("valid");
    let mut rng = Rng::new(&[0x5afe, 1]);
    let (mut accepted, mut refused, mut contacts) = (0, 0, 0);
    for _ in 0..30_000 {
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
        let from_p = if rng.chance(0.6) {
            p + n * rng.uniform(0.0, 0.12)
        } else {
            point(&mut rng)
        };
        let from_r = if rng.chance(0.5) {
            r
        } else {
            frame_from_z_and_x_hint(&unit(&mut rng), &unit(&mut rng)).unwrap_or(r)
        };
        let kind = [MoveKind::Transit, MoveKind::Approach, MoveKind::Retract]
            [(rng.next_u64() % 3) as usize];
        let m = MoveRequest {
            kind,
            from: pose(from_p, from_r),
            target: pose(p, r),
            speed_mps: rng.uniform(-0.01, 0.15),
            accel_mps2: rng.uniform(-0.1, 0.8),
            normal_in_base: if rng.chance(0.9) { Some(n) } else { None },
        };
        match env.validate_move(m) {
            Ok(v) => {
                accepted += 1;
                assert!(command_ok(&cfg, &v), "accepted outside the envelope: {m:?}");
            }
            Err(_) => refused += 1,
        }
        let c = ContactRequest {
            from: pose(from_p, r),
            deepest: pose(p, r),
            normal_in_base: n,
            speed_mps: rng.uniform(-0.001, 0.02),
            accel_mps2: rng.uniform(0.01, 0.6),
            force_limit_n: rng.uniform(-5.0, 50.0),
        };
        if let Ok(v) = env.validate_contact(c) {
            contacts += 1;
            assert!(
                contact_ok(&cfg, &v),
                "contact accepted outside the envelope: {c:?}"
            );
        }
    }
    // Every outcome exercised.
    assert!(
        accepted > 500 && refused > 5000 && contacts > 50,
        "{accepted} accepted, {refused} refused, {contacts} contacts"
    );
}

#[test]
fn random_targets_never_plan_a_command_outside_the_envelope() {
    let mut rng = Rng::new(&[0x5afe, 2]);
    let (mut planned, mut refused) = (0, 0);
    let now = 1.8e9;
    for case in 0..10_000u32 {
        // Random but valid configurations too.
        let cfg = EnvelopeConfig {
            reach_m: rng.uniform(0.3, 0.5),
            keep_out_m: rng.uniform(0.05, 0.15),
            cone_half_angle_rad: rng.uniform(1.0, 30.0).to_radians(),
            shoulder_height_m: rng.uniform(0.0, 0.2),
            ..EnvelopeConfig::default()
        };
        let env = Envelope::new(cfg).expect("valid");
        let acfg = ApproachConfig {
            standoff_m: rng.uniform(0.01, 0.1),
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
        let Some(r) = frame_from_z_and_x_hint(&z, &unit(&mut rng)) else {
            continue;
        };
        let age = rng.uniform(-1.0, 40.0);
        let t = TargetFix {
            name: format!("T{case}"),
            position_in_base: p,
            normal_in_base: n,
            base_from_tool: r,
            captured_at_s: now - age,
            single_view_inputs: Vec::new(),
        };
        let from_p = Point3::new(
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.5, 0.5),
            rng.uniform(-0.3, 0.5),
        );
        let from = pose(from_p, Matrix3::identity());
        match plan_approach(&t, &from, &env, &acfg, now) {
            Ok(plan) => {
                planned += 1;
                for leg in &plan.transit {
                    assert!(command_ok(&cfg, leg), "case {case}: {leg:?}");
                }
                assert!(
                    contact_ok(&cfg, &plan.contact),
                    "case {case}: {:?}",
                    plan.contact
                );
                // The legs chain from the arm to the stand-off, each inside
                // the envelope; the arm never goes lower than the clearance
                // height before the last leg, which descends straight
                // onto the stand-off from at least clearance_m above it.
                let legs = &plan.transit;
                assert!((1..=3).contains(&legs.len()), "case {case}: {legs:?}");
                assert!((legs[0].from().position_in_base - from_p).norm() < 1e-15);
                for w in legs.windows(2) {
                    assert!(
                        (w[0].target().position_in_base - w[1].from().position_in_base).norm()
                            < 1e-15
                    );
                }
                let last = legs[legs.len() - 1];
                let s = last.target().position_in_base;
                let top = last.from().position_in_base;
                let clearance_z = from_p.z.max(s.z + acfg.clearance_m);
                assert!(
                    ((top - s).xy()).norm() < 1e-12,
                    "case {case}: descent not vertical"
                );
                assert!(
                    (top.z - clearance_z).abs() < 1e-12,
                    "case {case}: {top} vs {clearance_z}"
                );
                for leg in &legs[..legs.len() - 1] {
                    assert!(leg.target().position_in_base.z >= clearance_z - 1e-12);
                }
                for leg in legs {
                    let (a, b) = (leg.from().position_in_base, leg.target().position_in_base);
                    assert!(
                        segment_inside(&cfg, &a, &b),
                        "case {case}: transit leaves the envelope"
                    );
                }
                // On the normal, at the stand-off, towards −normal.
                let n = n.normalize();
                assert!(((s - p) - n * acfg.standoff_m).norm() < 1e-9);
                assert!((plan.contact.direction_in_base() + n).norm() < 1e-9);
                assert!(
                    (plan.contact.max_travel_m() - (acfg.standoff_m + acfg.max_depth_m)).abs()
                        < 1e-9
                );
                assert!(plan.contact.force_limit_n() <= cfg.max_contact_force_n);
                // The retract from anywhere on the approach line below the
                // stand-off is allowed, out along the normal to its plane.
                let mid = pose(
                    p + n * rng.uniform(-acfg.max_depth_m, acfg.standoff_m - 2e-3),
                    r,
                );
                let back = plan
                    .retract_from(&env, mid)
                    .expect("retract")
                    .expect("below the stand-off: a move");
                assert!(command_ok(&cfg, &back), "case {case}: retract {back:?}");
                assert!((back.target().position_in_base - s).norm() < 1e-9);
                // At the stand-off there is nothing to retract.
                assert!(plan.retract_from(&env, pose(s, r)).expect("ok").is_none());
                assert!((0.0..=acfg.max_localization_age_s).contains(&age));
            }
            Err(e) => {
                refused += 1;
                // Stale and inconsistent fixes are refused for that reason.
                if age > acfg.max_localization_age_s {
                    assert!(matches!(e, PlanError::Stale { .. }), "{e}");
                }
                if n.norm() == 0.0 && (0.0..=acfg.max_localization_age_s).contains(&age) {
                    assert!(matches!(e, PlanError::Inconsistent { .. }), "{e}");
                }
            }
        }
    }
    assert!(
        planned > 150 && refused > 1000,
        "{planned} planned, {refused} refused"
    );
}

#[test]
fn stale_future_and_degenerate_fixes_are_not_planned() {
    let env = Envelope::new(EnvelopeConfig::default()).expect("valid");
    let r = frame_from_z_and_x_hint(&-Vector3::z(), &Vector3::y()).expect("frame");
    let from = pose(Point3::new(0.3, 0.0, 0.3), r);
    let now = 1.8e9;
    let good = TargetFix {
        name: "T1".into(),
        position_in_base: Point3::new(0.3, 0.1, 0.05),
        normal_in_base: Vector3::z(),
        base_from_tool: r,
        captured_at_s: now - 1.0,
        single_view_inputs: Vec::new(),
    };
    let cfg = ApproachConfig::default();
    let plan = plan_approach(&good, &from, &env, &cfg, now).expect("planned");
    assert!((plan.standoff.position_in_base.z - 0.10).abs() < 1e-12);
    assert!((plan.contact.deepest().position_in_base.z - 0.035).abs() < 1e-12);
    for (fix, want) in [
        (
            TargetFix {
                captured_at_s: now - 31.0,
                ..good.clone()
            },
            "stale",
        ),
        (
            TargetFix {
                captured_at_s: now + 5.0,
                ..good.clone()
            },
            "inconsistent",
        ),
        (
            TargetFix {
                captured_at_s: f64::NAN,
                ..good.clone()
            },
            "inconsistent",
        ),
        (
            TargetFix {
                normal_in_base: Vector3::zeros(),
                ..good.clone()
            },
            "inconsistent",
        ),
    ] {
        let e = plan_approach(&fix, &from, &env, &cfg, now).expect_err(want);
        let ok = match want {
            "stale" => matches!(e, PlanError::Stale { .. }),
            _ => matches!(e, PlanError::Inconsistent { .. }),
        };
        assert!(ok, "{want}: {e}");
    }
    // A transit that would sweep through the base's column is refused.
    let behind = pose(Point3::new(-0.3, -0.1, 0.1), r);
    assert!(matches!(
        plan_approach(&good, &behind, &env, &cfg, now),
        Err(PlanError::Envelope {
            step: "transit at the clearance height",
            ..
        })
    ));
}

#[test]
fn parking_rises_first_crosses_high_and_is_empty_when_there() {
    use super::plan::plan_park;
    let env = Envelope::new(EnvelopeConfig::default()).expect("envelope");
    let cfg = ApproachConfig::default();
    let down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    let park = pose(Point3::new(0.3, 0.0, 0.3), down);
    // From a stand-off on the chest: straight up to the park height, across.
    let legs =
        plan_park(&pose(Point3::new(0.35, 0.1, 0.1), down), &park, &env, &cfg).expect("plan");
    let ends: Vec<Point3<f64>> = legs.iter().map(|m| m.target().position_in_base).collect();
    assert_eq!(ends.len(), 2, "{ends:?}");
    assert!((ends[0] - Point3::new(0.35, 0.1, 0.3)).norm() < 1e-12);
    assert!((ends[1] - park.position_in_base).norm() < 1e-12);
    // From above: across at its own height, then down.
    let legs =
        plan_park(&pose(Point3::new(0.2, -0.1, 0.4), down), &park, &env, &cfg).expect("plan");
    let ends: Vec<Point3<f64>> = legs.iter().map(|m| m.target().position_in_base).collect();
    assert_eq!(ends.len(), 2, "{ends:?}");
    assert!((ends[0] - Point3::new(0.3, 0.0, 0.4)).norm() < 1e-12);
    assert!((ends[1] - park.position_in_base).norm() < 1e-12);
    // There already: nothing to do.
    assert!(plan_park(&park, &park, &env, &cfg)
        .expect("plan")
        .is_empty());
    // A park pose outside the envelope is refused, named.
    let far = pose(Point3::new(0.9, 0.0, 0.3), down);
    let e = plan_park(&park, &far, &env, &cfg).expect_err("outside");
    assert!(e.to_string().contains("park"), "{e}");
}
