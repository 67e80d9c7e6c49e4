//! Running the `pleura` binary on one fuzz case under a watchdog: a wall
//! clock limit and a memory cap (the child's peak resident set, polled from
//! `/proc`), its output captured to files and read back bounded, and the
//! verdict every case must pass.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A case that takes longer has hung: the slowest real case (eval of two
/// subjects) takes under 3 s on a 2-core machine.
pub const TIMEOUT: Duration = Duration::from_secs(60);
/// A case whose peak resident memory passes this has run away: the largest
/// real case (a pose model on both views) peaks under 400 MiB.
pub const RSS_CAP_KIB: u64 = 2 << 20;
/// What is read back of each of stdout and stderr.
const OUTPUT_CAP: u64 = 1 << 20;

/// What one run of the binary did.
#[derive(Debug)]
pub struct Outcome {
    pub code: Option<i32>,
    pub signal: Option<i32>,
    pub stdout: String,
    pub stderr: String,
    pub wall_s: f64,
    pub peak_rss_kib: u64,
    /// Why the watchdog killed it, if it did.
    pub killed: Option<String>,
}

fn peak_rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

fn read_capped(path: &Path) -> String {
    let mut buf = Vec::new();
    if let Ok(f) = std::fs::File::open(path) {
        let _ = f.take(OUTPUT_CAP).read_to_end(&mut buf);
    }
    String::from_utf8_lossy(&buf).into_owned()
}

/// Run `pleura args…` in `dir` (its stdout and stderr go to files there).
pub fn run(dir: &Path, args: &[String]) -> Outcome {
    use std::os::unix::process::ExitStatusExt;
    let out_path = dir.join("stdout.txt");
    let err_path = dir.join("stderr.txt");
    let mut child = Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .current_dir(dir)
        .env("NO_COLOR", "1")
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).expect("stdout file"))
        .stderr(std::fs::File::create(&err_path).expect("stderr file"))
        .spawn()
        .expect("spawn pleura");
    let start = Instant::now();
    let mut peak = 0;
    let mut killed = None;
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if let Some(k) = peak_rss_kib(child.id()) {
            peak = peak.max(k);
        }
        if killed.is_none() {
            if start.elapsed() > TIMEOUT {
                killed = Some(format!("still running after {} s", TIMEOUT.as_secs()));
            } else if peak > RSS_CAP_KIB {
                killed = Some(format!("peak memory {} MiB over the cap", peak >> 10));
            }
            if killed.is_some() {
                let _ = child.kill();
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Outcome {
        code: status.code(),
        signal: status.signal(),
        stdout: read_capped(&out_path),
        stderr: read_capped(&err_path),
        wall_s: start.elapsed().as_secs_f64(),
        peak_rss_kib: peak,
        killed,
    }
}

impl Outcome {
    /// What every case must satisfy: not killed, no signal, no panic, an
    /// exit code in `allowed`, and an error exit says why on stderr.
    pub fn verdict(&self, allowed: &[i32]) -> Result<(), String> {
        if let Some(k) = &self.killed {
            return Err(format!("killed by the watchdog: {k}"));
        }
        if let Some(s) = self.signal {
            return Err(format!("died of signal {s}"));
        }
        if self.stderr.contains("panicked") {
            return Err("panicked".into());
        }
        let code = self.code.unwrap_or(-1);
        if !allowed.contains(&code) {
            return Err(format!("exit {code}, expected one of {allowed:?}"));
        }
        if (code == 64 || code == 65)
            && !self
                .stderr
                .lines()
                .any(|l| l.starts_with("pleura: ") || l.starts_with("error: "))
        {
            return Err(format!("exit {code} without an error message"));
        }
        Ok(())
    }

    pub fn stderr_tail(&self) -> String {
        let lines: Vec<&str> = self.stderr.lines().collect();
        lines[lines.len().saturating_sub(8)..].join("\n")
    }
}
