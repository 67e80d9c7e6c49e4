use nalgebra::{Matrix3, Point3, Vector3};
use pleura_envelope::{ContactRequest, Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose};

use super::*;

fn down() -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
}

fn at(p: [f64; 3]) -> ToolPose {
    ToolPose {
        position_in_base: Point3::from(p),
        base_from_tool: down(),
    }
}

fn env() -> Envelope {
    Envelope::new(EnvelopeConfig::default()).expect("envelope")
}

fn transit(from: [f64; 3], to: [f64; 3]) -> ValidatedMove {
    env()
        .validate_move(MoveRequest {
            kind: MoveKind::Transit,
            from: at(from),
            target: at(to),
            speed_mps: 0.1,
            accel_mps2: 0.5,
            normal_in_base: None,
        })
        .expect("valid")
}

fn robot(faults: FaultPlan) -> SimRobot {
    SimRobot::new(
        SimConfig {
            faults,
            ..SimConfig::default()
        },
        MotionChecks::default(),
    )
    .expect("valid config")
}

#[test]
fn lifecycle_gates_motion_and_moves_complete_at_their_target() {
    let mut r = robot(FaultPlan::default());
    let m = transit([0.3, 0.0, 0.3], [0.3, 0.1, 0.2]);
    assert!(matches!(
        r.start_linear(&m),
        Err(RobotError::WrongLifecycle(Lifecycle::Unconfigured))
    ));
    r.connect().expect("connect");
    assert!(matches!(
        r.start_linear(&m),
        Err(RobotError::WrongLifecycle(Lifecycle::Connected))
    ));
    r.activate().expect("activate");
    r.start_linear(&m).expect("start");
    let mut s = r.read_state().expect("state");
    while s.motion == MotionStatus::Moving {
        assert!(s.tcp_speed_mps <= 0.1 + 1e-12);
        s = r.read_state().expect("state");
    }
    assert_eq!(s.motion, MotionStatus::Reached);
    assert!((s.tcp_pose[1] - 0.1).abs() < 1e-12 && (s.tcp_pose[2] - 0.2).abs() < 1e-12);
    r.shutdown();
    assert!(matches!(
        r.read_state(),
        Err(RobotError::WrongLifecycle(Lifecycle::Finalized))
    ));
}

#[test]
fn a_command_validated_from_elsewhere_is_refused() {
    let mut r = robot(FaultPlan::default());
    r.connect().expect("connect");
    r.activate().expect("activate");
    // Validated from 3 mm beside where the arm is.
    let m = transit([0.3, 0.003, 0.3], [0.3, 0.1, 0.2]);
    assert!(matches!(
        r.start_linear(&m),
        Err(RobotError::StartPoseDrift { position_m, .. }) if (position_m - 0.003).abs() < 1e-9
    ));
    let c = env()
        .validate_contact(ContactRequest {
            from: at([0.3, 0.0, 0.31]),
            deepest: at([0.3, 0.0, 0.25]),
            normal_in_base: Vector3::z(),
            speed_mps: 0.01,
            accel_mps2: 0.1,
            force_limit_n: 15.0,
        })
        .expect("valid");
    assert!(matches!(
        r.start_contact(&c),
        Err(RobotError::StartPoseDrift { .. })
    ));
    assert!(r.log.is_empty(), "nothing commanded: {:?}", r.log);
}

#[test]
fn bad_configuration_is_refused_at_construction() {
    for cfg in [
        SimConfig {
            cycle_s: 0.0,
            ..SimConfig::default()
        },
        SimConfig {
            cycle_s: f64::NAN,
            ..SimConfig::default()
        },
        SimConfig {
            start_pose: [f64::INFINITY, 0.0, 0.3, 0.0, 0.0, 0.0],
            ..SimConfig::default()
        },
    ] {
        assert!(matches!(
            SimRobot::new(cfg, MotionChecks::default()),
            Err(RobotError::Config(_))
        ));
    }
}

#[test]
fn a_fault_plan_with_a_time_that_never_fires_or_a_contact_that_is_not_one_is_refused() {
    // Regression (found writing the fuzz harness): a NaN time never fired
    // and a zero normal made every contact force NaN, silently.
    let contact = ContactModel {
        surface_point: [0.3, 0.1, 0.05],
        normal: [0.0, 0.0, 1.0],
        stiffness_n_per_m: 25_000.0,
    };
    let good = FaultPlan {
        disconnect_at_s: Some(1.0),
        online_again_at_s: Some(2.0),
        contact: Some(contact),
        ..FaultPlan::default()
    };
    assert_eq!(good.validate(), Ok(()));
    let bad = [
        (
            "disconnect_at_s",
            FaultPlan {
                disconnect_at_s: Some(f64::NAN),
                ..FaultPlan::default()
            },
        ),
        (
            "protective_stop_at_s",
            FaultPlan {
                protective_stop_at_s: Some(-1.0),
                ..FaultPlan::default()
            },
        ),
        (
            "online_again_at_s",
            FaultPlan {
                online_again_at_s: Some(1.0),
                ..FaultPlan::default()
            },
        ),
        (
            "online_again_at_s",
            FaultPlan {
                online_again_at_s: Some(0.5),
                ..good.clone()
            },
        ),
        (
            "progress_delay_s",
            FaultPlan {
                progress_delay_s: f64::INFINITY,
                ..FaultPlan::default()
            },
        ),
        (
            "contact.normal",
            FaultPlan {
                contact: Some(ContactModel {
                    normal: [0.0; 3],
                    ..contact
                }),
                ..FaultPlan::default()
            },
        ),
        (
            "contact.stiffness_n_per_m",
            FaultPlan {
                contact: Some(ContactModel {
                    stiffness_n_per_m: -5.0,
                    ..contact
                }),
                ..FaultPlan::default()
            },
        ),
    ];
    for (key, plan) in bad {
        let e = plan.validate().expect_err(key);
        assert!(e.contains(key), "{key}: {e}");
        let cfg = SimConfig {
            faults: plan,
            ..SimConfig::default()
        };
        assert!(
            matches!(
                SimRobot::new(cfg, MotionChecks::default()),
                Err(RobotError::Config(_))
            ),
            "{key}"
        );
    }
}

#[test]
fn faults_are_typed_and_the_emergency_stop_is_not_a_protective_stop() {
    let mk = |faults: FaultPlan| {
        let mut r = robot(faults);
        r.connect().map(|()| r)
    };
    assert!(matches!(
        mk(FaultPlan {
            refuse_connect: true,
            ..FaultPlan::default()
        }),
        Err(RobotError::Connect { .. })
    ));
    let mut r = mk(FaultPlan {
        refuse_program: true,
        ..FaultPlan::default()
    })
    .expect("connects");
    assert!(matches!(r.activate(), Err(RobotError::ProgramRefused(_))));
    for (plan, want) in [
        (
            FaultPlan {
                protective_stop_at_s: Some(0.01),
                ..FaultPlan::default()
            },
            "protective",
        ),
        (
            FaultPlan {
                emergency_stop_at_s: Some(0.01),
                ..FaultPlan::default()
            },
            "emergency",
        ),
        (
            FaultPlan {
                disconnect_at_s: Some(0.01),
                ..FaultPlan::default()
            },
            "lost",
        ),
        (
            FaultPlan {
                stream_stops_at_s: Some(0.01),
                ..FaultPlan::default()
            },
            "stream",
        ),
    ] {
        let mut r = mk(plan).expect("connects");
        r.activate().expect("active");
        let mut seen = None;
        for _ in 0..200 {
            match r.read_state() {
                Ok(s) if !s.safety.allows_motion() => {
                    seen = Some(match s.safety {
                        SafetyMode::ProtectiveStop => "protective",
                        SafetyMode::RobotEmergencyStop => "emergency",
                        other => panic!("{other:?}"),
                    });
                    let m = transit([0.3, 0.0, 0.3], [0.3, 0.1, 0.2]);
                    assert!(matches!(
                        r.start_linear(&m),
                        Err(RobotError::Safety(mode)) if mode == s.safety
                    ));
                    break;
                }
                Ok(_) => {}
                Err(RobotError::ConnectionLost(_)) => {
                    seen = Some("lost");
                    break;
                }
                Err(RobotError::StreamLost { silent_s }) => {
                    assert!(silent_s >= 0.1);
                    seen = Some("stream");
                    break;
                }
                Err(e) => panic!("{e}"),
            }
        }
        assert_eq!(seen, Some(want));
    }
}

#[test]
fn the_simulated_patient_can_be_placed_and_a_bad_one_is_refused() {
    let mut r = SimRobot::new(SimConfig::default(), MotionChecks::default()).expect("sim");
    let skin = ContactModel {
        surface_point: [0.3, 0.1, 0.05],
        normal: [0.0, 0.0, 1.0],
        stiffness_n_per_m: 25_000.0,
    };
    r.set_patient(Some(skin)).expect("a chest");
    assert!(matches!(
        r.set_patient(Some(ContactModel {
            normal: [0.0; 3],
            ..skin
        })),
        Err(RobotError::Config(_))
    ));
    r.set_patient(None).expect("no patient");
}
