//! Crash-only: the daemon killed (`kill -9`) while the probe holds on the
//! skin, with the fake UR controller in its own process (`pleura sim-ur`,
//! the arm outliving the daemon as a real one does) driven through the real
//! `ur_rtde`. The controller's RTDE watchdog stops the program; the
//! restarted daemon finds the probe below the journal's last approach's
//! stand-off and comes up Faulted `interrupted_in_contact`, moves nothing
//! until the operator's `clear_fault`, which retracts along the normal to
//! the stand-off before anything else.
#![cfg(feature = "ur-rtde")]

#[path = "common/mod.rs"]
mod common;
#[path = "common/daemon.rs"]
mod harness;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use harness::{state_is, Daemon};
use serde_json::{json, Value};

/// `pleura sim-ur` on `host` with the chest at `target`: its printed log,
/// collected by a reader thread.
struct Fake {
    child: std::process::Child,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Drop for Fake {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Fake {
    fn start(host: &str, plan: &std::path::Path) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .args(["sim-ur", "--host", host, "--fault-plan"])
            .arg(plan)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("sim-ur starts");
        // Listening once it says so on stderr.
        let mut err = BufReader::new(child.stderr.take().expect("stderr"));
        let mut line = String::new();
        err.read_line(&mut line).expect("sim-ur's first line");
        assert!(line.starts_with("sim-ur: fake UR controller on"), "{line}");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (l2, out) = (lines.clone(), child.stdout.take().expect("stdout"));
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                l2.lock().expect("lines").push(l);
            }
        });
        Self { child, lines }
    }

    fn since(&self, from: usize) -> Vec<String> {
        self.lines.lock().expect("lines")[from..].to_vec()
    }

    fn len(&self) -> usize {
        self.lines.lock().expect("lines").len()
    }

    /// Wait until a line from `from` on contains `what`.
    fn wait_for(&self, from: usize, what: &str, secs: f64) -> String {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        loop {
            if let Some(l) = self.since(from).into_iter().find(|l| l.contains(what)) {
                return l;
            }
            assert!(
                Instant::now() < end,
                "no {what:?} from the fake within {secs} s: {:?}",
                self.since(from)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn vec3(v: &Value) -> [f64; 3] {
    let a = v.as_array().expect("array");
    [0, 1, 2].map(|i| a[i].as_f64().expect("number"))
}

/// The numbers after "moveL to [" in one of the fake's lines.
fn move_target(line: &str) -> [f64; 3] {
    let inner = line
        .split("moveL to [")
        .nth(1)
        .and_then(|r| r.split(']').next())
        .unwrap_or_else(|| panic!("no target in {line}"));
    let v: Vec<f64> = inner
        .split(',')
        .map(|x| x.trim().parse().expect("number"))
        .collect();
    [v[0], v[1], v[2]]
}

#[test]
fn a_daemon_killed_mid_hold_comes_back_faulted_and_retracts_only_on_clear_fault() {
    let host = "127.0.0.152";
    let work = std::env::temp_dir().join(format!("pleura-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).expect("dir");
    // Where the replayed capture puts T1 (the chest's plane through it).
    let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["localize", "--json", "sim-fixtures/torso-01"])
        .output()
        .expect("localize");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let loc: Value = serde_json::from_slice(&o.stdout).expect("json");
    let p = vec3(&loc["targets"]["T1"]["position_in_base"]);
    let n = vec3(&loc["targets"]["T1"]["normal_in_base"]);
    let plan = work.join("chest.toml");
    std::fs::write(
        &plan,
        format!("[contact]\nsurface_point = {p:?}\nnormal = {n:?}\nstiffness_n_per_m = 25000.0\n"),
    )
    .expect("plan");
    let fake = Fake::start(host, &plan);
    let host_line = format!("host = \"{host}\"");
    let d = Daemon::start(
        "crash",
        &[
            ("robot", "driver = \"ur-rtde\""),
            ("robot.ur_rtde", &host_line),
            // A long hold: the kill comes during it.
            ("motion.approach", "hold_s = 60.0"),
        ],
    );
    let mut c = d.client();
    let r = c.ask(json!({"cmd": "localize", "posture": "front"}));
    assert_eq!(r["ok"], true, "{r}");
    let id = r["localization_id"].as_str().expect("id").to_owned();
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], true, "{r}");
    c.until(60.0, state_is("Holding"));
    // The probe is on the skin: kill -9.
    let before_kill = fake.len();
    let dir = d.dir.clone();
    let pid = d.child.id();
    assert!(Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .expect("kill")
        .success());
    drop(c);
    drop(d);
    // The controller's watchdog stops the program (no one kicks it).
    fake.wait_for(before_kill, "RTDE watchdog", 5.0);
    // Restarted on the same journal: Faulted, interrupted in contact.
    let restarted = fake.len();
    let d = Daemon::spawn(dir);
    let mut c = d.client();
    // (Polled: the fault may come before this client connects.)
    let end = Instant::now() + Duration::from_secs(30);
    let f = loop {
        let s = c.ask(json!({"cmd": "status"}));
        if s["state"] == "Faulted" || Instant::now() > end {
            break s;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let reason = f["reason"].as_str().unwrap_or_default().to_owned();
    assert!(
        reason.starts_with("interrupted_in_contact") && reason.contains("T1"),
        "{f}"
    );
    // The killed session is marked interrupted and names the last record
    // it holds (the journal's own listing against its records).
    let journal = |args: &[&str]| -> String {
        let o = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .arg("journal")
            .arg("--journal")
            .arg(d.dir.join("journal.sqlite3"))
            .args(args)
            .output()
            .expect("journal");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let first: Value =
        serde_json::from_str(journal(&["list"]).lines().next().expect("a session")).expect("json");
    assert_eq!(first["status"], "interrupted", "{first}");
    let last_held = journal(&["show", "1"])
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).expect("json")["record"].clone())
        .next_back()
        .expect("records");
    assert_eq!(first["last_record"]["record"], last_held, "{first}");
    // Nothing moves without the operator, and nothing else is taken:
    // a move is refused while faulted.
    std::thread::sleep(Duration::from_secs(1));
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], false, "{r}");
    let idle: Vec<String> = fake
        .since(restarted)
        .into_iter()
        .filter(|l| l.contains("moveL") || l.contains("zeroFtSensor"))
        .collect();
    assert!(idle.is_empty(), "before clear_fault: {idle:?}");
    // The operator's word: the retract, along the normal to the stand-off.
    let cleared = fake.len();
    let r = c.ask(json!({"cmd": "clear_fault"}));
    assert_eq!(r["ok"], true, "{r}");
    let line = fake.wait_for(cleared, "moveL to", 10.0);
    let to = move_target(&line);
    let standoff = pleura::motion::plan::ApproachConfig::default().standoff_m;
    let want: Vec<f64> = (0..3).map(|i| p[i] + n[i] * standoff).collect();
    // The retract ends on the stand-off's plane, straight out from where
    // the probe was: its end is within the search's depth of the
    // stand-off point along the axis, and exactly on the plane.
    let rel: Vec<f64> = (0..3).map(|i| to[i] - want[i]).collect();
    let along: f64 = (0..3).map(|i| rel[i] * n[i]).sum();
    let off: f64 = (0..3)
        .map(|i| (rel[i] - along * n[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        along.abs() < 1e-3,
        "{to:?}: {along} m off the stand-off plane"
    );
    assert!(off < 0.01, "{to:?}: {off} m off the axis");
    // No zeroing while pressed: the first zero comes after the retract.
    let after: Vec<String> = fake.since(cleared);
    let first_move = after
        .iter()
        .position(|l| l.contains("moveL"))
        .expect("move");
    assert!(
        !after[..first_move]
            .iter()
            .any(|l| l.contains("zeroFtSensor")),
        "{after:?}"
    );
    c.until(30.0, |e| {
        e["event"] == "state" && e["state"] != "Retracting" && e["state"] != "Faulted"
    });
}
