//! The machine stepped by hand, observation by observation.
use super::*;
use crate::motion::envelope::EnvelopeConfig;
use nalgebra::{Matrix3, Point3, Vector3};
use pleura_robot::{RobotMode, SafetyMode};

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
    assert!(ex.step(&lost, OperatorInput::None).finished().is_some());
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
    assert!(matches!(step.commands[..], [Command::Contact(_)]));
    assert_eq!(ex.phase(), Phase::ContactSearch);
}
