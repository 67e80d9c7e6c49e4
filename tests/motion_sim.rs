//! The motion task on the in-process simulated arm: a whole approach, STOP
//! in every phase (reaching the driver in the same cycle, then retracting
//! when near the skin), faults that latch until an operator clears them,
//! a surface that is not where it was localized, and targets the
//! localization does not support — refused before anything moves.

mod common;

use nalgebra::Point3;
use pleura::motion::executor::{MotionError, Phase};
use pleura::motion::plan::{PlanError, TargetFix};
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::{FaultPlan, SimConfig, SimRobot};
use pleura_robot::{Robot, RobotError, SafetyMode};

const SURFACE_Z: f64 = common::MOTION_SURFACE_Z;

fn chest(z: f64) -> ContactModel {
    ContactModel {
        surface_point: [0.3, 0.1, z],
        normal: [0.0, 0.0, 1.0],
        stiffness_n_per_m: 25_000.0,
    }
}

fn robot(faults: &FaultPlan) -> SimRobot {
    let mut r = SimRobot::new(SimConfig {
        faults: FaultPlan {
            contact: faults.contact.or(Some(chest(SURFACE_Z))),
            ..faults.clone()
        },
        ..SimConfig::default()
    });
    r.connect().expect("connect");
    r.activate().expect("activate");
    r
}

fn z(r: &mut SimRobot) -> f64 {
    r.read_state().expect("state").tcp_pose[2]
}

#[test]
fn a_whole_approach_stops_at_the_force_limit_and_retracts_to_the_standoff() {
    let mut r = robot(&FaultPlan::default());
    let mut ex = common::motion_executor();
    let rep = ex
        .run_approach(&mut r, &common::motion_target(), &mut || false)
        .expect("approach");
    // 15 N on 25 N/mm: 0.6 mm into the chest, from the 50 mm stand-off.
    assert!((rep.contact_travel_m - 0.0506).abs() < 5e-5, "{rep:?}");
    assert!(
        rep.contact_force_n >= 15.0 && rep.contact_force_n < 15.6,
        "{rep:?}"
    );
    let phases: Vec<Phase> = rep.phases.iter().map(|p| p.0).collect();
    assert_eq!(
        phases,
        [Phase::Transit, Phase::Approach, Phase::Hold, Phase::Retract]
    );
    assert!((z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-9);
    let cmds: Vec<&str> = r
        .log
        .iter()
        .map(|l| l.split(' ').nth(1).unwrap_or(""))
        .collect();
    assert_eq!(cmds, ["moveL", "moveUntilContact", "moveL"]);
    assert!(ex.fault().is_none());
}

/// Run with STOP raised at poll `at`; return the error and the robot.
fn stop_at(at: usize) -> (MotionError, SimRobot) {
    let mut r = robot(&FaultPlan::default());
    let mut ex = common::motion_executor();
    let mut polls = 0usize;
    let mut stop = || {
        polls += 1;
        polls >= at
    };
    let e = ex
        .run_approach(&mut r, &common::motion_target(), &mut stop)
        .expect_err("stopped");
    (e, r)
}

#[test]
fn stop_reaches_the_driver_in_the_same_cycle_and_retracts_near_the_skin() {
    // Polls: transit ≈ 1 200 cycles, approach ≈ 2 600, hold 100.
    for (at, phase, retracts) in [(300, Phase::Transit, false), (2500, Phase::Approach, true)] {
        let (e, mut r) = stop_at(at);
        assert!(
            matches!(e, MotionError::Stopped { phase: p, retracted } if p == phase && retracted == retracts),
            "{e}"
        );
        // The stopL went out at the simulated time of the poll that saw
        // STOP: no state read (no cycle) in between.
        let stop_line = r
            .log
            .iter()
            .find(|l| l.contains("stopL"))
            .expect("stopL sent");
        let t_stop: f64 = stop_line[2..]
            .split(' ')
            .next()
            .and_then(|t| t.parse().ok())
            .expect("time");
        let cycles_before_stop = (t_stop / 0.002).round() as usize;
        // One state read per poll from the first transit cycle on.
        assert!(
            cycles_before_stop <= at + 1,
            "{t_stop} s for STOP at poll {at}"
        );
        let zz = z(&mut r);
        if retracts {
            assert!(
                (zz - (SURFACE_Z + 0.05)).abs() < 1e-6,
                "not retracted: z {zz}"
            );
        }
        assert!(r.read_state().expect("state").tcp_speed_mps == 0.0);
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
            "safety",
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
                // twice the limit within one cycle.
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
        let e = ex
            .run_approach(&mut r, &common::motion_target(), &mut || false)
            .expect_err("faulted");
        let ok = match what {
            "safety" => matches!(
                e,
                MotionError::Safety {
                    safety: SafetyMode::ProtectiveStop,
                    ..
                }
            ),
            "lost" => matches!(
                e,
                MotionError::Robot {
                    source: RobotError::ConnectionLost(_),
                    ..
                }
            ),
            "stream" => matches!(
                e,
                MotionError::Robot {
                    source: RobotError::StreamLost { .. },
                    ..
                }
            ),
            _ => matches!(e, MotionError::Force { .. }),
        };
        assert!(ok, "{what}: {e}");
        assert!(ex.fault().is_some());
        if what == "force" {
            // Backed out along the normal to the stand-off.
            assert!(
                (z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-6,
                "not retracted after the force fault"
            );
        }
        // No motion without a new operator command — even on a healthy arm.
        let mut healthy = robot(&FaultPlan::default());
        let again = ex.run_approach(&mut healthy, &common::motion_target(), &mut || false);
        assert!(
            matches!(again, Err(MotionError::Faulted(_))),
            "{what}: {again:?}"
        );
        assert!(
            healthy.log.is_empty(),
            "{what}: moved while faulted: {:?}",
            healthy.log
        );
        ex.clear_fault();
        ex.run_approach(&mut healthy, &common::motion_target(), &mut || false)
            .expect("after clearing");
    }
}

#[test]
fn a_surface_that_is_not_there_ends_without_contact_and_retracts() {
    // The chest is 3 cm below where it was localized (15 mm allowed).
    let mut r = robot(&FaultPlan {
        contact: Some(chest(SURFACE_Z - 0.03)),
        ..FaultPlan::default()
    });
    let mut ex = common::motion_executor();
    let e = ex
        .run_approach(&mut r, &common::motion_target(), &mut || false)
        .expect_err("no contact");
    assert!(
        matches!(e, MotionError::NoContact { travel_m } if (travel_m - 0.065).abs() < 1e-9),
        "{e}"
    );
    assert!((z(&mut r) - (SURFACE_Z + 0.05)).abs() < 1e-6);
}

#[test]
fn unusable_localization_is_refused_before_anything_moves() {
    let mut ex = common::motion_executor();
    for (fix, want) in [
        (
            TargetFix {
                age_s: 120.0,
                ..common::motion_target()
            },
            "stale",
        ),
        (
            TargetFix {
                refusal: Some("needs right_shoulder".into()),
                ..common::motion_target()
            },
            "refused",
        ),
        (
            TargetFix {
                position_in_base: Some(Point3::new(0.3, 0.1, -0.4)),
                ..common::motion_target()
            },
            "envelope",
        ),
    ] {
        let mut r = robot(&FaultPlan::default());
        let e = ex
            .run_approach(&mut r, &fix, &mut || false)
            .expect_err("refused");
        let ok = match want {
            "stale" => matches!(e, MotionError::Plan(PlanError::Stale { .. })),
            "refused" => matches!(e, MotionError::Plan(PlanError::Refused { .. })),
            _ => matches!(e, MotionError::Plan(PlanError::Envelope { .. })),
        };
        assert!(ok, "{want}: {e}");
        assert!(r.log.is_empty(), "{want}: {:?}", r.log);
    }
}
