//! The real ur_rtde library (PyPI ur_rtde 1.6.5, unmodified, installed by
//! scripts/setup_ur.sh) against pleura's fake UR controller over loopback:
//! connect, read the pose, moveL completes at the asked pose, stopL stops
//! an asynchronous move mid-way, moveUntilContact stops at the contact
//! force, a protective stop mid-move is reported, a dropped connection is
//! seen. Each case runs its own fake on its own 127.0.0.N (ur_rtde's ports
//! are fixed). ur_rtde runs as a Python child process here; the pyo3
//! driver embeds the same library.
#![allow(clippy::doc_markdown)]

use std::net::{IpAddr, Ipv4Addr};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::FaultPlan;

fn python() -> PathBuf {
    let venv = pleura_robot::default_ur_venv();
    let py = venv.join("bin/python");
    assert!(
        py.is_file(),
        "ur_rtde is not installed at {} (run scripts/setup_ur.sh; the README's set-up does)",
        venv.display()
    );
    py
}

fn fake(n: u8, faults: FaultPlan) -> FakeUr {
    FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(Ipv4Addr::new(127, 0, 0, n)),
        faults,
        ..FakeUrConfig::default()
    })
    .expect("fake binds 127.0.0.N")
}

/// Run `script` (Python, `HOST` defined) and parse the JSON it prints last.
fn run(host: u8, script: &str) -> serde_json::Value {
    let code = format!("HOST = '127.0.0.{host}'\n{script}");
    let mut child = Command::new(python())
        .args(["-c", &code])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python runs");
    let deadline = Instant::now() + Duration::from_secs(60);
    while child.try_wait().expect("wait").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("ur_rtde script did not finish in 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().expect("output");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| {
            panic!(
                "no result from ur_rtde:\nstdout:\n{stdout}\nstderr:\n{}",
                String::from_utf8_lossy(&out.stderr)
            )
        });
    serde_json::from_str(last).expect("json")
}

fn f(v: &serde_json::Value, i: usize) -> f64 {
    v[i].as_f64().expect("number")
}

#[test]
fn ur_rtde_connects_moves_stops_and_finds_contact() {
    let fk = fake(
        21,
        FaultPlan {
            contact: Some(ContactModel {
                surface_point: [0.3, 0.1, 0.1],
                normal: [0.0, 0.0, 1.0],
                stiffness_n_per_m: 25_000.0,
            }),
            ..FaultPlan::default()
        },
    );
    let r = run(
        21,
        r"
import json, time, rtde_control, rtde_receive
r = rtde_receive.RTDEReceiveInterface(HOST)
c = rtde_control.RTDEControlInterface(HOST)
out = {'pose0': r.getActualTCPPose(), 'running': c.isProgramRunning()}
out['moveL'] = c.moveL([0.3, 0.1, 0.2, 3.14159, 0, 0], 0.1, 0.5)
time.sleep(0.05)
out['pose1'] = r.getActualTCPPose()
c.moveL([0.3, -0.1, 0.2, 3.14159, 0, 0], 0.1, 0.5, True)
time.sleep(0.6)
c.stopL(2.0)
time.sleep(0.1)
out['stopped'] = r.getActualTCPPose()
out['stopped_speed'] = r.getActualTCPSpeed()
out['moveL2'] = c.moveL([0.3, 0.1, 0.15, 3.14159, 0, 0], 0.1, 0.5)
out['contact'] = c.moveUntilContact([0, 0, -0.01, 0, 0, 0])
time.sleep(0.05)
out['contact_pose'] = r.getActualTCPPose()
out['force'] = r.getActualTCPForce()
c.stopScript()
print(json.dumps(out))
",
    );
    assert!((f(&r["pose0"], 2) - 0.3).abs() < 1e-9, "{r}");
    assert_eq!(r["running"], true);
    assert_eq!(r["moveL"], true, "{r}");
    assert!(
        (f(&r["pose1"], 1) - 0.1).abs() < 1e-6 && (f(&r["pose1"], 2) - 0.2).abs() < 1e-6,
        "{r}"
    );
    // Stopped mid-way between y = 0.1 and y = −0.1, at rest.
    let y = f(&r["stopped"], 1);
    assert!(y < 0.08 && y > -0.08, "stopL did not stop mid-move: y {y}");
    let v: f64 = (0..3)
        .map(|i| f(&r["stopped_speed"], i).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(v < 1e-6, "still moving at {v} m/s");
    assert_eq!(r["contact"], true, "{r}");
    // 10 N on 25 N/mm is 0.4 mm into the surface at z = 0.1; the control
    // script then backs off to where the contact began: the surface.
    let z = f(&r["contact_pose"], 2);
    assert!((z - 0.1).abs() < 0.00005, "backed off to z {z}");
    assert!(f(&r["force"], 2).abs() < 0.5, "{r}");
    let peak = fk.snapshot().peak_force_n;
    assert!(
        (10.0..11.0).contains(&peak),
        "stopped at the contact force: {peak} N"
    );
    let cmds = fk.snapshot().commands;
    for want in [
        "script of",
        "moveL",
        "stopL",
        "moveUntilContact",
        "contact detected",
        "stop script",
    ] {
        assert!(
            cmds.iter().any(|c| c.starts_with(want)),
            "{want} not executed: {cmds:?}"
        );
    }
}

#[test]
fn a_protective_stop_mid_move_is_reported_by_ur_rtde() {
    let fk = fake(22, FaultPlan::default());
    // Protective stop 0.5 s into a 4 s move (set once the script runs).
    let r = {
        let script = r"
import json, time, rtde_control, rtde_receive
r = rtde_receive.RTDEReceiveInterface(HOST)
c = rtde_control.RTDEControlInterface(HOST)
print('ready', flush=True)
ok = c.moveL([0.3, 0.0, 0.1, 3.14159, 0, 0], 0.05, 0.5)
time.sleep(0.1)
print(json.dumps({'moveL': ok, 'protective': r.isProtectiveStopped(), 'safety_mode': r.getSafetyMode(), 'pose': r.getActualTCPPose()}))
";
        let fk_ref = &fk;
        std::thread::scope(|s| {
            s.spawn(|| {
                assert!(fk_ref.wait_for(Duration::from_secs(20), |c| c
                    .commands
                    .iter()
                    .any(|l| l.starts_with("moveL"))));
                let t = fk_ref.snapshot().time_s;
                fk_ref.set_faults(FaultPlan {
                    protective_stop_at_s: Some(t + 0.5),
                    ..FaultPlan::default()
                });
            });
            run(22, script)
        })
    };
    assert_eq!(r["moveL"], false, "{r}");
    assert_eq!(r["protective"], true, "{r}");
    assert_eq!(r["safety_mode"], 3, "{r}");
    let z = f(&r["pose"], 2);
    assert!(z > 0.15 && z < 0.29, "stopped mid-move: z {z}");
}

#[test]
fn a_dropped_connection_is_seen_by_ur_rtde() {
    let _fk = fake(
        23,
        FaultPlan {
            disconnect_at_s: Some(1.5),
            ..FaultPlan::default()
        },
    );
    let r = run(
        23,
        r"
import json, time, rtde_receive
r = rtde_receive.RTDEReceiveInterface(HOST)
t0 = time.time()
first = r.isConnected()
while r.isConnected() and time.time() - t0 < 10:
    time.sleep(0.01)
print(json.dumps({'first': first, 'connected': r.isConnected(), 'after_s': time.time() - t0}))
",
    );
    assert_eq!(r["first"], true, "{r}");
    assert_eq!(r["connected"], false, "{r}");
    // The drop happens 1.5 s after the fake starts; ur_rtde notices within
    // its receive timeout.
    assert!(r["after_s"].as_f64().expect("s") < 5.0, "{r}");
}

#[test]
fn the_controller_side_nets_work_as_ur_rtde_drives_them() {
    // Contact detection stops an asynchronous move on its own; the RTDE
    // watchdog stops the program when the client stops writing;
    // triggerProtectiveStop protective-stops.
    let fk = FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(Ipv4Addr::new(127, 0, 0, 24)),
        tool_contact_n: 20.0,
        faults: FaultPlan {
            contact: Some(ContactModel {
                surface_point: [0.3, 0.0, 0.1],
                normal: [0.0, 0.0, 1.0],
                stiffness_n_per_m: 25_000.0,
            }),
            ..FaultPlan::default()
        },
        ..FakeUrConfig::default()
    })
    .expect("fake");
    let r = run(
        24,
        r"
import json, time, rtde_control, rtde_receive
r = rtde_receive.RTDEReceiveInterface(HOST)
c = rtde_control.RTDEControlInterface(HOST)
out = {}
c.moveL([0.3, 0.0, 0.13, 3.14159, 0, 0], 0.1, 0.5)
out['started'] = c.startContactDetection([0, 0, -1, 0, 0, 0])
c.moveL([0.3, 0.0, 0.08, 3.14159, 0, 0], 0.01, 0.1, True)
t0 = time.time()
while time.time() - t0 < 8 and not (c.getAsyncOperationProgressEx().isAsyncOperationRunning() is False and r.getActualTCPPose()[2] < 0.1005 and abs(r.getActualTCPSpeed()[2]) < 1e-6):
    time.sleep(0.01)
time.sleep(0.2)
out['after_contact'] = r.getActualTCPPose()
out['detected'] = c.readContactDetection()
out['stopped'] = c.stopContactDetection()
c.moveL([0.3, 0.0, 0.2, 3.14159, 0, 0], 0.1, 0.5)
out['watchdog'] = c.setWatchdog(20.0)
for i in range(20):
    c.kickWatchdog()
    time.sleep(0.01)
out['running_while_kicked'] = c.isProgramRunning()
time.sleep(0.3)
out['running_after_silence'] = c.isProgramRunning()
print(json.dumps(out))
",
    );
    assert_eq!(r["started"], true, "{r}");
    let z = f(&r["after_contact"], 2);
    assert!(
        (z - 0.1).abs() < 0.0001,
        "stopped and backed off to the surface: {z}"
    );
    assert_eq!(r["detected"], true, "{r}");
    let s = fk.snapshot();
    assert!(
        (20.0..21.0).contains(&s.peak_force_n),
        "the controller stopped at its contact force: {}",
        s.peak_force_n
    );
    assert_eq!(r["watchdog"], true, "{r}");
    assert_eq!(r["running_while_kicked"], true, "{r}");
    assert_eq!(r["running_after_silence"], false, "{r}");
    // The firing line ("RTDE watchdog: … not updated"), not the arming
    // one ("RTDE watchdog armed").
    assert!(
        s.commands.iter().any(|c| c.contains("RTDE watchdog:")),
        "{:?}",
        s.commands
    );
    let fk2 = fake(25, FaultPlan::default());
    let r = run(
        25,
        r"
import json, time, rtde_control, rtde_receive
r = rtde_receive.RTDEReceiveInterface(HOST)
c = rtde_control.RTDEControlInterface(HOST)
c.moveL([0.3, 0.1, 0.2, 3.14159, 0, 0], 0.1, 0.5, True)
time.sleep(0.3)
c.triggerProtectiveStop()
time.sleep(0.2)
print(json.dumps({'protective': r.isProtectiveStopped(), 'mode': r.getSafetyMode(), 'speed': r.getActualTCPSpeed()}))
",
    );
    assert_eq!(r["protective"], true, "{r}");
    assert_eq!(r["mode"], 3, "{r}");
    assert!(f(&r["speed"], 1).abs() < 1e-9, "{r}");
    assert!(fk2
        .snapshot()
        .commands
        .iter()
        .any(|c| c.contains("triggerProtectiveStop")));
}
