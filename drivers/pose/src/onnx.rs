//! The ONNX Runtime estimator: a session per configured model, run through
//! [`crate::pipeline`]. ONNX Runtime is loaded at run time (`ort`'s
//! `load-dynamic`) from the `libonnxruntime.so.1.*` the set-up script
//! installs; nothing is linked or downloaded at build time.
//!
//! Execution providers: CPU unless CUDA is asked for. With `load-dynamic`
//! a CPU-only runtime silently ignores CUDA, so the provider that really
//! runs is found out here (is the provider compiled in? did it register?)
//! and logged loudly, and reported with every result.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::execution_providers::{CUDAExecutionProvider, ExecutionProvider};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use crate::pipeline::{self, Engine};
pub use crate::spec::Provider;
use crate::spec::{ModelSpec, Output};
use crate::{PersonHint, PoseError, PoseEstimator, PoseResult, RgbImage};

/// How sessions are made.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeOptions {
    /// `libonnxruntime.so.1.*`.
    pub library: PathBuf,
    pub provider: Provider,
    /// Intra-op threads per session.
    pub threads: usize,
    pub cuda_device: i32,
}

static RUNTIME: OnceLock<Result<String, PoseError>> = OnceLock::new();

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_string()))
        .unwrap_or_else(|| "unknown failure".into())
}

/// Load ONNX Runtime from `library` (once per process; later calls return
/// the first outcome). Returns the runtime's version.
pub fn init_runtime(library: &Path) -> Result<String, PoseError> {
    RUNTIME
        .get_or_init(|| {
            let path = library.display().to_string();
            let err = |reason: String| PoseError::Runtime {
                path: path.clone(),
                reason,
            };
            if !library.is_file() {
                return Err(err(
                    "no such file (scripts/setup_models.sh installs it; or set pose.onnxruntime)"
                        .into(),
                ));
            }
            // `ort` panics when the library cannot be opened or is too old;
            // the panic becomes this error (the default hook's backtrace is
            // silenced for the once-per-process load).
            let lib = library.to_path_buf();
            let hook = std::panic::take_hook();
            std::panic::set_hook(Box::new(|_| {}));
            let r = catch_unwind(AssertUnwindSafe(move || {
                let committed = ort::init_from(lib.display().to_string())
                    .with_name("pleura")
                    .commit();
                committed.map(|_| {
                    ort::info()
                        .split(',')
                        .next()
                        .unwrap_or_default()
                        .trim()
                        .to_string()
                })
            }));
            std::panic::set_hook(hook);
            match r {
                Ok(Ok(v)) => {
                    tracing::info!(library = %path, version = %v, "ONNX Runtime loaded");
                    Ok(v)
                }
                Ok(Err(e)) => Err(err(e.to_string())),
                Err(p) => Err(err(panic_text(&*p))),
            }
        })
        .clone()
}

/// The model directory when none is configured: `$PLEURA_MODEL_DIR`, else
/// the installed package's (`<prefix>/lib/pleura/models` beside a binary in
/// `<prefix>/bin`, scripts/package.sh), else `$XDG_CACHE_HOME/pleura/models`,
/// else `~/.cache/pleura/models` (where `scripts/setup_models.sh` builds them).
#[must_use]
pub fn default_model_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("PLEURA_MODEL_DIR").filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    if let Some(d) = installed("models") {
        return d;
    }
    std::env::var_os("XDG_CACHE_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"))
        .join("pleura")
        .join("models")
}

/// `<prefix>/lib/pleura/<name>` when the running binary is
/// `<prefix>/bin/pleura` and that directory exists: the Debian package's
/// layout (scripts/package.sh).
#[must_use]
pub fn installed(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let bin = exe.parent()?;
    if bin.file_name()? != "bin" {
        return None;
    }
    let d = bin.parent()?.join("lib/pleura").join(name);
    d.is_dir().then_some(d)
}

/// The ONNX Runtime library named by `<dir>/manifest.json` (a relative
/// name is relative to `dir`, as the package writes it).
pub fn library_from_manifest(dir: &Path) -> Result<PathBuf, PoseError> {
    let manifest = dir.join("manifest.json");
    let err = |reason: String| PoseError::Runtime {
        path: manifest.display().to_string(),
        reason,
    };
    let text = std::fs::read_to_string(&manifest).map_err(|e| {
        err(format!(
            "{e}; run scripts/setup_models.sh (or set pose.onnxruntime)"
        ))
    })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err(format!("not JSON: {e}")))?;
    v["onnxruntime_library"]
        .as_str()
        .map(|p| dir.join(p))
        .ok_or_else(|| err("no onnxruntime_library entry".into()))
}

/// One model's ONNX Runtime session.
pub struct OnnxEstimator {
    spec: ModelSpec,
    session: Session,
    input_name: String,
    provider: String,
}

fn model_err(spec: &ModelSpec, path: &Path, reason: &dyn std::fmt::Display) -> PoseError {
    PoseError::ModelFile {
        model: spec.name.clone(),
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

/// The model file of `spec`: absolute, or relative to `model_dir`.
#[must_use]
pub fn model_path(spec: &ModelSpec, model_dir: &Path) -> PathBuf {
    let p = Path::new(&spec.path);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        model_dir.join(p)
    }
}

impl OnnxEstimator {
    /// Open `spec`'s model and check its input against the configuration.
    pub fn load(
        spec: &ModelSpec,
        model_dir: &Path,
        opts: &RuntimeOptions,
    ) -> Result<Self, PoseError> {
        spec.validate()?;
        let path = model_path(spec, model_dir);
        if !path.is_file() {
            return Err(model_err(
                spec,
                &path,
                &"no such file (scripts/setup_models.sh builds the embedded models)",
            ));
        }
        init_runtime(&opts.library)?;
        let ort_err = |e: ort::Error| model_err(spec, &path, &e);
        let mut builder = Session::builder()
            .and_then(|b| b.with_optimization_level(GraphOptimizationLevel::Level3))
            .and_then(|b| b.with_intra_threads(opts.threads.max(1)))
            .map_err(ort_err)?;
        let provider = match opts.provider {
            Provider::Cpu => "CPU".to_string(),
            Provider::Cuda => {
                let cuda = CUDAExecutionProvider::default().with_device_id(opts.cuda_device);
                if let Ok(true) = cuda.is_available() {
                    match cuda.register(&mut builder) {
                        Ok(()) => "CUDA".to_string(),
                        Err(e) => {
                            tracing::warn!(model = %spec.name, "CUDA was asked for but did not register ({e}): RUNNING ON CPU");
                            "CPU (CUDA failed to register)".to_string()
                        }
                    }
                } else {
                    tracing::warn!(
                        model = %spec.name,
                        "CUDA was asked for but this ONNX Runtime has no CUDA provider (install the onnxruntime-gpu wheel): RUNNING ON CPU"
                    );
                    "CPU (no CUDA in this ONNX Runtime)".to_string()
                }
            }
        };
        let session = builder.commit_from_file(&path).map_err(ort_err)?;
        let input = session
            .inputs
            .first()
            .ok_or_else(|| model_err(spec, &path, &"the model has no input"))?;
        let want = spec.input_shape();
        let got: Vec<i64> = match &input.input_type {
            ValueType::Tensor { shape, .. } => shape.iter().copied().collect(),
            other => {
                return Err(model_err(
                    spec,
                    &path,
                    &format!("input is not a tensor: {other:?}"),
                ))
            }
        };
        let fits = got.len() == want.len() && got.iter().zip(&want).all(|(g, w)| *g < 0 || g == w);
        if !fits {
            return Err(PoseError::InputShape {
                model: spec.name.clone(),
                name: input.name.clone(),
                got,
                want,
            });
        }
        tracing::info!(
            model = %spec.name,
            path = %path.display(),
            provider = %provider,
            threads = opts.threads,
            "pose model loaded; execution provider: {provider}"
        );
        Ok(Self {
            spec: spec.clone(),
            input_name: input.name.clone(),
            session,
            provider,
        })
    }

    /// The model's configuration.
    #[must_use]
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }
}

struct SessionEngine<'a> {
    session: &'a mut Session,
    input_name: &'a str,
    shape: Vec<i64>,
    model: &'a str,
    provider: &'a str,
}

impl Engine for SessionEngine<'_> {
    fn run(&mut self, input: Vec<f32>) -> Result<Vec<Output>, PoseError> {
        let fail = |e: ort::Error| PoseError::Inference {
            model: self.model.into(),
            reason: e.to_string(),
        };
        let tensor = Tensor::from_array((self.shape.clone(), input)).map_err(fail)?;
        let outputs = self
            .session
            .run(ort::inputs![self.input_name => tensor])
            .map_err(fail)?;
        let mut out = Vec::new();
        for (name, value) in &outputs {
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(fail)?;
            out.push(Output {
                name: name.to_string(),
                shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                data: data.to_vec(),
            });
        }
        Ok(out)
    }

    fn provider(&self) -> &str {
        self.provider
    }
}

impl PoseEstimator for OnnxEstimator {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn estimate(
        &mut self,
        image: RgbImage<'_>,
        hint: &PersonHint,
    ) -> Result<PoseResult, PoseError> {
        let shape = self.spec.input_shape();
        let mut engine = SessionEngine {
            session: &mut self.session,
            input_name: &self.input_name,
            shape,
            model: &self.spec.name,
            provider: &self.provider,
        };
        pipeline::estimate(&mut engine, &self.spec, image, hint)
    }
}
