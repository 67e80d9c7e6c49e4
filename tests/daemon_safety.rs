//! The daemon's safety under timing and hostile input, black box over TCP
//! (the real binary, the simulated arm): STOP at random moments around
//! `move`, `scan`, `resume` and the patient check never lets the arm go on
//! moving; STOP gets through a full server and a flood; an HTTP request on
//! the protocol's port executes nothing; a real arm is refused on recorded
//! data. The seeded simulation (`tests/cell_sim`) proves the coordination
//! under every interleaving; these show the daemon as built keeps it.

#[path = "common/mod.rs"]
mod common;
#[path = "common/daemon.rs"]
mod harness;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use pleura::synth::rng::Rng;
use serde_json::{json, Value};

use harness::{Client, Daemon};

/// The journal's records of session 1, in order.
fn journal(d: &Daemon) -> Vec<Value> {
    d.journal(&["show", "1"])
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON record"))
        .collect()
}

/// Until the session has no approach outstanding (the arm has come to
/// rest), within `secs`.
fn until_at_rest(c: &mut Client, secs: f64) -> Value {
    let t = Instant::now();
    loop {
        let s = c.ask(json!({"cmd": "status"}));
        if s["approach"].is_null() {
            return s;
        }
        assert!(t.elapsed().as_secs_f64() < secs, "not at rest: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// From the journal alone: after each acknowledged STOP, no move towards
/// the patient (a transit, an approach, a contact search) of an approach
/// whose plan was recorded before that STOP. The number of STOPs checked.
fn no_motion_after_an_acknowledged_stop(records: &[Value]) -> usize {
    // Where each approach's plan was recorded (its index).
    let mut planned_at = std::collections::BTreeMap::new();
    let mut last_stop: Option<usize> = None;
    let mut stops = 0;
    for (i, r) in records.iter().enumerate() {
        let b = &r["body"];
        match r["kind"].as_str() {
            Some("approach") => {
                planned_at.insert(b["approach"].as_u64().expect("approach number"), i);
            }
            Some("request") if b["request"]["cmd"] == "stop" && b["reply"]["ok"] == true => {
                last_stop = Some(i);
                stops += 1;
            }
            Some("command") => {
                let towards =
                    b["command"] == "contact" || b["command"] == "linear" && b["move"] != "retract";
                let Some(stop) = last_stop else { continue };
                if !towards || b["approach"].is_null() && b["command"] == "linear" {
                    // (A park move at shutdown; none here.)
                    continue;
                }
                let a = b["approach"].as_u64().expect("an approach's command");
                let at = planned_at.get(&a).copied().unwrap_or(usize::MAX);
                assert!(
                    at > stop,
                    "record {i}: approach {a}'s {} went out after the STOP acknowledged at record {stop}, planned before it (record {at}): {r}",
                    b["command"]
                );
            }
            _ => {}
        }
    }
    stops
}

/// STOP at random moments around `move`, `scan`, `resume` and right after
/// the patient check (the window where 8c6cbe5 lost 7 STOPs in 42):
/// hundreds of trials on two daemons at once, each ending at rest, and the
/// journal shows no move towards the patient after any acknowledged STOP
/// but of an approach planned after it.
#[test]
fn stop_at_random_moments_never_leaves_the_arm_moving() {
    let trials = 150;
    std::thread::scope(|s| {
        for k in 0..2u64 {
            s.spawn(move || {
                let d = Daemon::start(
                    &format!("stop-trials-{k}"),
                    &[
                        ("motion.approach", "hold_s = 0.2"),
                        ("server", "max_requests_per_s = 500.0"),
                    ],
                );
                let mut c = d.client();
                let mut rng = Rng::new(&[0x5709, k]);
                let mut loc = (c.localize(), Instant::now());
                let mut outcomes = std::collections::BTreeMap::<String, usize>::new();
                for trial in 0..trials {
                    if loc.1.elapsed() > Duration::from_secs(20) {
                        loc = (c.localize(), Instant::now());
                    }
                    let target = ["T1", "T2", "T4"][(rng.next_u64() % 3) as usize];
                    let kind = trial % 4;
                    c.next_id += 1;
                    let id = c.next_id;
                    let req = match kind {
                        1 | 2 => json!({"cmd": "scan", "localization_id": loc.0, "targets": ["T1", "T2"], "id": id}),
                        _ => json!({"cmd": "move", "target": target, "localization_id": loc.0, "id": id}),
                    };
                    let from = c.log.len();
                    c.send_raw(&req.to_string());
                    match kind {
                        2 => {
                            // Paused at once, then resumed: STOP around the resume.
                            let _ = c.reply_to(id);
                            let p = c.ask(json!({"cmd": "pause"}));
                            assert_eq!(p["ok"], true, "trial {trial}: pause {p}");
                            until_at_rest(&mut c, 30.0);
                            c.next_id += 1;
                            let rid = c.next_id;
                            c.send_raw(&json!({"cmd": "resume", "id": rid}).to_string());
                            std::thread::sleep(Duration::from_micros(rng.next_u64() % 60_000));
                        }
                        3 => {
                            // 0–3 ms after the patient check's event.
                            c.until(30.0, |e| e["event"] == "patient_check");
                            std::thread::sleep(Duration::from_micros(rng.next_u64() % 3000));
                        }
                        _ => std::thread::sleep(Duration::from_micros(rng.next_u64() % 120_000)),
                    }
                    c.next_id += 1;
                    let sid = c.next_id;
                    c.send_raw(&json!({"cmd": "stop", "id": sid}).to_string());
                    let r = c.reply_to(sid);
                    assert_eq!(r["ok"], true, "trial {trial}: {r}");
                    let rest = until_at_rest(&mut c, 30.0);
                    assert!(
                        matches!(rest["state"].as_str(), Some("Stopped" | "Localized")),
                        "trial {trial}: {rest}"
                    );
                    let done = c.log[from..]
                        .iter()
                        .filter(|e| e["event"] == "finished")
                        .map(|e| e["outcome"].as_str().unwrap_or("").to_owned())
                        .next_back()
                        .unwrap_or_else(|| "none began".into());
                    *outcomes.entry(done).or_default() += 1;
                }
                let records = journal(&d);
                let stops = no_motion_after_an_acknowledged_stop(&records);
                assert!(stops >= trials, "{stops} STOPs in the journal");
                eprintln!("daemon {k}: {trials} trials, outcomes {outcomes:?}");
                // The trials reached every window: STOPs before anything
                // moved and STOPs of approaches under way; none ran to its
                // end.
                assert!(outcomes.get("none began").copied().unwrap_or(0) > 5, "{outcomes:?}");
                assert!(outcomes.get("stopped").copied().unwrap_or(0) > 5, "{outcomes:?}");
                assert_eq!(outcomes.get("completed"), None, "{outcomes:?}");
            });
        }
    });
}

/// An HTTP request on the protocol's port — what any web page can make the
/// bedside browser send, its body a JSON line — is closed with nothing
/// done (before, `curl --data-binary $'\n{"cmd":"shutdown"}\n'` shut the
/// daemon down).
#[test]
fn an_http_request_on_the_protocols_port_executes_nothing() {
    let d = Daemon::start("http-on-tcp", &[]);
    let body = "\n{\"cmd\":\"shutdown\"}\n{\"cmd\":\"localize\",\"posture\":\"front\"}\n";
    for head in [
        format!(
            "POST / HTTP/1.1\r\nHost: {}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\n\r\n",
            d.addr,
            body.len()
        ),
        "GET /?x HTTP/1.0\r\n\r\n".to_string(),
    ] {
        let mut s = TcpStream::connect(&d.addr).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        s.write_all(head.as_bytes()).expect("send");
        let _ = s.write_all(body.as_bytes());
        let mut got = String::new();
        let _ = s.read_to_string(&mut got);
        assert!(got.contains("not_the_protocol"), "{got}");
        assert!(!got.contains("\"ok\":true"), "something was done: {got}");
    }
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(
        (s["state"].clone(), s["shutting_down"].clone()),
        (json!("Idle"), json!(false)),
        "{s}"
    );
}

/// A STOP always gets through: a client past `max_clients` is read, and
/// its first line taken when it is a STOP (anything else: told and
/// closed); a STOP with any extra fields is still a STOP; idle clients are
/// closed after `idle_timeout_s` (one with a request awaiting its reply is
/// not idle). Before: the 9th client's STOP got `too_many_clients` unread,
/// idle clients held their slots for ever, `{"cmd":"stop","id":1.5}` was a
/// bad request.
#[test]
fn a_stop_always_gets_through_a_full_server() {
    let d = Daemon::start(
        "full",
        &[("server", "max_clients = 2\nidle_timeout_s = 1.5")],
    );
    let mut held: Vec<Client> = (0..2).map(|_| d.client()).collect();
    for c in &mut held {
        let s = c.ask(json!({"cmd": "status"}));
        assert_eq!(s["ok"], true);
    }
    let first_line = |line: &str| {
        let mut s = TcpStream::connect(&d.addr).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        s.write_all(line.as_bytes()).expect("send");
        let mut r = BufReader::new(s);
        let mut l = String::new();
        r.read_line(&mut l).expect("a reply");
        let mut rest = String::new();
        let _ = r.read_to_string(&mut rest);
        (serde_json::from_str::<Value>(l.trim()).expect("JSON"), rest)
    };
    let (v, rest) = first_line("{\"cmd\":\"stop\",\"id\":1.5,\"why\":\"the patient coughed\"}\n");
    assert_eq!(v["ok"], true, "{v}");
    assert!(
        v["note"]
            .as_str()
            .is_some_and(|n| n.contains("too many clients")),
        "{v}"
    );
    assert!(rest.is_empty(), "closed after the STOP: {rest}");
    let (v, _) = first_line("STOP\n");
    assert_eq!(v["ok"], true, "{v}");
    let (v, _) = first_line("{\"cmd\":\"status\"}\n");
    assert_eq!(v["error"]["kind"], "too_many_clients", "{v}");
    // The STOPs reached the session (journaled, acknowledged).
    let s = held[0].ask(json!({"cmd": "status"}));
    assert_eq!(s["state"], "Stopped", "{s}");
    assert!(s["stop_epoch"].as_u64() >= Some(2), "{s}");
    // Idle for 1.5 s: closed, and told so; the slots are free again.
    let t = Instant::now();
    let bye = loop {
        let l = held[1].line();
        if l["event"] == "closed" {
            break l;
        }
    };
    assert!(
        bye["reason"].as_str().is_some_and(|r| r.contains("idle")),
        "{bye}"
    );
    assert!(t.elapsed() < Duration::from_secs(5));
    drop(held);
    let mut fresh = d.client();
    assert_eq!(fresh.ask(json!({"cmd": "status"}))["ok"], true);
}

/// A STOP flood cannot starve the arm's reads (before, each STOP sent the
/// motion loop back to its top, past the read, so a flood kept the retract
/// from ever starting): flooded in the hold, the probe still backs out.
#[test]
fn a_stop_flood_does_not_keep_the_probe_on_the_skin() {
    let d = Daemon::start("flood", &[("motion.approach", "hold_s = 5.0")]);
    let mut c = d.client();
    let id = c.localize();
    let r = c.ask(json!({"cmd": "move", "target": "T1", "localization_id": id}));
    assert_eq!(r["ok"], true, "{r}");
    c.until(60.0, |e| e["event"] == "phase" && e["phase"] == "hold");
    let before = c.ask(json!({"cmd": "status"}))["motion_cycles"]
        .as_u64()
        .unwrap_or(0);
    let addr = d.addr.clone();
    let flood = std::thread::spawn(move || {
        let mut s = TcpStream::connect(&addr).expect("connect");
        let burst = "STOP\n".repeat(4000);
        for _ in 0..5 {
            if s.write_all(burst.as_bytes()).is_err() {
                break;
            }
        }
    });
    let fin = c.until(20.0, |e| e["event"] == "finished");
    assert_eq!(
        (fin["outcome"].clone(), fin["retracted"].clone()),
        (json!("stopped"), json!(true)),
        "{fin}"
    );
    let _ = flood.join();
    let after = c.ask(json!({"cmd": "status"}))["motion_cycles"]
        .as_u64()
        .unwrap_or(0);
    assert!(
        after > before,
        "the motion loop kept cycling: {before} → {after}"
    );
}

/// A real arm never runs on recorded data: `ur-rtde` with the replay
/// cameras, to a host that is not loopback, is refused at start with exit
/// 64, naming the keys (a loopback host is a fake controller: allowed to
/// start, and here it finds none to connect to).
#[test]
fn a_real_arm_is_refused_with_replayed_cameras() {
    let dir = std::env::temp_dir().join(format!("pleura-real-arm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = dir.join("cell.toml");
    std::fs::write(
        &cfg,
        format!(
            "[server]\nlisten = \"127.0.0.1:0\"\nhttp_listen = \"\"\n[robot]\ndriver = \"ur-rtde\"\n[robot.ur_rtde]\nhost = \"192.0.2.7\"\n[journal]\npath = {:?}\nwarn_free_mb = 0.0\nmin_free_mb = 0.0\n",
            dir.join("j.sqlite3").to_string_lossy()
        ),
    )
    .expect("config");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pleura"))
        .arg("--config")
        .arg(&cfg)
        .arg("daemon")
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{err}");
    assert!(
        err.contains("[robot] driver = \"ur-rtde\"")
            && err.contains("replay_front")
            && err.contains("192.0.2.7"),
        "{err}"
    );
    assert!(
        !dir.join("j.sqlite3").exists(),
        "refused before anything started"
    );
}
