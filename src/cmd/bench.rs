//! `pleura bench`: fusion + targets, timed over repeated runs.

use std::path::PathBuf;

use pleura::config::PleuraConfig;
use pleura::method::{localize_timed, Mode};

use super::Failure;

/// The goal for fusion + targets on 2 cores, milliseconds.
const GOAL_MS: f64 = 50.0;

#[derive(clap::Args)]
pub struct Args {
    /// Capture folder; default: the real capture in ../shared/fixtures if
    /// present, else the project's own synthetic capture.
    pub capture: Option<PathBuf>,
    /// Timed runs, 1 to 10 000.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub runs: u32,
    #[arg(long)]
    pub mode: Option<Mode>,
}

pub fn default_capture() -> PathBuf {
    let shared = std::env::var_os("PLEURA_SHARED_FIXTURES")
        .map_or_else(|| PathBuf::from("../shared/fixtures"), PathBuf::from)
        .join("atp-vitpose-01");
    if shared.join("capture.json").is_file() {
        shared
    } else {
        PathBuf::from("sim-fixtures/torso-01")
    }
}

/// Peak resident set size of this process, from /proc (Linux).
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options(cfg, args.mode, None)?;
    let dir = args.capture.clone().unwrap_or_else(default_capture);
    let capture = pleura_camera::read_capture(&dir).map_err(Failure::data)?;
    let scene = super::scene_of(&capture, cfg);
    let runs = args.runs as usize;
    let mut totals = Vec::with_capacity(runs);
    // Default mode by patches: the whole region fused, timed in the same
    // runs (interleaved), is the baseline.
    let baseline = (opts.mode == Mode::Default && opts.surface.patches).then(|| {
        let mut o = opts;
        o.surface.patches = false;
        o
    });
    let mut base_totals = Vec::with_capacity(runs);
    let mut last = None;
    for _ in 0..runs {
        let t = std::time::Instant::now();
        let loc =
            localize_timed(&scene, &opts, Some(&super::WallClock::new())).map_err(Failure::data)?;
        totals.push(t.elapsed().as_secs_f64() * 1e3);
        last = Some(loc);
        if let Some(b) = &baseline {
            let t = std::time::Instant::now();
            localize_timed(&scene, b, None).map_err(Failure::data)?;
            base_totals.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    totals.sort_by(f64::total_cmp);
    base_totals.sort_by(f64::total_cmp);
    let median = totals[totals.len() / 2];
    let p90 = totals[(totals.len() * 9 / 10).min(totals.len() - 1)];
    println!("capture      {}", dir.display());
    println!("mode         {:?}, threads {}", opts.mode, opts.threads);
    println!("runs         {runs}");
    println!(
        "median       {median:.1} ms   (goal {GOAL_MS:.0} ms: ratio {:.2})",
        median / GOAL_MS
    );
    println!("min / p90    {:.1} / {p90:.1} ms", totals[0]);
    if let Some(&b) = base_totals.get(base_totals.len() / 2) {
        println!(
            "whole region {b:.1} ms median, same runs (patches off): patches {:.2}× faster",
            b / median
        );
    }
    if let Some(loc) = last {
        let stages: Vec<String> = loc
            .timing_ms
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        println!("last run     {}", stages.join(", "));
        println!(
            "surface      {} blocks ({:.0} MiB of voxels), {} raw points, {} points",
            loc.surface.blocks,
            loc.surface.tsdf_memory_bytes as f64 / 1_048_576.0,
            loc.surface.raw_points,
            loc.surface.points
        );
    }
    if let Some(m) = peak_rss_mib() {
        println!("peak RSS     {m:.0} MiB");
    }
    Ok(0)
}
