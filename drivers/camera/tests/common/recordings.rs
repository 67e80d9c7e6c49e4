//! librealsense recordings of capture folders, made once per test process
//! with `scripts/make_recordings.py` in the venv of
//! `scripts/setup_realsense.sh` (pyrealsense2's software device and
//! recorder). Without that venv a test skips, saying so — but fails under
//! CI, which must run the playback tests.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

/// The checkout (the first folder up from the crate with the script; this
/// file is shared by the camera crate's and the pleura package's tests).
pub fn repo() -> PathBuf {
    let mut d = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    while !d.join("scripts/make_recordings.py").is_file() {
        assert!(
            d.pop(),
            "no scripts/make_recordings.py above {}",
            env!("CARGO_MANIFEST_DIR")
        );
    }
    d
}

pub fn torso() -> PathBuf {
    repo().join("sim-fixtures/torso-01")
}

fn ci() -> bool {
    std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "0" && v != "false")
}

/// The venv's Python, or `None` (skip) — a panic under CI.
pub fn python() -> Option<PathBuf> {
    let venv = std::env::var_os("PLEURA_RS_VENV")
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("XDG_CACHE_HOME")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
                .map(|c| c.join("pleura/rs-venv"))
        });
    // No place to look (no PLEURA_*_VENV, XDG_CACHE_HOME or HOME): the
    // same skip, said, as a missing venv — never a silent one.
    let py = venv.map_or_else(
        || PathBuf::from("<PLEURA_*_VENV, XDG_CACHE_HOME and HOME all unset>/bin/python"),
        |v| v.join("bin/python"),
    );
    if py.is_file() {
        return Some(py);
    }
    assert!(
        !ci(),
        "{} not found and CI is set: run scripts/setup_realsense.sh (the playback tests must run in CI)",
        py.display()
    );
    eprintln!(
        "SKIPPED: {} not found (scripts/setup_realsense.sh makes it)",
        py.display()
    );
    None
}

/// One set of recordings: the folder and each camera's (serial, file).
#[derive(Debug, Clone)]
pub struct Recordings {
    pub dir: PathBuf,
    pub cameras: BTreeMap<String, (String, PathBuf)>,
}

static MADE: OnceLock<Mutex<BTreeMap<String, Recordings>>> = OnceLock::new();

/// Recordings of `capture` with the script's extra `args`, made once per
/// process per key.
pub fn make(key: &str, capture: &Path, args: &[&str]) -> Option<Recordings> {
    let py = python()?;
    let made = MADE.get_or_init(|| Mutex::new(BTreeMap::new()));
    let mut g = made
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(r) = g.get(key) {
        return Some(r.clone());
    }
    let dir = std::env::temp_dir().join(format!("pleura-rec-{}-{key}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(&py)
        .arg(repo().join("scripts/make_recordings.py"))
        .arg(capture)
        .arg(&dir)
        .args(args)
        .output()
        .expect("run make_recordings.py");
    assert!(
        out.status.success(),
        "make_recordings.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let index: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("recordings.json")).expect("recordings.json"),
    )
    .expect("recordings.json parses");
    let mut cameras = BTreeMap::new();
    for c in index["cameras"].as_array().expect("cameras") {
        cameras.insert(
            c["name"].as_str().expect("name").to_owned(),
            (
                c["serial"].as_str().expect("serial").to_owned(),
                dir.join(c["file"].as_str().expect("file")),
            ),
        );
    }
    let r = Recordings { dir, cameras };
    g.insert(key.to_owned(), r.clone());
    Some(r)
}
