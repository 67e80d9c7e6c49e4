//! `pleura bench-pose`: per-image latency and throughput of each configured
//! pose model on a capture's views (`pose.threads` intra-op threads, on the
//! configured execution provider), against the goal of both views in
//! 150 ms.

use std::path::PathBuf;
use std::time::Instant;

use pleura::config::PleuraConfig;
use serde_json::json;

use pleura::pipeline::{owned, view_hint};

use super::pose::start_worker;
use super::Failure;

/// Both views of one capture, on 2 CPU cores.
pub const GOAL_BOTH_VIEWS_MS: f64 = 150.0;

#[derive(clap::Args)]
pub struct Args {
    /// Capture folder (default: the project's synthetic torso).
    #[arg(default_value = "sim-fixtures/torso-01")]
    pub capture: PathBuf,
    /// Timed runs per model (after one warm-up).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub runs: u32,
    /// Models to time (comma-separated; default all configured).
    #[arg(long, value_delimiter = ',')]
    pub models: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let capture = pleura_camera::read_capture(&args.capture).map_err(Failure::data)?;
    let scene = super::scene_of(&capture, cfg);
    let names: Vec<String> = if args.models.is_empty() {
        cfg.pose.models.iter().map(|m| m.name.clone()).collect()
    } else {
        args.models.clone()
    };
    let worker = start_worker(cfg, &names)?;
    let hints: Vec<_> = scene.views.iter().map(|v| view_hint(cfg, v).0).collect();
    let mut rows = Vec::new();
    for name in &names {
        let mut per_image = Vec::new();
        let mut both = Vec::new();
        let mut provider = String::new();
        let mut infer_ms = Vec::new();
        let mut failure = None;
        let mut no_person = 0usize;
        for run in 0..=args.runs {
            let t = Instant::now();
            for (v, h) in capture.views.iter().zip(&hints) {
                let t1 = Instant::now();
                match worker.estimate(
                    Some(name),
                    owned(v.color_image().map_err(Failure::data)?),
                    *h,
                    cfg.pose.timeout(),
                ) {
                    Ok(r) => {
                        provider.clone_from(&r.provider);
                        if run > 0 {
                            per_image.push(t1.elapsed().as_secs_f64() * 1e3);
                            infer_ms.push(r.timing_ms.get("infer").copied().unwrap_or(f64::NAN));
                        }
                    }
                    // The model ran and saw nobody: still a timed run.
                    Err(pleura_pose::PoseError::NoPerson(_)) => {
                        if run > 0 {
                            per_image.push(t1.elapsed().as_secs_f64() * 1e3);
                            no_person += 1;
                        }
                    }
                    Err(e) => failure = Some(e.to_string()),
                }
            }
            if run > 0 {
                both.push(t.elapsed().as_secs_f64() * 1e3);
            }
            if failure.is_some() {
                break;
            }
        }
        if let Some(e) = failure {
            eprintln!("bench-pose: {name}: {e}");
            rows.push(json!({ "model": name, "error": e }));
            continue;
        }
        per_image.sort_by(f64::total_cmp);
        both.sort_by(f64::total_cmp);
        let mean = per_image.iter().sum::<f64>() / per_image.len() as f64;
        let infer = if infer_ms.is_empty() {
            f64::NAN
        } else {
            infer_ms.iter().sum::<f64>() / infer_ms.len() as f64
        };
        let both_median = pct(&both, 0.5);
        rows.push(json!({
            "model": name,
            "provider": provider,
            "threads": cfg.pose.threads,
            "views": capture.views.len(),
            "per_image_ms": { "mean": mean, "p50": pct(&per_image, 0.5), "p90": pct(&per_image, 0.9) },
            "infer_ms_mean": infer,
            "both_views_ms_p50": both_median,
            "throughput_images_per_s": 1e3 / mean,
            "goal_both_views_ms": GOAL_BOTH_VIEWS_MS,
            "ratio_to_goal": both_median / GOAL_BOTH_VIEWS_MS,
            "images_without_a_person": no_person,
        }));
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&rows).map_err(Failure::other)?
        );
    } else {
        println!(
            "{:<18} {:<10} {:>10} {:>10} {:>10} {:>12} {:>9} {:>8}",
            "model", "provider", "img mean", "img p90", "infer", "both views", "img/s", "x goal"
        );
        for r in &rows {
            if let Some(e) = r.get("error") {
                println!("{:<18} error: {}", r["model"].as_str().unwrap_or("?"), e);
                continue;
            }
            println!(
                "{:<18} {:<10} {:>8.1}ms {:>8.1}ms {:>8.1}ms {:>10.1}ms {:>9.1} {:>8.2}",
                r["model"].as_str().unwrap_or("?"),
                r["provider"].as_str().unwrap_or("?"),
                r["per_image_ms"]["mean"].as_f64().unwrap_or(f64::NAN),
                r["per_image_ms"]["p90"].as_f64().unwrap_or(f64::NAN),
                r["infer_ms_mean"].as_f64().unwrap_or(f64::NAN),
                r["both_views_ms_p50"].as_f64().unwrap_or(f64::NAN),
                r["throughput_images_per_s"].as_f64().unwrap_or(f64::NAN),
                r["ratio_to_goal"].as_f64().unwrap_or(f64::NAN),
            );
        }
        for r in &rows {
            if let Some(n) = r["images_without_a_person"].as_u64().filter(|n| *n > 0) {
                println!(
                    "note: {}: no person found in {n} of the timed images (timed all the same)",
                    r["model"].as_str().unwrap_or("?")
                );
            }
        }
        println!("goal: both views <= {GOAL_BOTH_VIEWS_MS} ms on 2 CPU cores ('x goal' = both-views median / goal)");
    }
    Ok(0)
}
