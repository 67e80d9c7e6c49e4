//! Loading an evaluation set: every capture folder under a directory that
//! has `truth.json`, prepared once. A capture that cannot be used is
//! skipped with its reason; the rest go on.

use std::path::{Path, PathBuf};

use pleura::eval::{prepare_case, Case};
use pleura::ingest::scene_from_capture;
use pleura::method::LocalizeOptions;

use super::Failure;

/// What `fit` and `eval` share on the command line.
#[derive(clap::Args)]
pub struct SetArgs {
    /// Folder of capture folders with truth.json (e.g. from `pleura synth`).
    pub dir: PathBuf,
    /// `default` or `paper`.
    #[arg(long)]
    pub mode: Option<pleura::method::Mode>,
    /// Keypoint set: reads `keypoints-<NAME>.json` instead of `keypoints.json`.
    #[arg(long)]
    pub keypoints: Option<String>,
    /// Side-model solver: `sgd` (the paper) or `lm`; default by mode.
    #[arg(long)]
    pub side_solver: Option<pleura::eval::SideSolver>,
    /// Target model: `ratios` (the paper's two per target) or `linear`
    /// (default mode: past two ratios, docs/evaluation.md).
    #[arg(long, default_value = "ratios")]
    pub model_kind: pleura::eval::ModelKind,
}

impl SetArgs {
    /// Refuse the linear model in paper mode (paper mode is the paper's method).
    pub fn check_model(&self, mode: pleura::method::Mode) -> Result<(), Failure> {
        if self.model_kind == pleura::eval::ModelKind::Linear && mode == pleura::method::Mode::Paper
        {
            return Err(Failure::config(anyhow::anyhow!(
                "--model-kind linear is default mode's: paper mode places targets with the paper's two ratios"
            )));
        }
        Ok(())
    }
}

/// The usable cases and the skipped ones with why.
pub struct Loaded {
    pub cases: Vec<Case>,
    pub skipped: Vec<(String, String)>,
}

/// A folder with any of a capture's files (so a broken capture is
/// reported, while output folders such as `eval-*` are left alone).
fn looks_like_capture(p: &Path) -> bool {
    std::fs::read_dir(p).is_ok_and(|rd| {
        rd.filter_map(Result::ok).any(|e| {
            let n = e.file_name().to_string_lossy().to_ascii_lowercase();
            n == "capture.json"
                || n == "truth.json"
                || (n.starts_with("keypoints")
                    && Path::new(&n)
                        .extension()
                        .is_some_and(|x| x.eq_ignore_ascii_case("json")))
                || n.contains("_depth.")
                || n.contains("_color.")
        })
    })
}

/// Capture folders: `dir` itself if it has `capture.json`, else its
/// sub-folders that hold capture files (a broken one is reported).
pub fn capture_dirs(dir: &Path) -> Result<Vec<PathBuf>, Failure> {
    if dir.join("capture.json").is_file() {
        return Ok(vec![dir.to_path_buf()]);
    }
    let rd = std::fs::read_dir(dir)
        .map_err(|e| Failure::data(anyhow::anyhow!("cannot read {}: {e}", dir.display())))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir() && looks_like_capture(p))
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(Failure::data(anyhow::anyhow!(
            "{} holds no capture folders",
            dir.display()
        )));
    }
    Ok(out)
}

fn load_one(
    path: &Path,
    keypoints: Option<&str>,
    opts: &LocalizeOptions,
    click_noise_px: f64,
    cell: &pleura::config::CellConfig,
) -> Result<Case, String> {
    let mut cap = pleura_camera::read_capture(path).map_err(|e| e.to_string())?;
    let Some(truth) = cap.truth.take() else {
        return Err("no truth.json: nothing to score against".to_owned());
    };
    if let Some(key) = keypoints {
        let names: Vec<String> = cap.meta.cameras.iter().map(|c| c.name.clone()).collect();
        cap.keypoints = Some(
            pleura_camera::read_keypoints_named(path, key, &names).map_err(|e| e.to_string())?,
        );
    }
    let mut scene = scene_from_capture(&cap);
    if let Some(w) = cell.apply(&mut scene) {
        tracing::warn!("{}: {w}", path.display());
    }
    let id = path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    prepare_case(&id, &scene, truth, opts, click_noise_px).map_err(|e| e.to_string())
}

/// Load and prepare every capture under `dir`, in parallel (one capture
/// per worker).
pub fn load(
    dir: &Path,
    keypoints: Option<&str>,
    opts: &LocalizeOptions,
    click_noise_px: f64,
    cell: &pleura::config::CellConfig,
) -> Result<Loaded, Failure> {
    let dirs = capture_dirs(dir)?;
    let mut single = *opts;
    single.threads = 1;
    let results = super::pool::run_indexed("prepare", dirs.len(), opts.threads, |i| {
        load_one(&dirs[i], keypoints, &single, click_noise_px, cell)
    });
    let mut loaded = Loaded {
        cases: Vec::new(),
        skipped: Vec::new(),
    };
    for (d, r) in dirs.iter().zip(results) {
        match r {
            Ok(c) => loaded.cases.push(c),
            Err(e) => {
                tracing::warn!(capture = %d.display(), "skipped: {e}");
                loaded.skipped.push((d.display().to_string(), e));
            }
        }
    }
    Ok(loaded)
}
