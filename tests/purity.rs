//! The core library stays pure: the daemon's runtime and the binary's
//! crates are used only by the binary (`src/main.rs`, `src/cmd/`). A core
//! module that named them would make the core depend on an async runtime.

use std::path::Path;

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read dir") {
        let p = e.expect("entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn the_core_library_names_no_runtime_or_binary_crate() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let core: Vec<_> = files
        .iter()
        .filter(|p| !p.starts_with(src.join("cmd")) && *p != &src.join("main.rs"))
        .collect();
    assert!(
        core.len() > 40,
        "the core's modules were found: {}",
        core.len()
    );
    let mut offenders = Vec::new();
    for p in core {
        let text = std::fs::read_to_string(p).expect("read");
        for word in [
            "tokio",
            "clap::",
            "anyhow",
            "tracing_subscriber",
            "axum",
            "hyper",
            "rusqlite",
        ] {
            if text.contains(word) {
                offenders.push(format!("{} uses {word}", p.display()));
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}
