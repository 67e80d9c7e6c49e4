//! The machine stepped by hand, observation by observation.
use super::*;
use crate::motion::envelope::EnvelopeConfig;
use nalgebra::{Matrix3, Point3, Vector3};
use pleura_robot::{ContactSource, RobotMode, SafetyMode};

const NOW: f64 = 1.8e9;

fn down() -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
}

fn state(t: f64, z: f64, motion: MotionStatus) -> RobotState {
    let p = ToolPose {
        position_in_base: Point3::new(0.3, 0.1, z),
        base_from_tool: down(),
    }
    .to_pose6();
    RobotState {
        timestamp_s: t,
        tcp_pose: p,
        tcp_speed_mps: if motion == MotionStatus::Moving {
            0.05
        } else {
            0.0
        },
        joint_positions_rad: [0.0; 6],
        tcp_force: [0.0; 6],
        safety: SafetyMode::Normal,
        robot_mode: RobotMode::Running,
        program_running: true,
        motion,
    }
}

fn begun() -> Executor {
    let mut ex = Executor::new(
        Envelope::new(EnvelopeConfig::default()).expect("envelope"),
        ApproachConfig::default(),
        2.0,
    )
    .expect("executor");
    let fix = TargetFix {
        name: "T1".into(),
        position_in_base: Point3::new(0.3, 0.1, 0.05),
        normal_in_base: Vector3::z(),
        base_from_tool: down(),
        captured_at_s: NOW - 1.0,
        single_view_inputs: Vec::new(),
    };
    let step = ex
        .begin(&fix, &state(1.0, 0.3, MotionStatus::Idle), NOW)
        .expect("begun");
    assert!(matches!(step.commands[..], [Command::Linear(_)]));
    ex
}

#[test]
fn stop_goes_out_without_waiting_for_a_read() {
    let mut ex = begun();
    let step = ex.step(&Observation::NoRead, OperatorInput::Stop);
    assert_eq!(step.commands, [Command::Stop]);
    assert_eq!(ex.phase(), Phase::Stopping);
    // A second STOP while stopping sends nothing new.
    let step = ex.step(&Observation::NoRead, OperatorInput::Stop);
    assert!(step.commands.is_empty());
    // At rest: done, not retracted (it was in transit).
    let step = ex.step(
        &Observation::State(state(1.1, 0.25, MotionStatus::Stopped)),
        OperatorInput::None,
    );
    assert_eq!(
        step.finished(),
        Some(&Outcome::Stopped {
            phase: Phase::Transit,
            retracted: false
        })
    );
    assert_eq!(ex.phase(), Phase::Idle);
}

#[test]
fn a_failed_stop_is_retried_once_then_halted() {
    let mut ex = begun();
    ex.step(&Observation::NoRead, OperatorInput::Stop);
    let failed = |e: &str| Observation::CommandFailed {
        command: CommandKind::Stop,
        error: RobotError::Rejected(e.into()),
    };
    assert_eq!(
        ex.step(&failed("1"), OperatorInput::None).commands,
        [Command::Stop]
    );
    let step = ex.step(&failed("2"), OperatorInput::None);
    assert_eq!(step.commands, [Command::Halt]);
    assert!(matches!(ex.fault(), Some(MotionFault::StopFailed { .. })));
    assert_eq!(ex.phase(), Phase::Halting);
    // Halted to rest: the run ends faulted, and stays faulted.
    let step = ex.step(
        &Observation::State(state(1.2, 0.25, MotionStatus::Moving)),
        OperatorInput::None,
    );
    assert!(step.finished().is_none(), "still moving");
    let mut rest = state(1.3, 0.25, MotionStatus::Moving);
    rest.tcp_speed_mps = 0.0;
    let step = ex.step(&Observation::State(rest), OperatorInput::None);
    assert!(matches!(
        step.finished(),
        Some(Outcome::Faulted(MotionFault::StopFailed { .. }))
    ));
    assert_eq!(ex.phase(), Phase::Faulted);
    assert!(ex.clear_fault());
    assert_eq!(ex.phase(), Phase::Idle);
}

#[test]
fn a_stopped_program_waits_a_moment_for_its_cause() {
    // The program-running flag and the safety mode come on different
    // RTDE streams: a protective stop may show the stopped program one
    // cycle before its safety mode.
    let mut ex = begun();
    let mut s = state(1.002, 0.29, MotionStatus::Moving);
    s.program_running = false;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(step.finished().is_none() && ex.fault().is_none());
    s.timestamp_s = 1.004;
    s.safety = SafetyMode::ProtectiveStop;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(
        matches!(
            step.finished(),
            Some(Outcome::Faulted(MotionFault::Safety {
                mode: SafetyMode::ProtectiveStop,
                ..
            }))
        ),
        "{step:?}"
    );
    // Without a cause it is a program stop, after the grace.
    let mut ex = begun();
    let mut s = state(1.002, 0.29, MotionStatus::Moving);
    s.program_running = false;
    ex.step(&Observation::State(s), OperatorInput::None);
    s.timestamp_s = 1.03;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(matches!(
        step.finished(),
        Some(Outcome::Faulted(MotionFault::ProgramStopped { .. }))
    ));
}

#[test]
fn a_blind_arm_is_stopped_then_halted_and_a_deadline_is_a_fault() {
    let mut ex = begun();
    let lost = Observation::ReadFailed(RobotError::ReadFailed("x".into()));
    assert_eq!(
        ex.step(&lost, OperatorInput::None).commands,
        [Command::Stop]
    );
    assert_eq!(
        ex.step(&lost, OperatorInput::None).commands,
        [Command::Halt]
    );
    // Blind through the halt: the run ends, faulted with the fault the
    // first lost read latched (where it struck: the transit).
    let step = ex.step(&lost, OperatorInput::None);
    let latched = MotionFault::Robot {
        phase: Phase::Transit,
        error: RobotError::ReadFailed("x".into()),
    };
    assert_eq!(ex.fault(), Some(&latched));
    assert_eq!(step.finished(), Some(&Outcome::Faulted(latched)));
    // A transit that never arrives overruns: 0.2 m at 0.1 m/s plus the
    // margins is well under 10 s.
    let mut ex = begun();
    let step = ex.step(
        &Observation::State(state(11.0, 0.2, MotionStatus::Moving)),
        OperatorInput::None,
    );
    assert_eq!(step.commands, [Command::Stop]);
    assert!(matches!(
        ex.fault(),
        Some(MotionFault::Overrun {
            phase: Phase::Transit,
            ..
        })
    ));
}

/// The position a state reports, anywhere.
fn state_at(t: f64, p: Point3<f64>, motion: MotionStatus) -> RobotState {
    let mut s = state(t, p.z, motion);
    s.tcp_pose = ToolPose {
        position_in_base: p,
        base_from_tool: down(),
    }
    .to_pose6();
    s
}

#[test]
fn transit_rises_crosses_and_descends_one_leg_at_a_time() {
    let mut ex = Executor::new(
        Envelope::new(EnvelopeConfig::default()).expect("envelope"),
        ApproachConfig::default(),
        2.0,
    )
    .expect("executor");
    // The arm rests at one target's stand-off; the next target is 10 cm
    // away at the same height.
    let start = Point3::new(0.3, 0.1, 0.1);
    let fix = TargetFix {
        name: "T2".into(),
        position_in_base: Point3::new(0.3, 0.2, 0.05),
        normal_in_base: Vector3::z(),
        base_from_tool: down(),
        captured_at_s: NOW - 1.0,
        single_view_inputs: Vec::new(),
    };
    let linear = |step: &Step| match step.commands[..] {
        [Command::Linear(m)] => m,
        ref c => panic!("expected one linear move, got {c:?}"),
    };
    let step = ex
        .begin(&fix, &state_at(1.0, start, MotionStatus::Idle), NOW)
        .expect("begun");
    let rise = linear(&step);
    // Up by the clearance (stand-off 0.10 + 0.05), orientation kept.
    assert!((rise.target().position_in_base - Point3::new(0.3, 0.1, 0.15)).norm() < 1e-12);
    // Moving: nothing new.
    let step = ex.step(
        &Observation::State(state_at(1.2, start, MotionStatus::Moving)),
        OperatorInput::None,
    );
    assert!(step.commands.is_empty());
    let step = ex.step(
        &Observation::State(state_at(
            1.5,
            rise.target().position_in_base,
            MotionStatus::Reached,
        )),
        OperatorInput::None,
    );
    let cross = linear(&step);
    assert!((cross.target().position_in_base - Point3::new(0.3, 0.2, 0.15)).norm() < 1e-12);
    assert_eq!(ex.phase(), Phase::Transit);
    let step = ex.step(
        &Observation::State(state_at(
            3.0,
            cross.target().position_in_base,
            MotionStatus::Reached,
        )),
        OperatorInput::None,
    );
    let descend = linear(&step);
    assert!((descend.target().position_in_base - Point3::new(0.3, 0.2, 0.1)).norm() < 1e-12);
    assert_eq!(ex.phase(), Phase::Transit);
    // At the stand-off: the contact search begins.
    let step = ex.step(
        &Observation::State(state_at(
            4.0,
            descend.target().position_in_base,
            MotionStatus::Reached,
        )),
        OperatorInput::None,
    );
    // The force sensor is zeroed at the stand-off first.
    assert!(matches!(
        step.commands[..],
        [Command::ZeroFt, Command::Contact(_)]
    ));
    assert_eq!(ex.phase(), Phase::ContactSearch);
}

/// `begun()`'s approach at the stand-off: the contact search starts.
fn searching() -> Executor {
    let mut ex = begun();
    let step = ex.step(
        &Observation::State(state(3.0, 0.1, MotionStatus::Reached)),
        OperatorInput::None,
    );
    assert!(matches!(
        step.commands[..],
        [Command::ZeroFt, Command::Contact(_)]
    ));
    ex
}

/// The search's contact, at the skin (z = 0.05) 3.5 s in, 15 N.
fn contact_at_the_skin() -> RobotState {
    state(
        3.5,
        0.05,
        MotionStatus::Contact {
            travel_m: 0.05,
            force_n: 15.0,
            detected_by: ContactSource::Host,
        },
    )
}

/// … on the skin (z = 0.05), holding.
fn holding() -> Executor {
    let mut ex = searching();
    ex.step(
        &Observation::State(contact_at_the_skin()),
        OperatorInput::None,
    );
    assert_eq!(ex.phase(), Phase::Hold);
    ex
}

fn at_rest(t: f64, z: f64) -> Observation {
    Observation::State(state(t, z, MotionStatus::Stopped))
}

/// A STOP once the retract has begun lets it go on: the probe is never
/// left on the skin by a second press (before, the second STOP stopped the
/// retract where it was — one press sets the flag twice — and the run
/// ended "stopped" with the probe on the patient).
#[test]
fn a_stop_during_the_retract_lets_it_back_out() {
    let mut ex = holding();
    assert_eq!(
        ex.step(&Observation::NoRead, OperatorInput::Stop).commands,
        [Command::Stop]
    );
    let step = ex.step(&at_rest(3.6, 0.05), OperatorInput::None);
    let retract = match step.commands[..] {
        [Command::Linear(m)] => m,
        ref c => panic!("a retract, not {c:?}"),
    };
    assert_eq!(ex.phase(), Phase::Retract);
    // The same press again (its second path), and another press.
    for _ in 0..2 {
        let step = ex.step(&Observation::NoRead, OperatorInput::Stop);
        assert!(step.commands.is_empty(), "{step:?}");
        assert_eq!(ex.phase(), Phase::Retract);
    }
    let step = ex.step(
        &Observation::State(state(3.7, 0.06, MotionStatus::Moving)),
        OperatorInput::Stop,
    );
    assert!(step.commands.is_empty(), "{step:?}");
    let step = ex.step(
        &Observation::State(state(
            4.5,
            retract.target().position_in_base.z,
            MotionStatus::Reached,
        )),
        OperatorInput::None,
    );
    assert_eq!(
        step.finished(),
        Some(&Outcome::Stopped {
            phase: Phase::Retract,
            retracted: true
        })
    );
    // A retract after the hold, stopped: it goes on too.
    let mut ex = holding();
    ex.step(
        &Observation::State(state(5.0, 0.05, MotionStatus::Idle)),
        OperatorInput::None,
    );
    assert_eq!(ex.phase(), Phase::Retract);
    assert!(ex
        .step(&Observation::NoRead, OperatorInput::Stop)
        .commands
        .is_empty());
    assert_eq!(ex.phase(), Phase::Retract);
}

/// Halt freezes everything, the retract included, and latches.
#[test]
fn halt_freezes_every_phase_and_latches() {
    let mut ex = holding();
    ex.step(
        &Observation::State(state(5.0, 0.05, MotionStatus::Idle)),
        OperatorInput::None,
    );
    assert_eq!(ex.phase(), Phase::Retract);
    let step = ex.step(&Observation::NoRead, OperatorInput::Halt);
    assert_eq!(step.commands, [Command::Halt]);
    assert!(matches!(ex.fault(), Some(MotionFault::OperatorHalt { .. })));
    let mut s = state(5.1, 0.052, MotionStatus::Stopped);
    s.tcp_speed_mps = 0.0;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(matches!(
        step.finished(),
        Some(Outcome::Faulted(MotionFault::OperatorHalt {
            phase: Phase::Retract
        }))
    ));
    // At rest too: the driver's halt, latched.
    let mut ex = begun();
    ex.step(&Observation::NoRead, OperatorInput::Stop);
    ex.step(&at_rest(1.2, 0.2), OperatorInput::None);
    assert_eq!(ex.phase(), Phase::Idle);
    let step = ex.step(&Observation::NoRead, OperatorInput::Halt);
    assert_eq!(step.commands, [Command::Halt]);
    assert_eq!(ex.phase(), Phase::Faulted);
}

/// A NaN in the state is an arm that cannot be seen: stop, then halt (a
/// NaN speed while stopping never escalated before: neither "at rest" nor
/// past a deadline computed from it).
#[test]
fn a_non_finite_state_is_a_blind_arm_and_escalates() {
    let mut ex = begun();
    ex.step(&Observation::NoRead, OperatorInput::Stop);
    let mut s = state(1.1, 0.25, MotionStatus::Moving);
    s.tcp_speed_mps = f64::NAN;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(matches!(
        ex.fault(),
        Some(MotionFault::Robot {
            error: RobotError::NonFinite { field: "TCP speed" },
            ..
        })
    ));
    assert!(step.commands.is_empty(), "already stopping: {step:?}");
    s.timestamp_s = 1.102;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert_eq!(step.commands, [Command::Halt]);
    // A NaN force in the hold: the probe backs out once the arm is seen.
    let mut ex = holding();
    let mut s = state(3.6, 0.05, MotionStatus::Idle);
    s.tcp_force[2] = f64::NAN;
    assert_eq!(
        ex.step(&Observation::State(s), OperatorInput::None)
            .commands,
        [Command::Stop]
    );
    let step = ex.step(&at_rest(3.7, 0.05), OperatorInput::None);
    assert!(
        matches!(step.commands[..], [Command::Linear(_)]),
        "{step:?}"
    );
    assert_eq!(ex.phase(), Phase::Retract);
}

/// The tool off its commanded straight path is stopped (the envelope
/// validated the path, not wherever the arm goes instead).
#[test]
fn a_tool_off_its_path_is_stopped_as_a_fault() {
    let mut ex = begun();
    // On the descent (x = 0.3, y = 0.1): 4 mm off is within 5 mm.
    let mut s = state(1.1, 0.2, MotionStatus::Moving);
    s.tcp_pose[0] += 0.004;
    assert!(ex
        .step(&Observation::State(s), OperatorInput::None)
        .commands
        .is_empty());
    s.tcp_pose[0] += 0.002;
    s.timestamp_s = 1.102;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert_eq!(step.commands, [Command::Stop]);
    assert!(matches!(
        ex.fault(),
        Some(MotionFault::PathDeviation { deviation_m, .. }) if (deviation_m - 0.006).abs() < 1e-9
    ));
}

/// The force is watched whatever was latched before, and at rest: a
/// fault's stop that meets more than the hard limit backs the probe out
/// (before, any fault latched first switched the force check off), and a
/// probe left on the patient whom the patient pushes into is backed out.
#[test]
fn the_force_is_watched_after_a_fault_and_at_rest() {
    let limit = EnvelopeConfig::default().max_contact_force_n;
    // A retract that overruns is stopped where it is; a force over the
    // limit while it stops turns that into a retract again.
    let mut ex = holding();
    ex.step(
        &Observation::State(state(5.0, 0.05, MotionStatus::Idle)),
        OperatorInput::None,
    );
    assert_eq!(ex.phase(), Phase::Retract);
    let step = ex.step(
        &Observation::State(state(60.0, 0.06, MotionStatus::Moving)),
        OperatorInput::None,
    );
    assert_eq!(step.commands, [Command::Stop]);
    assert!(matches!(ex.fault(), Some(MotionFault::Overrun { .. })));
    let mut s = state(60.01, 0.06, MotionStatus::Moving);
    s.tcp_force[2] = limit + 5.0;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    assert!(
        step.events
            .iter()
            .any(|e| matches!(e, Event::Fault(MotionFault::Force { .. }))),
        "{step:?}"
    );
    let step = ex.step(&at_rest(60.2, 0.06), OperatorInput::None);
    assert!(
        matches!(step.commands[..], [Command::Linear(_)]),
        "{step:?}"
    );
    // At rest after the run, the probe below its stand-off: the patient
    // pushes past the limit and the probe backs out.
    let mut ex = holding();
    ex.step(&Observation::NoRead, OperatorInput::Halt);
    let mut rest = state(3.6, 0.05, MotionStatus::Stopped);
    rest.tcp_speed_mps = 0.0;
    ex.step(&Observation::State(rest), OperatorInput::None);
    assert_eq!(ex.phase(), Phase::Faulted);
    let mut pushed = rest;
    pushed.timestamp_s = 4.0;
    pushed.tcp_force[2] = limit + 1.0;
    let step = ex.step(&Observation::State(pushed), OperatorInput::None);
    assert!(
        step.events.iter().any(|e| matches!(
            e,
            Event::Fault(MotionFault::Force {
                phase: Phase::Idle,
                ..
            })
        )),
        "{step:?}"
    );
    assert!(
        matches!(step.commands[..], [Command::Linear(_)]),
        "{step:?}"
    );
    assert_eq!(ex.phase(), Phase::Retract);
    // Once: the next cycle over the limit commands nothing new.
    pushed.timestamp_s = 4.002;
    pushed.motion = MotionStatus::Moving;
    assert!(ex
        .step(&Observation::State(pushed), OperatorInput::None)
        .commands
        .is_empty());
}

/// The probe ends its contact within the arrival tolerance of the plan's
/// orientation (0.5°); the retract keeps the arm's orientation and is
/// accepted (before, it had to be within 1e-3 rad of the actual pose's
/// orientation to the plan's: `RetractRefused` with the probe on the skin).
#[test]
fn a_retract_starts_wherever_an_arrival_may_end() {
    let mut ex = searching();
    let mut s = contact_at_the_skin();
    let turned = ToolPose {
        position_in_base: Point3::new(0.3, 0.1, 0.05),
        base_from_tool: down()
            * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), 0.45f64.to_radians())
                .into_inner(),
    };
    s.tcp_pose = turned.to_pose6();
    ex.step(&Observation::State(s), OperatorInput::None);
    s.timestamp_s = 5.0;
    s.motion = MotionStatus::Idle;
    let step = ex.step(&Observation::State(s), OperatorInput::None);
    let m = match step.commands[..] {
        [Command::Linear(m)] => m,
        ref c => panic!("a retract, not {c:?} ({:?})", ex.fault()),
    };
    // Straight out along the normal, the orientation kept.
    assert!((m.target().position_in_base - Point3::new(0.3, 0.1, 0.1)).norm() < 1e-9);
    assert!((m.target().base_from_tool - turned.base_from_tool).amax() < 1e-12);
}

/// The operator's retract after a stop or fault: out to the stand-off
/// from wherever the probe rests below it, the fault kept; nothing to do
/// at the stand-off.
#[test]
fn the_operators_retract_backs_out_of_a_faulted_stop() {
    let mut ex = holding();
    ex.step(&Observation::NoRead, OperatorInput::Halt);
    let mut rest = state(3.6, 0.05, MotionStatus::Stopped);
    rest.tcp_speed_mps = 0.0;
    ex.step(&Observation::State(rest), OperatorInput::None);
    assert_eq!(ex.phase(), Phase::Faulted);
    assert!((ex.below_standoff_m(&rest).expect("a plan") - 0.05).abs() < 1e-9);
    let step = ex.begin_retract(&rest).expect("a retract");
    assert!(matches!(step.commands[..], [Command::Linear(_)]));
    let step = ex.step(
        &Observation::State(state(5.0, 0.1, MotionStatus::Reached)),
        OperatorInput::None,
    );
    assert_eq!(step.finished(), Some(&Outcome::Retracted));
    assert!(
        matches!(ex.fault(), Some(MotionFault::OperatorHalt { .. })),
        "kept"
    );
    let at = state(5.1, 0.1, MotionStatus::Idle);
    assert!(matches!(
        ex.begin_retract(&at),
        Err(MotionError::NothingToRetract(_))
    ));
}

/// An approach is refused while the probe is below the last approach's
/// stand-off (a halt on the skin cleared without backing out): its transit
/// would rise vertically off the skin. At the stand-off (within an
/// arrival's tolerance) it is planned; the retract is what leaves the
/// skin (before, the plan began with a vertical rise from the chest).
#[test]
fn no_approach_begins_below_the_last_standoff() {
    let mut ex = holding();
    ex.step(&Observation::NoRead, OperatorInput::Halt);
    let rest = state(3.6, 0.05, MotionStatus::Stopped);
    ex.step(&Observation::State(rest), OperatorInput::None);
    assert!(ex.clear_fault());
    let t2 = TargetFix {
        name: "T2".into(),
        position_in_base: Point3::new(0.25, -0.05, 0.04),
        normal_in_base: Vector3::z(),
        base_from_tool: down(),
        captured_at_s: NOW - 1.0,
        single_view_inputs: Vec::new(),
    };
    let e = ex.plan(&t2, &rest, NOW).expect_err("from the skin");
    assert!(
        matches!(&e, MotionError::NotReady(m) if m.contains("50 mm below T1's stand-off")),
        "{e:?}"
    );
    // The retract is allowed, and from the stand-off the approach is.
    assert!(ex.begin_retract(&rest).is_ok());
    let mut ex = holding();
    ex.step(&Observation::NoRead, OperatorInput::Halt);
    let standoff = ApproachConfig::default().standoff_m;
    let at = state(3.6, 0.05 + standoff - 0.001, MotionStatus::Stopped);
    ex.step(&Observation::State(at), OperatorInput::None);
    assert!(ex.clear_fault());
    assert!(ex.plan(&t2, &at, NOW).is_ok());
}
