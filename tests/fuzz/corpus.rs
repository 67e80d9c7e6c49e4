//! The corpus the mutations start from, generated at the start of a run
//! (nothing of it is committed): the project's own capture
//! (`sim-fixtures/torso-01`), two synthetic subjects in both postures
//! (`pleura synth`), ratios fitted on them (`pleura fit`), the shipped
//! configuration, a fault plan using every key, and, where `../shared` is
//! there, a copy of one real capture (read, never committed).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub struct Corpus {
    pub root: PathBuf,
    /// A capture folder with keypoints.json and truth.json.
    pub capture: PathBuf,
    /// A folder of four capture folders (2 subjects × front, side).
    pub synth: PathBuf,
    pub config: String,
    pub ratios: String,
    /// A target-model file whose every group reads both features.
    pub target_model: String,
    pub fault_plan: String,
    /// A real capture (JPEG colour) where `../shared` has it.
    pub real: Option<PathBuf>,
}

/// A fault plan that sets every key.
const FAULT_PLAN: &str = r#"refuse_connect = false
refuse_program = false
disconnect_at_s = 5.0
online_again_at_s = 6.0
stream_stops_at_s = 7.0
protective_stop_at_s = 8.0
emergency_stop_at_s = 9.0
stop_fault = "ignore"
halt_fails = false
progress_delay_s = 0.05

[contact]
surface_point = [0.3, 0.1, 0.05]
normal = [0.0, 0.0, 1.0]
stiffness_n_per_m = 25000.0
"#;

pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("create dir");
    for e in std::fs::read_dir(from).expect("read dir") {
        let e = e.expect("dir entry");
        let t = to.join(e.file_name());
        if e.file_type().expect("file type").is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).expect("copy");
        }
    }
}

fn pleura(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_pleura"))
        .args(args)
        .output()
        .expect("run pleura");
    assert!(
        out.status.success(),
        "corpus: pleura {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn build() -> Corpus {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fuzz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).expect("corpus dir");
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let capture = root.join("torso-01");
    copy_dir(&manifest.join("sim-fixtures/torso-01"), &capture);
    let synth = root.join("synth");
    pleura(&[
        "synth",
        "--subjects",
        "2",
        "--seed",
        "9",
        "--out",
        &synth.to_string_lossy(),
    ]);
    let ratios_path = root.join("ratios.json");
    pleura(&[
        "fit",
        &synth.to_string_lossy(),
        "--out",
        &ratios_path.to_string_lossy(),
    ]);
    let real = crate::common::shared_fixture("atp-vitpose-01").map(|src| {
        let dst = root.join("atp-vitpose-01");
        copy_dir(&src, &dst);
        dst
    });
    Corpus {
        config: std::fs::read_to_string(manifest.join("config/pleura.toml")).expect("config"),
        ratios: std::fs::read_to_string(&ratios_path).expect("ratios"),
        target_model: target_model(),
        fault_plan: FAULT_PLAN.to_owned(),
        capture,
        synth,
        real,
        root,
    }
}

/// The corpus, built once per run and shared by every sweep.
pub fn corpus() -> &'static Corpus {
    static C: OnceLock<Corpus> = OnceLock::new();
    C.get_or_init(build)
}

/// A target model whose every group uses every feature (so that every
/// field of the file is read).
fn target_model() -> String {
    use pleura::method::model::LinearTarget;
    let g = |x1: f64, x2: f64| LinearTarget {
        used: [true, true, true],
        mean: [0.85, 0.65, 0.55],
        scale: [0.08, 0.06, 0.05],
        min: [0.6, 0.45, 0.4],
        max: [1.1, 0.9, 0.7],
        x1: [x1, 0.01, -0.01, 0.005],
        x2: [x2, 0.02, 0.01, -0.005],
        lambda: 0.1,
    };
    pleura::method::LinearModel {
        t1: g(0.3, 0.1),
        t2: g(0.3, 0.55),
        t4: g(0.35, 0.035),
    }
    .to_json()
}
