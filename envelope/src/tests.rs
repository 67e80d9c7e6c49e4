//! Each limit is its own typed refusal; bad configurations are rejected.
//! Expected values are written down by hand (poses, distances), not
//! computed by the code under test.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};

use crate::{
    ContactRequest, Envelope, EnvelopeConfig, EnvelopeError, MoveKind, MoveRequest, ToolPose,
};

type Check = fn(&EnvelopeError) -> bool;

/// Probe straight down, tool x along base x.
fn down() -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
}

fn tilted(deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::y_axis(), deg.to_radians()).matrix() * down()
}

fn at(p: [f64; 3]) -> ToolPose {
    ToolPose {
        position_in_base: Point3::from(p),
        base_from_tool: down(),
    }
}

fn req(kind: MoveKind, p: [f64; 3], speed: f64) -> MoveRequest {
    MoveRequest {
        kind,
        from: at([p[0], p[1], p[2] + 0.02]),
        target: at(p),
        speed_mps: speed,
        accel_mps2: 0.3,
        normal_in_base: Some(Vector3::z()),
    }
}

fn env() -> Envelope {
    Envelope::new(EnvelopeConfig::default()).expect("valid")
}

#[test]
fn each_limit_is_its_own_typed_refusal() {
    let e = env();
    assert!(e
        .validate_move(req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01))
        .is_ok());
    let cases: Vec<(MoveRequest, Check)> = vec![
        (req(MoveKind::Transit, [0.3, 0.1, 0.5], 0.05), |e| {
            matches!(e, EnvelopeError::OutsideWorkspace { axis: 'z', .. })
        }),
        // (0.4, 0.3, 0.15185) is 0.5 m from the shoulder: beyond 0.48.
        (
            MoveRequest {
                from: at([0.4, 0.3, 0.15185]),
                ..req(MoveKind::Transit, [0.4, 0.3, 0.15185], 0.05)
            },
            |e| matches!(e, EnvelopeError::OutOfReach { distance_m, .. } if (distance_m - 0.5).abs() < 1e-12),
        ),
        (req(MoveKind::Transit, [0.05, 0.05, 0.2], 0.05), |e| {
            matches!(e, EnvelopeError::InsideKeepOut { .. })
        }),
        (req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.02), |e| {
            matches!(
                e,
                EnvelopeError::TooFast {
                    kind: MoveKind::Approach,
                    ..
                }
            )
        }),
        (req(MoveKind::Transit, [0.3, 0.1, 0.05], f64::NAN), |e| {
            matches!(e, EnvelopeError::NonFinite(_))
        }),
        (req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.0), |e| {
            matches!(e, EnvelopeError::NotPositive { .. })
        }),
        (
            MoveRequest {
                accel_mps2: 3.0,
                ..req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.05)
            },
            |e| matches!(e, EnvelopeError::TooHardAccel { .. }),
        ),
        (
            MoveRequest {
                target: ToolPose {
                    base_from_tool: tilted(15.0),
                    ..at([0.3, 0.1, 0.05])
                },
                ..req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01)
            },
            |e| matches!(e, EnvelopeError::OffNormal { angle_deg, .. } if (angle_deg - 15.0).abs() < 1e-9),
        ),
        (
            MoveRequest {
                normal_in_base: Some(Vector3::zeros()),
                ..req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01)
            },
            |e| matches!(e, EnvelopeError::ZeroNormal),
        ),
        (
            MoveRequest {
                normal_in_base: None,
                ..req(MoveKind::Retract, [0.3, 0.1, 0.05], 0.01)
            },
            |e| matches!(e, EnvelopeError::ZeroNormal),
        ),
        // Near the skin the probe does not turn (5° inside the cone, still refused).
        (
            MoveRequest {
                from: ToolPose {
                    base_from_tool: tilted(5.0),
                    ..at([0.3, 0.1, 0.07])
                },
                ..req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01)
            },
            |e| matches!(e, EnvelopeError::TurnsNearSkin { angle_deg, .. } if (angle_deg - 5.0).abs() < 1e-9),
        ),
        // The start is checked as well as the target: a path from outside.
        (
            MoveRequest {
                from: at([0.3, 0.1, 0.47]),
                ..req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.05)
            },
            |e| matches!(e, EnvelopeError::OutsideWorkspace { axis: 'z', .. }),
        ),
        // A straight path through the base's column, both ends outside it.
        (
            MoveRequest {
                from: at([-0.2, 0.01, 0.1]),
                ..req(MoveKind::Transit, [0.2, 0.01, 0.1], 0.05)
            },
            |e| matches!(e, EnvelopeError::InsideKeepOut { distance_m, .. } if (distance_m - 0.01).abs() < 1e-12),
        ),
    ];
    for (i, (m, ok)) in cases.into_iter().enumerate() {
        let err = e.validate_move(m).expect_err("refused");
        assert!(ok(&err), "case {i}: {err}");
    }
    let mut bad_rot = req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.05);
    bad_rot.target.base_from_tool *= 1.01;
    assert!(matches!(
        e.validate_move(bad_rot),
        Err(EnvelopeError::NotARotation {
            which: "target",
            ..
        })
    ));
}

#[test]
fn reach_is_measured_from_the_shoulder_not_the_base() {
    let e = env();
    // 0.47 m straight above the shoulder is within reach; from the base
    // origin it would be 0.62 m.
    let mut cfg = EnvelopeConfig::default();
    cfg.workspace_max_m[2] = 0.7;
    let e_high = Envelope::new(cfg).expect("valid");
    assert!(e_high
        .check_position(&Point3::new(0.1, 0.0, 0.15185 + 0.4587))
        .is_ok());
    // At the base's height, 0.4597 m out: 0.4841 m from the shoulder →
    // refused, although it is within 0.48 m of the base origin.
    let p = Point3::new(0.32, 0.33, 0.0);
    match e.check_position(&p) {
        Err(EnvelopeError::OutOfReach { distance_m, .. }) => {
            assert!(
                (distance_m - (0.32f64.powi(2) + 0.33f64.powi(2) + 0.15185f64.powi(2)).sqrt())
                    .abs()
                    < 1e-12
            );
        }
        other => panic!("{other:?}"),
    }
}

fn contact(from_z: f64, deepest: [f64; 3], force: f64) -> ContactRequest {
    ContactRequest {
        from: at([0.3, 0.1, from_z]),
        deepest: at(deepest),
        normal_in_base: Vector3::z(),
        speed_mps: 0.01,
        accel_mps2: 0.1,
        force_limit_n: force,
    }
}

#[test]
fn a_contact_search_is_validated_whole() {
    let e = env();
    let c = e
        .validate_contact(contact(0.10, [0.3, 0.1, 0.035], 15.0))
        .expect("valid");
    assert!((c.max_travel_m() - 0.065).abs() < 1e-12);
    assert!((c.direction_in_base() + Vector3::z()).norm() < 1e-12);
    assert!((c.deepest_pose6()[2] - 0.035).abs() < 1e-15);
    let cases: Vec<(ContactRequest, Check)> = vec![
        (contact(0.10, [0.3, 0.1, 0.035], 45.0), |e| {
            matches!(e, EnvelopeError::ContactForce { .. })
        }),
        (contact(0.10, [0.3, 0.1, 0.035], f64::NAN), |e| {
            matches!(e, EnvelopeError::ContactForce { .. })
        }),
        // 2 cm sideways over 6.5 cm: not along the normal.
        (contact(0.10, [0.32, 0.1, 0.035], 15.0), |e| {
            matches!(e, EnvelopeError::OffAxisContact { .. })
        }),
        (
            contact(0.25, [0.3, 0.1, 0.035], 15.0),
            |e| matches!(e, EnvelopeError::TooLongContact { travel_m, .. } if (travel_m - 0.215).abs() < 1e-12),
        ),
        (contact(0.10, [0.3, 0.1, 0.10], 15.0), |e| {
            matches!(e, EnvelopeError::ZeroTravel)
        }),
        // Upwards: away from the skin, against the normal's sense.
        (
            contact(0.05, [0.3, 0.1, 0.10], 15.0),
            |e| matches!(e, EnvelopeError::OffAxisContact { angle_deg, .. } if (angle_deg - 180.0).abs() < 1e-6),
        ),
        (
            ContactRequest {
                speed_mps: 0.05,
                ..contact(0.10, [0.3, 0.1, 0.035], 15.0)
            },
            |e| matches!(e, EnvelopeError::TooFast { .. }),
        ),
        (contact(0.10, [0.3, 0.1, -0.26], 15.0), |e| {
            matches!(e, EnvelopeError::OutsideWorkspace { .. })
        }),
    ];
    for (i, (c, ok)) in cases.into_iter().enumerate() {
        let err = e.validate_contact(c).expect_err("refused");
        assert!(ok(&err), "case {i}: {err}");
    }
}

#[test]
fn bad_configurations_are_rejected_not_clamped() {
    let d = EnvelopeConfig::default();
    for c in [
        EnvelopeConfig { reach_m: 0.8, ..d },
        EnvelopeConfig {
            approach_speed_mps: 0.2,
            ..d
        },
        EnvelopeConfig {
            max_speed_mps: 1.0,
            transit_speed_mps: 1.0,
            ..d
        },
        EnvelopeConfig {
            workspace_min_m: [0.5, -0.45, -0.25],
            ..d
        },
        EnvelopeConfig {
            keep_out_m: 0.6,
            ..d
        },
        // The keep-out cannot be switched off.
        EnvelopeConfig {
            keep_out_m: 0.0,
            ..d
        },
        EnvelopeConfig {
            cone_half_angle_rad: f64::NAN,
            ..d
        },
        EnvelopeConfig {
            max_contact_force_n: 100.0,
            ..d
        },
        EnvelopeConfig {
            max_contact_travel_m: 0.0,
            ..d
        },
        EnvelopeConfig {
            shoulder_height_m: -0.1,
            ..d
        },
    ] {
        assert!(
            matches!(Envelope::new(c), Err(EnvelopeError::Config(_))),
            "{c:?}"
        );
    }
}
