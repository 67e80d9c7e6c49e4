//! Subcommands of the `pleura` binary.

pub mod args;
pub mod bench;
#[cfg(feature = "realsense")]
pub mod bench_cameras;
pub mod bench_daemon;
pub mod bench_eval;
#[cfg(feature = "onnx")]
pub mod bench_pose;
#[cfg(feature = "ur-rtde")]
pub mod bench_stop;
#[cfg(feature = "ur-rtde")]
pub mod bench_stop_daemon;
pub mod calibrate;
pub mod cameras;
pub mod ctl;
pub mod daemon;
pub mod dataset;
pub mod eval;
pub mod fit;
pub mod fixture;
pub mod localize;
pub mod logging;
pub mod pool;
#[cfg(feature = "onnx")]
pub mod pose;
pub mod progress;
pub mod sim_ur;
pub mod synth;

use std::path::Path;

use anyhow::Context;
use pleura::config::PleuraConfig;
use pleura::method::{LocalizeOptions, Mode, RatioSet};

/// The binary's clock, injected into the core for stage timings.
pub struct WallClock(std::time::Instant);

impl WallClock {
    #[must_use]
    pub fn new() -> Self {
        Self(std::time::Instant::now())
    }
}

impl pleura::clock::Clock for WallClock {
    fn now_s(&self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// An error with the exit code it maps to.
pub struct Failure {
    pub error: anyhow::Error,
    pub code: u8,
}

impl Failure {
    pub fn config(e: impl Into<anyhow::Error>) -> Self {
        Self {
            error: e.into(),
            code: crate::EXIT_CONFIG,
        }
    }
    pub fn data(e: impl Into<anyhow::Error>) -> Self {
        Self {
            error: e.into(),
            code: crate::EXIT_DATA,
        }
    }
    pub fn other(e: impl Into<anyhow::Error>) -> Self {
        Self {
            error: e.into(),
            code: crate::EXIT_INTERNAL,
        }
    }
}

/// The core's scene of a capture, with the cell's configured head
/// direction where the capture records none (a disagreement is logged).
pub fn scene_of(capture: &pleura_camera::Capture, cfg: &PleuraConfig) -> pleura::scene::Scene {
    let (scene, warning) = pleura::pipeline::scene_of(capture, cfg);
    if let Some(w) = warning {
        tracing::warn!("{}: {w}", capture.dir.display());
    }
    scene
}

/// A text file the user names (configuration, ratios, fault plan): a
/// regular file under the size cap, read once.
pub fn read_text_file(path: &Path, what: &str) -> anyhow::Result<String> {
    pleura_camera::read::read_text_bounded(path)
        .map_err(|e| anyhow::anyhow!("reading {what} {}: {}", path.display(), e.problem))
}

/// The configuration: the defaults, the file (if any), then the
/// environment's `PLEURA__SECTION__KEY` overrides; validated as a whole.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<PleuraConfig> {
    let env: Vec<(String, String)> = std::env::vars()
        .filter(|(k, _)| k.starts_with(pleura::config::ENV_PREFIX))
        .collect();
    let text = match path {
        Some(p) => read_text_file(p, "configuration")?,
        None => String::new(),
    };
    PleuraConfig::from_layers(&text, &env)
        .map_err(anyhow::Error::msg)
        .with_context(|| match path {
            Some(p) => format!("in {}", p.display()),
            None => "in the defaults".to_owned(),
        })
}

/// Options from config, overridden by the command line.
pub fn options(
    cfg: &PleuraConfig,
    mode: Option<Mode>,
    ratios: Option<&Path>,
) -> Result<LocalizeOptions, Failure> {
    options_with(cfg, mode, ratios, None)
}

/// [`options`], with a target-model file from the command line. The
/// configured `target_model_file` belongs to default mode: paper mode
/// leaves it alone (a file named on the command line with paper mode is
/// refused by the options' validation).
pub fn options_with(
    cfg: &PleuraConfig,
    mode: Option<Mode>,
    ratios: Option<&Path>,
    target_model: Option<&Path>,
) -> Result<LocalizeOptions, Failure> {
    let effective = mode.unwrap_or(cfg.localize.mode);
    let model_path = target_model.map(Path::to_path_buf).or_else(|| {
        (effective == Mode::Default && !cfg.localize.target_model_file.is_empty())
            .then(|| std::path::PathBuf::from(&cfg.localize.target_model_file))
    });
    let linear = match model_path {
        None => None,
        Some(p) => {
            let text = read_text_file(&p, "target-model file").map_err(Failure::config)?;
            Some(
                pleura::method::LinearModel::parse(&text)
                    .map_err(anyhow::Error::msg)
                    .with_context(|| format!("target-model file {}", p.display()))
                    .map_err(Failure::config)?,
            )
        }
    };
    let ratio_path = ratios.map(Path::to_path_buf).or_else(|| {
        (!cfg.localize.ratios_file.is_empty())
            .then(|| std::path::PathBuf::from(&cfg.localize.ratios_file))
    });
    let ratios = match ratio_path {
        None => RatioSet::REFERENCE_DEFAULT,
        Some(p) => {
            let text = read_text_file(&p, "ratios file").map_err(Failure::config)?;
            RatioSet::parse(&text)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("ratios file {}", p.display()))
                .map_err(Failure::config)?
        }
    };
    let mut cfg = cfg.clone();
    if let Some(m) = mode {
        cfg.localize.mode = m;
    }
    cfg.options(ratios, linear)
        .map_err(|e| Failure::config(anyhow::anyhow!(e)))
}
