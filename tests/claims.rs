//! Every figure the README prints, and every row of the safety case
//! (docs/motion.md), mapped to what proves it — and checked so that the
//! map cannot go stale:
//!
//! - every README line outside code blocks that carries a figure (a number
//!   with a unit) holds at least one claim's anchor, so a figure added
//!   without its evidence fails here;
//! - every anchor is found in the README (a claim whose figure went is
//!   removed, not left behind);
//! - a claim a test asserts names the test's file, its function and the
//!   literal its assertion holds the figure by: the function must exist
//!   and the literal be in that file;
//! - a figure that is a shipped default is asserted here, on the shipped
//!   `config/pleura.toml`;
//! - a measurement (the evaluation harness, a benchmark: the brief keeps
//!   speed and accuracy figures out of timed tests) names the command that
//!   produced it, which must be printed in the README or docs/;
//! - context (the paper's result, download sizes, the suite's time) says
//!   why no test can hold it;
//! - every row of the safety case's two tables names, in its proof
//!   column, at least one test function that exists; the first is the
//!   row's test.
//!
//! `cargo test --test claims -- --nocapture` prints the map.

use std::path::{Path, PathBuf};

/// What proves a figure.
enum Evidence {
    /// A test asserts it.
    Test {
        file: &'static str,
        test: &'static str,
        /// The text its assertion holds the figure by (a constant, a
        /// bound), found in `file`.
        literal: &'static str,
    },
    /// A shipped default, asserted here on `config/pleura.toml`.
    Shipped(fn(&pleura::config::PleuraConfig)),
    /// A parameter of a model, set in code.
    Parameter {
        file: &'static str,
        literal: &'static str,
    },
    /// Measured by a command the README or docs/ print.
    Measured { command: &'static str },
    /// Not the software's behaviour: why no test holds it.
    Context(&'static str),
}

struct Claim {
    /// A substring of the README line(s) the figure stands on.
    anchor: &'static str,
    evidence: Evidence,
}

const fn test(
    anchor: &'static str,
    file: &'static str,
    t: &'static str,
    literal: &'static str,
) -> Claim {
    Claim {
        anchor,
        evidence: Evidence::Test {
            file,
            test: t,
            literal,
        },
    }
}

const fn measured(anchor: &'static str, command: &'static str) -> Claim {
    Claim {
        anchor,
        evidence: Evidence::Measured { command },
    }
}

const fn context(anchor: &'static str, why: &'static str) -> Claim {
    Claim {
        anchor,
        evidence: Evidence::Context(why),
    }
}

const fn parameter(anchor: &'static str, file: &'static str, literal: &'static str) -> Claim {
    Claim {
        anchor,
        evidence: Evidence::Parameter { file, literal },
    }
}

const fn shipped(anchor: &'static str, check: fn(&pleura::config::PleuraConfig)) -> Claim {
    Claim {
        anchor,
        evidence: Evidence::Shipped(check),
    }
}

fn approx(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs().max(1.0)
}

const EVAL_GENERAL: &str = "eval data/synth-30 --mode default --keypoints vitpose-l";
const EVAL_PAPER_POP: &str = "synth --subjects 30 --seed 11 --population paper";
const EVAL_TEST_SEED: &str =
    "pleura eval T --keypoints vitpose-l --no-fit --target-model model.json";
const BENCH_STOP: &str = "bench-stop --runs 50";
const BENCH_STOP_DAEMON: &str = "bench-stop --daemon\n--runs 40 --pages 20";
const BENCH_DAEMON: &str = "pleura bench-daemon --runs 100\n--keypoints model";
const BENCH_CALIB: &str = "pleura calibrate\nbench --samples 30";

fn claims() -> Vec<Claim> {
    vec![
        context(
            "≈ 400 MB fetched and ≈ 2 min the first time",
            "the set-up's downloads on a fresh machine (scripts/setup_models.sh)",
        ),
        context(
            "`scripts/open3d-requirements.txt`, ≈ 1.8 GB installed",
            "the Open3D venv's size on disk (scripts/setup_open3d.sh)",
        ),
        test(
            "1e-9 m (see below)",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "BEFORE_NN_M: f64 = 5e-10",
        ),
        test(
            "| triangulated keypoints | 2e-15 m",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "KEYPOINT_M: f64 = 2e-15",
        ),
        test(
            "| targets before the surface update | 5e-10 m",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "BEFORE_NN_M: f64 = 5e-10",
        ),
        test(
            "| targets after it | 5e-10 m",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "AFTER_NN_M: f64 = 5e-10",
        ),
        test(
            "| the nearest cloud point, its planar distance | 5e-10 m",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "NN_POINT_M: f64 = 5e-10",
        ),
        test(
            "| normals (signed) | 1e-5°",
            "tests/reference_fidelity.rs",
            "paper_mode_matches_reference_json",
            "NORMAL_DEG: f64 = 1e-5",
        ),
        test(
            "bounding box's corners | 5e-10 m",
            "tests/reference_fidelity.rs",
            "paper_mode_cloud_matches_the_reference_fingerprint",
            "CLOUD_M: f64 = 5e-10",
        ),
        test(
            "| cloud: sum of the sorted coordinates | 1e-8 m",
            "tests/reference_fidelity.rs",
            "paper_mode_cloud_matches_the_reference_fingerprint",
            "CLOUD_SUM_M: f64 = 1e-8",
        ),
        test(
            "matched one to one with Open3D 0.19's run beside it | 5e-7 m",
            "tests/reference_fidelity.rs",
            "paper_mode_cloud_matches_open3d_point_by_point",
            "CLOUD_POINT_M: f64 = 5e-7",
        ),
        test(
            "2.2e-10 m, the farthest 2.3e-7 m (0.23 µm)",
            "tests/reference_fidelity.rs",
            "paper_mode_cloud_matches_open3d_point_by_point",
            "CLOUD_POINT_M: f64 = 5e-7",
        ),
        test(
            "within 0.07 mm and",
            "tests/sim_fixture.rs",
            "default_mode_recovers_analytic_truth",
            "worst_mm < 0.075",
        ),
        test(
            "0.21° of the analytic truth",
            "tests/sim_fixture.rs",
            "default_mode_recovers_analytic_truth",
            "worst_deg < 0.215",
        ),
        test(
            "surface lies within 0.35 mm",
            "tests/geometry_truth.rs",
            "tilted_plane",
            "dist < 0.35e-3",
        ),
        test(
            "normals within 0.25°",
            "tests/geometry_truth.rs",
            "sphere",
            "deg < 0.25",
        ),
        parameter(
            "1 mm quantisation",
            "src/synth/render.rs",
            "quantisation to the depth unit (1 mm)",
        ),
        // The evaluation tables and what the text draws from them.
        context(
            "16.00 ± 9.79",
            "the paper's published result (Long et al., ../shared/paper)",
        ),
        measured("| pleura, `--mode paper` | 35.86", EVAL_GENERAL),
        measured("| pleura, `--mode default` | 24.94", EVAL_GENERAL),
        measured("| | position (mm) | orientation (°)", EVAL_GENERAL),
        parameter(
            "placed more than 10 mm from the true skin",
            "src/eval/mod.rs",
            "OFF_BODY_MM: f64 = 10.0",
        ),
        measured("better by 11 mm and 8°", EVAL_GENERAL),
        measured("4 of 30 T4s 0.2 m low", EVAL_GENERAL),
        measured("errors hardly change (23 mm)", EVAL_GENERAL),
        parameter(
            "168–187 cm, 50–130 kg",
            "src/synth/anatomy.rs",
            "height_m: [1.68, 1.87]",
        ),
        measured("| population | | position (mm)", EVAL_PAPER_POP),
        measured("| paper | floor (oracle) | 14.84", EVAL_PAPER_POP),
        measured("| paper | `--mode default` | 20.02", EVAL_PAPER_POP),
        measured("| paper | `--mode paper` | 29.28", EVAL_PAPER_POP),
        measured("| general | floor (oracle) | 18.24", EVAL_GENERAL),
        measured("| general | `--mode default` | 24.94", EVAL_GENERAL),
        measured("| general | `--mode paper` | 35.86", EVAL_GENERAL),
        measured(
            "the floor *is* the paper's result (14.8 mm /",
            EVAL_PAPER_POP,
        ),
        measured("5.5° against 16.0 mm / 4.4°", EVAL_PAPER_POP),
        measured("(2.1° over all placed targets", EVAL_PAPER_POP),
        measured("placement (12.8°)", EVAL_PAPER_POP),
        measured("| population (test seed) | model", EVAL_TEST_SEED),
        measured("| paper (1011) |", EVAL_TEST_SEED),
        measured("| general (1001) |", EVAL_TEST_SEED),
        measured("11.4 % below the two-ratio default mode", EVAL_TEST_SEED),
        measured("not the 20 % asked for", EVAL_TEST_SEED),
        measured("on the paper's population 11.4 %", EVAL_TEST_SEED),
        measured("1.4 mm above the paper's mean", EVAL_TEST_SEED),
        measured("normal estimation (≈ 2° at the placement)", EVAL_TEST_SEED),
        parameter(
            "within 10 px of the image's edge",
            "src/method/options.rs",
            "single_view_min_edge_px: 10.0",
        ),
        parameter(
            "a ray flatter than 60°",
            "src/method/options.rs",
            "single_view_min_ray_z: 0.5",
        ),
        measured("(−1.1 ± 5.8 mm paired)", "scripts/single_view_eval.sh SET"),
        // Pose inference.
        test(
            "13–44 px (mean 26 px)",
            "tests/pose_model.rs",
            "real_photos_shoulders_land_near_vitpose",
            "SHOULDER_BOUND_PX: f64 = 60.0",
        ),
        test(
            "the test asserts 60 px",
            "tests/pose_model.rs",
            "real_photos_shoulders_land_near_vitpose",
            "SHOULDER_BOUND_PX: f64 = 60.0",
        ),
        context(
            "on the 640 × 480 photos",
            "the real photos' size (../shared/fixtures)",
        ),
        measured(
            "gives 85–100 px",
            "pleura pose ../shared/fixtures/atp-vitpose-01",
        ),
        measured(
            "lighter BlazePose-full 200–380 px",
            "pleura pose ../shared/fixtures/atp-vitpose-01",
        ),
        measured(
            "104 ms on 2 CPU cores",
            "pleura bench-pose\n../shared/fixtures/atp-vitpose-01",
        ),
        measured(
            "(0.70× the 150 ms goal)",
            "pleura bench-pose\n../shared/fixtures/atp-vitpose-01",
        ),
        // Motion: the shipped envelope and approach.
        shipped("within 10° of −normal", |c| {
            assert!(approx(
                c.motion.envelope.cone_half_angle_rad,
                10f64.to_radians()
            ));
        }),
        shipped("≤ 0.1 m/s near the patient", |c| {
            let e = &c.motion.envelope;
            assert!(
                e.max_speed_mps <= 0.1 && e.approach_speed_mps <= 0.1 && e.retract_speed_mps <= 0.1
            );
        }),
        shipped("contact force ≤ 30 N", |c| {
            assert!(approx(c.motion.envelope.max_contact_force_n, 30.0));
        }),
        shipped("50 mm stand-off", |c| {
            assert!(approx(c.motion.approach.standoff_m, 0.05));
        }),
        shipped(
            "10 mm/s to exactly the validated deepest pose until 15 N",
            |c| {
                assert!(approx(c.motion.envelope.approach_speed_mps, 0.01));
                assert!(approx(c.motion.approach.contact_force_n, 15.0));
            },
        ),
        shipped("older than 30 s", |c| {
            assert!(approx(c.motion.approach.max_localization_age_s, 30.0));
        }),
        measured("median 0.74–1.34 ms", BENCH_STOP),
        measured("1.93–2.45 ms (0.37–0.67", BENCH_STOP),
        measured("1.06–1.18 / 1.75–1.97 ms", BENCH_STOP),
        measured("median 1.1–1.8 ms (0.6–0.9 cycles)", BENCH_STOP_DAEMON),
        measured("1.8–2.3 ms, the same with 20", BENCH_STOP_DAEMON),
        measured("3.8–5.8 ms median", BENCH_STOP_DAEMON),
        // The daemon.
        shipped("within 10 mm of where it was", |c| {
            assert!(approx(c.daemon.max_displacement_m, 0.010));
        }),
        shipped("Lines are bounded (64 KiB), clients (8)", |c| {
            assert_eq!((c.server.max_line_bytes, c.server.max_clients), (65_536, 8));
        }),
        shipped(
            "(20/s per client) limited, idle clients closed after 300 s",
            |c| {
                assert!(approx(c.server.max_requests_per_s, 20.0));
                assert!(approx(c.server.idle_timeout_s, 300.0));
            },
        ),
        context(
            "limit, and that the session and the arm agree (≈ 6 s",
            "the simulation's run time on 2 cores; no test asserts a time",
        ),
        test(
            "peaks under 512 MiB",
            "tests/daemon.rs",
            "a_seeded_soak_from_several_clients_moves_the_arm_only_on_well_formed_requests",
            "hwm_kib < 512 * 1024",
        ),
        test(
            "phases, contact, 10 Hz force",
            "tests/daemon.rs",
            "localize_move_contact_hold_retract_over_tcp",
            "about 10 Hz over the 0.3 s hold",
        ),
        measured("p50 204 ms, p99 277 ms", BENCH_DAEMON),
        measured("the 250 ms goal is met (0.82×)", BENCH_DAEMON),
        measured("264–269 ms against 224–236 ms", BENCH_DAEMON),
        measured("203 / 289 ms with the capture's keypoints", BENCH_DAEMON),
        // Cameras.
        test(
            "(within 0.5 mm of the truth, 10 µm of the original)",
            "tests/realsense_capture.rs",
            "playback_capture_command_reproduces_the_fixture_and_its_targets",
            "dist(p, q) < 1e-5",
        ),
        context(
            "Host time per view on 2 cores (`scripts/bench_cameras.sh`, two 640 × 480",
            "the recordings' image size and the machine's cores: what the benchmark ran on",
        ),
        measured("3.6 ms raw, 10.6 ms aligned", "scripts/bench_cameras.sh"),
        measured("15.6 ms with a 5-frame median", "scripts/bench_cameras.sh"),
        // Calibration.
        measured("tagStandard41h12 72 mm, a D415-like", BENCH_CALIB),
        measured("| 0 px | 2.40 mm", BENCH_CALIB),
        measured("| 0.3 px | 13.2 mm", BENCH_CALIB),
        measured("| 1 px | 39.2 mm", BENCH_CALIB),
        measured("fixes its tilt poorly in one image (~0.2°", BENCH_CALIB),
        measured("from corners within 0.03 px", BENCH_CALIB),
        test(
            "cameras within 1 mm / 0.1°",
            "tests/calibrate.rs",
            "calibrate_run_on_the_simulated_cell_gives_a_calibration_that_places_the_same_targets",
            "mm < 1.0 && deg < 0.1",
        ),
        test(
            "within 2 mm of those of the true calibration",
            "tests/calibrate.rs",
            "calibrate_run_on_the_simulated_cell_gives_a_calibration_that_places_the_same_targets",
            "d < 2e-3",
        ),
        // Speed and memory: benchmarks, never timed tests.
        measured("default mode **33–41 ms median**", "`pleura bench`"),
        measured("110–127 ms for the whole region", "`pleura bench`"),
        measured(
            "mode (whole scene, as the reference) 550–580 ms",
            "`pleura bench`",
        ),
        measured("made 16–19 % faster on 2026-12-17", "`pleura bench`"),
        measured("best 33.0 ms, 40 alternated processes", "`pleura bench`"),
        measured("instructions), 32 MiB peak", "`pleura bench`"),
        measured(
            "10.5 s, so default mode (40.4 ms)",
            "scripts/bench_reference.py",
        ),
        measured(
            "**15×** — past the 100× and 10× goals",
            "scripts/bench_reference.py",
        ),
        measured(
            "stored ≈ 3.5 s for the reference (87× and 5×",
            "scripts/bench_reference.py",
        ),
        measured("goal's \"≈ 35 ms quiet\"", "scripts/bench_reference.py"),
        measured("(60 captures, 240 images) in ≈ 32 s", "pleura synth"),
        measured("takes ≈ 13 s in default mode, ≈ 2.5 min", "pleura eval"),
        measured("**220 s, 3.7× the", "pleura bench-eval --subjects 300"),
        measured(
            "60 s goal — not met** (rendering depth 0.39 s",
            "pleura bench-eval --subjects 300",
        ),
        measured(
            "fit + leave-one-out 1.8 s; 1.6 GiB peak; 413 s",
            "pleura bench-eval --subjects 300",
        ),
        measured("needs 117 s on 2 cores", "pleura bench-eval --subjects 300"),
        // Tests.
        context(
            "(≈ 15 min on 2 cores)",
            "the suite's run time on CI's 2 cores; no test asserts a time",
        ),
        context(
            "(`tests/fuzz/`, ≈ 50 s;",
            "the harness's run time on 2 cores; no test asserts a time",
        ),
        test(
            "within 60 s and 2 GiB",
            "tests/fuzz/runner.rs",
            "run",
            "RSS_CAP_KIB: u64 = 2 << 20",
        ),
    ]
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A figure: a number with a unit (what a reader takes as a claim).
fn has_figure(line: &str) -> bool {
    const UNITS: [&str; 22] = [
        "mm", "°", "ms", "m/s²", "m/s", "m", "%", "s", "N", "Hz", "MiB", "GiB", "KiB", "px", "×",
        "min", "µs", "kN/m", "cm", "kg", "MB", "GB",
    ];
    let chars: Vec<char> = line.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        let starts = chars[i].is_ascii_digit()
            && (i == 0
                || !(chars[i - 1].is_alphanumeric() || chars[i - 1] == '.' || chars[i - 1] == '_'));
        if !starts {
            i += 1;
            continue;
        }
        let mut j = i;
        while j < chars.len()
            && (chars[j].is_ascii_digit()
                || chars[j] == '.'
                || chars[j] == ','
                || chars[j] == 'e'
                || chars[j] == '-')
        {
            j += 1;
        }
        let rest: String = chars[j..].iter().collect();
        let rest = rest.strip_prefix(' ').unwrap_or(&rest);
        for u in UNITS {
            if let Some(after) = rest.strip_prefix(u) {
                if !after.chars().next().is_some_and(char::is_alphanumeric) {
                    return true;
                }
            }
        }
        i = j.max(i + 1);
    }
    false
}

/// README lines outside code blocks that carry a figure (1-based numbers).
fn figure_lines(readme: &str) -> Vec<(usize, &str)> {
    let mut inside = false;
    let mut out = Vec::new();
    for (i, l) in readme.lines().enumerate() {
        if l.starts_with("```") {
            inside = !inside;
            continue;
        }
        if !inside && has_figure(l) {
            out.push((i + 1, l));
        }
    }
    out
}

/// Every Rust source file of the workspace.
fn rust_sources() -> Vec<(PathBuf, String)> {
    fn walk(d: &Path, out: &mut Vec<(PathBuf, String)>) {
        for e in std::fs::read_dir(d).expect("dir").flatten() {
            let p = e.path();
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if p.is_dir() {
                if !name.starts_with('.') && name != "target" {
                    walk(&p, out);
                }
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push((p.clone(), read(&p)));
            }
        }
    }
    let mut out = Vec::new();
    for d in ["src", "tests", "drivers", "envelope"] {
        walk(&repo().join(d), &mut out);
    }
    out
}

fn defines_fn(text: &str, name: &str) -> bool {
    text.contains(&format!("fn {name}("))
}

#[test]
fn every_readme_figure_has_its_evidence() {
    let readme = read(&repo().join("README.md"));
    // Joined lines too: an anchor may run over a line break.
    let docs: String = std::fs::read_dir(repo().join("docs"))
        .expect("docs")
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "md"))
        .map(|e| read(&e.path()))
        .collect::<Vec<_>>()
        .join("\n");
    let cfg = pleura::config::PleuraConfig::from_toml(&read(&repo().join("config/pleura.toml")))
        .expect("the shipped configuration");
    let claims = claims();
    let mut problems = Vec::new();
    for c in &claims {
        if !readme.contains(c.anchor) {
            problems.push(format!("claim {:?}: no longer in the README", c.anchor));
            continue;
        }
        let what = match &c.evidence {
            Evidence::Test {
                file,
                test,
                literal,
            } => {
                let text = read(&repo().join(file));
                if !defines_fn(&text, test) {
                    problems.push(format!("claim {:?}: {file} has no fn {test}", c.anchor));
                }
                if !text.contains(literal) {
                    problems.push(format!(
                        "claim {:?}: {file} does not hold {literal:?}",
                        c.anchor
                    ));
                }
                format!("test {file} {test} ({literal})")
            }
            Evidence::Shipped(check) => {
                check(&cfg);
                "shipped default, asserted here on config/pleura.toml".to_owned()
            }
            Evidence::Parameter { file, literal } => {
                if !read(&repo().join(file)).contains(literal) {
                    problems.push(format!(
                        "claim {:?}: {file} does not set {literal:?}",
                        c.anchor
                    ));
                }
                format!("parameter {file} ({literal})")
            }
            Evidence::Measured { command } => {
                if !readme.contains(command) && !docs.contains(command) {
                    problems.push(format!(
                        "claim {:?}: its command {command:?} is printed nowhere",
                        c.anchor
                    ));
                }
                format!("measured: {}", command.replace('\n', " "))
            }
            Evidence::Context(why) => format!("context: {why}"),
        };
        eprintln!("{:<60} {what}", c.anchor.replace('\n', " "));
    }
    let lines = figure_lines(&readme);
    for (n, l) in &lines {
        if !claims
            .iter()
            .any(|c| l.contains(c.anchor) || multi_line_anchor_covers(&readme, c.anchor, *n))
        {
            problems.push(format!("README line {n} has a figure no claim covers: {l}"));
        }
    }
    assert!(
        lines.len() > 80,
        "{} figure lines: the scan is broken",
        lines.len()
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// An anchor that runs over line breaks covers each line it spans.
fn multi_line_anchor_covers(readme: &str, anchor: &str, line: usize) -> bool {
    if !anchor.contains('\n') {
        return false;
    }
    let Some(at) = readme.find(anchor) else {
        return false;
    };
    let first = readme[..at].matches('\n').count() + 1;
    let last = first + anchor.matches('\n').count();
    (first..=last).contains(&line)
}

/// The rows of the safety case's tables in docs/motion.md: `(table, row,
/// proof column)`.
fn safety_rows(motion: &str) -> Vec<(String, String, String)> {
    let mut rows = Vec::new();
    let mut table = None;
    for l in motion.lines() {
        if l.starts_with("| # | Hazard") {
            table = Some(l.to_owned());
            continue;
        }
        if !l.starts_with('|') {
            table = None;
            continue;
        }
        let Some(t) = &table else { continue };
        if l.starts_with("|---") {
            continue;
        }
        let cells: Vec<&str> = l.trim_matches('|').split(" | ").collect();
        if cells.len() < 4 {
            continue;
        }
        rows.push((
            t.clone(),
            cells[0].trim().to_owned(),
            cells[cells.len() - 1].to_owned(),
        ));
    }
    rows
}

/// The backticked names in a proof that look like test functions (two
/// underscores or more; a trailing `…` abbreviates).
fn named_tests(proof: &str) -> Vec<String> {
    proof
        .split('`')
        .skip(1)
        .step_by(2)
        .filter(|t| {
            let t = t.trim_end_matches('…');
            t.matches('_').count() >= 2
                && t.chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        })
        .map(str::to_owned)
        .collect()
}

#[test]
fn every_safety_case_row_names_a_test_that_exists() {
    let motion = read(&repo().join("docs/motion.md"));
    let rows = safety_rows(&motion);
    // Issue 10's table (nine rows and two unnumbered) and issue 29's (13).
    assert!(
        rows.len() >= 24,
        "{} safety rows found: the parse is broken",
        rows.len()
    );
    let sources = rust_sources();
    let exists = |name: &str| {
        if let Some(prefix) = name.strip_suffix('…') {
            sources
                .iter()
                .any(|(_, t)| t.contains(&format!("fn {prefix}")))
        } else {
            sources.iter().any(|(_, t)| defines_fn(t, name))
        }
    };
    // A test file or module named beside its tests (`motion_ur`,
    // `ur_rtde_fake`): a name, not a test.
    let is_file = |name: &str| {
        sources
            .iter()
            .any(|(p, _)| p.file_stem().is_some_and(|s| s == name))
    };
    // `compile_fail` doc tests named by the files that hold them.
    let doc_tests = |proof: &str| -> Vec<String> {
        if !proof.contains("`compile_fail` doc tests in") {
            return Vec::new();
        }
        proof
            .split('`')
            .skip(1)
            .step_by(2)
            .filter(|t| Path::new(t).extension().is_some_and(|x| x == "rs"))
            .filter(|f| read(&repo().join(f)).contains("```compile_fail"))
            .map(|f| format!("compile_fail doc test in {f}"))
            .collect()
    };
    let mut problems = Vec::new();
    for (table, row, proof) in &rows {
        let issue = table
            .split("issue ")
            .nth(1)
            .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
            .unwrap_or("?");
        let named = named_tests(proof);
        let missing: Vec<&String> = named.iter().filter(|n| !exists(n) && !is_file(n)).collect();
        if !missing.is_empty() {
            problems.push(format!("issue {issue} row {row}: no such test {missing:?}"));
        }
        let found: Vec<String> = doc_tests(proof)
            .into_iter()
            .chain(named.iter().filter(|n| exists(n)).cloned())
            .collect();
        match found.first() {
            Some(first) => eprintln!("safety case, issue {issue} row {row:>2}: {first}"),
            None => problems.push(format!("issue {issue} row {row}: names no test: {proof}")),
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
