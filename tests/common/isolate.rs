//! One case of a test in a child process of the test binary, so that a
//! crash in native code fails (or, for the one known crash, repeats) that
//! case instead of killing every test beside it.
//!
//! The known crash: ur_rtde 1.6.5's `RTDEControlInterface`, on a lost link,
//! reconnects from inside its own receive thread; the reconnect starts a
//! second receive thread while the first still runs, and replaces the
//! robot state another thread may be reading. Both race on one socket and
//! one state: now and then a SIGSEGV (or an abort), printed after ur_rtde's
//! `Reconnecting...`. Nothing outside ur_rtde can make that code safe; the
//! daemon's answer is a process of its own for the driver (crash-only, with
//! the controller's watchdog stopping the arm when the host dies). Here the
//! test case that drops the link runs in a child: a child that died by a
//! signal after ur_rtde printed its reconnect line is run again (up to
//! [`ATTEMPTS`] times) and one attempt must pass whole; any other death,
//! or every attempt crashing, fails the test with the child's output.
#![allow(clippy::doc_markdown)]

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Attempts a case whose child keeps dying in ur_rtde's reconnect.
pub const ATTEMPTS: usize = 4;
const VAR: &str = "PLEURA_ISOLATED_CASE";
/// What ur_rtde prints as it enters its reconnect path.
const SIGNATURE: &str = "Reconnecting...";

/// Run `case` (named `key`, unique within the calling test) in a child
/// process. In the child (this binary, re-run for that one test with the
/// case's key in the environment) `case` runs and the others are skipped;
/// in the parent this waits for the child and judges how it ended.
/// `limit`: the most one attempt may take.
pub fn case(key: &str, limit: Duration, case: impl FnOnce()) {
    if let Ok(wanted) = std::env::var(VAR) {
        if wanted == key {
            case();
        }
        return;
    }
    let test = std::thread::current()
        .name()
        .expect("libtest names a test's thread after the test")
        .to_owned();
    for attempt in 1..=ATTEMPTS {
        let end = run_child(&test, key, limit);
        match end {
            End::Passed => return,
            End::Crashed { signal, output } if output.contains(SIGNATURE) => {
                eprintln!(
                    "{test} {key}: attempt {attempt} of {ATTEMPTS} died by signal {signal} in ur_rtde's reconnect path (known, see tests/common/isolate.rs)"
                );
            }
            End::Crashed { signal, output } => {
                panic!("{test} {key}: the child died by signal {signal}:\n{output}")
            }
            End::Failed { code, output } => {
                panic!("{test} {key}: the child failed (exit {code:?}):\n{output}")
            }
            End::TimedOut { output } => {
                panic!("{test} {key}: the child ran past {limit:?}:\n{output}")
            }
        }
    }
    panic!("{test} {key}: every one of {ATTEMPTS} attempts died in ur_rtde's reconnect path");
}

enum End {
    Passed,
    Failed { code: Option<i32>, output: String },
    Crashed { signal: i32, output: String },
    TimedOut { output: String },
}

fn run_child(test: &str, key: &str, limit: Duration) -> End {
    use std::os::unix::process::ExitStatusExt;
    let exe = std::env::current_exe().expect("the test binary");
    let mut child = Command::new(exe)
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(VAR, key)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the test binary");
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            // Bounded: a child's whole output, capped at 4 MiB.
            let mut buf = Vec::new();
            let _ = r.by_ref().take(4 << 20).read_to_end(&mut buf);
            String::from_utf8_lossy(&buf).into_owned()
        })
    };
    let out = drain(Box::new(child.stdout.take().expect("stdout")));
    let err = drain(Box::new(child.stderr.take().expect("stderr")));
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait for the child") {
            break Some(s);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let output = format!(
        "--- stdout\n{}\n--- stderr\n{}",
        out.join().unwrap_or_default(),
        err.join().unwrap_or_default()
    );
    match status {
        None => End::TimedOut { output },
        // libtest's own line, so that a child that ran nothing (a renamed
        // test, a filter that matched none) cannot pass.
        Some(s) if s.success() && output.contains("test result: ok. 1 passed") => End::Passed,
        Some(s) => match s.signal() {
            Some(signal) => End::Crashed { signal, output },
            None => End::Failed {
                code: s.code(),
                output,
            },
        },
    }
}
