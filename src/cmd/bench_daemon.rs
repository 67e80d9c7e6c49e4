//! `pleura bench-daemon`: trigger → targets through the real daemon. Starts
//! `pleura daemon` on a replay capture (a private journal in a temporary
//! folder), sends `localize` N times over TCP and times each request to
//! its reply; beside it, in the same run, the baseline: the same capture's
//! pipeline in this process (read + pose + targets, no daemon). Prints
//! p50 / p99 of both, their ratio, the stages' medians from the daemon's
//! replies, and the goal (p50 ≤ 250 ms with the pose model).

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Instant;

use pleura::config::{KeypointSourceConfig, PleuraConfig};
use serde_json::{json, Value};

use super::Failure;

/// The goal for trigger → targets with the pose model (ms, p50).
const GOAL_MS: f64 = 250.0;

#[derive(clap::Args)]
pub struct Args {
    /// The capture the replay camera serves (default: the real capture in
    /// ../shared/fixtures if present, else sim-fixtures/torso-01).
    pub capture: Option<PathBuf>,
    /// Triggers, 1 to 10 000.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub runs: u32,
    /// Keypoints from `file` (the capture's) or `model` (`pose.model`).
    #[arg(long, default_value = "file")]
    pub keypoints: super::localize::KeypointSource,
}

/// A daemon started by [`spawn`].
pub(super) struct Spawned {
    pub child: std::process::Child,
    /// The protocol's address.
    pub addr: String,
    /// The page's `host:port`, when `[server] http_listen` is set (read by
    /// `bench-stop --daemon`, built with `ur-rtde`).
    #[cfg_attr(not(feature = "ur-rtde"), allow(dead_code))]
    pub page: Option<String>,
    /// Held open: the daemon's stdout must not become a broken pipe.
    _stdout: BufReader<std::process::ChildStdout>,
}

/// Start `pleura daemon` on `dcfg` (written to `dir`), its stderr
/// dropped; the addresses come from the daemon's start-up lines.
pub(super) fn spawn(dcfg: &PleuraConfig, dir: &std::path::Path) -> Result<Spawned, Failure> {
    let cfg_path = dir.join("bench.toml");
    std::fs::write(&cfg_path, toml::to_string(dcfg).map_err(Failure::other)?)
        .map_err(Failure::other)?;
    let exe = std::env::current_exe().map_err(Failure::other)?;
    let mut child = Command::new(exe)
        .arg("--config")
        .arg(&cfg_path)
        .arg("daemon")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(Failure::other)?;
    let mut out = BufReader::new(child.stdout.take().expect("piped"));
    let mut next = |prefix: &str| -> Result<String, Failure> {
        let mut line = String::new();
        out.read_line(&mut line).map_err(Failure::other)?;
        line.trim()
            .strip_prefix(prefix)
            .map(|a| a.trim_end_matches('/').to_owned())
            .ok_or_else(|| Failure::other(anyhow::anyhow!("the daemon did not start: {line:?}")))
    };
    let started = (|| {
        let addr = next("pleura daemon: listening on ")?;
        let page = if dcfg.server.http_listen.is_empty() {
            None
        } else {
            Some(next("pleura daemon: page on http://")?)
        };
        Ok((addr, page))
    })();
    match started {
        Ok((addr, page)) => Ok(Spawned {
            child,
            addr,
            page,
            _stdout: out,
        }),
        Err(e) => {
            let _ = child.kill();
            let _ = child.wait();
            Err(e)
        }
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let capture = args
        .capture
        .clone()
        .unwrap_or_else(super::bench::default_capture);
    let capture = std::fs::canonicalize(&capture)
        .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", capture.display())))?;
    let model = args.keypoints == super::localize::KeypointSource::Model;
    let runs = args.runs as usize;
    // The baseline, in this process: read + (pose) + targets.
    let opts = super::options(cfg, None, None)?;
    #[cfg(feature = "onnx")]
    let worker = if model {
        Some(super::pose::start_worker(
            cfg,
            std::slice::from_ref(&cfg.pose.model),
        )?)
    } else {
        None
    };
    let mut base = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        let c = pleura_camera::read_capture(&capture).map_err(Failure::data)?;
        let kp = match () {
            #[cfg(feature = "onnx")]
            () if model => pleura::pipeline::Keypoints::Model {
                service: worker.as_ref().expect("started"),
                model: None,
            },
            () => pleura::pipeline::Keypoints::File,
        };
        // A refused target is a result too; only a failed pipeline is not.
        pleura::pipeline::localize_capture(&c, None, cfg, &opts, kp, None)
            .map_err(|e| Failure::data(e.error))?;
        base.push(t.elapsed().as_secs_f64() * 1e3);
    }
    #[cfg(feature = "onnx")]
    drop(worker);
    // The daemon, on a private journal.
    let dir = std::env::temp_dir().join(format!("pleura-bench-daemon-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(Failure::other)?;
    let mut dcfg = cfg.clone();
    dcfg.server.listen = "127.0.0.1:0".into();
    // No page: the benchmark times the protocol (and must not need port 7879).
    dcfg.server.http_listen = String::new();
    dcfg.daemon.replay_front = capture.to_string_lossy().into_owned();
    dcfg.daemon.keypoints = if model {
        KeypointSourceConfig::Model
    } else {
        KeypointSourceConfig::File
    };
    dcfg.journal.path = dir.join("journal.sqlite3").to_string_lossy().into_owned();
    dcfg.server.max_requests_per_s = 1000.0;
    let mut d = spawn(&dcfg, &dir)?;
    let result = (|| -> Result<(Vec<f64>, Vec<Value>), Failure> {
        let s = TcpStream::connect(&d.addr).map_err(Failure::other)?;
        s.set_nodelay(true).map_err(Failure::other)?;
        let mut w = s.try_clone().map_err(Failure::other)?;
        let mut r = BufReader::new(s);
        let mut times = Vec::with_capacity(runs);
        let mut replies = Vec::with_capacity(runs);
        for i in 0..runs {
            let t = Instant::now();
            writeln!(
                w,
                "{}",
                json!({"cmd": "localize", "posture": "front", "id": i})
            )
            .map_err(Failure::other)?;
            let reply = loop {
                let mut l = String::new();
                if r.read_line(&mut l).map_err(Failure::other)? == 0 {
                    return Err(Failure::other(anyhow::anyhow!(
                        "the daemon closed the connection"
                    )));
                }
                let v: Value = serde_json::from_str(l.trim()).map_err(Failure::other)?;
                if v.get("event").is_none() && v["id"] == json!(i) {
                    break v;
                }
            };
            times.push(t.elapsed().as_secs_f64() * 1e3);
            if reply["ok"] != json!(true) {
                return Err(Failure::data(anyhow::anyhow!("localize refused: {reply}")));
            }
            replies.push(reply);
        }
        let _ = writeln!(w, "{}", json!({"cmd": "shutdown", "id": "end"}));
        Ok((times, replies))
    })();
    let _ = d.child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let (times, replies) = result?;
    let (base, times) = (sorted(base), sorted(times));
    let (b50, b99, d50, d99) = (
        percentile(&base, 0.5),
        percentile(&base, 0.99),
        percentile(&times, 0.5),
        percentile(&times, 0.99),
    );
    println!(
        "bench-daemon: {} triggers, capture {}, keypoints {}",
        runs,
        capture.display(),
        if model { "model" } else { "file" }
    );
    println!("  daemon   trigger -> targets  p50 {d50:7.1} ms  p99 {d99:7.1} ms");
    println!("  baseline in-process pipeline p50 {b50:7.1} ms  p99 {b99:7.1} ms");
    println!("  ratio daemon / baseline (p50) {:.2}", d50 / b50);
    // Where the time goes: the stages the daemon's replies report.
    let mut stages: std::collections::BTreeMap<String, Vec<f64>> =
        std::collections::BTreeMap::new();
    for r in &replies {
        if let Some(t) = r["timing_ms"].as_object() {
            for (k, v) in t {
                if let Some(x) = v.as_f64() {
                    stages.entry(k.clone()).or_default().push(x);
                }
            }
        }
    }
    for (k, v) in stages {
        let v = sorted(v);
        println!("    {k:<12} median {:7.1} ms", percentile(&v, 0.5));
    }
    if model {
        println!(
            "  goal p50 <= {GOAL_MS:.0} ms with the pose model: {} ({:.2}x)",
            if d50 <= GOAL_MS { "met" } else { "NOT met" },
            d50 / GOAL_MS
        );
    } else {
        println!("  (the goal is stated with the pose model: --keypoints model)");
    }
    Ok(0)
}
