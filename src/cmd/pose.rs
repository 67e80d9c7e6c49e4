//! `pleura pose`: run a pose model on an image or on every view of a
//! capture; and the helpers `localize --keypoints model` and `bench-pose`
//! share (model directory, runtime, worker, per-view hints).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use pleura::config::PleuraConfig;
use pleura::overlay;
use pleura::pipeline::{detect, estimate_view, owned};
use pleura_camera::ColorImage;
use pleura_pose::onnx::RuntimeOptions;
use pleura_pose::worker::PoseWorker;
use pleura_pose::{require_shoulders, PersonHint, PoseError, PoseResult};
use serde_json::json;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// An image (PNG/JPEG) or a capture folder (every view, with the
    /// person's region from depth).
    pub input: PathBuf,
    /// Model name (`[[pose.models]]`); default `pose.model`.
    #[arg(long)]
    pub model: Option<String>,
    /// Write the image with keypoints, skeleton and the model's crops here
    /// (for a capture: a folder, one `<camera>_pose.png` per view).
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// The person's box `x,y,w,h` in pixels (images only; default: the whole image).
    #[arg(long, value_parser = super::args::pixel_box, allow_hyphen_values = true)]
    pub r#box: Option<[f64; 4]>,
}

/// The model directory: config, else the default (see
/// [`pleura_pose::onnx::default_model_dir`]).
#[must_use]
pub fn model_dir(cfg: &PleuraConfig) -> PathBuf {
    if cfg.pose.model_dir.is_empty() {
        pleura_pose::onnx::default_model_dir()
    } else {
        PathBuf::from(&cfg.pose.model_dir)
    }
}

/// Runtime options: the library from config or the model manifest.
pub fn runtime_options(cfg: &PleuraConfig, dir: &Path) -> Result<RuntimeOptions, PoseError> {
    let library = if cfg.pose.onnxruntime.is_empty() {
        pleura_pose::onnx::library_from_manifest(dir)?
    } else {
        PathBuf::from(&cfg.pose.onnxruntime)
    };
    Ok(RuntimeOptions {
        library,
        provider: cfg.pose.provider,
        threads: cfg.pose.threads,
        cuda_device: cfg.pose.cuda_device,
    })
}

/// Start the worker with the named models (all configured when empty).
pub fn start_worker(cfg: &PleuraConfig, only: &[String]) -> Result<PoseWorker, Failure> {
    for name in only {
        if !cfg.pose.models.iter().any(|m| &m.name == name) {
            return Err(Failure::config(PoseError::UnknownModel(name.clone())));
        }
    }
    let dir = model_dir(cfg);
    let opts = runtime_options(cfg, &dir).map_err(Failure::config)?;
    let models: Vec<_> = cfg
        .pose
        .models
        .iter()
        .filter(|m| only.is_empty() || only.contains(&m.name))
        .cloned()
        .collect();
    let default = only
        .first()
        .cloned()
        .unwrap_or_else(|| cfg.pose.model.clone());
    PoseWorker::start(models, &default, dir, opts).map_err(Failure::config)
}

/// One estimate to report: view name, image, result, warning.
type Done = (
    String,
    ColorImage,
    Result<PoseResult, PoseError>,
    Option<String>,
);

const SKELETON: [(usize, usize); 12] = [
    (5, 6),
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),
    (5, 11),
    (6, 12),
    (11, 12),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
];

/// Keypoints, skeleton and the model's crops on a copy of the image.
#[must_use]
pub fn draw(img: &ColorImage, r: &PoseResult, min_conf: f64) -> ColorImage {
    let mut out = img.clone();
    for c in &r.crops {
        let (s, co) = c[4].sin_cos();
        let corner = |u: f64, v: f64| {
            let (ox, oy) = (u * c[2] / 2.0, v * c[3] / 2.0);
            [c[0] + co * ox - s * oy, c[1] + s * ox + co * oy]
        };
        let pts = [
            corner(-1.0, -1.0),
            corner(1.0, -1.0),
            corner(1.0, 1.0),
            corner(-1.0, 1.0),
        ];
        for i in 0..4 {
            overlay::line(&mut out, pts[i], pts[(i + 1) % 4], [90, 90, 255]);
        }
    }
    for (a, b) in SKELETON {
        let (p, q) = (r.keypoints[a], r.keypoints[b]);
        if p[2] >= min_conf && q[2] >= min_conf {
            overlay::line(&mut out, [p[0], p[1]], [q[0], q[1]], [255, 220, 0]);
        }
    }
    for k in &r.keypoints {
        let c = if k[2] >= min_conf {
            overlay::KEYPOINT
        } else {
            overlay::BAD
        };
        overlay::cross(&mut out, k[0], k[1], 6.0, c);
    }
    out
}

/// The JSON of one result.
#[must_use]
pub fn result_json(r: &PoseResult) -> serde_json::Value {
    json!({
        "model": r.model,
        "provider": r.provider,
        "keypoints": r.keypoints,
        "timing_ms": r.timing_ms,
    })
}

fn text(r: &PoseResult) -> String {
    let mut s = format!("model {} on {}\n", r.model, r.provider);
    for (name, k) in pleura_pose::COCO_NAMES.iter().zip(&r.keypoints) {
        let _ = writeln!(s, "  {name:<15} {:8.1} {:8.1}  {:.2}", k[0], k[1], k[2]);
    }
    let t: Vec<String> = r
        .timing_ms
        .iter()
        .map(|(k, v)| format!("{k} {v:.1}"))
        .collect();
    let _ = writeln!(s, "  time (ms): {}", t.join(", "));
    s
}

fn write_png(path: &Path, img: &ColorImage) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bytes = pleura_camera::replay::encode_png_rgb(img)?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

fn exit_for(e: &PoseError) -> u8 {
    match e {
        PoseError::LowConfidence { .. } | PoseError::NoPerson(_) => crate::EXIT_REFUSED,
        PoseError::BadImage { .. } => crate::EXIT_DATA,
        // A model that loads but does not run as configured (wrong
        // outputs, NaN, a runtime error) is the configuration's fault, not
        // the image's.
        PoseError::ModelFile { .. }
        | PoseError::Runtime { .. }
        | PoseError::InputShape { .. }
        | PoseError::Config(_)
        | PoseError::UnknownModel(_)
        | PoseError::BadOutput { .. }
        | PoseError::NonFinite { .. }
        | PoseError::Inference { .. } => crate::EXIT_CONFIG,
        PoseError::WorkerGone(_) | PoseError::Timeout { .. } => crate::EXIT_INTERNAL,
    }
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let only: Vec<String> = vec![args.model.clone().unwrap_or_else(|| cfg.pose.model.clone())];
    let worker = start_worker(cfg, &only)?;
    let min_conf = cfg.pose.min_shoulder_confidence;
    // (name, image, result, warning)
    let mut done: Vec<Done> = Vec::new();
    if args.input.is_dir() {
        if args.r#box.is_some() {
            return Err(Failure::config(anyhow::anyhow!(
                "--box applies to an image; a capture's person region comes from its depth"
            )));
        }
        let capture = pleura_camera::read_capture(&args.input).map_err(Failure::data)?;
        let scene = super::scene_of(&capture, cfg);
        for (v, sv) in capture.views.iter().zip(&scene.views) {
            let color = v.color_image().map_err(Failure::data)?;
            let (r, w) = estimate_view(&worker, cfg, None, sv, color);
            done.push((v.meta.name.clone(), color.clone(), r, w));
        }
    } else {
        let img = pleura_camera::read::read_image(&args.input, None)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .map_err(Failure::data)?
            .to_rgb8();
        let color = ColorImage {
            width: img.width(),
            height: img.height(),
            rgb: img.into_raw(),
        };
        if let Some([x, y, w, h]) = args.r#box {
            let (iw, ih) = (f64::from(color.width), f64::from(color.height));
            if x < 0.0 || y < 0.0 || x + w > iw || y + h > ih {
                return Err(Failure::config(anyhow::anyhow!(
                    "--box {x},{y},{w},{h} does not lie within the {iw}×{ih} image"
                )));
            }
        }
        let hint = PersonHint {
            bbox: args.r#box,
            ..PersonHint::default()
        };
        let (hint, warning) = detect(&worker, cfg, &color, hint);
        let r = worker
            .estimate(None, owned(&color), hint, cfg.pose.timeout())
            .and_then(|r| require_shoulders(&r, min_conf).map(|()| r));
        let name = args
            .input
            .file_stem()
            .map_or_else(|| "image".into(), |s| s.to_string_lossy().into_owned());
        done.push((name, color, r, warning));
    }
    let single = !args.input.is_dir();
    let mut code = 0u8;
    let mut views = BTreeMap::new();
    for (name, img, r, warning) in &done {
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        match r {
            Ok(r) => {
                if let Some(o) = &args.overlay {
                    let path = if single {
                        o.clone()
                    } else {
                        o.join(format!("{name}_pose.png"))
                    };
                    write_png(&path, &draw(img, r, min_conf)).map_err(Failure::other)?;
                }
                if !args.json {
                    print!("{name}: {}", text(r));
                }
                views.insert(name.clone(), result_json(r));
            }
            Err(e) => {
                eprintln!("pleura: {name}: {e}");
                code = code.max(exit_for(e));
                views.insert(name.clone(), json!({ "error": e.to_string() }));
            }
        }
    }
    if args.json {
        let v = if single {
            views.into_values().next().unwrap_or_default()
        } else {
            json!({ "model": only[0], "views": views })
        };
        println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(Failure::other)?
        );
    }
    Ok(code)
}
