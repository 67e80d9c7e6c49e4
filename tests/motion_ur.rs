//! The motion task end to end on the real driver stack: the executor →
//! the `ur_rtde` driver (pyo3, embedded `ur_rtde` 1.6.5) → the fake UR
//! controller over loopback. A whole approach stops at the contact-force
//! limit; STOP mid-approach stops and retracts; a protective stop
//! mid-move latches a fault. Built with `--features ur-rtde`.
#![cfg(feature = "ur-rtde")]
#![allow(clippy::doc_markdown)]

mod common;

use std::net::{IpAddr, Ipv4Addr};

use pleura::motion::executor::{MotionError, Phase};

use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::FaultPlan;
use pleura_robot::ur_rtde::{UrRtdeConfig, UrRtdeRobot};
use pleura_robot::{Robot, SafetyMode};

const SURFACE_Z: f64 = common::MOTION_SURFACE_Z;

/// One embedded interpreter serves every driver in a process and ur_rtde
/// holds its lock inside calls (a control interface's connect takes about
/// a second): the cases run one at a time, as one robot per process does.
static ONE_ROBOT: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_robot() -> std::sync::MutexGuard<'static, ()> {
    ONE_ROBOT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn setup(n: u8) -> (FakeUr, UrRtdeRobot) {
    let fake = FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(Ipv4Addr::new(127, 0, 0, n)),
        faults: FaultPlan {
            contact: Some(ContactModel {
                surface_point: [0.3, 0.1, SURFACE_Z],
                normal: [0.0, 0.0, 1.0],
                stiffness_n_per_m: 25_000.0,
            }),
            ..FaultPlan::default()
        },
        ..FakeUrConfig::default()
    })
    .expect("fake");
    let mut r = UrRtdeRobot::new(UrRtdeConfig {
        host: format!("127.0.0.{n}"),
        venv: pleura_robot::default_ur_venv(),
        ..UrRtdeConfig::default()
    });
    r.connect().expect("connect");
    r.activate().expect("activate");
    (fake, r)
}

#[test]
fn a_whole_approach_through_ur_rtde_stops_at_the_force_limit() {
    let _one = one_robot();
    let (fake, mut r) = setup(31);
    let mut ex = common::motion_executor();
    let rep = ex
        .run_approach(&mut r, &common::motion_target(), &mut || false)
        .unwrap_or_else(|e| panic!("approach: {e}: {:?}", fake.snapshot().commands));
    // 15 N on 25 N/mm is 0.6 mm in; one 2 ms cycle at 10 mm/s may add 20 µm,
    // the RTDE round trip a few more.
    assert!(
        rep.contact_force_n >= 15.0 && rep.contact_force_n < 17.0,
        "{rep:?}"
    );
    assert!((rep.contact_travel_m - 0.0506).abs() < 0.0002, "{rep:?}");
    let s = fake.snapshot();
    assert!(
        (s.tcp_pose[2] - (SURFACE_Z + 0.05)).abs() < 1e-4,
        "retracted to the stand-off: {:?}",
        s.tcp_pose
    );
    assert!(
        s.commands.iter().any(|c| c.starts_with("stopL")),
        "contact ended by stopL"
    );
    r.shutdown();
}

#[test]
fn stop_mid_approach_through_ur_rtde_stops_and_retracts() {
    let _one = one_robot();
    let (fake, mut r) = setup(32);
    let mut ex = common::motion_executor();
    let mut stop = || {
        let p = fake.snapshot().tcp_pose;
        // In the slow approach, 2 cm above the skin.
        (p[2] - SURFACE_Z) < 0.02
    };
    let e = ex
        .run_approach(&mut r, &common::motion_target(), &mut stop)
        .expect_err("stopped");
    assert!(
        matches!(
            e,
            MotionError::Stopped {
                phase: Phase::Approach,
                retracted: true
            }
        ),
        "{e}"
    );
    let s = fake.snapshot();
    assert!(
        (s.tcp_pose[2] - (SURFACE_Z + 0.05)).abs() < 1e-4,
        "{:?}",
        s.tcp_pose
    );
    assert!(s.force_n == 0.0);
    r.shutdown();
}

#[test]
fn a_protective_stop_mid_move_latches_a_fault() {
    let _one = one_robot();
    let (fake, mut r) = setup(33);
    let t = fake.snapshot().time_s;
    fake.set_faults(FaultPlan {
        protective_stop_at_s: Some(t + 1.0),
        contact: Some(ContactModel {
            surface_point: [0.3, 0.1, SURFACE_Z],
            normal: [0.0, 0.0, 1.0],
            stiffness_n_per_m: 25_000.0,
        }),
        ..FaultPlan::default()
    });
    let mut ex = common::motion_executor();
    let e = ex
        .run_approach(&mut r, &common::motion_target(), &mut || false)
        .expect_err("faulted");
    assert!(
        matches!(
            e,
            MotionError::Safety {
                safety: SafetyMode::ProtectiveStop,
                ..
            }
        ),
        "{e}"
    );
    assert!(ex.fault().is_some());
    assert!(matches!(
        ex.run_approach(&mut r, &common::motion_target(), &mut || false),
        Err(MotionError::Faulted(_))
    ));
    r.shutdown();
}

#[test]
fn a_lost_connection_reconnects_by_itself_but_motion_needs_a_new_activation() {
    use pleura_robot::{Lifecycle, LinearMove, RobotError};
    let _one = one_robot();
    let (fake, mut r) = setup(34);
    let t = fake.snapshot().time_s;
    fake.set_faults(FaultPlan {
        disconnect_at_s: Some(t + 0.3),
        online_again_at_s: Some(t + 1.5),
        ..FaultPlan::default()
    });
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    let lost = loop {
        match r.read_state() {
            Ok(_) => assert!(
                std::time::Instant::now() < deadline,
                "the drop was never seen"
            ),
            Err(e) => break e,
        }
    };
    assert!(matches!(lost, RobotError::ConnectionLost(_)), "{lost}");
    assert_eq!(
        r.lifecycle(),
        Lifecycle::Connected,
        "motion must be off once the link is lost"
    );
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(15);
    while r.read_state().is_err() {
        assert!(std::time::Instant::now() < deadline, "never reconnected");
    }
    // Reconnected, still not allowed to move.
    let m = LinearMove {
        pose: [0.3, 0.05, 0.25, std::f64::consts::PI, 0.0, 0.0],
        speed_mps: 0.1,
        accel_mps2: 0.5,
    };
    assert!(matches!(
        r.start_linear(&m),
        Err(RobotError::WrongLifecycle(Lifecycle::Connected))
    ));
    r.activate().expect("an operator re-activates");
    r.start_linear(&m).expect("moves again");
    let moved = fake.wait_for(std::time::Duration::from_secs(5), |s| {
        (s.tcp_pose[1] - 0.05).abs() < 1e-9
    });
    assert!(moved, "{:?}", fake.snapshot().commands);
    r.shutdown();
}
