//! The motion state machine on the in-process simulated arm, through the
//! runner: a whole approach; STOP in every phase (reaching the driver at
//! the cycle it is seen, then retracting when near the skin); abort;
//! faults that latch until an operator clears them (protective stop and
//! emergency stop told apart); a stop that fails or is ignored escalates
//! to a halt; a blind arm is stopped then halted; a surface that is not
//! where it was localized; targets the planner refuses before anything
//! moves.

mod common;

use common::{current_phase, run_motion, Run, MOTION_SURFACE_Z};
use nalgebra::Point3;
use pleura::motion::events::{MotionError, MotionFault, OperatorInput, Outcome, Phase};
use pleura::motion::plan::{PlanError, TargetFix};
use pleura_robot::checks::MotionChecks;
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::{FaultPlan, SimConfig, SimRobot, StopFault};
use pleura_robot::{ContactSource, Robot, RobotError, SafetyMode};

fn chest(z: f64) -> ContactModel {
    ContactModel {
        surface_point: [0.3, 0.1, z],
        normal: [0.0, 0.0, 1.0],
        stiffness_n_per_m: 25_000.0,
    }
}

fn robot(faults: &FaultPlan) -> SimRobot {
    let mut r = SimRobot::new(
        SimConfig {
            faults: FaultPlan {
                contact: faults.contact.or(Some(chest(SURFACE_Z))),
                ..faults.clone()
            },
            ..SimConfig::default()
        },
        MotionChecks::default(),
    )
    .expect("sim");
    r.connect().expect("connect");
    r.activate().expect("activate");
    r
}

const SURFACE_Z: f64 = MOTION_SURFACE_Z;

fn z(r: &mut SimRobot) -> f64 {
    r.read_state().expect("state").tcp_pose[2]
}

fn run(
    r: &mut SimRobot,
    input: &mut dyn FnMut(usize, &[pleura::motion::events::Event]) -> OperatorInput,
) -> Run {
    let mut ex = common::motion_executor();
    run_motion(&mut ex, r, &common::motion_target(), input, &mut || {}).expect("begun")
}

fn commands(r: &SimRobot) -> Vec<String> {
    r.log
        .iter()
        .map(|l| l.split(' ').nth(1).unwrap_or("").to_string())
        .collect()
}

#[test]
fn a_whole_approach_stops_at_the_force_limit_and_retracts_to_the_standoff() {
    let mut r = robot(&FaultPlan::default());
    let mut ex = common::motion_executor();
    let run = run_motion(
        &mut ex,
        &mut r,
        &common::motion_target(),
        &mut |_, _| OperatorInput::None,
        &mut || {},
    )
    .expect("begun");
    let Outcome::Completed(rep) = &run.outcome else {
        panic!("{:?}", run.outcome);
    };
    // 15 N on 25 N/mm: 0.6 mm into the chest, from the 50 mm stand-off.
    assert!((rep.contact_travel_m - 0.0506).abs() < 5e-5, "{rep:?}");
    assert!(
        rep.contact_force_n >= 15.0 && rep.contact_force_n < 15.6,
        "{rep:?}"
    );
    assert_eq!(rep.detected_by, ContactSource::Host);
    let phases: Vec<Phase> = rep.phases.iter().map(|p| p.0).collect();
    assert_eq!(
        phases,
        [
            Phase::Transit,
            Phase::ContactSearch,
            Phase::Hold,
            Phase::Retract
        ]
    );
    // The hold lasted its 0.2 s of controller time.
    assert!((rep.phases[2].1 - 0.2).abs() < 0.005, "{:?}", rep.phases);
    assert_eq!(
        run.phases(),
        [
            Phase::Transit,
            Phase::ContactSearch,
            Phase::Hold,
            Phase::Retract,
            Phase::Done
        ]
    );
    assert!((z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-9);
    // From the start pose (0.3, 0, 0.3), above the clearance height: across
    // at that height, straight down onto the stand-off, the sensor zeroed
    // there, the search, the retract.
    assert_eq!(
        commands(&r),
        ["moveL", "moveL", "zeroFtSensor", "contact", "moveL"]
    );
    assert!(ex.fault().is_none());
    assert_eq!(ex.phase(), Phase::Idle);
}

/// STOP in every phase: the arm is told to stop in the cycle STOP is seen,
/// and near the skin it then backs out — except in the retract, which is
/// the safe state itself: it goes on to the stand-off (before, a STOP in
/// the retract stopped it where it was, the probe near or on the skin).
#[test]
fn stop_works_in_every_phase_at_the_cycle_it_is_seen() {
    for (phase, retracts) in [
        (Phase::Transit, false),
        (Phase::ContactSearch, true),
        (Phase::Hold, true),
        (Phase::Retract, true),
    ] {
        let mut r = robot(&FaultPlan::default());
        // STOP the 20th poll into the phase.
        let mut since = None;
        let mut stop_poll = 0;
        let run = run(&mut r, &mut |poll, ev| {
            if current_phase(ev) == phase {
                let s = *since.get_or_insert(poll);
                if poll == s + 20 {
                    stop_poll = poll;
                    return OperatorInput::Stop;
                }
            }
            OperatorInput::None
        });
        assert_eq!(
            run.outcome,
            Outcome::Stopped {
                phase,
                retracted: retracts
            },
            "{phase:?}"
        );
        // The stopL went out at the simulated time of the poll that saw
        // STOP: poll k comes after k reads of 2 ms, and no read came
        // between the poll and the stop. (In the retract: none at all.)
        let stop_line = r.log.iter().find(|l| l.contains("stopL"));
        if phase == Phase::Retract {
            assert!(
                stop_line.is_none(),
                "the retract was stopped: {stop_line:?}"
            );
        } else {
            let t_stop: f64 = stop_line.expect("stopL sent")[2..]
                .split(' ')
                .next()
                .and_then(|t| t.parse().ok())
                .expect("time");
            assert!(
                (t_stop - stop_poll as f64 * 0.002).abs() < 1e-6,
                "{phase:?}: stop at {t_stop} s for poll {stop_poll}"
            );
        }
        let s = r.read_state().expect("state");
        assert!(s.tcp_speed_mps == 0.0, "{phase:?}: still moving");
        if retracts {
            assert!(
                (s.tcp_pose[2] - (SURFACE_Z + 0.05)).abs() < 1e-6,
                "{phase:?}: not retracted: z {}",
                s.tcp_pose[2]
            );
            assert!(s.force_n() == 0.0);
        }
    }
}

#[test]
fn abort_retracts_from_the_skin_and_lets_a_retract_finish() {
    for (phase, want) in [
        (
            Phase::Hold,
            Outcome::Aborted {
                phase: Phase::Hold,
                retracted: true,
            },
        ),
        (
            Phase::Retract,
            Outcome::Aborted {
                phase: Phase::Retract,
                retracted: true,
            },
        ),
        (
            Phase::Transit,
            Outcome::Aborted {
                phase: Phase::Transit,
                retracted: false,
            },
        ),
    ] {
        let mut r = robot(&FaultPlan::default());
        let mut sent = false;
        let run = run(&mut r, &mut |_, ev| {
            if current_phase(ev) == phase && !sent {
                sent = true;
                return OperatorInput::Abort;
            }
            OperatorInput::None
        });
        assert_eq!(run.outcome, want, "{phase:?}");
        if phase != Phase::Transit {
            assert!((z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-6, "{phase:?}");
        }
    }
}

fn faulted(run: &Run) -> &MotionFault {
    match &run.outcome {
        Outcome::Faulted(f) => f,
        other => panic!("not faulted: {other:?}"),
    }
}

#[test]
fn faults_latch_until_an_operator_clears_them() {
    for (faults, what) in [
        (
            FaultPlan {
                protective_stop_at_s: Some(1.0),
                ..FaultPlan::default()
            },
            "protective",
        ),
        (
            FaultPlan {
                emergency_stop_at_s: Some(1.0),
                ..FaultPlan::default()
            },
            "emergency",
        ),
        (
            FaultPlan {
                disconnect_at_s: Some(1.0),
                ..FaultPlan::default()
            },
            "lost",
        ),
        (
            FaultPlan {
                stream_stops_at_s: Some(1.0),
                ..FaultPlan::default()
            },
            "stream",
        ),
        (
            FaultPlan {
                // A chest far stiffer than modelled: the force spikes past
                // the 30 N hard limit within one cycle.
                contact: Some(ContactModel {
                    stiffness_n_per_m: 5.0e6,
                    ..chest(SURFACE_Z)
                }),
                ..FaultPlan::default()
            },
            "force",
        ),
    ] {
        let mut r = robot(&faults);
        let mut ex = common::motion_executor();
        let run = run_motion(
            &mut ex,
            &mut r,
            &common::motion_target(),
            &mut |_, _| OperatorInput::None,
            &mut || {},
        )
        .expect("begun");
        // The outcome is faulted; the latched fault is the first cause.
        faulted(&run);
        let f = ex.fault().expect("latched").clone();
        let ok = match what {
            "protective" => matches!(
                f,
                MotionFault::Safety {
                    mode: SafetyMode::ProtectiveStop,
                    ..
                }
            ),
            "emergency" => matches!(
                f,
                MotionFault::Safety {
                    mode: SafetyMode::RobotEmergencyStop,
                    ..
                }
            ),
            "lost" => matches!(
                f,
                MotionFault::Robot {
                    error: RobotError::ConnectionLost(_),
                    ..
                }
            ),
            "stream" => matches!(
                f,
                MotionFault::Robot {
                    error: RobotError::StreamLost { .. },
                    ..
                }
            ),
            _ => matches!(f, MotionFault::Force { .. }),
        };
        assert!(ok, "{what}: {f}");
        assert!(
            run.events
                .iter()
                .any(|e| *e == pleura::motion::events::Event::Fault(f.clone())),
            "{what}: reported"
        );
        assert_eq!(ex.phase(), Phase::Faulted);
        if what == "force" {
            // Backed out along the normal to the stand-off.
            assert!(
                (z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-6,
                "not retracted after the force fault"
            );
        }
        // No motion without a new operator command — even on a healthy arm.
        let mut healthy = robot(&FaultPlan::default());
        let again = run_motion(
            &mut ex,
            &mut healthy,
            &common::motion_target(),
            &mut |_, _| OperatorInput::None,
            &mut || {},
        );
        assert!(
            matches!(again, Err(MotionError::Faulted(_))),
            "{what}: moved while faulted"
        );
        assert!(
            healthy.log.is_empty(),
            "{what}: moved while faulted: {:?}",
            healthy.log
        );
        assert!(ex.clear_fault());
        let run = run_motion(
            &mut ex,
            &mut healthy,
            &common::motion_target(),
            &mut |_, _| OperatorInput::None,
            &mut || {},
        )
        .expect("after clearing");
        assert!(matches!(run.outcome, Outcome::Completed(_)), "{what}");
    }
}

#[test]
fn a_stop_that_fails_or_is_ignored_escalates_to_a_halt() {
    for (stop_fault, halt_fails) in [
        (StopFault::Refuse, false),
        (StopFault::Hang, false),
        (StopFault::Ignore, false),
        (StopFault::Ignore, true),
    ] {
        let mut r = robot(&FaultPlan {
            stop_fault: Some(stop_fault),
            halt_fails,
            ..FaultPlan::default()
        });
        let mut ex = common::motion_executor();
        let mut sent = false;
        let run = run_motion(
            &mut ex,
            &mut r,
            &common::motion_target(),
            &mut |_, ev| {
                if current_phase(ev) == Phase::Transit && !sent {
                    sent = true;
                    return OperatorInput::Stop;
                }
                OperatorInput::None
            },
            &mut || {},
        )
        .expect("begun");
        let f = faulted(&run).clone();
        let case = format!("{stop_fault:?}, halt fails {halt_fails}");
        match (stop_fault, halt_fails) {
            (StopFault::Refuse | StopFault::Hang, false) => {
                assert!(matches!(f, MotionFault::StopFailed { .. }), "{case}: {f}");
                // Tried twice on the ordinary path, then halted.
                let stops = r.log.iter().filter(|l| l.contains("stopL")).count();
                assert_eq!(stops, 2, "{case}: {:?}", r.log);
            }
            (StopFault::Ignore, false) => {
                assert!(
                    matches!(f, MotionFault::StopIneffective { .. }),
                    "{case}: {f}"
                );
            }
            _ => {
                assert!(matches!(f, MotionFault::HaltFailed { .. }), "{case}: {f}");
            }
        }
        // Latched: the first cause (an ignored stop is found ineffective
        // before the halt fails).
        let first = ex.fault().expect("latched");
        if halt_fails {
            assert!(
                matches!(first, MotionFault::StopIneffective { .. }),
                "{case}: {first}"
            );
        } else {
            assert_eq!(first, &f, "{case}");
        }
        let s = r.read_state().expect("state");
        if halt_fails {
            // Nothing stopped it: the loud fault is all the host can do (on
            // the real arm the starved watchdog stops the program).
            assert!(s.tcp_speed_mps > 0.0, "{case}");
        } else {
            assert!(
                r.log.iter().any(|l| l.contains("halt: protective stop")),
                "{case}"
            );
            assert_eq!(s.safety, SafetyMode::ProtectiveStop, "{case}");
            assert!(s.tcp_speed_mps == 0.0, "{case}");
        }
    }
}

#[test]
fn a_surface_that_is_not_there_ends_without_contact_and_retracts() {
    // The chest is 3 cm below where it was localized (15 mm allowed).
    let mut r = robot(&FaultPlan {
        contact: Some(chest(SURFACE_Z - 0.03)),
        ..FaultPlan::default()
    });
    let run = run(&mut r, &mut |_, _| OperatorInput::None);
    assert!(
        matches!(run.outcome, Outcome::NoContact { travel_m, retracted: true } if (travel_m - 0.065).abs() < 1e-6),
        "{:?}",
        run.outcome
    );
    assert!((z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-6);
}

#[test]
fn unusable_localization_is_refused_before_anything_moves() {
    let mut ex = common::motion_executor();
    for (fix, want) in [
        (
            TargetFix {
                captured_at_s: common::MOTION_NOW_S - 120.0,
                ..common::motion_target()
            },
            "stale",
        ),
        (
            TargetFix {
                position_in_base: Point3::new(0.3, 0.1, -0.4),
                ..common::motion_target()
            },
            "envelope",
        ),
    ] {
        let mut r = robot(&FaultPlan::default());
        let e = run_motion(
            &mut ex,
            &mut r,
            &fix,
            &mut |_, _| OperatorInput::None,
            &mut || {},
        )
        .err()
        .expect("refused");
        let ok = match want {
            "stale" => matches!(e, MotionError::Plan(PlanError::Stale { .. })),
            _ => matches!(e, MotionError::Plan(PlanError::Envelope { .. })),
        };
        assert!(ok, "{want}: {e}");
        assert!(r.log.is_empty(), "{want}: {:?}", r.log);
        assert!(ex.fault().is_none(), "a refusal is not a fault");
    }
}

#[test]
fn a_localized_target_becomes_a_fix_and_is_approached_end_to_end() {
    use pleura::method::{localize, LocalizeOptions, Mode};
    use pleura::motion::plan::FixRefusal;
    let capture = pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("reads");
    let mut scene = pleura::ingest::scene_from_capture(&capture);
    // Without a capture time nothing may move on it.
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    let untimed = TargetFix::try_from(&loc.targets["T1"]);
    assert!(
        matches!(untimed, Err(FixRefusal::CaptureTimeUnknown { .. })),
        "{untimed:?}"
    );
    scene.captured_at_s = Some(common::MOTION_NOW_S - 1.0);
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Default)).expect("localizes");
    let t1 = &loc.targets["T1"];
    let fix = TargetFix::try_from(t1).expect("usable");
    assert_eq!(fix.name, "T1");
    let p = t1.position_in_base.expect("placed");
    assert!((fix.position_in_base - Point3::from(p)).norm() < 1e-12);
    assert!((fix.normal_in_base.norm() - 1.0).abs() < 1e-12);
    assert!((fix.base_from_tool.column(2).dot(&-fix.normal_in_base) - 1.0).abs() < 1e-9);
    // Paper mode's results are for comparison only.
    let paper = localize(&scene, &LocalizeOptions::new(Mode::Paper)).expect("localizes");
    assert!(matches!(
        TargetFix::try_from(&paper.targets["T1"]),
        Err(FixRefusal::PaperMode { .. })
    ));
    // A refused target carries its typed refusals across.
    let mut refused = t1.clone();
    refused.refusals = vec![pleura::method::TargetRefusal::NotVisible];
    refused.usable = false;
    assert!(matches!(
        TargetFix::try_from(&refused),
        Err(FixRefusal::Refused { refusals, .. }) if refusals == [pleura::method::TargetRefusal::NotVisible]
    ));
    // The fix, approached on the simulated arm against a chest where it was
    // localized.
    let n = fix.normal_in_base;
    let mut r = robot(&FaultPlan {
        contact: Some(ContactModel {
            surface_point: p,
            normal: [n.x, n.y, n.z],
            stiffness_n_per_m: 25_000.0,
        }),
        ..FaultPlan::default()
    });
    let mut ex = common::motion_executor();
    let run = run_motion(
        &mut ex,
        &mut r,
        &fix,
        &mut |_, _| OperatorInput::None,
        &mut || {},
    )
    .expect("planned");
    let Outcome::Completed(rep) = &run.outcome else {
        panic!("{:?}", run.outcome);
    };
    assert!((15.0..15.6).contains(&rep.contact_force_n), "{rep:?}");
}

#[test]
fn a_stop_after_a_fault_does_not_hide_the_fault() {
    // Regression (found by the soak): a force fault, then STOP during the
    // retract from it, ended as "stopped" although the fault was latched.
    let mut r = robot(&FaultPlan {
        contact: Some(ContactModel {
            stiffness_n_per_m: 5.0e6,
            ..chest(SURFACE_Z)
        }),
        ..FaultPlan::default()
    });
    let mut ex = common::motion_executor();
    let mut sent = false;
    let run = run_motion(
        &mut ex,
        &mut r,
        &common::motion_target(),
        &mut |_, ev| {
            if !sent && current_phase(ev) == Phase::Retract {
                sent = true;
                return OperatorInput::Stop;
            }
            OperatorInput::None
        },
        &mut || {},
    )
    .expect("begun");
    assert!(sent, "the retract after the force fault ran");
    assert!(
        matches!(run.outcome, Outcome::Faulted(MotionFault::Force { .. })),
        "{:?}",
        run.outcome
    );
    assert_eq!(ex.phase(), Phase::Faulted);
}
