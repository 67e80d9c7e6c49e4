// With the `realsense` feature: tell the linker where librealsense lives at
// run time (realsense-sys links it but cannot set a search path for the
// binaries that use it), and link libpython when the librealsense found is
// the one inside PyPI's pyrealsense2 (scripts/setup_realsense.sh), whose
// Python C API symbols must then come from the process. The pleura
// package's build.rs includes this file. Without the feature: nothing.

use std::process::Command;

fn pkg_config_var(var: &str) -> Option<String> {
    let out = Command::new("pkg-config")
        .arg(format!("--variable={var}"))
        .arg("realsense2")
        .output()
        .ok()?;
    let v = String::from_utf8(out.stdout).ok()?.trim().to_owned();
    (out.status.success() && !v.is_empty()).then_some(v)
}

fn main() {
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_PATH");
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_REALSENSE").is_none() {
        return;
    }
    if let Ok(out) = Command::new("pkg-config")
        .args(["--path", "realsense2"])
        .output()
    {
        if let Ok(p) = String::from_utf8(out.stdout) {
            if !p.trim().is_empty() {
                println!("cargo:rerun-if-changed={}", p.trim());
            }
        }
    }
    // realsense-sys reports a missing librealsense itself.
    let Some(libdir) = pkg_config_var("libdir") else {
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
    if let Some(py) = pkg_config_var("pleura_needs_python") {
        if let Some(dir) = pkg_config_var("pleura_python_libdir") {
            println!("cargo:rustc-link-search=native={dir}");
        }
        println!("cargo:rustc-link-arg=-Wl,--push-state,--no-as-needed,-l{py},--pop-state");
    }
}
