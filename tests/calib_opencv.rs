//! pleura's own hand-eye solvers (nalgebra, `pleura::calib`) against
//! OpenCV's `calibrateHandEye` (PyPI opencv-python-headless 4.10, in the
//! venv of `scripts/setup_opencv.sh`) on the same eye-to-hand samples:
//! exact data, and noisy data with every pair used as OpenCV uses them.
//! Without the venv the test skips, saying so — and fails under CI.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use pleura::calib::handeye::{difference, isometry, rows, solve, Options, Solver};
use pleura::calib::poses::{samples, Truth};

fn python() -> Option<PathBuf> {
    let venv = std::env::var_os("PLEURA_CV_VENV")
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("XDG_CACHE_HOME")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
                .map(|c| c.join("pleura/cv-venv"))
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
    let ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "0" && v != "false");
    assert!(
        !ci,
        "{} missing under CI: run scripts/setup_opencv.sh",
        py.display()
    );
    eprintln!(
        "SKIPPED: {} not found (scripts/setup_opencv.sh makes it)",
        py.display()
    );
    None
}

fn opencv(py: &PathBuf, s: &[pleura::calib::handeye::Sample]) -> serde_json::Value {
    let input = serde_json::json!({
        "samples": s.iter().map(|x| serde_json::json!({
            "base_from_gripper": rows(&x.base_from_gripper),
            "camera_from_tag": rows(&x.camera_from_tag),
        })).collect::<Vec<_>>()
    });
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/opencv_handeye.py");
    let mut child = Command::new(py)
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python runs");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(input.to_string().as_bytes())
        .expect("write");
    let out = child.wait_with_output().expect("output");
    assert!(out.status.success());
    serde_json::from_slice(&out.stdout).expect("json")
}

fn matrix(v: &serde_json::Value) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| v[r][c].as_f64().expect("number")))
}

#[test]
fn our_solvers_agree_with_opencv_calibrate_hand_eye() {
    let Some(py) = python() else { return };
    let t = Truth::reference_like();
    // Exact data: both recover the truth, so they agree to rounding.
    // Noisy data (0.5 mm, 0.1°): every pair used, as OpenCV does.
    for (noise_mm, noise_deg, tol_mm, tol_deg, seed) in
        [(0.0, 0.0, 1e-6, 1e-6, 11), (0.5, 0.1, 1e-6, 1e-6, 12)]
    {
        // OpenCV's Tsai takes each motion's rotation as the quaternion of
        // Shepperd's largest-element branch without fixing its sign: past
        // 120° (trace ≤ 0) that quaternion may be −q, and its modified
        // Rodrigues vector flips, so pairs that turn that far enter its
        // system with a sign ours (angle in [0, π]) does not have. On data
        // whose motions all turn less than that the two are the same
        // computation; keep those samples.
        let pool = samples(&t, 80, 35.0, noise_mm, noise_deg, seed);
        let mut s: Vec<pleura::calib::handeye::Sample> = Vec::new();
        for c in pool {
            let turn = |a: &pleura::calib::handeye::Sample| {
                (c.base_from_gripper.rotation * a.base_from_gripper.rotation.inverse())
                    .angle()
                    .to_degrees()
                    .max(
                        (c.camera_from_tag.rotation * a.camera_from_tag.rotation.inverse())
                            .angle()
                            .to_degrees(),
                    )
            };
            if s.len() < 25 && s.iter().all(|a| turn(a) < 110.0) {
                s.push(c);
            }
        }
        assert_eq!(s.len(), 25);
        let cv = opencv(&py, &s);
        let opts = Options {
            min_pair_rotation_deg: 0.0,
            ..Options::default()
        };
        for solver in Solver::ALL {
            let ours = solve(&s, solver, &opts).expect("solves").base_from_camera;
            let theirs = isometry(&matrix(&cv[solver.name()]));
            let (dt, dr) = difference(&ours, &theirs);
            let (et, er) = difference(&ours, &t.base_from_camera);
            let (ct, cr) = difference(&theirs, &t.base_from_camera);
            eprintln!(
                "{:<11} noise {noise_mm} mm: ours vs OpenCV {dt:.6} mm {dr:.6}°, ours vs truth {et:.4} mm {er:.4}°, OpenCV vs truth {ct:.4} mm {cr:.4}°",
                solver.name()
            );
            // OpenCV's Tsai differs from the paper's equations by a few
            // micrometres and thousandths of a degree on noisy data (its
            // least squares of the same system lands slightly elsewhere);
            // ours is checked against a numpy transcription of the paper to
            // rounding, and against OpenCV to that small margin.
            let (tol_mm, tol_deg) = if solver == Solver::Tsai && noise_mm > 0.0 {
                let numpy = isometry(&matrix(&cv["tsai_numpy"]));
                let (nt, nr) = difference(&ours, &numpy);
                eprintln!("tsai        ours vs the paper in numpy {nt:.9} mm {nr:.9}°");
                assert!(nt < 1e-6 && nr < 1e-6, "Tsai vs numpy: {nt} mm {nr}°");
                (0.05, 0.01)
            } else {
                (tol_mm, tol_deg)
            };
            assert!(
                dt < tol_mm && dr < tol_deg,
                "{solver:?} at {noise_mm} mm: {dt} mm {dr}° from OpenCV"
            );
        }
    }
}
