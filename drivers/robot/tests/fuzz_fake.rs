#![allow(clippy::doc_markdown)]
//! The fake UR controller's ports under seeded garbage (part of the fuzz
//! harness; `tests/fuzz/` drives the binary's input files): random bytes,
//! RTDE packages of every type with random payloads and sizes, recipe
//! set-ups with random variable names and edge frequencies, data packages
//! for recipes that do and do not exist, dashboard lines (known commands
//! garbled, invalid UTF-8, over-long), and script uploads. Every few cases
//! the fake must still greet and answer on the dashboard, negotiate RTDE
//! and report a finite pose; at the end no thread has panicked and every
//! descriptor is back. `PLEURA_FUZZ_SEED` and `PLEURA_FUZZ_ROUNDS` as for
//! the binary's harness.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Shutdown, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use pleura_robot::fake_ur::wire::{read_package, write_package};
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::sim::FaultPlan;

static PANICS: AtomicUsize = AtomicUsize::new(0);

/// xorshift64*: a case is named by its seed and index alone.
struct Rng(u64);

impl Rng {
    fn new(seed: u64, index: u64) -> Self {
        let mut r = Self((seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15)) | 1);
        for _ in 0..4 {
            r.next();
        }
        r
    }
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

const VARIABLES: &[&str] = &[
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "actual_TCP_speed",
    "actual_TCP_force",
    "runtime_state",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "output_int_register_0",
    "output_int_register_47",
    "output_int_register_48",
    "output_double_register_23",
    "input_int_register_0",
    "input_int_register_1",
    "input_double_register_0",
    "input_double_register_99",
    "input_bit_register_64",
    "speed_slider_mask",
    "",
    "no_such_variable",
    "output_int_register_-1",
    "output_int_register_99999999999999999999",
];

const DASHBOARD: &[&str] = &[
    "PolyscopeVersion",
    "get serial number",
    "is in remote control",
    "robotmode",
    "safetystatus",
    "programState",
    "running",
    "stop",
    "unlock protective stop",
    "power on",
    "brake release",
    "close safety popup",
    "load /programs/x.urp",
    "play",
];

fn frequency(r: &mut Rng) -> f64 {
    *r.pick(&[
        500.0,
        125.0,
        0.0,
        -1.0,
        f64::NAN,
        f64::INFINITY,
        1e300,
        5e-324,
        501.0,
    ])
}

/// Bytes of an RTDE conversation: optionally negotiated, then garbage of
/// one kind.
fn rtde_case(r: &mut Rng) -> (Vec<u8>, String) {
    let mut out = Vec::new();
    let pkg = |out: &mut Vec<u8>, kind: u8, payload: &[u8]| {
        write_package(out, kind, &payload[..payload.len().min(60_000)]).expect("in memory");
    };
    let kind = r.below(6);
    if kind >= 2 {
        pkg(&mut out, b'V', &2u16.to_be_bytes());
    }
    let what = match kind {
        0 => {
            let n = 1 + r.below(3000);
            out.extend(r.bytes(n));
            format!("{n} random bytes")
        }
        1 => {
            let size = r.below(65_536) as u16;
            out.extend_from_slice(&size.to_be_bytes());
            out.push(r.next() as u8);
            let n = r.below(200);
            out.extend(r.bytes(n));
            format!("header size {size} then {n} bytes")
        }
        2 => {
            let t = *r.pick(b"VvOISPUMx\0");
            let n = r.below(400);
            let p = r.bytes(n);
            pkg(&mut out, t, &p);
            format!("package {:?} with {n} random bytes", t as char)
        }
        3 => {
            let f = frequency(r);
            // Mostly names the controller knows, so that streams start.
            let pool = if r.below(4) == 0 {
                VARIABLES
            } else {
                &VARIABLES[..10]
            };
            let names: Vec<&str> = (0..=r.below(12)).map(|_| *r.pick(pool)).collect();
            let mut o = f.to_be_bytes().to_vec();
            o.extend_from_slice(names.join(",").as_bytes());
            pkg(&mut out, b'O', &o);
            pkg(&mut out, b'S', &[]);
            if r.below(2) == 0 {
                pkg(&mut out, b'P', &[]);
            }
            format!("outputs at {f} Hz: {names:?}")
        }
        4 => {
            let names: Vec<&str> = (0..=r.below(12)).map(|_| *r.pick(VARIABLES)).collect();
            pkg(&mut out, b'I', names.join(",").as_bytes());
            pkg(&mut out, b'S', &[]);
            for _ in 0..=r.below(4) {
                let mut u = vec![r.below(4) as u8];
                let n = r.below(120);
                u.extend(r.bytes(n));
                pkg(&mut out, b'U', &u);
            }
            format!("inputs {names:?} and data packages")
        }
        _ => {
            // Recipes set up many times over (bounded per connection).
            for _ in 0..100 {
                pkg(&mut out, b'I', b"input_int_register_0");
            }
            "100 input recipes".into()
        }
    };
    (out, what)
}

fn dashboard_case(r: &mut Rng) -> (Vec<u8>, String) {
    match r.below(4) {
        0 => {
            let n = 1 + r.below(2000);
            (r.bytes(n), format!("{n} random bytes"))
        }
        1 => {
            let mut out = Vec::new();
            let n = 1 + r.below(50);
            for _ in 0..n {
                let mut l = r.pick(DASHBOARD).as_bytes().to_vec();
                match r.below(5) {
                    0 => {
                        let n = r.below(20);
                        l.extend(r.bytes(n));
                    }
                    1 => l.insert(0, 0),
                    2 => l.extend_from_slice(b"\r"),
                    3 => l.extend_from_slice(&[0xff, 0xfe]),
                    _ => {}
                }
                l.push(b'\n');
                out.extend(l);
            }
            (out, format!("{n} garbled command lines"))
        }
        2 => (vec![b'x'; 5000], "a 5000-byte line".into()),
        _ => (b"\n\n\n\n".repeat(500), "2000 empty lines".into()),
    }
}

fn script_case(r: &mut Rng) -> (Vec<u8>, String) {
    if r.below(2) == 0 {
        let n = 1 + r.below(20_000);
        (r.bytes(n), format!("{n} random bytes"))
    } else {
        let mut s = b"def rtde_control():\n".to_vec();
        let n = r.below(2000);
        s.extend(r.bytes(n));
        s.extend_from_slice(b"\nend\n");
        (s, format!("a control script with {n} random bytes"))
    }
}

fn wait_closed(f: &FakeUr, after: &str) {
    let t = Instant::now();
    while f.open_connections() > 0 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "{} connections still open 10 s after their peers left (the last: {after})",
            f.open_connections()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The fake still works: greets and answers, negotiates, has a finite pose.
fn healthy(f: &FakeUr, after: &str) {
    wait_closed(f, after);
    let s = TcpStream::connect(f.dashboard_addr).expect("dashboard connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut w = s.try_clone().expect("clone");
    let mut rd = BufReader::new(s);
    let mut line = String::new();
    rd.read_line(&mut line).expect("greeting");
    assert!(
        line.starts_with("Connected: Universal Robots Dashboard Server"),
        "after {after}: {line:?}"
    );
    w.write_all(b"robotmode\n").expect("ask");
    line.clear();
    rd.read_line(&mut line).expect("answer");
    assert_eq!(line.trim(), "Robotmode: RUNNING", "after {after}");
    let mut s = TcpStream::connect(f.rtde_addr).expect("rtde connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    write_package(&mut s, b'V', &2u16.to_be_bytes()).expect("send");
    let (k, p) = read_package(&mut s).expect("read").expect("open");
    assert_eq!((k, p), (b'V', vec![1]), "after {after}");
    let snap = f.snapshot();
    assert!(
        snap.tcp_pose.iter().all(|v| v.is_finite()),
        "after {after}: {:?}",
        snap.tcp_pose
    );
}

fn open_fds() -> usize {
    std::fs::read_dir("/proc/self/fd").map_or(0, Iterator::count)
}

#[test]
fn seeded_garbage_on_every_port_never_panics_leaks_or_silences_the_fake() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        PANICS.fetch_add(1, Ordering::SeqCst);
        default_hook(info);
    }));
    let seed: u64 = std::env::var("PLEURA_FUZZ_SEED").map_or(1, |s| s.parse().expect("integer"));
    let rounds: u64 =
        std::env::var("PLEURA_FUZZ_ROUNDS").map_or(1, |s| s.parse().expect("integer"));
    let f = FakeUr::start(&FakeUrConfig {
        dashboard_port: 0,
        script_port: 0,
        rtde_port: 0,
        faults: FaultPlan::default(),
        ..FakeUrConfig::default()
    })
    .expect("fake starts");
    healthy(&f, "start");
    let before = open_fds();
    let mut cases: u64 = 0;
    for s in seed..seed + rounds {
        for i in 0..1500u64 {
            let mut r = Rng::new(s, i);
            let (addr, (bytes, what), port) = match r.below(3) {
                0 => (f.rtde_addr, rtde_case(&mut r), "rtde"),
                1 => (f.dashboard_addr, dashboard_case(&mut r), "dashboard"),
                _ => (f.script_addr, script_case(&mut r), "script"),
            };
            let what = format!("seed {s} case {i}: {port}: {what}");
            let mut c = TcpStream::connect(addr).expect("connect");
            c.set_read_timeout(Some(Duration::from_millis(10)))
                .expect("timeout");
            c.set_write_timeout(Some(Duration::from_secs(2)))
                .expect("timeout");
            // The fake may close on the first bad byte: a failed write is fine.
            let _ = c.write_all(&bytes);
            if r.below(2) == 0 {
                let _ = c.shutdown(Shutdown::Write);
            }
            let mut sink = vec![0u8; 1 << 16];
            let _ = c.read(&mut sink);
            drop(c);
            cases += 1;
            wait_closed(&f, &what);
            if i % 50 == 49 {
                healthy(&f, &what);
            }
            assert_eq!(
                PANICS.load(Ordering::SeqCst),
                0,
                "a fake thread panicked (at or just before {what})"
            );
        }
    }
    healthy(&f, "the last case");
    wait_closed(&f, "the health check");
    let after = open_fds();
    assert!(
        after <= before + 2,
        "{cases} cases left descriptors open: {before} before, {after} after"
    );
    assert_eq!(PANICS.load(Ordering::SeqCst), 0, "a fake thread panicked");
    let logged = f.snapshot().commands.len();
    eprintln!("fuzz fake: {cases} cases on three ports, {logged} commands logged");
    // Every case was sent, and the fake read them: a sweep that reached
    // no parser (the ports closed, every connection refused) fails.
    assert_eq!(cases, 1500 * rounds, "cases run");
    assert!(
        logged > 1000,
        "{logged} commands logged: the fake did not read the cases"
    );
}
