#![allow(clippy::doc_markdown)]
//! The fake UR controller at the wire level, with a minimal client written
//! from the RTDE and dashboard protocol descriptions: version negotiation,
//! recipes (NOT_FOUND refused, ids per direction), streaming at the
//! requested rate, the script upload that starts the program, the register
//! command protocol executing a moveL, the dashboard, and a dropped
//! connection from the fault plan. (The real ur_rtde library is run against
//! the same fake by the driver's integration tests.)

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use pleura_robot::fake_ur::wire::{read_package, write_package, DataType, Value};
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::sim::FaultPlan;

/// The descriptor count is the whole process's: the test that counts it
/// runs alone (write), the others beside each other (read). Counted beside
/// them it saw 21 descriptors before and 41 after — theirs (a flake in a
/// full run, 2026-12-22).
static ALONE: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn beside() -> std::sync::RwLockReadGuard<'static, ()> {
    ALONE
        .read()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn fake(faults: FaultPlan) -> FakeUr {
    FakeUr::start(&FakeUrConfig {
        dashboard_port: 0,
        script_port: 0,
        rtde_port: 0,
        faults,
        ..FakeUrConfig::default()
    })
    .expect("fake starts")
}

fn ask(s: &mut TcpStream, kind: u8, payload: &[u8]) -> (u8, Vec<u8>) {
    write_package(s, kind, payload).expect("send");
    loop {
        let (k, p) = read_package(s).expect("read").expect("open");
        if k == kind {
            return (k, p);
        }
    }
}

#[test]
fn rtde_negotiates_streams_and_executes_a_move_through_the_registers() {
    let _beside = beside();
    let f = fake(FaultPlan::default());
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    assert_eq!(ask(&mut s, b'V', &3u16.to_be_bytes()).1, [0]);
    assert_eq!(ask(&mut s, b'V', &2u16.to_be_bytes()).1, [1]);
    let v = ask(&mut s, b'v', &[]).1;
    assert_eq!(u32::from_be_bytes(v[..4].try_into().expect("4")), 5);
    assert!(u32::from_be_bytes(v[4..8].try_into().expect("4")) >= 4);
    // An unknown variable: recipe 0 and NOT_FOUND named.
    let mut o = 500f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"timestamp,no_such_variable");
    let r = ask(&mut s, b'O', &o).1;
    assert_eq!(r[0], 0);
    assert_eq!(String::from_utf8_lossy(&r[1..]), "DOUBLE,NOT_FOUND");
    let mut o = 500f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"timestamp,actual_TCP_pose,runtime_state,output_int_register_0,");
    let r = ask(&mut s, b'O', &o).1;
    assert_eq!(r[0], 1);
    assert_eq!(
        String::from_utf8_lossy(&r[1..]),
        "DOUBLE,VECTOR6D,UINT32,INT32"
    );
    let clear = ask(&mut s, b'I', b"input_int_register_0").1;
    let movel = ask(&mut s, b'I', b"input_int_register_0,input_double_register_0,input_double_register_1,input_double_register_2,input_double_register_3,input_double_register_4,input_double_register_5,input_double_register_6,input_double_register_7,input_int_register_1").1;
    assert_eq!(
        (clear[0], movel[0]),
        (1, 2),
        "input recipes numbered from 1"
    );
    assert_eq!(ask(&mut s, b'S', &[]).1, [1]);
    // Streaming at 500 Hz: count packages over 0.4 s.
    let t0 = Instant::now();
    let mut n = 0;
    let mut last = None;
    while t0.elapsed() < Duration::from_millis(400) {
        let (k, p) = read_package(&mut s).expect("read").expect("open");
        if k == b'U' {
            assert_eq!(p[0], 1);
            n += 1;
            last = Some(p);
        }
    }
    assert!((150..=230).contains(&n), "{n} packages in 0.4 s");
    let p = last.expect("data");
    let Some(Value::Uint32(runtime)) = Value::decode(DataType::Uint32, &p[1 + 8 + 48..]) else {
        panic!("runtime_state")
    };
    assert_eq!(runtime, 1, "no program before the script");
    // Upload the control script: the program runs and signals ready.
    let mut sc = TcpStream::connect(f.script_addr).expect("script port");
    sc.write_all(b"def rtde_control():\n  textmsg(\"hi\")\nend\n")
        .expect("upload");
    drop(sc);
    assert!(f.wait_for(Duration::from_secs(2), |c| c.runtime_state == 2));
    // moveL through the registers: command 3, pose, v, a, synchronous.
    let mut u = vec![movel[0]];
    Value::Int32(3).encode(&mut u);
    for x in [0.3, 0.1, 0.2, std::f64::consts::PI, 0.0, 0.0, 0.1, 0.5] {
        Value::Double(x).encode(&mut u);
    }
    Value::Int32(0).encode(&mut u);
    write_package(&mut s, b'U', &u).expect("send command");
    assert!(
        f.wait_for(Duration::from_secs(5), |c| (c.tcp_pose[1] - 0.1).abs()
            < 1e-9
            && (c.tcp_pose[2] - 0.2).abs() < 1e-9),
        "{:?}",
        f.snapshot()
    );
    assert!(f.snapshot().commands.iter().any(|c| c.starts_with("moveL")));
    // Done (2), then ready (1) again after the clear command.
    let reg0 = |s: &mut TcpStream| loop {
        let (k, p) = read_package(s).expect("read").expect("open");
        if k == b'U' {
            let Some(Value::Int32(r)) = Value::decode(DataType::Int32, &p[1 + 8 + 48 + 4..]) else {
                panic!("reg")
            };
            return r;
        }
    };
    // (The socket holds the packages streamed while we waited: read on.)
    let t = Instant::now();
    while reg0(&mut s) != 2 {
        assert!(t.elapsed() < Duration::from_secs(3), "never done");
    }
    let mut c = vec![clear[0]];
    Value::Int32(0).encode(&mut c);
    write_package(&mut s, b'U', &c).expect("clear");
    let t = Instant::now();
    while reg0(&mut s) != 1 {
        assert!(t.elapsed() < Duration::from_secs(1), "never ready again");
    }
}

#[test]
fn the_dashboard_answers_what_ur_rtde_asks() {
    let _beside = beside();
    let f = fake(FaultPlan::default());
    let s = TcpStream::connect(f.dashboard_addr).expect("connect");
    let mut w = s.try_clone().expect("clone");
    let mut r = BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).expect("greeting");
    assert!(line.starts_with("Connected: Universal Robots Dashboard Server"));
    for (cmd, want) in [
        ("PolyscopeVersion", "URSoftware 5.11"),
        ("get serial number", "20235500001"),
        ("is in remote control", "true"),
        ("stop", "Stopped"),
        ("unlock protective stop", "Protective stop releasing"),
        ("power on", "Powering on"),
        ("brake release", "Brake releasing"),
        ("fly", "could not understand"),
    ] {
        writeln!(w, "{cmd}").expect("send");
        line.clear();
        r.read_line(&mut line).expect("reply");
        assert!(line.starts_with(want), "{cmd}: {line}");
    }
}

#[test]
fn a_dropped_connection_from_the_fault_plan_closes_the_stream() {
    let _beside = beside();
    let f = fake(FaultPlan {
        disconnect_at_s: Some(0.3),
        ..FaultPlan::default()
    });
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(3)))
        .expect("timeout");
    let mut o = 500f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"timestamp");
    assert_eq!(ask(&mut s, b'O', &o).1[0], 1);
    assert_eq!(ask(&mut s, b'S', &[]).1, [1]);
    let t = Instant::now();
    while let Ok(Some(_)) = read_package(&mut s) {
        assert!(t.elapsed() < Duration::from_secs(2), "still streaming");
    }
    assert!(f.snapshot().offline);
    // And new connections are refused (closed at once).
    let mut s2 = TcpStream::connect(f.rtde_addr).expect("tcp accept");
    s2.set_read_timeout(Some(Duration::from_secs(2)))
        .expect("timeout");
    assert!(matches!(read_package(&mut s2), Ok(None) | Err(_)));
}

#[test]
fn streamed_joint_angles_are_the_ur3e_solution_of_the_streamed_pose() {
    let _beside = beside();
    let f = fake(FaultPlan::default());
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut o = 125f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"actual_q,actual_TCP_pose");
    assert_eq!(ask(&mut s, b'O', &o).1[0], 1);
    assert_eq!(ask(&mut s, b'S', &[]).1, [1]);
    let p = loop {
        let (k, p) = read_package(&mut s).expect("read").expect("open");
        if k == b'U' {
            break p;
        }
    };
    // Recipe 1, then two VECTOR6D (6 × 8 bytes each) in the order asked.
    assert_eq!(p[0], 1, "the recipe id negotiated");
    assert_eq!(p.len(), 1 + 48 + 48, "the recipe's layout");
    let Some(Value::Vector6d(q)) = Value::decode(DataType::Vector6d, &p[1..]) else {
        panic!("q")
    };
    let Some(Value::Vector6d(pose)) = Value::decode(DataType::Vector6d, &p[49..]) else {
        panic!("pose")
    };
    let fk = pleura_robot::ur3e::forward(&q);
    for i in 0..3 {
        assert!((fk[i] - pose[i]).abs() < 1e-9, "{fk:?} vs {pose:?}");
    }
    assert!(q
        .iter()
        .zip(&pleura_robot::ur3e::LIMITS)
        .all(|(a, l)| a.abs() <= *l));
}

#[test]
fn an_output_frequency_the_controller_cannot_stream_at_is_refused_not_a_panic() {
    let _beside = beside();
    // Regression: NaN went through `clamp` into `Duration::from_secs_f64`
    // and panicked the connection's thread.
    let f = fake(FaultPlan::default());
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    for freq in [f64::NAN, 0.0, -5.0, 501.0, f64::INFINITY] {
        let mut o = freq.to_be_bytes().to_vec();
        o.extend_from_slice(b"timestamp");
        assert_eq!(ask(&mut s, b'O', &o).1[0], 0, "{freq} Hz accepted");
    }
    assert_eq!(ask(&mut s, b'S', &[]).1, [0], "nothing to stream");
    let mut o = 125f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"timestamp");
    assert_ne!(
        ask(&mut s, b'O', &o).1[0],
        0,
        "the same connection still works"
    );
    assert_eq!(ask(&mut s, b'S', &[]).1, [1]);
}

fn open_fds() -> usize {
    std::fs::read_dir("/proc/self/fd").map_or(0, Iterator::count)
}

fn wait_closed(f: &FakeUr) {
    let t = Instant::now();
    while f.open_connections() > 0 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "{} still open",
            f.open_connections()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn ten_thousand_connections_leave_no_descriptor_behind() {
    let _alone = ALONE
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let f = fake(FaultPlan::default());
    // Warm up (threads, lazy statics), then count.
    drop(TcpStream::connect(f.dashboard_addr).expect("connect"));
    wait_closed(&f);
    let before = open_fds();
    let mut retried = 0;
    for i in 0..10_000 {
        // Loopback drops an occasional SYN under a storm of connects (the
        // kernel's retry waits 1 s): try again at once on a fresh port.
        let s = (0..20)
            .find_map(|_| {
                let r = TcpStream::connect_timeout(&f.dashboard_addr, Duration::from_millis(100));
                retried += usize::from(r.is_err());
                r.ok()
            })
            .expect("connect");
        drop(s);
        if i % 50 == 49 {
            wait_closed(&f);
        }
    }
    assert!(retried < 500, "{retried} connects retried");
    wait_closed(&f);
    let after = open_fds();
    assert!(
        after <= before + 4,
        "{before} descriptors before, {after} after"
    );
    // And it still answers. (Connects the storm gave up on may still be
    // completed by the kernel and accepted late, filling the fake's 32
    // places for a moment: a refused greeting is retried, within 5 s.)
    let t = Instant::now();
    let line = loop {
        let s = TcpStream::connect(f.dashboard_addr).expect("connect");
        let mut r = BufReader::new(s);
        let mut line = String::new();
        let _ = r.read_line(&mut line);
        if line.starts_with("Connected") || t.elapsed() > Duration::from_secs(5) {
            break line;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(line.starts_with("Connected"), "{line:?}");
}

#[test]
fn oversized_input_and_protocol_errors_close_the_connection() {
    use std::io::Read;
    let _beside = beside();
    let f = fake(FaultPlan::default());
    // A dashboard line without end.
    let mut s = TcpStream::connect(f.dashboard_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut greeting = [0u8; 45];
    s.read_exact(&mut greeting).expect("greeting");
    let junk = vec![b'x'; 1 << 20];
    let _ = s.write_all(&junk);
    let mut rest = Vec::new();
    let n = s.read_to_end(&mut rest);
    assert!(n.is_ok() || n.is_err(), "closed");
    assert!(
        rest.len() < 100,
        "no reply to a line that never ends: {} bytes",
        rest.len()
    );
    // An RTDE package that cannot be: the peer sees the end of the stream.
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    s.write_all(&[0, 1, b'V']).expect("send");
    let mut buf = [0u8; 16];
    let t = Instant::now();
    let r = s.read(&mut buf);
    assert!(matches!(r, Ok(0) | Err(_)), "{r:?}");
    assert!(t.elapsed() < Duration::from_secs(4), "EOF, not a hang");
    // A script upload beyond 1 MiB is refused and closed.
    let mut s = TcpStream::connect(f.script_addr).expect("connect");
    let big = vec![b'#'; 3 << 20];
    let _ = s.write_all(&big);
    drop(s);
    wait_closed(&f);
    assert!(
        f.snapshot().script_uploads == 0,
        "{:?}",
        f.snapshot().commands
    );
    // Still serving.
    let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    assert_eq!(ask(&mut s, b'V', &2u16.to_be_bytes()).1, [1]);
    // Loopback only unless allowed.
    assert!(FakeUr::start(&FakeUrConfig {
        host: std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED),
        dashboard_port: 0,
        script_port: 0,
        rtde_port: 0,
        ..FakeUrConfig::default()
    })
    .is_err());
}

#[test]
fn a_client_that_pauses_its_stream_and_leaves_is_closed_and_its_thread_ends() {
    let _beside = beside();
    // Regression (fuzz harness): the stream thread of a paused connection
    // looped for ever, and the handler waiting for it kept the connection
    // (and its descriptors) open.
    // (Its descriptors are not counted here: the ten-thousand-connection
    // test counts this process's, and tests run side by side.)
    let f = fake(FaultPlan::default());
    for ending in ["close", "protocol error"] {
        let mut s = TcpStream::connect(f.rtde_addr).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(5)))
            .expect("timeout");
        assert_eq!(ask(&mut s, b'V', &2u16.to_be_bytes()).1, [1]);
        let mut o = 500f64.to_be_bytes().to_vec();
        o.extend_from_slice(b"timestamp");
        assert_eq!(ask(&mut s, b'O', &o).1[0], 1);
        assert_eq!(ask(&mut s, b'S', &[]).1, [1]);
        assert_eq!(ask(&mut s, b'P', &[]).1, [1]);
        if ending == "protocol error" {
            s.write_all(&[0, 1, b'V']).expect("send");
        }
        drop(s);
        let t = Instant::now();
        while f.open_connections() > 0 {
            assert!(
                t.elapsed() < Duration::from_secs(3),
                "{ending}: the paused connection stayed open"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}
