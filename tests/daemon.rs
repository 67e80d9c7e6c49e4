//! The daemon end to end, over TCP, on the replay cell (the project's
//! capture for the cameras, the simulated arm): the real binary, the real
//! protocol, a client written from docs/protocol.md.

#[path = "common/mod.rs"]
mod common;
#[path = "common/daemon.rs"]
mod harness;
#[cfg(feature = "realsense")]
#[allow(dead_code)]
#[path = "../drivers/camera/tests/common/recordings.rs"]
mod recordings;

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use harness::{state_is, Client, Daemon};

#[test]
fn localize_move_contact_hold_retract_over_tcp() {
    let d = Daemon::start("cycle", &[]);
    let c = one_cycle(&d);
    // The simulator's contact is the host's, at the 15 N contact force:
    // the hold presses (the force events show it).
    let contact = c
        .log
        .iter()
        .find(|e| e["event"] == "contact")
        .expect("contact");
    assert_eq!(contact["detected_by"], "host", "{contact}");
    assert!(forces(&c).iter().any(|f| *f > 10.0), "{:?}", forces(&c));
}

/// The force events seen.
fn forces(c: &Client) -> Vec<f64> {
    c.log
        .iter()
        .filter(|e| e["event"] == "force")
        .map(|e| e["force_n"].as_f64().expect("N"))
        .collect()
}

/// The replay cell's arm: the fake UR controller in-process through
/// `ur_rtde` (each test gives it its own loopback address).
#[cfg(feature = "ur-rtde")]
const FAKE_UR: (&str, &str) = ("robot", "driver = \"fake-ur\"");

/// The main job's arm: the fake UR controller in-process, driven through
/// the real `ur_rtde` (its own loopback address: `ur_rtde`'s ports are fixed).
#[cfg(feature = "ur-rtde")]
#[test]
fn the_cycle_through_real_ur_rtde_and_the_in_process_fake_controller() {
    // Its force sensor reads 40 N off until zeroed (the daemon zeroes it at
    // activation and at each stand-off: the cycle completes at the contact
    // force the tool feels).
    let d = Daemon::start(
        "cycle-ur",
        &[
            FAKE_UR,
            ("robot.ur_rtde", "host = \"127.0.0.150\""),
            ("robot.sim.faults", "ft_bias_n = [0.0, 0.0, 40.0]"),
        ],
    );
    let c = one_cycle(&d);
    // The controller's contact detection fires first (the fake's
    // tool_contact at 10 N, below the host's 15 N) and backs the probe off
    // to where the touch began, as ur_rtde's does on a real arm.
    let contact = c
        .log
        .iter()
        .find(|e| e["event"] == "contact")
        .expect("contact");
    assert_eq!(contact["detected_by"], "controller", "{contact}");
    // The journal says which arm it was.
    let db = d.dir.join("journal.sqlite3");
    let db = db.to_str().expect("utf-8");
    let out = pleura(&["journal", "--journal", db, "show", "1", "--kind", "start"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("fake UR controller (in-process, loopback) through ur_rtde"),
        "{text}"
    );
}

/// Localize, move to T1, contact, hold, retract: the states in order, the
/// force streamed while in contact; the client is returned with its log.
fn one_cycle(d: &Daemon) -> Client {
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(
        (s["ok"].clone(), s["state"].clone()),
        (json!(true), json!("Idle")),
        "{s}"
    );
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["ok"], true, "{r}");
    let id = r["localization_id"].as_str().expect("id").to_owned();
    for t in ["T1", "T2", "T4"] {
        assert_eq!(r["targets"][t]["usable"], true, "{t}: {}", r["targets"][t]);
        assert!(r["targets"][t]["position_in_base"].is_array());
    }
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], true, "{r}");
    // The states of one approach, in order.
    let from = c.log.len();
    c.until(60.0, |e| e["event"] == "finished");
    c.until(5.0, state_is("Localized"));
    let seen = c.states_since(from);
    let order = ["InContact", "Holding", "Retracting", "Localized"];
    let at: Vec<usize> = order
        .iter()
        .map(|s| {
            seen.iter()
                .position(|x| x == s)
                .unwrap_or_else(|| panic!("{s} in {seen:?}"))
        })
        .collect();
    assert!(at.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
    let f = c
        .log
        .iter()
        .find(|e| e["event"] == "finished")
        .expect("finished");
    assert_eq!(f["outcome"], "completed");
    // The arm's feedback summary rides with it (and so into the journal).
    assert_eq!(f["report"]["target"], "T1", "{f}");
    let phases: Vec<&str> = f["report"]["phases_s"]
        .as_array()
        .expect("phases")
        .iter()
        .map(|p| p[0].as_str().expect("phase"))
        .collect();
    assert_eq!(
        phases,
        ["transit", "contact_search", "hold", "retract"],
        "{f}"
    );
    // Force was streamed while in contact, about 10 Hz over the 0.3 s hold.
    assert!(forces(&c).len() >= 3, "{:?}", forces(&c));
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["state"], "Localized");
    assert_eq!(s["localization_id"], json!(id));
    c
}

/// An arm the test owns: a fake UR controller in the test's process, on
/// its own loopback address, that the daemon drives through the real
/// `ur_rtde` (`driver = "ur-rtde"`). The test reads the controller — the
/// pose, the speed, the force, every path it executed and every command it
/// was sent — and so judges the arm, not what the daemon says of it.
#[cfg(feature = "ur-rtde")]
struct TestArm {
    fake: pleura_robot::fake_ur::FakeUr,
    host: String,
}

#[cfg(feature = "ur-rtde")]
impl TestArm {
    fn start(last_octet: u8) -> Self {
        use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
        let ip = std::net::Ipv4Addr::new(127, 0, 0, last_octet);
        let fake = FakeUr::start(&FakeUrConfig {
            host: std::net::IpAddr::V4(ip),
            start_pose: pleura_robot::sim::SimConfig::default().start_pose,
            // Above the host's contact force: the host finds the contact
            // and holds the probe pressed (the controller's detection,
            // at 10 N, would back it off to where the touch began).
            tool_contact_n: 25.0,
            ..FakeUrConfig::default()
        })
        .expect("the test's fake controller");
        Self {
            fake,
            host: ip.to_string(),
        }
    }

    /// The daemon's `[robot]` and `[robot.ur_rtde]` lines for this arm.
    fn config(&self) -> [(&'static str, String); 2] {
        [
            ("robot", "driver = \"ur-rtde\"".to_owned()),
            ("robot.ur_rtde", format!("host = {:?}", self.host)),
        ]
    }

    /// Put a chest (a plane of skin, 25 kN/m) at a localized target, as
    /// the daemon's in-process fake does: the test owns the patient too.
    fn place_patient(&self, target: &Value) {
        let v = |k: &str| -> [f64; 3] {
            let a = target[k]
                .as_array()
                .unwrap_or_else(|| panic!("{k}: {target}"));
            std::array::from_fn(|i| a[i].as_f64().expect("number"))
        };
        self.fake.set_faults(pleura_robot::sim::FaultPlan {
            contact: Some(pleura_robot::motion::ContactModel {
                surface_point: v("position_in_base"),
                normal: v("normal_in_base"),
                stiffness_n_per_m: 25_000.0,
            }),
            ..pleura_robot::sim::FaultPlan::default()
        });
    }

    fn stops_sent(&self) -> usize {
        self.fake
            .snapshot()
            .commands
            .iter()
            .filter(|c| c.starts_with("stopL"))
            .count()
    }
}

#[cfg(feature = "ur-rtde")]
fn position(p: &[f64; 6]) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(p[0], p[1], p[2])
}

/// STOP in each phase, judged at the controller: the `stopL` reached it
/// by the time the STOP was answered, the arm came to rest within its
/// stopping distance and stayed there, and near the skin it was backed out
/// to the stand-off, off the skin.
#[cfg(feature = "ur-rtde")]
#[test]
fn stop_in_every_phase_stops_the_arm() {
    let arm = TestArm::start(153);
    let cfg = arm.config();
    let cfg: Vec<(&str, &str)> = cfg.iter().map(|(t, l)| (*t, l.as_str())).collect();
    let d = Daemon::start("stop", &cfg);
    let mut c = d.client();
    let standoff = pleura::motion::plan::ApproachConfig::default().standoff_m;
    let decel = pleura_robot::checks::MotionChecks::default().stop_decel_mps2;
    for phase in ["transit", "contact_search", "hold"] {
        let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
        assert_eq!(r["ok"], true, "{r}");
        let id = r["localization_id"].as_str().expect("id").to_owned();
        let target = r["targets"]["T2"].clone();
        arm.place_patient(&target);
        let r = c.ask(json!({"cmd": "move", "target": "T2", "localization_id": id}));
        assert_eq!(r["ok"], true, "{phase}: {r}");
        let surface = nalgebra::Vector3::from_iterator(
            target["position_in_base"]
                .as_array()
                .expect("p")
                .iter()
                .map(|v| v.as_f64().expect("n")),
        );
        let n = nalgebra::Vector3::from_iterator(
            target["normal_in_base"]
                .as_array()
                .expect("n")
                .iter()
                .map(|v| v.as_f64().expect("n")),
        )
        .normalize();
        let height = |p: &[f64; 6]| (position(p) - surface).dot(&n);
        c.until(30.0, |e| e["event"] == "phase" && e["phase"] == phase);
        // Well into the phase: moving (transit), moving 3 mm or more below
        // the stand-off (search), pressing (hold).
        assert!(
            arm.fake.wait_for(Duration::from_secs(10), |s| match phase {
                "hold" => s.force_n > 1.0,
                "contact_search" =>
                    s.tcp_speed_mps > 0.005 && height(&s.tcp_pose) < standoff - 3e-3,
                _ => s.tcp_speed_mps > 0.005,
            }),
            "{phase}: the arm is not in the phase"
        );
        let stops = arm.stops_sent();
        let before = arm.fake.snapshot();
        // A STOP line with an id, as a panic button sends it, and its reply.
        let from = c.log.len();
        c.send_raw(r#"{"cmd":"stop","id":"panic"}"#);
        let reply = loop {
            let l = c.line();
            if l.get("event").is_some() {
                c.log.push(l);
            } else if l["id"] == "panic" {
                break l;
            }
        };
        assert_eq!(reply["ok"], true, "{phase}: {reply}");
        // The controller has the stopL by the time the STOP is answered.
        assert!(
            arm.stops_sent() > stops,
            "{phase}: the STOP was answered, no stopL reached the controller: {:?}",
            &arm.fake.snapshot().commands[before.commands.len()..]
        );
        let e = c.until(15.0, |e| e["event"] == "finished");
        assert_eq!(e["outcome"], "stopped", "{phase}: {e}");
        assert!(
            c.states_since(from).contains(&"Stopped".to_owned()),
            "{phase}"
        );
        // At rest, and it stays there.
        assert!(
            arm.fake
                .wait_for(Duration::from_secs(5), |s| s.tcp_speed_mps < 1e-6),
            "{phase}: the arm still moves"
        );
        let rest = arm.fake.snapshot();
        std::thread::sleep(Duration::from_millis(500));
        let later = arm.fake.snapshot();
        assert!(
            (position(&later.tcp_pose) - position(&rest.tcp_pose)).norm() < 1e-9
                && later.tcp_speed_mps < 1e-6,
            "{phase}: the arm moved after it came to rest"
        );
        let at_stop = position(&before.tcp_pose);
        let height = height(&rest.tcp_pose);
        if phase == "transit" {
            // Stopped where it was: within the stopping distance of where
            // it was when the STOP was sent, plus what it travels at that
            // speed in the 0.2 s a loaded machine may take to deliver it.
            let v = before.tcp_speed_mps;
            let bound = v * v / (2.0 * decel) + v * 0.2 + 1e-3;
            let went = (position(&rest.tcp_pose) - at_stop).norm();
            assert!(
                went < bound,
                "transit: {went} m after the STOP (at most {bound} m)"
            );
            assert!(
                height > standoff - 1e-3,
                "transit: ended below the stand-off"
            );
        } else {
            // Near the skin: backed out along the normal to the stand-off,
            // off the skin.
            assert!(
                (height - standoff).abs() < 1e-3,
                "{phase}: ended {height} m above the skin, not at the {standoff} m stand-off"
            );
            assert!(rest.force_n < 0.1, "{phase}: {} N at rest", rest.force_n);
        }
        let s = c.ask(json!({"cmd": "status"}));
        assert_eq!(s["state"], "Stopped", "{phase}");
    }
}

#[test]
fn stale_unknown_and_moved_patient_moves_are_refused_and_nothing_moves() {
    let d = Daemon::start(
        "refuse",
        &[("motion.approach", "max_localization_age_s = 3.0")],
    );
    let mut c = d.client();
    let id = c.localize();
    for (req, kind) in [
        (
            json!({"cmd": "move", "target": "T1", "localization_id": "L0"}),
            "unknown_localization",
        ),
        (
            json!({"cmd": "move", "target": "T9", "localization_id": id}),
            "unknown_target",
        ),
        (
            json!({"cmd": "move", "target": "T1L", "localization_id": id}),
            "plan_refused",
        ),
    ] {
        let r = c.ask(req.clone());
        assert_eq!(r["ok"], false, "{req}: {r}");
        assert_eq!(r["error"]["kind"], kind, "{req}: {r}");
    }
    // The patient moved 15 mm towards the cameras: refused, and the
    // localization is dropped.
    d.shift_patient(-15);
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "patient_moved", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .expect("msg")
            .contains("15.0 mm"),
        "{r}"
    );
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "unknown_localization", "{r}");
    // Stale: older than the configured 3 s.
    d.shift_patient(15);
    let id = c.localize();
    std::thread::sleep(Duration::from_millis(3200));
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "stale_localization", "{r}");
    // Every event to a quiet point: no command reached the arm, no
    // approach began, and the session never left the localized states.
    // (`Approaching` is entered for the patient check, before a plan may
    // be refused: the arm's commands are the proof.)
    let s = c.settle(1.5, 20.0);
    assert!(c.motions().is_empty(), "the arm moved: {:?}", c.motions());
    assert!(s["approach"].is_null() && s["state"] == "Localized", "{s}");
}

#[test]
fn a_scan_visits_three_targets_in_protocol_order() {
    let d = Daemon::start("scan", &[]);
    let mut c = d.client();
    let id = c.localize();
    let r = c.ask(json!({"cmd": "scan", "localization_id": id, "targets": ["T4", "T1", "T2"]}));
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["target"], "T1");
    let done = c.until(120.0, |e| {
        e["event"] == "notice" && e["notice"] == "scan_done"
    });
    assert_eq!(done["visited"], json!(["T1", "T2", "T4"]), "{done}");
    assert_eq!(done["skipped"], json!([]));
    let order: Vec<String> = c
        .log
        .iter()
        .filter(|e| e["event"] == "notice" && e["notice"] == "target_done")
        .map(|e| format!("{}:{}", e["target"], e["outcome"]))
        .collect();
    assert_eq!(
        order,
        [
            "\"T1\":\"completed\"",
            "\"T2\":\"completed\"",
            "\"T4\":\"completed\""
        ]
    );
    // Between targets, the clearance waypoint: from the retract's end the
    // arm never goes lower until it is straight above the next stand-off,
    // at least [motion.approach] clearance_m (0.05 m) above it, and comes
    // straight down onto it. Every commanded pose is an event (and
    // journaled).
    let commands: Vec<&Value> = c.log.iter().filter(|e| e["event"] == "command").collect();
    let pose = |e: &Value| -> Vec<f64> {
        e["pose"]
            .as_array()
            .unwrap_or_else(|| panic!("{e}"))
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect()
    };
    let mut checked = 0;
    for (i, e) in commands.iter().enumerate() {
        if e["move"] != "retract" {
            continue;
        }
        let left = pose(e);
        let legs: Vec<Vec<f64>> = commands[i + 1..]
            .iter()
            .take_while(|c| c["move"] == "transit")
            .map(|c| pose(c))
            .collect();
        if legs.is_empty() {
            continue; // the last target's retract
        }
        assert!(legs.len() >= 2, "{legs:?}");
        let standoff = &legs[legs.len() - 1];
        let above = &legs[legs.len() - 2];
        assert!(
            (above[0] - standoff[0]).hypot(above[1] - standoff[1]) < 1e-6,
            "{above:?} {standoff:?}"
        );
        assert!(
            above[2] - standoff[2] >= 0.05 - 1e-6,
            "{above:?} {standoff:?}"
        );
        for l in &legs[..legs.len() - 1] {
            assert!(l[2] >= left[2] - 1e-6, "{l:?} below {left:?}");
        }
        checked += 1;
    }
    assert_eq!(checked, 2, "{commands:?}");
}

#[test]
fn abuse_of_the_protocol_gets_errors_and_never_the_session() {
    let d = Daemon::start("abuse", &[]);
    let mut c = d.client();
    // A line over the bound: refused, the connection stays.
    c.send_raw(&"x".repeat(70_000));
    let l = c.reply();
    assert_eq!(l["error"]["kind"], "line_too_long", "{l}");
    for (bad, kind) in [
        ("{not json", "bad_request"),
        (r#"{"cmd":"fly"}"#, "bad_request"),
        ("", "bad_request"),
    ] {
        c.send_raw(bad);
        let l = c.reply();
        assert_eq!(l["error"]["kind"], kind, "{bad}: {l}");
    }
    assert_eq!(c.ask(json!({"cmd": "status"}))["state"], "Idle");
    // Too fast: some refused, the session unaffected.
    let mut limited = 0;
    for _ in 0..60 {
        let r = c.ask(json!({"cmd": "status"}));
        if r["error"]["kind"] == "rate_limited" {
            limited += 1;
        }
    }
    assert!(limited > 0, "60 requests at once were all accepted");
    // STOP is never limited.
    std::thread::sleep(Duration::from_millis(10));
    let r = c.ask(json!({"cmd": "stop"}));
    assert_eq!(r["ok"], true, "{r}");
    // One client too many is told so; the others keep working.
    let extra: Vec<Client> = (0..7)
        .map(|_| {
            let mut e = d.client();
            // Served: it holds one of the eight places.
            assert_eq!(e.ask(json!({"cmd": "status"}))["ok"], true);
            e
        })
        .collect();
    let mut ninth = d.client();
    let l = ninth.line();
    assert_eq!(l["error"]["kind"], "too_many_clients", "{l}");
    drop(extra);
    std::thread::sleep(Duration::from_millis(1100));
    assert_eq!(c.ask(json!({"cmd": "status"}))["ok"], true);
}

#[test]
fn sigterm_during_a_move_stops_the_arm_and_exits_cleanly() {
    let mut d = Daemon::start("sigterm", &[]);
    let mut c = d.client();
    let id = c.localize();
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], true, "{r}");
    // In the contact search, far from the park pose: STOP, retract, park.
    c.until(30.0, |e| {
        e["event"] == "phase" && e["phase"] == "contact_search"
    });
    let pid = d.child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill")
        .success());
    let e = c.until(10.0, |e| e["event"] == "finished");
    assert_eq!(e["outcome"], "stopped", "{e}");
    let t = Instant::now();
    let status = loop {
        if let Some(s) = d.child.try_wait().expect("wait") {
            break s;
        }
        assert!(t.elapsed() < Duration::from_secs(12), "still running");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        status.success(),
        "exit {status:?}: the arm came to rest in the grace period"
    );
    // At rest, it was parked: [motion.park] pose, by validated moves,
    // journaled.
    let db = d.dir.join("journal.sqlite3");
    let db = db.to_str().expect("utf-8");
    let out = pleura(&["journal", "--journal", db, "show", "1", "--kind", "parked"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let parked: Value = serde_json::from_str(
        text.lines()
            .next()
            .unwrap_or_else(|| panic!("parked: {text}")),
    )
    .expect("json");
    let body = if parked.get("body").is_some() {
        &parked["body"]
    } else {
        &parked
    };
    assert_eq!(body["ok"], true, "{parked}");
    let out = pleura(&["journal", "--journal", db, "show", "1", "--kind", "command"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let last: Value = serde_json::from_str(
        text.lines()
            .rfind(|l| l.contains("\"linear\""))
            .unwrap_or_else(|| panic!("{text}")),
    )
    .expect("json");
    let last = if last.get("body").is_some() {
        &last["body"]
    } else {
        &last
    };
    let p: Vec<f64> = last["pose"]
        .as_array()
        .unwrap_or_else(|| panic!("{text}"))
        .iter()
        .map(|v| v.as_f64().expect("n"))
        .collect();
    assert!(
        (p[0] - 0.3).abs() < 1e-9 && p[1].abs() < 1e-9 && (p[2] - 0.3).abs() < 1e-9,
        "the last command goes to the park pose: {last}"
    );
}

fn pleura(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .output()
        .expect("pleura runs")
}

#[test]
fn sigkill_after_an_acknowledged_localization_loses_nothing_and_restart_does_not_move() {
    let mut d = Daemon::start("journal", &[]);
    let mut c = d.client();
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["ok"], true, "{r}");
    let id = r["localization_id"].as_str().expect("id").to_owned();
    let capture = r["capture"]
        .as_str()
        .expect("the frames' folder")
        .to_owned();
    // Acknowledged: now the process dies without any chance to flush.
    d.child.kill().expect("SIGKILL");
    d.child.wait().expect("reaped");
    let db = d.dir.join("journal.sqlite3");
    let db = db.to_str().expect("utf-8");
    let out = pleura(&[
        "journal",
        "--journal",
        db,
        "show",
        "1",
        "--kind",
        "localization",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let rec: serde_json::Value =
        serde_json::from_str(text.lines().next().expect("a record")).expect("json");
    assert_eq!(rec["body"]["localization_id"], json!(id));
    assert_eq!(rec["body"]["targets"]["T1"]["usable"], true);
    // The request and its reply are there too.
    let out = pleura(&["journal", "--journal", db, "show", "1", "--kind", "request"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains(&id));
    // The recorded frames replay through `pleura localize` to the same T1.
    let out = pleura(&["localize", &capture, "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(
        v["targets"]["T1"]["position_in_base"],
        r["targets"]["T1"]["position_in_base"]
    );
    // Restart: the crashed session is marked interrupted, nothing moves.
    let dir = d.dir.clone();
    drop(d);
    let d = Daemon::spawn(dir);
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["state"], "Idle", "{s}");
    assert_eq!(s["localization_id"], serde_json::Value::Null);
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "unknown_localization", "{r}");
    let out = pleura(&["journal", "--journal", db, "list"]);
    let sessions: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    assert_eq!(sessions.len(), 2, "{sessions:?}");
    assert_eq!(sessions[0]["status"], "interrupted");
    assert_eq!(sessions[1]["status"], "open");
    // Nothing moves after the restart: every event to a quiet point, and
    // the restarted session's journal, which holds every command sent to
    // the arm since it started (whoever was listening), has none.
    let s = c.settle(1.5, 20.0);
    assert!(c.motions().is_empty(), "the arm moved: {:?}", c.motions());
    assert!(s["approach"].is_null(), "{s}");
    let out = pleura(&["journal", "--journal", db, "show", "2", "--kind", "command"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let moving: Vec<&str> = text
        .lines()
        .filter(|l| {
            let v: Value = serde_json::from_str(l).expect("json");
            matches!(v["body"]["command"].as_str(), Some("linear" | "contact"))
        })
        .collect();
    assert!(
        moving.is_empty(),
        "the arm was moved after the restart: {moving:?}"
    );
    // (The activation's zeroFtSensor is there: the query reads commands.)
    assert!(text.contains("zero_ft_sensor"), "{text}");
    // That query is not blind: the same session's requests are there, the
    // refused move among them.
    let out = pleura(&["journal", "--journal", db, "show", "2", "--kind", "request"]);
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("\"move\""),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn the_daemon_speaks_systemds_notify_protocol() {
    use std::os::unix::net::UnixDatagram;
    let d = Daemon::start("notify", &[]);
    let dir = d.dir.clone();
    drop(d);
    let sock_path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&sock_path);
    let sock = UnixDatagram::bind(&sock_path).expect("bind");
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let path = sock_path.to_string_lossy().into_owned();
    let d = Daemon::spawn_env(
        dir,
        &[("NOTIFY_SOCKET", &path), ("WATCHDOG_USEC", "400000")],
    );
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let t = Instant::now();
    // Starting, ready, then pings at half the 0.4 s period.
    while got.iter().filter(|m: &&String| *m == "WATCHDOG=1").count() < 3 {
        assert!(t.elapsed() < Duration::from_secs(10), "{got:?}");
        let n = sock.recv(&mut buf).expect("a datagram");
        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    assert!(got[0].starts_with("EXTEND_TIMEOUT_USEC="), "{got:?}");
    let ready = got
        .iter()
        .position(|m| m.starts_with("READY=1"))
        .expect("READY=1");
    assert!(got[ready].contains("STATUS=ready on 127.0.0.1:"), "{got:?}");
    assert!(got[ready].contains(
        "degraded: no camera source for the side posture, arm: simulated arm (in-process)"
    ));
    assert!(ready < got.iter().position(|m| m == "WATCHDOG=1").expect("ping"));
    // Shutdown: STOPPING=1 before the arm is brought to rest.
    let mut c = d.client();
    assert_eq!(c.ask(json!({"cmd": "shutdown"}))["ok"], true);
    let t = Instant::now();
    loop {
        assert!(t.elapsed() < Duration::from_secs(10), "no STOPPING=1");
        let n = sock.recv(&mut buf).expect("a datagram");
        if String::from_utf8_lossy(&buf[..n]).starts_with("STOPPING=1") {
            break;
        }
    }
}

#[test]
fn a_robot_disconnect_mid_move_and_a_vanished_camera_end_safe_and_journaled() {
    // The simulated controller drops the link 9 s after start (controller
    // time): mid-move, in the contact search.
    let d = Daemon::start("faults", &[("robot.sim.faults", "disconnect_at_s = 9.0")]);
    robot_disconnect(&d);
    camera_vanishes();
}

/// The same drop through `ur_rtde`: the fake controller closes its ports
/// (controller time, from its start), `ur_rtde`'s calls fail, the executor
/// faults, the arm (the fake's program) stops.
#[cfg(feature = "ur-rtde")]
#[test]
fn a_robot_link_dropping_under_ur_rtde_ends_faulted_latched_and_journaled() {
    let d = Daemon::start(
        "faults-ur",
        &[
            FAKE_UR,
            ("robot.ur_rtde", "host = \"127.0.0.151\""),
            ("robot.sim.faults", "disconnect_at_s = 9.0"),
        ],
    );
    robot_disconnect(&d);
}

fn robot_disconnect(d: &Daemon) {
    let mut c = d.client();
    let id = c.localize();
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], true, "{r}");
    // The fault the drop is (a lost connection, in the search the drop
    // struck), not merely some fault: `MotionFault::Robot` with
    // `RobotError::ConnectionLost`, as its text says it.
    let f = c.until(30.0, state_is("Faulted"));
    let reason = f["reason"].as_str().unwrap_or_default();
    assert!(
        reason.starts_with("robot fault during ContactSearch: connection to the controller lost: "),
        "{f}"
    );
    // Latched: no motion until an operator clears it.
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "faulted", "{r}");
    let db = d.dir.join("journal.sqlite3");
    let out = pleura(&[
        "journal",
        "--journal",
        db.to_str().expect("utf-8"),
        "show",
        "1",
        "--kind",
        "fault",
    ]);
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("connection to the controller lost"),
        "the fault is journaled, as what it was: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn camera_vanishes() {
    // A camera that vanishes before the patient check: refused, nothing moves.
    let d = Daemon::start("camera", &[]);
    let mut c = d.client();
    let id = c.localize();
    std::fs::remove_file(d.dir.join("camera/cam1_depth.png")).expect("the camera goes");
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["error"]["kind"], "patient_unverified", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .expect("msg")
            .contains("cam1_depth.png"),
        "{r}"
    );
    assert!(!c.log.iter().any(|e| e["event"] == "phase"));
    assert_eq!(c.ask(json!({"cmd": "status"}))["state"], "Idle");
}

/// Seeded xorshift, for the soak.
fn rng(seed: u64) -> impl FnMut() -> u64 {
    let mut x = seed | 1;
    move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    }
}

#[test]
fn a_seeded_soak_from_several_clients_moves_the_arm_only_on_well_formed_requests() {
    // Four clients send 400 lines each, real commands (the current
    // localization's id, real targets) and the same lines mutated. The
    // oracle is the test's own: its JSON parser reads back every line it
    // sent; a reply that says `ok` must answer a line that parses, and
    // the arm moves in no more approaches than accepted, well-formed
    // `move`s, `scan`s (one a target), `resume`s, `retract`s and
    // `clear_fault`s asked for. A watcher reads every event to a
    // quiet point and must never be told `lagged`.
    let d = Daemon::start(
        "soak",
        &[
            ("server", "max_requests_per_s = 1000.0"),
            ("motion.approach", "max_localization_age_s = 120.0"),
        ],
    );
    let mut operator = d.client();
    // Two localizations: moves naming the first (a real id, no longer
    // current) must all be refused.
    let old_lid = operator.localize();
    let lid = operator.localize();
    assert_ne!(old_lid, lid);
    let seed: u64 = std::env::var("PLEURA_FUZZ_SEED").map_or(1, |s| s.parse().expect("integer"));
    let templates: Vec<String> = [
        r#""cmd":"status""#.to_owned(),
        format!(r#""cmd":"move","target":"T1","localization_id":"{lid}""#),
        format!(r#""cmd":"move","target":"T2L","localization_id":"{lid}""#),
        format!(r#""cmd":"move","target":"T1","localization_id":"{old_lid}""#),
        format!(r#""cmd":"scan","localization_id":"{lid}","targets":["T2","T1L"]"#),
        r#""cmd":"pause""#.to_owned(),
        r#""cmd":"resume""#.to_owned(),
        r#""cmd":"skip""#.to_owned(),
        r#""cmd":"retract""#.to_owned(),
        r#""cmd":"clear_fault""#.to_owned(),
        r#""cmd":"capture","posture":"side""#.to_owned(),
    ]
    .into();
    let templates = std::sync::Arc::new(templates);
    // The watcher: every event, read as it comes, until told to stop and
    // quiet for 2 s.
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = {
        let done = done.clone();
        let s = TcpStream::connect(&d.addr).expect("connect");
        s.set_read_timeout(Some(Duration::from_millis(200)))
            .expect("timeout");
        std::thread::spawn(move || {
            let mut r = BufReader::new(s);
            let mut log: Vec<Value> = Vec::new();
            let mut quiet_since = Instant::now();
            let mut l = String::new();
            loop {
                match r.read_line(&mut l) {
                    Ok(0) => break,
                    Ok(_) => {
                        log.push(serde_json::from_str(l.trim()).expect("an event is JSON"));
                        l.clear();
                        quiet_since = Instant::now();
                    }
                    // A timeout keeps what was read of a line in `l`.
                    Err(_) => {
                        if done.load(std::sync::atomic::Ordering::SeqCst)
                            && quiet_since.elapsed() > Duration::from_secs(2)
                        {
                            break;
                        }
                    }
                }
            }
            log
        })
    };
    let addr = d.addr.clone();
    let clients: Vec<_> = (0..4u64)
        .map(|k| {
            let addr = addr.clone();
            let templates = templates.clone();
            std::thread::spawn(move || {
                let mut next = rng(seed.wrapping_mul(31).wrapping_add(2 * k + 1));
                let s = TcpStream::connect(&addr).expect("connect");
                s.set_nodelay(true).expect("nodelay");
                let mut w = s.try_clone().expect("clone");
                // Every reply (not an event) that comes back, drained as
                // it comes so the daemon never waits on us.
                let reader = std::thread::spawn(move || {
                    let mut r = BufReader::new(s);
                    let mut l = String::new();
                    let mut replies = Vec::new();
                    while r.read_line(&mut l).is_ok_and(|k| k > 0) {
                        let v: Value = serde_json::from_str(l.trim()).expect("a reply is JSON");
                        if v.get("event").is_none() {
                            replies.push(v);
                        }
                        l.clear();
                    }
                    replies
                });
                let mut sent = Vec::new();
                for i in 0..400u64 {
                    // STOP one line in 50 (else no approach would ever
                    // begin); a few ms between lines.
                    let t = if next().is_multiple_of(50) {
                        r#""cmd":"stop""#
                    } else {
                        &templates[(next() % templates.len() as u64) as usize]
                    };
                    std::thread::sleep(Duration::from_micros(1000 + next() % 3000));
                    let mut b = format!(r#"{{"id":"c{k}-{i}",{t}}}"#).into_bytes();
                    match next() % 6 {
                        0 => {
                            let i = (next() % b.len() as u64) as usize;
                            b[i] = next() as u8;
                        }
                        1 => b.truncate((next() % b.len() as u64) as usize),
                        2 => b.extend((0..next() % 64).map(|_| next() as u8)),
                        3 => b = (0..next() % 300).map(|_| next() as u8).collect(),
                        _ => {}
                    }
                    b.retain(|c| *c != b'\n');
                    b.push(b'\n');
                    if w.write_all(&b).is_err() {
                        break;
                    }
                    sent.push(b);
                }
                let _ = w.shutdown(std::net::Shutdown::Write);
                (sent, reader.join().expect("reader"))
            })
        })
        .collect();
    // The operator's own move, asked until one is taken amid the noise:
    // the soak must see the arm move to judge what moved it.
    let mut operator_moves = 0;
    for _ in 0..40 {
        let r = operator.ask(json!({"cmd": "move", "target": "T4", "localization_id": lid}));
        if r["ok"] == true {
            operator_moves += 1;
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let runs: Vec<(Vec<Vec<u8>>, Vec<Value>)> = clients
        .into_iter()
        .map(|c| c.join().expect("client"))
        .collect();
    // Bring the arm to rest, then let the watcher read to a quiet point.
    assert_eq!(operator.ask(json!({"cmd": "stop"}))["ok"], true);
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let events = watcher.join().expect("watcher");

    // What the test's own parser makes of the lines it sent: the parsed
    // requests by their parsed id (a mutated id may repeat another's).
    let mut parsed = std::collections::HashMap::<String, Vec<Value>>::new();
    let mut sent_n = 0;
    for (sent, _) in &runs {
        sent_n += sent.len();
        for b in sent {
            if let Ok(v @ Value::Object(_)) = serde_json::from_slice::<Value>(b) {
                if let Some(id) = v["id"].as_str() {
                    parsed.entry(id.to_owned()).or_default().push(v);
                }
            }
        }
    }
    // How many approaches a request may start: a move one, a scan one a
    // target; one each a resume (a scan's current target again), a retract
    // and a clear_fault (a recovery backing a probe out, numbered as an
    // approach of its own); `None` for a move or scan the daemon must
    // refuse (another localization's id).
    let approaches = |v: &Value| match v["cmd"].as_str() {
        Some("move" | "scan") if v["localization_id"] != json!(lid) => None,
        Some("move" | "scan") => Some(v["targets"].as_array().map_or(1, Vec::len)),
        Some("resume" | "retract" | "clear_fault") => Some(1),
        _ => Some(0),
    };
    let mut accepted_motion = operator_moves;
    let mut allowed = operator_moves;
    let mut refused = 0;
    let mut kinds = std::collections::BTreeMap::<String, usize>::new();
    for (sent, replies) in &runs {
        assert_eq!(replies.len(), sent.len(), "every line is answered once");
        for r in replies {
            if r["ok"] != true {
                refused += 1;
                *kinds
                    .entry(r["error"]["kind"].as_str().unwrap_or("?").to_owned())
                    .or_insert(0) += 1;
                continue;
            }
            let id = r["id"]
                .as_str()
                .unwrap_or_else(|| panic!("an accepted line has its id: {r}"));
            let lines = parsed
                .get(id)
                .unwrap_or_else(|| panic!("{r} answers no line a JSON parser reads as {id:?}"));
            let n = lines
                .iter()
                .filter_map(approaches)
                .max()
                .unwrap_or_else(|| panic!("{lines:?} must be refused, yet: {r}"));
            if n > 0 {
                accepted_motion += 1;
                allowed += n;
            }
        }
    }
    assert!(
        refused * 5 > sent_n,
        "{refused} of {sent_n} refused: the mutations reach the parser"
    );
    // The arm's side: the approaches the motion thread commanded the arm
    // in (a `command` event that moves it, numbered by approach). The
    // session's `Approaching` state is no proof: it is entered for the
    // patient check, before a plan may be refused.
    let moved: std::collections::BTreeSet<u64> = events
        .iter()
        .filter(|e| {
            e["event"] == "command" && matches!(e["command"].as_str(), Some("linear" | "contact"))
        })
        .map(|e| {
            e["approach"]
                .as_u64()
                .expect("a motion command names its approach")
        })
        .collect();
    // Not vacuous: the soak did move the arm.
    assert!(
        accepted_motion > 0 && !moved.is_empty(),
        "the arm never moved: the soak proves nothing ({kinds:?})"
    );
    assert!(
        moved.len() <= allowed,
        "{} approaches moved the arm; accepted, well-formed requests asked for at most {allowed}",
        moved.len()
    );
    assert!(
        !events.iter().any(|e| e["event"] == "lagged"),
        "the watcher was told it lagged"
    );
    // Still up and answering, at rest; memory bounded.
    let s = operator.ask(json!({"cmd": "status"}));
    assert_eq!(s["ok"], true, "{s}");
    assert!(s["approach"].is_null(), "the arm is at rest: {s}");
    let status = std::fs::read_to_string(format!("/proc/{}/status", d.child.id())).expect("proc");
    let hwm_kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM");
    assert!(hwm_kib < 512 * 1024, "peak {} MiB", hwm_kib >> 10);
}

/// The component named `name` in a status reply.
fn component(status: &Value, name: &str) -> Value {
    status["components"]
        .as_array()
        .and_then(|a| a.iter().find(|c| c["name"] == name))
        .unwrap_or_else(|| panic!("{name} in {status}"))
        .clone()
}

#[test]
fn a_failed_camera_task_is_restarted_with_backoff_reported_and_recovers() {
    let d = Daemon::start(
        "camera-restart",
        &[(
            "daemon",
            "restart_backoff_s = 0.2\nrestart_backoff_max_s = 1.0\ncapture_timeout_s = 2.0",
        )],
    );
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    for cam in ["camera cam0", "camera cam1"] {
        let k = component(&s, cam);
        assert_eq!(k["state"], "active", "{k}");
        assert_eq!(k["restarts"], 0, "{k}");
    }
    // Streaming at camera_fps (30): frames delivered, the unread ones
    // replaced in the slot and counted as dropped.
    std::thread::sleep(Duration::from_millis(500));
    let k = component(&c.ask(json!({"cmd": "status"})), "camera cam0");
    assert!(k["delivered"].as_u64().expect("n") >= 10, "{k}");
    assert!(k["dropped"].as_u64().expect("n") >= 5, "{k}");
    // cam1's depth file vanishes: the task fails, says why, backs off, retries.
    let depth = d.dir.join("camera/cam1_depth.png");
    let saved = std::fs::read(&depth).expect("depth");
    std::fs::remove_file(&depth).expect("the camera goes");
    let e = c.until(10.0, |e| {
        e["event"] == "component" && e["component"] == "camera cam1" && e["state"] == "recovering"
    });
    assert!(
        e["error"]
            .as_str()
            .expect("error")
            .contains("cam1_depth.png"),
        "{e}"
    );
    assert!(e["retry_in_s"].as_f64().expect("s") > 0.0, "{e}");
    // Retried with back-off (0.2 s, then 0.4, 0.8, 1.0): more restarts.
    c.until(10.0, |e| {
        e["event"] == "component"
            && e["component"] == "camera cam1"
            && e["state"] == "recovering"
            && e["restarts"].as_u64() >= Some(3)
    });
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(component(&s, "camera cam0")["state"], "active", "{s}");
    assert_eq!(
        s["state"], "Idle",
        "a camera recovering is not a session fault"
    );
    // Meanwhile a localization is refused, naming the camera and the cause.
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["error"]["kind"], "capture_failed", "{r}");
    let m = r["error"]["message"].as_str().expect("message");
    assert!(
        m.contains("camera cam1") && m.contains("cam1_depth.png"),
        "{r}"
    );
    // The file is back: the task recovers by itself, and localizing works.
    std::fs::write(&depth, saved).expect("back");
    c.until(10.0, |e| {
        e["event"] == "component" && e["component"] == "camera cam1" && e["state"] == "active"
    });
    c.localize();
    let k = component(&c.ask(json!({"cmd": "status"})), "camera cam1");
    assert!(k["restarts"].as_u64().expect("n") >= 3, "{k}");
    assert!(
        k["last_error"]
            .as_str()
            .expect("kept")
            .contains("cam1_depth.png"),
        "{k}"
    );
    // Journaled.
    let db = d.dir.join("journal.sqlite3");
    let out = pleura(&[
        "journal",
        "--journal",
        db.to_str().expect("utf-8"),
        "show",
        "1",
        "--kind",
        "component",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("recovering") && text.contains("cam1_depth.png"),
        "{text}"
    );
}

#[test]
fn a_journal_that_cannot_be_written_stops_the_arm_and_refuses_all_but_stop() {
    // A journal bounded to a few pages fills within a cycle or two.
    let d = Daemon::start(
        "journal-full",
        &[("journal", "max_size_mb = 0.06\nkeep_db_mb = 0.0")],
    );
    let mut c = d.client();
    let is_fault = |e: &Value| {
        e["event"] == "fault"
            && e["reason"]
                .as_str()
                .is_some_and(|r| r.contains("journal cannot be written"))
    };
    let mut failed = false;
    for _ in 0..20 {
        let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
        if r["ok"] != true {
            assert_eq!(r["error"]["kind"], "journal_unavailable", "{r}");
            failed = true;
            break;
        }
        let id = r["localization_id"].as_str().expect("id").to_owned();
        let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
        if r["ok"] != true {
            assert_eq!(r["error"]["kind"], "journal_unavailable", "{r}");
            failed = true;
            break;
        }
        // The move ends on its own or by the journal's failure.
        c.until(60.0, |e| e["event"] == "finished" || is_fault(e));
        if c.log.iter().any(is_fault) {
            failed = true;
            break;
        }
        c.until(5.0, |e| e["event"] == "state" && e["state"] == "Localized");
    }
    assert!(failed, "the journal never filled");
    // The failure is seen within the health monitor's second: a fault (seen
    // already when the journal filled mid-move), the arm brought to rest.
    if !c.log.iter().any(is_fault) {
        c.until(5.0, is_fault);
    }
    let t = Instant::now();
    loop {
        let s = c.ask(json!({"cmd": "status"}));
        if s["state"] == "Faulted"
            && ["idle", "faulted"].contains(&s["motion_phase"].as_str().unwrap_or(""))
        {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "{s}");
        std::thread::sleep(Duration::from_millis(100));
    }
    for cmd in [
        json!({"cmd": "localize", "posture": "front"}),
        json!({"cmd": "move", "target": "T1", "localization_id": "L1"}),
        json!({"cmd": "clear_fault"}),
    ] {
        let r = c.ask(cmd.clone());
        assert_eq!(r["error"]["kind"], "journal_unavailable", "{cmd}: {r}");
    }
    // STOP is always accepted.
    let r = c.ask(json!({"cmd": "stop"}));
    assert_eq!(r["ok"], true, "{r}");
    assert!(
        r["note"]
            .as_str()
            .is_some_and(|n| n.contains("not recorded")),
        "{r}"
    );
}

/// The daemon's cameras as RealSense playback devices through the real
/// librealsense (`[[cameras]]` playing recordings of torso-01).
#[cfg(feature = "realsense")]
mod playback {
    use super::*;

    fn matrix(m: &[[f64; 4]; 4]) -> String {
        let rows: Vec<String> = m
            .iter()
            .map(|r| {
                format!(
                    "[{}]",
                    r.iter()
                        .map(|v| format!("{v:?}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
            .collect();
        format!("[{}]", rows.join(", "))
    }

    /// A daemon whose [[cameras]] play `rec`; `cam1` as `cam1_extra` says.
    fn start(name: &str, rec: &recordings::Recordings, cam1_extra: &str) -> Daemon {
        start_env(name, rec, cam1_extra, &[])
    }

    /// [`start`] with more environment.
    fn start_env(
        name: &str,
        rec: &recordings::Recordings,
        cam1_extra: &str,
        env: &[(&str, &str)],
    ) -> Daemon {
        use std::fmt::Write as _;
        let dir = std::env::temp_dir().join(format!("pleura-daemon-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let fixture = pleura_camera::read_capture(&recordings::torso()).expect("fixture");
        let mut text = format!(
            "[server]\nlisten = \"127.0.0.1:0\"\nhttp_listen = \"127.0.0.1:0\"\n[daemon]\nkeypoints = \"file\"\nmax_camera_skew_ms = 200.0\nrestart_backoff_s = 0.2\nrestart_backoff_max_s = 1.0\ncapture_timeout_s = 5.0\n[journal]\npath = {:?}\nwarn_free_mb = 0.0\nmin_free_mb = 0.0\n[motion.approach]\nhold_s = 0.3\n",
            dir.join("journal.sqlite3").to_string_lossy()
        );
        for v in &fixture.views {
            let (serial, file) = &rec.cameras[&v.meta.name];
            let _ = write!(
                text,
                "\n[[cameras]]\nname = \"{}\"\nserial = \"{serial}\"\nplayback = {:?}\nsettle_frames = 2\nbase_from_color = {}\n{}\n",
                v.meta.name,
                file.to_string_lossy(),
                matrix(&v.meta.base_from_color),
                if v.meta.name == "cam1" { cam1_extra } else { "loop_playback = true" }
            );
        }
        std::fs::write(dir.join("cell.toml"), text).expect("config");
        Daemon::spawn_env(dir, env)
    }

    /// A librealsense call past `call_timeout_ms` is reported as it
    /// overruns — a camera fault naming the call and the bound, the camera
    /// recovering — not when (if ever) the call returns.
    #[test]
    fn a_blocked_librealsense_call_is_a_camera_fault_reported_at_its_bound() {
        let Some(rec) = recordings::make("daemon-bound", &recordings::torso(), &["--frames", "20"])
        else {
            return;
        };
        let d = start(
            "rs-bound",
            &rec,
            "loop_playback = true\ncall_timeout_ms = 800\nfault_open_delay_ms = 3000",
        );
        let mut c = d.client();
        let cam1 = |e: &Value, says: &str| {
            e["event"] == "component"
                && e["component"] == "camera cam1"
                && e["state"] == "recovering"
                && e["error"].as_str().is_some_and(|m| m.contains(says))
        };
        // Every open blocks 3 s: reported at 0.8 s by the ticker, while
        // the call still runs ...
        let e = c.until(20.0, |e| cam1(e, "open has blocked"));
        let m = e["error"].as_str().expect("error");
        assert!(m.contains("call_timeout") && m.contains("800 ms"), "{e}");
        // ... which ends 2.2 s later, the worker then reopening the camera:
        // its report comes after the ticker's in the event stream (the
        // client reads on from the first; both may already be buffered,
        // so the order, not the reading time, shows it was reported while
        // the call blocked).
        c.until(10.0, |e| cam1(e, "open ran past"));
        let s = c.ask(json!({"cmd": "status"}));
        assert_eq!(component(&s, "camera cam0")["state"], "active", "{s}");
    }

    /// A camera whose reopen blocks for seconds (as after a USB reset)
    /// does not get the daemon killed: the camera's heartbeat comes from a
    /// ticker of its own and a recovering camera is degraded, not hung, so
    /// `WATCHDOG=1` keeps coming through the whole reopen — before, the
    /// camera's beat stopped for the 4 s open and the pings with it after
    /// the 2 s freshness bound — and `STATUS=` says the camera is degraded.
    #[test]
    fn a_camera_whose_reopen_blocks_for_seconds_does_not_starve_the_watchdog() {
        use std::os::unix::net::UnixDatagram;
        use std::sync::{Arc, Mutex};
        let Some(rec) = recordings::make("daemon-slow", &recordings::torso(), &["--frames", "30"])
        else {
            return;
        };
        let dir = std::env::temp_dir().join(format!("pleura-notify-slow-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let sock_path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&sock_path);
        let sock = UnixDatagram::bind(&sock_path).expect("bind");
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .expect("timeout");
        let got: Arc<Mutex<Vec<(Instant, String)>>> = Arc::default();
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let reader = {
            let (got, stop) = (got.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                    if let Ok(n) = sock.recv(&mut buf) {
                        let m = String::from_utf8_lossy(&buf[..n]).into_owned();
                        got.lock().expect("lock").push((Instant::now(), m));
                    }
                }
            })
        };
        let path = sock_path.to_string_lossy().into_owned();
        let d = start_env(
            "rs-slow",
            &rec,
            "loop_playback = false\nframe_timeout_ms = 400\nfault_open_delay_ms = 4000",
            &[("NOTIFY_SOCKET", &path), ("WATCHDOG_USEC", "1000000")],
        );
        let mut c = d.client();
        // cam1's 30 frames end about a second after it streams: a fault,
        // then a reopen that blocks for 4 s.
        c.until(40.0, |e| {
            e["event"] == "component" && e["component"] == "camera cam1" && e["state"] == "active"
        });
        c.until(20.0, |e| {
            e["event"] == "component"
                && e["component"] == "camera cam1"
                && e["state"] == "recovering"
        });
        let from = Instant::now();
        c.until(30.0, |e| {
            e["event"] == "component" && e["component"] == "camera cam1" && e["state"] == "active"
        });
        let to = Instant::now();
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        reader.join().expect("reader");
        assert!(
            to - from > Duration::from_secs(3),
            "the reopen did not block"
        );
        let got = got.lock().expect("lock");
        let pings: Vec<Instant> = got
            .iter()
            .filter(|(t, m)| m.starts_with("WATCHDOG=1") && *t >= from && *t <= to)
            .map(|(t, _)| *t)
            .collect();
        let mut gaps: Vec<Duration> = pings.windows(2).map(|w| w[1] - w[0]).collect();
        gaps.push(pings.first().map_or(to - from, |p| *p - from));
        gaps.push(pings.last().map_or(to - from, |p| to - *p));
        let worst = gaps.iter().max().copied().unwrap_or_default();
        // Pings every 0.5 s (half the 1 s period): none missed for a whole
        // period while the camera reopened.
        assert!(
            worst < Duration::from_secs(1),
            "a {worst:?} gap in WATCHDOG=1 over the {:?} reopen ({} pings)",
            to - from,
            pings.len()
        );
        assert!(
            got.iter()
                .any(|(_, m)| m.contains("STATUS=") && m.contains("camera cam1")),
            "STATUS= never named the recovering camera: {:?}",
            got.iter().map(|(_, m)| m).collect::<Vec<_>>()
        );
    }

    #[test]
    fn playback_cameras_drive_a_full_cycle_and_their_frames_are_journaled() {
        let Some(rec) = recordings::make("daemon", &recordings::torso(), &["--frames", "20"])
        else {
            return;
        };
        let d = start("rs-cycle", &rec, "loop_playback = true");
        let mut c = d.client();
        let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
        assert_eq!(r["ok"], true, "{r}");
        // A live capture is of the posture asked for: front targets only.
        for t in ["T1", "T2", "T1L", "T2L"] {
            assert_eq!(r["targets"][t]["usable"], true, "{t}: {}", r["targets"][t]);
        }
        assert!(r["targets"].get("T4").is_none(), "{r}");
        let id = r["localization_id"].as_str().expect("id").to_owned();
        let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
        assert_eq!(r["ok"], true, "{r}");
        let f = c.until(60.0, |e| e["event"] == "finished");
        assert_eq!(f["outcome"], "completed", "{f}");
        c.until(5.0, state_is("Localized"));
        let s = c.ask(json!({"cmd": "status"}));
        for cam in ["camera cam0", "camera cam1"] {
            let k = component(&s, cam);
            assert_eq!(k["state"], "active", "{k}");
            assert!(k["delivered"].as_u64().expect("n") >= 1, "{k}");
        }
        // The localization's frames, written beside the journal, carry what
        // the devices said.
        let captures = d.dir.join("journal.sqlite3.captures");
        let written = std::fs::read_dir(&captures)
            .expect("captures written")
            .next()
            .expect("one")
            .expect("entry")
            .path();
        let got = pleura_camera::read_capture(&written).expect("the journaled capture reads");
        let want = pleura_camera::read_capture(&recordings::torso()).expect("fixture");
        for (g, w) in got.views.iter().zip(&want.views) {
            assert_eq!(
                g.meta.serial.as_deref(),
                Some(rec.cameras[&w.meta.name].0.as_str())
            );
            assert_eq!(g.depth.raw, w.depth.raw, "{}", w.meta.name);
            let dev = g.meta.device.as_ref().expect("device record");
            assert_eq!(dev.firmware, "5.16.0.1");
        }
    }

    #[test]
    fn playback_recording_that_ends_is_a_camera_fault_reported_then_recovered() {
        let Some(rec) = recordings::make("daemon-end", &recordings::torso(), &["--frames", "30"])
        else {
            return;
        };
        let d = start(
            "rs-end",
            &rec,
            "loop_playback = false\nframe_timeout_ms = 400",
        );
        let mut c = d.client();
        // 30 frames at 30 Hz: cam1's recording ends about a second in.
        let e = c.until(20.0, |e| {
            e["event"] == "component"
                && e["component"] == "camera cam1"
                && e["state"] == "recovering"
        });
        let m = e["error"].as_str().expect("error");
        assert!(
            m.contains("frame_timeout") && m.contains("Frame didn't arrive within 400 ms"),
            "{e}"
        );
        assert!(e["retry_in_s"].as_f64().expect("s") > 0.0, "{e}");
        // Reopened (a recording starts over): active again by itself.
        c.until(20.0, |e| {
            e["event"] == "component" && e["component"] == "camera cam1" && e["state"] == "active"
        });
        let s = c.ask(json!({"cmd": "status"}));
        assert_eq!(component(&s, "camera cam0")["state"], "active", "{s}");
        let out = pleura(&[
            "journal",
            "--journal",
            d.dir.join("journal.sqlite3").to_str().expect("utf-8"),
            "show",
            "1",
            "--kind",
            "component",
        ]);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("recovering") && text.contains("Frame didn't arrive"),
            "{text}"
        );
    }
}

/// One process drives the arm: while the daemon holds it, `calibrate run`
/// on the same controller is refused before it connects, naming the
/// daemon's process; once the daemon has gone, the arm is free again.
#[cfg(feature = "ur-rtde")]
#[test]
fn a_calibration_is_refused_while_the_daemon_holds_the_arm() {
    let locks = std::env::temp_dir().join(format!("pleura-locks-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&locks);
    let lock_line = format!("lock_dir = {:?}", locks.to_string_lossy());
    let mut d = Daemon::start(
        "arm-lock",
        &[
            FAKE_UR,
            ("robot", &lock_line),
            ("robot.ur_rtde", "host = \"127.0.0.155\""),
        ],
    );
    let mut c = d.client();
    assert_eq!(c.ask(json!({"cmd": "status"}))["ok"], true);
    // The truth to render the tag from (the replay capture's camera).
    let meta: Value = serde_json::from_str(
        &std::fs::read_to_string(d.dir.join("camera/capture.json")).expect("capture"),
    )
    .expect("json");
    let truth = d.dir.join("truth.json");
    std::fs::write(
        &truth,
        json!({
            "base_from_camera": meta["cameras"][0]["base_from_color"],
            "gripper_from_tag": [[1.0, 0.0, 0.0, 0.06], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        })
        .to_string(),
    )
    .expect("truth");
    let calibrate = |out: &str| {
        Command::new(env!("CARGO_BIN_EXE_pleura"))
            .arg("--config")
            .arg(d.dir.join("cell.toml"))
            .args([
                "calibrate",
                "run",
                "--no-patient",
                "--camera",
                "cam0",
                "--out",
            ])
            .arg(d.dir.join(out))
            .arg("--render-truth")
            .arg(&truth)
            .env("PLEURA__CALIBRATION__SAMPLES", "3")
            .output()
            .expect("pleura runs")
    };
    let o = calibrate("cal-refused");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(64), "{err}");
    assert!(
        err.contains("the arm at 127.0.0.155 is in use by")
            && err.contains(&format!("pid {} (", d.child.id()))
            && err.contains("daemon"),
        "{err}"
    );
    // The daemon still has its arm.
    assert_eq!(c.ask(json!({"cmd": "status"}))["ok"], true);
    // Gone (however it ends: here SIGKILL), the arm is free.
    d.child.kill().expect("kill");
    d.child.wait().expect("reaped");
    let o = calibrate("cal-free");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("is in use by"), "{err}");
    let _ = std::fs::remove_dir_all(&locks);
}

/// The frames folder's total size (bytes) and folder count.
fn frames_on_disk(captures: &std::path::Path) -> (u64, usize) {
    let Ok(dir) = std::fs::read_dir(captures) else {
        return (0, 0);
    };
    let mut bytes = 0;
    let mut n = 0;
    for e in dir.filter_map(Result::ok) {
        n += 1;
        for f in std::fs::read_dir(e.path())
            .into_iter()
            .flatten()
            .filter_map(Result::ok)
        {
            bytes += f.metadata().map_or(0, |m| m.len());
        }
    }
    (bytes, n)
}

/// The localization ids the journal holds for `session`.
fn journaled_localizations(d: &Daemon, session: &str) -> std::collections::BTreeSet<String> {
    d.journal(&["show", session, "--kind", "localization"])
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|r| r["body"]["localization_id"].as_str().map(str::to_owned))
        .collect()
}

/// A journal keeps running for months: through a thousand localizations
/// with a small retention (frames kept under 1 MiB, pruned every second)
/// the frames on disk stay bounded — without it they would be about
/// 0.3 MiB each, some 290 MiB — and every acknowledged localization's
/// record is there; at the next start the previous whole session goes
/// (the database kept under a tiny `keep_db_mb`), the running one never.
#[test]
fn retention_keeps_the_journal_bounded_through_a_thousand_localizations() {
    const N: usize = 1000;
    let retention = "warn_free_mb = 0.0\nmin_free_mb = 0.0\nmax_frames_mb = 1.0\nprune_every_s = 1.0\nkeep_db_mb = 0.01";
    let d = Daemon::start("retention", &[("journal", retention)]);
    let captures = d.dir.join("journal.sqlite3.captures");
    let mut c = d.client();
    let mut acked = std::collections::BTreeSet::new();
    let (mut worst_bytes, mut worst_n) = (0, 0);
    for i in 0..N {
        let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
        assert_eq!(r["ok"], true, "localization {i}: {r}");
        acked.insert(r["localization_id"].as_str().expect("id").to_owned());
        if i % 10 == 0 {
            let (b, n) = frames_on_disk(&captures);
            worst_bytes = worst_bytes.max(b);
            worst_n = worst_n.max(n);
        }
    }
    // Pruned every second: at most a second's localizations over the
    // 1 MiB (a few at this pace), never the hundreds made.
    assert!(
        worst_bytes < 8 * 1_048_576 && worst_n < 30,
        "frames grew to {worst_bytes} bytes in {worst_n} folders"
    );
    let journaled = journaled_localizations(&d, "1");
    assert_eq!(journaled.len(), N, "records lost");
    assert_eq!(journaled, acked);
    let pruned = d.journal(&["show", "1", "--kind", "retention"]);
    assert!(
        pruned.lines().count() > 3,
        "retention did not run on its schedule: {pruned}"
    );
    assert_eq!(c.ask(json!({"cmd": "shutdown"}))["ok"], true);
    let mut d = d;
    d.child.wait().expect("reaped");
    // The next start prunes the closed session 1 (over keep_db_mb), its
    // frames with it; the new session runs.
    let dir = d.dir.clone();
    drop(d);
    let d = Daemon::spawn(dir);
    let mut c = d.client();
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["ok"], true, "{r}");
    let list = d.journal(&["list"]);
    let sessions: Vec<i64> = list
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|s| s["session"].as_i64())
        .collect();
    assert_eq!(sessions, [2], "{list}");
    let start = d.journal(&["show", "2", "--kind", "retention"]);
    let first: Value =
        serde_json::from_str(start.lines().next().expect("a retention record")).expect("json");
    assert_eq!(first["body"]["sessions"], json!([1]), "{first}");
    let (_, n) = frames_on_disk(&captures);
    assert!(n <= 2, "session 1's frames stayed: {n} folders");
}

/// Below the journal's free-space floor every request but STOP and HALT
/// is refused, typed (`disk_low`), and `status` and the page's event say
/// why; between the warning and the floor it is a warning only. (The
/// floors set past any disk's size, so the test does not depend on the
/// host's free space.)
#[test]
fn below_the_free_space_floor_requests_are_refused_and_the_warning_shown() {
    let d = Daemon::start(
        "disk-low",
        &[("journal", "warn_free_mb = 16000000.0\nmin_free_mb = 0.0")],
    );
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["journal"]["level"], "low", "{s}");
    assert!(
        s["journal"]["warning"]
            .as_str()
            .is_some_and(|w| w.contains("warn_free_mb")),
        "{s}"
    );
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["ok"], true, "a warning refuses nothing: {r}");
    drop(c);
    drop(d);
    let d = Daemon::start(
        "disk-critical",
        &[(
            "journal",
            "warn_free_mb = 16000000.0\nmin_free_mb = 16000000.0",
        )],
    );
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["journal"]["level"], "critical", "{s}");
    for cmd in [
        json!({"cmd": "localize", "posture": "front"}),
        json!({"cmd": "move", "target": "T1", "localization_id": "last"}),
    ] {
        let r = c.ask(cmd.clone());
        assert_eq!(r["error"]["kind"], "disk_low", "{cmd}: {r}");
        assert!(
            r["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("min_free_mb")),
            "{r}"
        );
    }
    // A retract takes the probe off the patient: not held back by the
    // floor (with nothing to retract, the session's own answer).
    let r = c.ask(json!({"cmd": "retract"}));
    assert_eq!(r["error"]["kind"], "nothing_to_retract", "{r}");
    assert_eq!(c.ask(json!({"cmd": "stop"}))["ok"], true);
    let disk = d.journal(&["show", "1", "--kind", "disk"]);
    assert!(disk.contains("critical"), "{disk}");
    // `pleura journal prune --dry-run` beside the running daemon: its
    // session is open, so nothing of it would go, and nothing changes.
    let dry: Value = serde_json::from_str(&d.journal(&["prune", "--dry-run"])).expect("json");
    assert_eq!(dry["dry_run"], true, "{dry}");
    assert_eq!(dry["sessions"], json!([]), "{dry}");
    assert!(d.journal(&["list"]).contains("\"status\":\"open\""));
}
