//! `pleura localize`.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use pleura::config::PleuraConfig;
use pleura::method::refusal::joined;
use pleura::method::{Localization, Mode};
use pleura::overlay;
use pleura::pipeline::{localize_capture, Keypoints, Localized};

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Capture folder (pleura-capture/1).
    pub capture: PathBuf,
    /// paper | default (overrides the config).
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Ratios file (JSON or TOML) with T1, T2, T4 = [r1, r2].
    #[arg(long)]
    pub ratios: Option<PathBuf>,
    /// Default mode: a target-model file (`pleura fit --model-kind linear`),
    /// overriding the config's `target_model_file`.
    #[arg(long)]
    pub target_model: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write `<camera>_overlay.png` images with keypoints and targets here.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Where the 2D keypoints come from: `file` (the capture's
    /// keypoints.json) or `model` (run `pose.model` on each view's colour
    /// image, the person's region from depth).
    #[arg(long, default_value = "file")]
    pub keypoints: KeypointSource,
    /// With `--keypoints model`: the model (default `pose.model`).
    #[arg(long)]
    pub model: Option<String>,
}

/// Source of the 2D keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KeypointSource {
    File,
    Model,
}

/// The pose worker `--keypoints model` runs (none for `file`).
#[cfg(feature = "onnx")]
fn model_worker(
    args: &Args,
    cfg: &PleuraConfig,
) -> Result<Option<pleura_pose::worker::PoseWorker>, Failure> {
    if args.keypoints == KeypointSource::File {
        return Ok(None);
    }
    let name = args.model.clone().unwrap_or_else(|| cfg.pose.model.clone());
    super::pose::start_worker(cfg, std::slice::from_ref(&name)).map(Some)
}

#[cfg(not(feature = "onnx"))]
fn model_worker(args: &Args, _: &PleuraConfig) -> Result<Option<NoModel>, Failure> {
    if args.keypoints == KeypointSource::File {
        return Ok(None);
    }
    Err(Failure::config(anyhow::anyhow!(
        "--keypoints model needs pleura built with the `onnx` feature"
    )))
}

/// Stands in for the worker type without the `onnx` feature (never built).
#[cfg(not(feature = "onnx"))]
enum NoModel {}

#[cfg(not(feature = "onnx"))]
impl pleura_pose::PoseService for NoModel {
    fn estimate(
        &self,
        _: Option<&str>,
        _: pleura_pose::OwnedImage,
        _: pleura_pose::PersonHint,
        _: std::time::Duration,
    ) -> Result<pleura_pose::PoseResult, pleura_pose::PoseError> {
        match *self {}
    }
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options_with(
        cfg,
        args.mode,
        args.ratios.as_deref(),
        args.target_model.as_deref(),
    )?;
    let t_load = std::time::Instant::now();
    // Colour is read by the pose model and the overlays only: otherwise its
    // images are checked, not decoded (a few milliseconds of a localization).
    let color = if args.keypoints == KeypointSource::File && args.overlay.is_none() {
        pleura_camera::ColorRead::HeaderOnly
    } else {
        pleura_camera::ColorRead::Decode
    };
    let capture = pleura_camera::read_capture_with(&args.capture, color).map_err(Failure::data)?;
    let load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    let worker = model_worker(args, cfg)?;
    let keypoints = match &worker {
        Some(w) => Keypoints::Model {
            service: w,
            model: args.model.as_deref(),
        },
        None => Keypoints::File,
    };
    let clock = super::WallClock::new();
    let Localized {
        scene,
        localization: mut loc,
    } = match localize_capture(&capture, None, cfg, &opts, keypoints, Some(&clock)) {
        Ok(l) => l,
        Err(e) => {
            // What the pose model said explains the failure: not lost.
            for w in &e.warnings {
                tracing::warn!("{w}");
            }
            return Err(Failure::data(e.error));
        }
    };
    loc.timing_ms.insert("load".to_owned(), load_ms);
    for w in &loc.warnings {
        tracing::warn!("{w}");
    }
    for (name, t) in &loc.targets {
        if !t.refusals.is_empty() {
            tracing::warn!(target = %name, "refused: {}", joined(&t.refusals));
        }
    }
    if let Some(dir) = &args.overlay {
        write_overlays(dir, &capture, &scene, &loc).map_err(Failure::other)?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&loc).map_err(Failure::other)?
        );
    } else {
        print!("{}", text_report(&loc));
    }
    let refused = loc.targets.values().any(|t| !t.usable);
    Ok(if refused { crate::EXIT_REFUSED } else { 0 })
}

fn fmt3(p: Option<[f64; 3]>) -> String {
    p.map_or_else(
        || "-".to_owned(),
        |p| format!("({:+.4}, {:+.4}, {:+.4})", p[0], p[1], p[2]),
    )
}

fn text_report(loc: &Localization) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "mode {:?}, posture {:?}", loc.mode, loc.posture);
    let _ = writeln!(s, "keypoints (base frame, m):");
    for (name, k) in &loc.keypoints {
        let reproj: Vec<String> = k
            .reprojection_error_px
            .iter()
            .map(|(v, e)| format!("{v} {e:.1}px"))
            .collect();
        let conf: Vec<String> = k
            .confidence
            .iter()
            .map(|(v, c)| format!("{v} {c:.2}"))
            .collect();
        let _ = writeln!(
            s,
            "  {name:<15} {} tri {} surf {}  conf [{}] reproj [{}]{}",
            if k.ok { "ok     " } else { "REFUSED" },
            fmt3(k.triangulated_in_base),
            fmt3(k.after_nn_in_base),
            conf.join(", "),
            reproj.join(", "),
            if k.problems.is_empty() {
                String::new()
            } else {
                format!("\n      {}", k.problems.join("; "))
            }
        );
    }
    let lat = &loc.laterality;
    let _ = writeln!(
        s,
        "laterality: shoulders {:?}, left hip {:?}, right hip {:?} ({})",
        lat.shoulders,
        lat.left_hip,
        lat.right_hip,
        if lat.votes.is_empty() {
            "no cue".to_string()
        } else {
            lat.summary()
        }
    );
    let _ = writeln!(s, "targets:");
    for (name, t) in &loc.targets {
        if t.usable {
            let p = t.probe_pose.unwrap_or_default();
            let _ = writeln!(
                s,
                "  {name:<4} ok  at {} normal {} nn {:.1} mm\n       probe pose X Y Z RX RY RZ: {:.4} {:.4} {:.4} {:.4} {:.4} {:.4}",
                fmt3(t.position_in_base),
                fmt3(t.normal_in_base),
                t.nn_xy_distance_m.unwrap_or(f64::NAN) * 1e3,
                p[0],
                p[1],
                p[2],
                p[3],
                p[4],
                p[5]
            );
        } else {
            let _ = writeln!(s, "  {name:<4} REFUSED: {}", joined(&t.refusals));
        }
        for w in &t.warnings {
            let _ = writeln!(s, "       warning: {w}");
        }
    }
    for w in &loc.warnings {
        let _ = writeln!(s, "warning: {w}");
    }
    let _ = writeln!(
        s,
        "time: {:.1} ms total",
        loc.timing_ms.get("total").copied().unwrap_or(f64::NAN)
    );
    s
}

fn write_overlays(
    dir: &std::path::Path,
    capture: &pleura_camera::Capture,
    scene: &pleura::scene::Scene,
    loc: &Localization,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for view in &capture.views {
        let name = &view.meta.name;
        let mut img = view.color_image()?.clone();
        for k in loc.keypoints.values() {
            if let Some(px) = k.pixels.get(name) {
                let c = if k.ok {
                    overlay::KEYPOINT
                } else {
                    overlay::BAD
                };
                overlay::cross(&mut img, px[0], px[1], 7.0, c);
            }
        }
        for (tname, t) in &loc.targets {
            if let Some(px) = t.pixels.get(name) {
                let c = if t.usable { overlay::OK } else { overlay::BAD };
                overlay::disc(&mut img, px[0], px[1], 5.0, c);
                overlay::ring(&mut img, px[0], px[1], 10.0, c);
                // Its name, and for a refused one why (as the page draws it).
                let text = match t.refusals.first() {
                    Some(r) if !t.usable => format!("{tname}: {}", r.kind()),
                    _ => tname.clone(),
                };
                overlay::label(&mut img, px[0] + 13.0, px[1] - 16.0, &text, 1, c);
            }
        }
        let path = dir.join(format!("{name}_overlay.png"));
        let bytes = pleura_camera::replay::encode_png_rgb(&img)?;
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    // Depth registered onto colour: shows how well the two line up.
    for v in &scene.views {
        let Some(view) = capture.views.iter().find(|c| c.meta.name == v.name) else {
            continue;
        };
        let Some(img) = overlay::depth_on_color(v, view.color_image()?) else {
            continue;
        };
        let path = dir.join(format!("{}_depth_on_color.png", v.name));
        let bytes = pleura_camera::replay::encode_png_rgb(&img)?;
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
