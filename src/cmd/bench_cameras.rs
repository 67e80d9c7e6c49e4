//! `pleura bench-cameras`: the configured `[[cameras]]` (playback
//! recordings or devices) → capture model, per capture and per view, in
//! three variants run back to back in one process: the cameras as raw
//! depth (the baseline), with librealsense's align block, and with a
//! 5-frame temporal median. Prints each variant's wall time per capture
//! (bounded below by the stream rate: a capture is made of frames that
//! arrive after the request) and the host time per view, split into
//! depth copy, colour copy, align and median, with the ratio to the
//! baseline's host time and the share of align and median.
//! `scripts/bench_cameras.sh` makes recordings of torso-01 and runs it.

use std::time::Instant;

use pleura::config::PleuraConfig;
use pleura_camera::realsense::{FrameCost, RealSenseSource};
use pleura_camera::RgbdSource;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Captures per variant, 1 to 10 000.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub captures: u32,
}

struct Row {
    name: String,
    wall_ms: Vec<f64>,
    views: u32,
    cost: FrameCost,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn variant(
    cfg: &PleuraConfig,
    name: &str,
    align: bool,
    median_frames: u32,
    n: u32,
) -> Result<Row, Failure> {
    let mut c = cfg.clone();
    for cam in &mut c.cameras {
        cam.align_depth_to_color = align;
        cam.median_frames = median_frames;
        cam.loop_playback = true;
    }
    let mut src: RealSenseSource = super::cameras::source(&c)?;
    let fail = |e: pleura_camera::CaptureError| Failure {
        error: anyhow::anyhow!("{name}: {e}"),
        code: super::ctl::EXIT_UNAVAILABLE,
    };
    src.connect().map_err(fail)?;
    src.activate().map_err(fail)?;
    let mut row = Row {
        name: name.into(),
        wall_ms: Vec::new(),
        views: 0,
        cost: FrameCost::default(),
    };
    // One capture to warm up (first frames, allocations).
    src.capture_views().map_err(fail)?;
    for _ in 0..n {
        let t = Instant::now();
        let frames = src.capture_views().map_err(fail)?;
        row.wall_ms.push(t.elapsed().as_secs_f64() * 1e3);
        for f in &frames {
            row.views += 1;
            row.cost.frames += f.cost.frames;
            row.cost.align_ms += f.cost.align_ms;
            row.cost.depth_ms += f.cost.depth_ms;
            row.cost.median_ms += f.cost.median_ms;
            row.cost.color_ms += f.cost.color_ms;
        }
    }
    let _ = src.shutdown();
    Ok(row)
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    if cfg.cameras.is_empty() {
        return Err(Failure::config(anyhow::anyhow!(
            "no [[cameras]] in the configuration (scripts/bench_cameras.sh writes one)"
        )));
    }
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    println!(
        "bench-cameras: {} cameras, {} captures per variant, {cores} cores",
        cfg.cameras.len(),
        args.captures
    );
    let rows = [
        variant(cfg, "raw depth (baseline)", false, 1, args.captures)?,
        variant(cfg, "aligned to colour", true, 1, args.captures)?,
        variant(cfg, "median of 5", false, 5, args.captures)?,
    ];
    let base = rows[0].cost.total_ms() / f64::from(rows[0].views.max(1));
    println!(
        "{:<22} {:>11} {:>10} {:>8} {:>8} {:>8} {:>8} {:>9} {:>7} {:>7}",
        "variant",
        "capture p50",
        "view host",
        "depth",
        "colour",
        "align",
        "median",
        "vs base",
        "align%",
        "median%"
    );
    for r in &rows {
        let v = f64::from(r.views.max(1));
        let total = r.cost.total_ms() / v;
        println!(
            "{:<22} {:>8.1} ms {:>7.2} ms {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2}x {:>6.0}% {:>6.0}%",
            r.name,
            median(&mut r.wall_ms.clone()),
            total,
            r.cost.depth_ms / v,
            r.cost.color_ms / v,
            r.cost.align_ms / v,
            r.cost.median_ms / v,
            total / base,
            100.0 * r.cost.align_ms / r.cost.total_ms().max(1e-12),
            100.0 * r.cost.median_ms / r.cost.total_ms().max(1e-12),
        );
    }
    println!(
        "host time per view, ms (frames per view: {}); a capture waits for frames arriving after the request (≥ one period at the stream rate)",
        rows.iter()
            .map(|r| format!("{:.1}", f64::from(r.cost.frames) / f64::from(r.views.max(1))))
            .collect::<Vec<_>>()
            .join(" / ")
    );
    Ok(0)
}
