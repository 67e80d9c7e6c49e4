//! The motion task end to end on the real driver stack: the state machine
//! → the `ur_rtde` driver (pyo3, embedded `ur_rtde` 1.6.5) → the fake UR
//! controller over loopback, paced at the real 2 ms cycle. A whole
//! approach; STOP in every phase; a host loop frozen mid-contact or in
//! transit (the controller's contact detection or watchdog stops the arm);
//! a STOP that hangs or is ignored (escalated and latched); a progress
//! register that lags (no false "reached"); a start pose that drifted
//! (refused); protective and emergency stops; a lost link. Built with
//! `--features ur-rtde`.
#![cfg(feature = "ur-rtde")]
#![allow(clippy::doc_markdown)]

mod common;

use std::net::{IpAddr, Ipv4Addr};
use std::time::{Duration, Instant};

use common::{current_phase, pacer, run_motion, Run, MOTION_SURFACE_Z};
use nalgebra::Point3;
use pleura::motion::envelope::{Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose};
use pleura::motion::events::{MotionFault, OperatorInput, Outcome, Phase};
use pleura_robot::checks::MotionChecks;
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::{FaultPlan, StopFault};
use pleura_robot::ur_rtde::{UrRtdeConfig, UrRtdeRobot};
use pleura_robot::{ContactSource, Lifecycle, MotionStatus, Robot, RobotError, SafetyMode};

const SURFACE_Z: f64 = MOTION_SURFACE_Z;

/// One embedded interpreter serves every driver in a process and ur_rtde
/// holds its lock inside calls (a control interface's connect takes about
/// a second): the cases run one at a time, as one robot per process does.
static ONE_ROBOT: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_robot() -> std::sync::MutexGuard<'static, ()> {
    ONE_ROBOT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn chest() -> ContactModel {
    ContactModel {
        surface_point: [0.3, 0.1, SURFACE_Z],
        normal: [0.0, 0.0, 1.0],
        stiffness_n_per_m: 25_000.0,
    }
}

struct Cell {
    fake: FakeUr,
    robot: UrRtdeRobot,
}

/// A fake on 127.0.0.`n` with the chest, its `tool_contact` above the
/// host's 15 N (so both nets can be told apart), and the driver active.
fn setup(n: u8, faults: &FaultPlan, tweak: impl FnOnce(&mut UrRtdeConfig)) -> Cell {
    let fake = FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(Ipv4Addr::new(127, 0, 0, n)),
        tool_contact_n: 20.0,
        faults: FaultPlan {
            contact: Some(chest()),
            ..faults.clone()
        },
        ..FakeUrConfig::default()
    })
    .expect("fake");
    let mut cfg = UrRtdeConfig {
        host: format!("127.0.0.{n}"),
        ..UrRtdeConfig::default()
    };
    tweak(&mut cfg);
    let mut robot = UrRtdeRobot::new(cfg, MotionChecks::default()).expect("config");
    robot.connect().expect("connect");
    robot.activate().expect("activate");
    Cell { fake, robot }
}

fn approach(
    robot: &mut UrRtdeRobot,
    fake: &FakeUr,
    input: &mut dyn FnMut(usize, &[pleura::motion::events::Event]) -> OperatorInput,
) -> (Run, pleura::motion::executor::Executor) {
    let mut ex = common::motion_executor();
    let run = run_motion(
        &mut ex,
        robot,
        &common::motion_target(),
        input,
        &mut pacer(),
    )
    .unwrap_or_else(|e| panic!("begun: {e}: {:?}", fake.snapshot().commands));
    (run, ex)
}

fn fault(run: &Run) -> &MotionFault {
    match &run.outcome {
        Outcome::Faulted(f) => f,
        other => panic!("not faulted: {other:?}"),
    }
}

fn logged(cell: &Cell, what: &str) -> bool {
    cell.fake
        .snapshot()
        .commands
        .iter()
        .any(|c| c.contains(what))
}

#[test]
fn a_whole_approach_through_ur_rtde_stops_at_the_force_limit() {
    let _one = one_robot();
    let mut cell = setup(31, &FaultPlan::default(), |_| {});
    let (run, ex) = approach(&mut cell.robot, &cell.fake, &mut |_, _| OperatorInput::None);
    let Outcome::Completed(rep) = &run.outcome else {
        panic!("{:?}: {:?}", run.outcome, cell.fake.snapshot().commands);
    };
    // 15 N on 25 N/mm is 0.6 mm in; one 2 ms cycle at 10 mm/s may add 20 µm,
    // the RTDE round trip a few more.
    assert!(
        rep.contact_force_n >= 15.0 && rep.contact_force_n < 17.0,
        "{rep:?}"
    );
    assert_eq!(rep.detected_by, ContactSource::Host);
    assert!((rep.contact_travel_m - 0.0506).abs() < 0.0002, "{rep:?}");
    let s = cell.fake.snapshot();
    assert!(
        (s.tcp_pose[2] - (SURFACE_Z + 0.05)).abs() < 1e-4,
        "retracted to the stand-off: {:?}",
        s.tcp_pose
    );
    // The stop's latency (a cycle to see the force, the stopL round trip)
    // at 0.25 N/ms: under 18 N, below the controller's 20 N and the 30 N
    // hard limit.
    assert!(s.peak_force_n < 18.0, "{}", s.peak_force_n);
    // The controller's nets were armed: the watchdog throughout, contact
    // detection during the search (stopped before the retract).
    for want in [
        "RTDE watchdog armed",
        "start contact detection",
        "stopL",
        "stop contact detection",
    ] {
        assert!(logged(&cell, want), "{want}: {:?}", s.commands);
    }
    assert!(ex.fault().is_none());
    cell.robot.shutdown();
}

/// STOP in every phase through ur_rtde: stopped, and near the skin backed
/// out to the stand-off; in the retract (the safe state) the retract goes
/// on to the stand-off and no stopL is sent.
#[test]
fn stop_through_ur_rtde_works_in_every_phase() {
    let _one = one_robot();
    for (i, (phase, retracts)) in [
        (Phase::Transit, false),
        (Phase::ContactSearch, true),
        (Phase::Hold, true),
        (Phase::Retract, true),
    ]
    .into_iter()
    .enumerate()
    {
        let mut cell = setup(32 + i as u8, &FaultPlan::default(), |_| {});
        let mut since = None;
        let (run, _) = approach(&mut cell.robot, &cell.fake, &mut |poll, ev| {
            if current_phase(ev) == phase {
                let s = *since.get_or_insert(poll);
                if poll == s + 25 {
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
            "{phase:?}: {:?}",
            cell.fake.snapshot().commands
        );
        let s = cell.fake.snapshot();
        assert!(s.tcp_speed_mps == 0.0, "{phase:?}");
        if phase == Phase::Retract {
            // (The contact search's own stop comes before the retract.)
            let retract = s
                .commands
                .iter()
                .rposition(|c| c.starts_with("moveL") && c.contains("v=0.05"))
                .expect("the retract's moveL");
            assert!(
                !s.commands[retract..].iter().any(|c| c.starts_with("stopL")),
                "the retract was stopped: {:?}",
                s.commands
            );
        }
        if retracts {
            assert!(
                (s.tcp_pose[2] - (SURFACE_Z + 0.05)).abs() < 1e-4,
                "{phase:?}: {:?}",
                s.tcp_pose
            );
            assert!(s.force_n == 0.0);
        }
        cell.robot.shutdown();
    }
}

#[test]
fn a_host_frozen_mid_contact_is_stopped_by_the_controller() {
    let _one = one_robot();
    // A slow watchdog (2 Hz), so the contact detection acts first.
    let mut cell = setup(36, &FaultPlan::default(), |c| c.watchdog_hz = 2.0);
    let mut froze = false;
    let snapshot_of = FakeSnapshots::new(&cell.fake);
    let (run, ex) = approach(&mut cell.robot, &cell.fake, &mut |_, ev| {
        if !froze && current_phase(ev) == Phase::ContactSearch {
            let z = snapshot_of.z();
            if z < SURFACE_Z + 0.002 {
                froze = true;
                // The host loop freezes: no reads, no kicks, no stops.
                std::thread::sleep(Duration::from_millis(1500));
            }
        }
        OperatorInput::None
    });
    let s = cell.fake.snapshot();
    let i_contact = s
        .commands
        .iter()
        .position(|c| c.contains("contact detected"))
        .unwrap_or_else(|| panic!("no controller contact stop: {:?}", s.commands));
    let i_watchdog = s
        .commands
        .iter()
        .position(|c| c.contains("RTDE watchdog:"))
        .expect("the starved watchdog stopped the program too");
    assert!(i_contact < i_watchdog, "{:?}", s.commands);
    // The controller stopped at its 20 N, under the 30 N hard limit, and
    // backed off to where the contact began.
    assert!(
        (20.0..21.0).contains(&s.peak_force_n),
        "peak {} N",
        s.peak_force_n
    );
    assert!(s.force_n < 1.0 && s.tcp_speed_mps == 0.0);
    // Back awake, the host finds the program stopped: a latched fault.
    assert!(
        matches!(fault(&run), MotionFault::ProgramStopped { .. }),
        "{:?}",
        run.outcome
    );
    assert!(ex.fault().is_some());
    cell.robot.shutdown();
}

/// Reads the fake's state from inside the operator hook.
struct FakeSnapshots<'a>(&'a FakeUr);

impl<'a> FakeSnapshots<'a> {
    fn new(f: &'a FakeUr) -> Self {
        Self(f)
    }
    fn z(&self) -> f64 {
        self.0.snapshot().tcp_pose[2]
    }
}

#[test]
fn a_host_frozen_in_transit_is_stopped_by_the_watchdog() {
    let _one = one_robot();
    let mut cell = setup(37, &FaultPlan::default(), |_| {});
    let snap = FakeSnapshots::new(&cell.fake);
    let mut frozen_at = None;
    let (run, _) = approach(&mut cell.robot, &cell.fake, &mut |poll, ev| {
        if frozen_at.is_none() && current_phase(ev) == Phase::Transit && poll > 100 {
            frozen_at = Some(snap.0.snapshot());
            std::thread::sleep(Duration::from_millis(800));
        }
        OperatorInput::None
    });
    let before = frozen_at.expect("froze");
    // The arm was moving when the host froze: what stops it is the net.
    assert!(
        before.tcp_speed_mps > 0.05,
        "the arm was at {} m/s when the host froze",
        before.tcp_speed_mps
    );
    let s = cell.fake.snapshot();
    assert!(logged(&cell, "RTDE watchdog:"), "{:?}", s.commands);
    // 10 Hz: silent > 100 ms stops the program; at 0.1 m/s the arm coasts
    // ≤ 10 mm (less the time since the last kick) + its 3 m/s² stop
    // (1.7 mm) + a cycle.
    let moved = ((s.tcp_pose[0] - before.tcp_pose[0]).powi(2)
        + (s.tcp_pose[1] - before.tcp_pose[1]).powi(2)
        + (s.tcp_pose[2] - before.tcp_pose[2]).powi(2))
    .sqrt();
    assert!(moved < 0.013, "moved {moved} m after the freeze");
    assert!(s.tcp_speed_mps == 0.0);
    assert!(
        matches!(fault(&run), MotionFault::ProgramStopped { .. }),
        "{:?}",
        run.outcome
    );
    cell.robot.shutdown();
}

#[test]
fn a_stop_that_hangs_or_is_ignored_is_escalated_and_latched() {
    let _one = one_robot();
    for (i, stop_fault) in [StopFault::Hang, StopFault::Ignore].into_iter().enumerate() {
        // A slow watchdog (2 Hz), so that the host's escalation, not the
        // starved watchdog, is what stops the arm here.
        let mut cell = setup(
            38 + i as u8,
            &FaultPlan {
                stop_fault: Some(stop_fault),
                ..FaultPlan::default()
            },
            |c| c.watchdog_hz = 2.0,
        );
        let mut sent = false;
        let (run, ex) = approach(&mut cell.robot, &cell.fake, &mut |poll, ev| {
            if !sent && current_phase(ev) == Phase::Transit && poll > 100 {
                sent = true;
                return OperatorInput::Stop;
            }
            OperatorInput::None
        });
        let f = fault(&run).clone();
        let s = cell.fake.snapshot();
        if stop_fault == StopFault::Hang {
            // ur_rtde blocks on the unanswered stopL; the retry and the
            // protective stop cannot get through; the dashboard's stop (a
            // native socket) does.
            assert!(matches!(f, MotionFault::StopFailed { .. }), "{f}");
            assert!(logged(&cell, "dashboard \"stop\""), "{:?}", s.commands);
            assert!(logged(&cell, "program stopped: dashboard stop"));
        } else {
            assert!(matches!(f, MotionFault::StopIneffective { .. }), "{f}");
            assert!(logged(&cell, "triggerProtectiveStop"), "{:?}", s.commands);
            assert_eq!(s.safety_mode, 3);
        }
        assert!(s.tcp_speed_mps == 0.0, "{stop_fault:?}: still moving");
        assert_eq!(ex.fault(), Some(&f), "{stop_fault:?}: latched");
        assert_eq!(
            cell.robot.lifecycle(),
            Lifecycle::Connected,
            "motion off after a halt"
        );
        cell.robot.shutdown();
    }
}

fn transit(cell: &mut Cell, from_offset_m: f64, to: [f64; 3]) -> pleura_robot::ValidatedMove {
    let env = Envelope::new(EnvelopeConfig::default()).expect("envelope");
    let s = cell.robot.read_state().expect("state");
    let mut from = ToolPose::from_pose6(&s.tcp_pose);
    from.position_in_base.y += from_offset_m;
    env.validate_move(MoveRequest {
        kind: MoveKind::Transit,
        from,
        target: ToolPose {
            position_in_base: Point3::from(to),
            ..from
        },
        speed_mps: 0.1,
        accel_mps2: 0.5,
        normal_in_base: None,
    })
    .expect("valid")
}

#[test]
fn a_lagging_progress_register_gives_no_false_reached_and_drift_is_refused() {
    let _one = one_robot();
    let mut cell = setup(
        40,
        &FaultPlan {
            progress_delay_s: 0.1,
            ..FaultPlan::default()
        },
        |_| {},
    );
    // Drift: validated from 3 mm beside the arm: refused, nothing sent.
    let m = transit(&mut cell, 0.003, [0.3, 0.05, 0.25]);
    let n_before = cell.fake.snapshot().commands.len();
    assert!(matches!(
        cell.robot.start_linear(&m),
        Err(RobotError::StartPoseDrift { position_m, .. }) if (position_m - 0.003).abs() < 1e-4
    ));
    assert_eq!(cell.fake.snapshot().commands.len(), n_before);
    // The lag: for 0.1 s after moveL returns the controller reports the old
    // operation finished and the arm at rest at the start.
    let m = transit(&mut cell, 0.0, [0.3, 0.05, 0.25]);
    cell.robot.start_linear(&m).expect("start");
    let mut pace = pacer();
    let mut at_start_and_moving = 0;
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        pace();
        let s = cell.robot.read_state().expect("state");
        if s.motion == MotionStatus::Reached {
            assert!(
                (s.tcp_pose[1] - 0.05).abs() < 1e-3 && (s.tcp_pose[2] - 0.25).abs() < 1e-3,
                "reached away from the target: {:?}",
                s.tcp_pose
            );
            break;
        }
        assert_eq!(s.motion, MotionStatus::Moving);
        if s.tcp_speed_mps == 0.0 && s.tcp_pose[1].abs() < 1e-9 {
            at_start_and_moving += 1;
        }
        assert!(Instant::now() < deadline, "never reached");
    }
    assert!(
        at_start_and_moving > 20,
        "the lag was seen: {at_start_and_moving} cycles"
    );
    // And a whole approach is right through the lag.
    let (run, _) = approach(&mut cell.robot, &cell.fake, &mut |_, _| OperatorInput::None);
    assert!(
        matches!(run.outcome, Outcome::Completed(_)),
        "{:?}",
        run.outcome
    );
    cell.robot.shutdown();
}

#[test]
fn protective_and_emergency_stops_are_told_apart_and_latched() {
    let _one = one_robot();
    for (i, estop) in [false, true].into_iter().enumerate() {
        let mut cell = setup(41 + i as u8, &FaultPlan::default(), |_| {});
        let t = cell.fake.snapshot().time_s;
        cell.fake.set_faults(FaultPlan {
            protective_stop_at_s: (!estop).then_some(t + 0.8),
            emergency_stop_at_s: estop.then_some(t + 0.8),
            contact: Some(chest()),
            ..FaultPlan::default()
        });
        let (run, mut ex) = approach(&mut cell.robot, &cell.fake, &mut |_, _| OperatorInput::None);
        let want = if estop {
            SafetyMode::RobotEmergencyStop
        } else {
            SafetyMode::ProtectiveStop
        };
        assert!(
            matches!(fault(&run), MotionFault::Safety { mode, .. } if *mode == want),
            "{:?}",
            run.outcome
        );
        // Latched: the next approach is refused without a command.
        let n = cell.fake.snapshot().commands.len();
        let again = run_motion(
            &mut ex,
            &mut cell.robot,
            &common::motion_target(),
            &mut |_, _| OperatorInput::None,
            &mut || {},
        );
        assert!(again.is_err());
        assert_eq!(cell.fake.snapshot().commands.len(), n);
        cell.robot.shutdown();
    }
}

#[test]
fn a_lost_connection_reconnects_beside_the_loop_and_motion_needs_a_new_activation() {
    let _one = one_robot();
    // In a child process: ur_rtde's own reconnect thread can crash the
    // process (tests/common/isolate.rs).
    common::isolate::case("reconnect", Duration::from_secs(60), lost_link_case);
}

fn lost_link_case() {
    let mut cell = setup(43, &FaultPlan::default(), |_| {});
    let t = cell.fake.snapshot().time_s;
    cell.fake.set_faults(FaultPlan {
        disconnect_at_s: Some(t + 0.3),
        online_again_at_s: Some(t + 1.5),
        ..FaultPlan::default()
    });
    let mut pace = pacer();
    let deadline = Instant::now() + Duration::from_secs(5);
    let lost = loop {
        pace();
        match cell.robot.read_state() {
            Ok(_) => assert!(Instant::now() < deadline, "the drop was never seen"),
            Err(e) => break e,
        }
    };
    assert!(matches!(lost, RobotError::ConnectionLost(_)), "{lost}");
    assert_eq!(
        cell.robot.lifecycle(),
        Lifecycle::Connected,
        "motion must be off once the link is lost"
    );
    // Reconnecting runs beside the loop: no read blocks for it.
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut slowest = Duration::ZERO;
    loop {
        pace();
        let t0 = Instant::now();
        let r = cell.robot.read_state();
        slowest = slowest.max(t0.elapsed());
        if r.is_ok() {
            break;
        }
        assert!(Instant::now() < deadline, "never reconnected");
    }
    assert!(
        slowest < Duration::from_millis(60),
        "a read blocked {slowest:?}"
    );
    // Reconnected, still not allowed to move.
    let m = transit(&mut cell, 0.0, [0.3, 0.05, 0.25]);
    assert!(matches!(
        cell.robot.start_linear(&m),
        Err(RobotError::WrongLifecycle(Lifecycle::Connected))
    ));
    cell.robot.activate().expect("an operator re-activates");
    let m = transit(&mut cell, 0.0, [0.3, 0.05, 0.25]);
    cell.robot.start_linear(&m).expect("moves again");
    let mut pace = pacer();
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        pace();
        if cell.robot.read_state().expect("state").motion == MotionStatus::Reached {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "{:?}",
            cell.fake.snapshot().commands
        );
    }
    cell.robot.shutdown();
}

/// The force sensor is zeroed and the payload set through the real
/// ur_rtde, and the fake plays both: a sensor reading 40 N off (its bias
/// in the fault plan) reads zero once zeroed, and an approach then holds
/// at the contact force the tool really feels; zeroed only at the
/// stand-off, before the search, it still does. (Before, neither call
/// existed: the bias shifted both the 15 N contact force and the 30 N hard
/// limit.)
#[test]
fn the_ft_sensor_is_zeroed_at_the_standoff_and_the_payload_set() {
    let _one = one_robot();
    let biased = FaultPlan {
        ft_bias_n: [0.0, 0.0, 40.0],
        ..FaultPlan::default()
    };
    let mut cell = setup(58, &biased, |_| {});
    let reading = |c: &mut Cell| c.robot.read_state().expect("read").force_n();
    assert!((reading(&mut cell) - 40.0).abs() < 1e-6, "the bias reads");
    let p = pleura_robot::Payload::default();
    cell.robot.set_payload(&p).expect("setPayload");
    cell.robot.zero_ft_sensor().expect("zeroFtSensor");
    // (The next RTDE sample carries it.)
    let mut f = reading(&mut cell);
    for _ in 0..20 {
        if f < 1e-6 {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
        f = reading(&mut cell);
    }
    assert!(f < 1e-6, "zeroed: {f} N");
    let s = cell.fake.snapshot();
    assert_eq!(s.payload, Some((p.mass_kg, p.cog_m)), "{:?}", s.commands);
    // The approach: zeroed again at the stand-off, the search stops at the
    // contact force the tool feels.
    let (run, _) = approach(&mut cell.robot, &cell.fake, &mut |_, _| OperatorInput::None);
    let Outcome::Completed(rep) = &run.outcome else {
        panic!("{:?}: {:?}", run.outcome, cell.fake.snapshot().commands);
    };
    let s = cell.fake.snapshot();
    assert!(
        s.peak_force_n < 18.0 && s.peak_force_n > 14.0,
        "{} N felt",
        s.peak_force_n
    );
    assert!(rep.contact_force_n >= 15.0, "{rep:?}");
    let zeroes = s
        .commands
        .iter()
        .filter(|c| c.contains("zeroFtSensor"))
        .count();
    assert_eq!(
        zeroes, 2,
        "at activation (here by hand) and at the stand-off: {:?}",
        s.commands
    );
    cell.robot.shutdown();
}
