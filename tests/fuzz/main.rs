//! The fuzz harness: bounded and seeded, run by `cargo test` (about two
//! minutes on two cores). Every field of every input file is mutated in
//! turn (deleted, nested deep, retyped, pushed to an edge value), and each
//! file is also mutated byte by byte (truncated, bit-flipped, spliced; a
//! PNG's header rewritten with a valid CRC); special files (a FIFO,
//! `/dev/zero`, a directory) stand in for each file, and every numeric
//! argument gets values it must refuse. Each case runs the real binary
//! (`localize`, `pose`, `fit`, `eval`, `synth`, `sim-ur`) under a watchdog
//! and must end with a documented exit code, no panic, no signal, within
//! 60 s and 2 GiB; an error exit names its cause. Where the answer can be
//! checked it is: a changed PNG or a truncated image is an error, never a
//! result; `localize --json`'s exit code agrees with its targets and every
//! usable target is finite with a unit normal. The fake controller's ports
//! are fuzzed in `drivers/robot/tests/fuzz_fake.rs`.
//!
//! `PLEURA_FUZZ_SEED` (default 1) picks the mutations, `PLEURA_FUZZ_ROUNDS`
//! (default 1) runs every sweep again with the following seeds. A failing
//! case keeps its input under `target/tmp/fuzz-failures/<sweep>-s<seed>-<index>/`
//! with `case.txt` (the command, the mutation, the outcome).

#[path = "../common/mod.rs"]
mod common;
mod corpus;
mod mutate;
mod runner;

use std::path::{Path, PathBuf};

use corpus::{copy_dir, corpus};
use mutate::{
    json_fields, mutate_bytes, mutate_json_at, mutate_png_header, mutate_toml_at, toml_fields, Rng,
};
use runner::Outcome;

/// `localize`: done, refused, bad configuration / ratios, bad data.
const LOCALIZE: &[i32] = &[0, 3, 64, 65];
/// A capture's data files through `localize`: never a configuration error.
const LOCALIZE_DATA: &[i32] = &[0, 3, 65];
/// `pose`: found, no person, bad data.
const POSE_DATA: &[i32] = &[0, 3, 65];
/// `fit` and `eval` on mutated data.
const FIT_EVAL_DATA: &[i32] = &[0, 65];
/// Byte-level cases per file and round.
const BYTE_CASES: u64 = 8;

fn seeds() -> Vec<u64> {
    let seed = std::env::var("PLEURA_FUZZ_SEED")
        .ok()
        .map_or(1, |s| s.parse().expect("PLEURA_FUZZ_SEED: an integer"));
    let rounds = std::env::var("PLEURA_FUZZ_ROUNDS")
        .ok()
        .map_or(1, |s| s.parse().expect("PLEURA_FUZZ_ROUNDS: an integer"));
    (seed..seed + rounds).collect()
}

fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| (*s).to_owned()).collect()
}

/// One sweep: its cases, their folders and the failures collected.
struct Sweep {
    name: &'static str,
    dir: PathBuf,
    /// The fewest cases a round of this sweep must run: a sweep whose
    /// corpus shrank (a field list come back empty, a loop cut short)
    /// fails instead of passing on nothing.
    min_per_round: usize,
    cases: usize,
    slowest_s: f64,
    peak_kib: u64,
    failures: Vec<String>,
}

impl Sweep {
    fn new(name: &'static str, min_per_round: usize) -> Self {
        let dir = corpus().root.join(name);
        std::fs::create_dir_all(&dir).expect("sweep dir");
        Self {
            name,
            dir,
            min_per_round,
            cases: 0,
            slowest_s: 0.0,
            peak_kib: 0,
            failures: Vec::new(),
        }
    }

    /// A fresh, empty folder for case `index` of round `seed`.
    fn case_dir(&self, seed: u64, index: usize) -> PathBuf {
        let d = self.dir.join(format!("s{seed}-{index}"));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("case dir");
        d
    }

    /// Run one case in `dir` and judge it; `check` adds what this kind of
    /// case can say about the answer.
    fn run(
        &mut self,
        (seed, index): (u64, usize),
        what: &str,
        dir: &Path,
        argv: &[String],
        allowed: &[i32],
        check: impl FnOnce(&Outcome) -> Result<(), String>,
    ) {
        self.cases += 1;
        let o = runner::run(dir, argv);
        self.slowest_s = self.slowest_s.max(o.wall_s);
        self.peak_kib = self.peak_kib.max(o.peak_rss_kib);
        match o.verdict(allowed).and_then(|()| check(&o)) {
            Ok(()) => {}
            Err(why) => {
                let keep = Path::new(env!("CARGO_TARGET_TMPDIR"))
                    .join("fuzz-failures")
                    .join(format!("{}-s{seed}-{index}", self.name));
                let _ = std::fs::remove_dir_all(&keep);
                copy_dir(dir, &keep);
                let text = format!(
                    "sweep {} seed {seed} case {index}\nmutation: {what}\ncommand: pleura {}\nexit {:?} signal {:?} after {:.2} s, peak {} MiB\nfailure: {why}\n--- stderr (tail)\n{}\n",
                    self.name,
                    argv.join(" "),
                    o.code,
                    o.signal,
                    o.wall_s,
                    o.peak_rss_kib >> 10,
                    o.stderr_tail()
                );
                std::fs::write(keep.join("case.txt"), &text).expect("case.txt");
                self.failures.push(format!(
                    "{}: {why}\n    mutation: {what}\n    pleura {}\n    {}\n    kept in {}",
                    index,
                    argv.join(" "),
                    o.stderr_tail().replace('\n', "\n    "),
                    keep.display()
                ));
                return;
            }
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    fn finish(self) {
        eprintln!(
            "fuzz {}: {} cases, slowest {:.2} s, peak {} MiB, {} failed",
            self.name,
            self.cases,
            self.slowest_s,
            self.peak_kib >> 10,
            self.failures.len()
        );
        let at_least = self.min_per_round * seeds().len();
        assert!(
            self.cases >= at_least,
            "fuzz {}: {} cases run, at least {at_least} expected",
            self.name,
            self.cases
        );
        assert!(
            self.failures.is_empty(),
            "fuzz {}: {} of {} cases failed:\n{}",
            self.name,
            self.failures.len(),
            self.cases,
            self.failures.join("\n")
        );
    }
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

/// `localize --json`'s answer agrees with its exit code, and every usable
/// target is a finite point with a unit normal and a finite probe pose.
fn consistent_localize(o: &Outcome) -> Result<(), String> {
    let code = o.code.unwrap_or(-1);
    if code != 0 && code != 3 {
        return Ok(());
    }
    let v: serde_json::Value = serde_json::from_str(&o.stdout)
        .map_err(|e| format!("exit {code} but stdout is not JSON: {e}"))?;
    let targets = v["targets"]
        .as_object()
        .ok_or("exit 0/3 without a targets object")?;
    if targets.is_empty() {
        return Err("no targets".into());
    }
    let finite = |x: &serde_json::Value, n: usize| {
        x.as_array()
            .filter(|a| a.len() == n)
            .and_then(|a| {
                a.iter()
                    .map(serde_json::Value::as_f64)
                    .collect::<Option<Vec<f64>>>()
            })
            .filter(|a| a.iter().all(|c| c.is_finite()))
    };
    let mut all_usable = true;
    for (name, t) in targets {
        if t["usable"].as_bool() != Some(true) {
            all_usable = false;
            if t["refusals"].as_array().is_none_or(Vec::is_empty) {
                return Err(format!("{name} is not usable and says no refusal"));
            }
            continue;
        }
        finite(&t["position_in_base"], 3)
            .ok_or(format!("{name}: usable without a finite position"))?;
        finite(&t["probe_pose"], 6).ok_or(format!("{name}: usable without a finite probe pose"))?;
        let n = finite(&t["normal_in_base"], 3)
            .ok_or(format!("{name}: usable without a finite normal"))?;
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if (len - 1.0).abs() > 1e-6 {
            return Err(format!("{name}: usable with a normal of length {len}"));
        }
    }
    match (code, all_usable) {
        (0, false) => Err("exit 0 with a refused target".into()),
        (3, true) => Err("exit 3 with every target usable".into()),
        _ => Ok(()),
    }
}

/// A damaged image must be an error, never an answer.
fn must_fail(o: &Outcome) -> Result<(), String> {
    match o.code {
        Some(0 | 3) => Err(format!(
            "exit {:?}: the damaged input gave an answer",
            o.code
        )),
        _ => Ok(()),
    }
}

/// Every field of capture.json and keypoints.json through `localize` (and
/// capture.json through `pose` on the capture), then byte-level mutations.
fn sweep_capture_file(name: &'static str, file: &str, min_cases: usize) {
    let c = corpus();
    let base_text = std::fs::read_to_string(c.capture.join(file)).expect("read");
    let base = read_json(&c.capture.join(file));
    let fields = json_fields(&base);
    let mut sw = Sweep::new(name, min_cases);
    for seed in seeds() {
        for (i, f) in fields.iter().enumerate() {
            let mut r = Rng::new(seed, i as u64);
            let (text, what) = mutate_json_at(&mut r, &base, f);
            let dir = sw.case_dir(seed, i);
            copy_dir(&c.capture, &dir);
            std::fs::write(dir.join(file), text).expect("write");
            sw.run(
                (seed, i),
                &what,
                &dir,
                &args(&["localize", ".", "--json"]),
                LOCALIZE_DATA,
                consistent_localize,
            );
            #[cfg(feature = "onnx")]
            if file == "capture.json" && i.is_multiple_of(3) {
                let dir = sw.case_dir(seed, i + 10_000);
                copy_dir(&c.capture, &dir);
                let (text, _) = mutate_json_at(&mut Rng::new(seed, i as u64), &base, f);
                std::fs::write(dir.join(file), text).expect("write");
                sw.run(
                    (seed, i + 10_000),
                    &what,
                    &dir,
                    &args(&["pose", ".", "--json"]),
                    POSE_DATA,
                    |_| Ok(()),
                );
            }
        }
        for k in 0..BYTE_CASES {
            let i = 20_000 + k as usize;
            let mut r = Rng::new(seed, i as u64);
            let dir = sw.case_dir(seed, i);
            copy_dir(&c.capture, &dir);
            let (bytes, what) = mutate_bytes(&mut r, base_text.as_bytes())
                .unwrap_or_else(|| (Vec::new(), "emptied".into()));
            std::fs::write(dir.join(file), bytes).expect("write");
            sw.run(
                (seed, i),
                &what,
                &dir,
                &args(&["localize", ".", "--json"]),
                LOCALIZE_DATA,
                consistent_localize,
            );
        }
    }
    sw.finish();
}

#[test]
fn every_field_of_capture_json() {
    sweep_capture_file("capture-json", "capture.json", 80);
}

#[test]
fn every_field_of_keypoints_json() {
    sweep_capture_file("keypoints-json", "keypoints.json", 42);
}

/// Every field of a synthetic capture's truth.json (front, and the side's
/// fields the front does not have) through `fit` and `eval --no-fit`
/// alternately, on a folder of that one capture; then byte-level mutations.
#[test]
fn every_field_of_truth_json() {
    let c = corpus();
    let mut sw = Sweep::new("truth-json", 120);
    let ratios = c.root.join("ratios.json");
    let front = c.synth.join("s000-front");
    let side = c.synth.join("s000-side");
    let fb = read_json(&front.join("truth.json"));
    let sb = read_json(&side.join("truth.json"));
    let front_fields = json_fields(&fb);
    let mut cases: Vec<(&Path, &serde_json::Value, Vec<String>)> = front_fields
        .iter()
        .map(|f| (front.as_path(), &fb, f.clone()))
        .collect();
    cases.extend(
        json_fields(&sb)
            .into_iter()
            .filter(|f| !front_fields.contains(f))
            .map(|f| (side.as_path(), &sb, f)),
    );
    let run = |sw: &mut Sweep, id: (u64, usize), what: &str, dir: &Path| {
        let argv = if id.1.is_multiple_of(2) {
            args(&["fit", "in", "--out", "r.json"])
        } else {
            args(&[
                "eval",
                "in",
                "--no-fit",
                "--ratios",
                &ratios.to_string_lossy(),
                "--out",
                "e",
            ])
        };
        sw.run(id, what, dir, &argv, FIT_EVAL_DATA, |_| Ok(()));
    };
    for seed in seeds() {
        for (i, (src, base, f)) in cases.iter().enumerate() {
            let (text, what) = mutate_json_at(&mut Rng::new(seed, i as u64), base, f);
            let dir = sw.case_dir(seed, i);
            let cap = dir.join("in").join(src.file_name().expect("name"));
            copy_dir(src, &cap);
            std::fs::write(cap.join("truth.json"), text).expect("write");
            run(&mut sw, (seed, i), &what, &dir);
        }
        let text = std::fs::read(front.join("truth.json")).expect("read");
        for k in 0..BYTE_CASES {
            let i = 20_000 + k as usize;
            let (b, what) = mutate_bytes(&mut Rng::new(seed, i as u64), &text)
                .unwrap_or((Vec::new(), "emptied".into()));
            let dir = sw.case_dir(seed, i);
            let cap = dir.join("in/s000-front");
            copy_dir(&front, &cap);
            std::fs::write(cap.join("truth.json"), b).expect("write");
            run(&mut sw, (seed, i), &what, &dir);
        }
        // A keypoint set fit reads by name.
        let kp = std::fs::read_to_string(front.join("keypoints-openpose.json")).expect("read");
        let kb: serde_json::Value = serde_json::from_str(&kp).expect("json");
        for (j, f) in json_fields(&kb).iter().enumerate().step_by(4) {
            let i = 30_000 + j;
            let (text, what) = mutate_json_at(&mut Rng::new(seed, i as u64), &kb, f);
            let dir = sw.case_dir(seed, i);
            let cap = dir.join("in/s000-front");
            copy_dir(&front, &cap);
            std::fs::write(cap.join("keypoints-openpose.json"), text).expect("write");
            sw.run(
                (seed, i),
                &what,
                &dir,
                &args(&["fit", "in", "--keypoints", "openpose", "--out", "r.json"]),
                FIT_EVAL_DATA,
                |_| Ok(()),
            );
        }
    }
    sw.finish();
}

/// Byte-level and header mutations of every image: through `localize` (and
/// `pose` on the colour images); a changed PNG and a truncated JPEG must be
/// errors.
#[test]
fn every_image_bytes_and_headers() {
    let c = corpus();
    let mut sw = Sweep::new("images", 80);
    let mut inputs: Vec<(&Path, &str)> = [
        "cam0_color.png",
        "cam0_depth.png",
        "cam1_color.png",
        "cam1_depth.png",
    ]
    .into_iter()
    .map(|f| (c.capture.as_path(), f))
    .collect();
    if let Some(real) = &c.real {
        inputs.push((real, "cam0_color.jpg"));
        inputs.push((real, "cam1_depth.png"));
    }
    for seed in seeds() {
        for (n, (src, file)) in inputs.iter().enumerate() {
            let original = std::fs::read(src.join(file)).expect("read");
            let png = Path::new(file)
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("png"));
            for k in 0..BYTE_CASES + 3 {
                let i = n * 100 + k as usize;
                let mut r = Rng::new(seed, i as u64);
                let header = k >= BYTE_CASES;
                let (bytes, what) = if header {
                    match mutate_png_header(&mut r, &original) {
                        Some(m) => m,
                        None => continue,
                    }
                } else {
                    mutate_bytes(&mut r, &original).unwrap_or((Vec::new(), "emptied".into()))
                };
                if bytes == original {
                    continue;
                }
                let damaged = png || what.starts_with("truncated") || bytes.is_empty();
                let dir = sw.case_dir(seed, i);
                copy_dir(src, &dir);
                std::fs::write(dir.join(file), &bytes).expect("write");
                let what = format!("{file}: {what}");
                sw.run(
                    (seed, i),
                    &what,
                    &dir,
                    &args(&["localize", ".", "--json"]),
                    LOCALIZE_DATA,
                    |o| {
                        // A rewritten header with a valid CRC may still describe
                        // a decodable image of another kind; the rest is damage.
                        if damaged && !header {
                            must_fail(o)?;
                        }
                        consistent_localize(o)
                    },
                );
                #[cfg(feature = "onnx")]
                if file.contains("color") {
                    let dir = sw.case_dir(seed, i + 50_000);
                    std::fs::write(dir.join(file), &bytes).expect("write");
                    sw.run(
                        (seed, i + 50_000),
                        &what,
                        &dir,
                        &args(&["pose", file, "--json"]),
                        POSE_DATA,
                        |o| {
                            if damaged && !header {
                                must_fail(o)?;
                            }
                            Ok(())
                        },
                    );
                }
            }
        }
    }
    sw.finish();
}

/// Every key of the shipped configuration through `localize --config`, the
/// `[synth]` keys also through `synth` and the `[pose]` keys through `pose`;
/// then byte-level mutations.
#[test]
fn every_key_of_the_configuration() {
    let c = corpus();
    let mut sw = Sweep::new("config", 230);
    let base: toml::Table = c.config.parse().expect("shipped config parses");
    let fields = toml_fields(&base);
    let capture = c.capture.to_string_lossy().into_owned();
    let image = c
        .capture
        .join("cam0_color.png")
        .to_string_lossy()
        .into_owned();
    for seed in seeds() {
        for (i, f) in fields.iter().enumerate() {
            let (text, what) = mutate_toml_at(&mut Rng::new(seed, i as u64), &base, f);
            let dir = sw.case_dir(seed, i);
            std::fs::write(dir.join("c.toml"), &text).expect("write");
            let argv = match f[0].as_str() {
                "synth" if i.is_multiple_of(2) => args(&[
                    "--config",
                    "c.toml",
                    "synth",
                    "--subjects",
                    "1",
                    "--out",
                    "o",
                ]),
                #[cfg(feature = "onnx")]
                "pose" if i.is_multiple_of(2) => {
                    args(&["--config", "c.toml", "pose", &image, "--json"])
                }
                _ => args(&["--config", "c.toml", "localize", &capture, "--json"]),
            };
            let localize = argv[2] == "localize";
            sw.run((seed, i), &what, &dir, &argv, LOCALIZE, |o| {
                if localize {
                    consistent_localize(o)
                } else {
                    Ok(())
                }
            });
        }
        for k in 0..BYTE_CASES {
            let i = 20_000 + k as usize;
            let (b, what) = mutate_bytes(&mut Rng::new(seed, i as u64), c.config.as_bytes())
                .unwrap_or((Vec::new(), "emptied".into()));
            let dir = sw.case_dir(seed, i);
            std::fs::write(dir.join("c.toml"), b).expect("write");
            sw.run(
                (seed, i),
                &what,
                &dir,
                &args(&["--config", "c.toml", "localize", &capture, "--json"]),
                LOCALIZE,
                consistent_localize,
            );
        }
    }
    let _ = image;
    sw.finish();
}

/// The ratios file (every field and bytes) through `localize --ratios` and
/// `eval --no-fit --ratios`; the target-model file (every field and
/// bytes) through `localize --target-model`; the fault plan (every key and
/// bytes) through `sim-ur --fault-plan`.
#[test]
fn every_field_of_the_ratios_and_the_fault_plan() {
    let c = corpus();
    let mut sw = Sweep::new("ratios-faults", 95);
    let capture = c.capture.to_string_lossy().into_owned();
    let synth = c.synth.to_string_lossy().into_owned();
    let ratios: serde_json::Value = serde_json::from_str(&c.ratios).expect("ratios json");
    let plan: toml::Table = c.fault_plan.parse().expect("fault plan");
    let model: serde_json::Value = serde_json::from_str(&c.target_model).expect("model json");
    for seed in seeds() {
        let fields = json_fields(&ratios);
        let n = fields.len() * 3 + BYTE_CASES as usize;
        for i in 0..n {
            let mut r = Rng::new(seed, i as u64);
            let (text, what) = if i < fields.len() * 3 {
                mutate_json_at(&mut r, &ratios, &fields[i % fields.len()])
            } else {
                mutate_bytes(&mut r, c.ratios.as_bytes())
                    .map_or((String::new(), "emptied".into()), |(b, w)| {
                        (String::from_utf8_lossy(&b).into_owned(), w)
                    })
            };
            let dir = sw.case_dir(seed, i);
            std::fs::write(dir.join("r.json"), &text).expect("write");
            let argv = if i % 4 == 3 {
                args(&[
                    "eval", &synth, "--no-fit", "--ratios", "r.json", "--out", "e",
                ])
            } else {
                args(&["localize", &capture, "--ratios", "r.json", "--json"])
            };
            let localize = argv[0] == "localize";
            sw.run((seed, i), &what, &dir, &argv, &[0, 3, 64, 65], |o| {
                if localize {
                    consistent_localize(o)
                } else if o.code == Some(3) {
                    Err("eval exited 3".into())
                } else {
                    Ok(())
                }
            });
        }
        // The target-model file through `localize --target-model`.
        let fields = json_fields(&model);
        for i in 0..fields.len() * 2 + BYTE_CASES as usize {
            let id = 3000 + i;
            let mut r = Rng::new(seed, id as u64);
            let (text, what) = if i < fields.len() * 2 {
                mutate_json_at(&mut r, &model, &fields[i % fields.len()])
            } else {
                mutate_bytes(&mut r, c.target_model.as_bytes())
                    .map_or((String::new(), "emptied".into()), |(b, w)| {
                        (String::from_utf8_lossy(&b).into_owned(), w)
                    })
            };
            let dir = sw.case_dir(seed, id);
            std::fs::write(dir.join("m.json"), &text).expect("write");
            let argv = args(&["localize", &capture, "--target-model", "m.json", "--json"]);
            sw.run(
                (seed, id),
                &what,
                &dir,
                &argv,
                &[0, 3, 64, 65],
                consistent_localize,
            );
        }
        let fields = toml_fields(&plan);
        for i in 0..fields.len() + BYTE_CASES as usize {
            let id = 1000 + i;
            let mut r = Rng::new(seed, id as u64);
            let (text, what) = if i < fields.len() {
                mutate_toml_at(&mut r, &plan, &fields[i])
            } else {
                mutate_bytes(&mut r, c.fault_plan.as_bytes())
                    .map_or((String::new(), "emptied".into()), |(b, w)| {
                        (String::from_utf8_lossy(&b).into_owned(), w)
                    })
            };
            let dir = sw.case_dir(seed, id);
            std::fs::write(dir.join("f.toml"), &text).expect("write");
            sw.run(
                (seed, id),
                &what,
                &dir,
                &args(&[
                    "sim-ur",
                    "--fault-plan",
                    "f.toml",
                    "--seconds",
                    "0.2",
                    "--host",
                    "127.0.0.211",
                ]),
                &[0, 64],
                |_| Ok(()),
            );
        }
    }
    sw.finish();
}

/// Special files in place of each input (a FIFO would block a reader for
/// ever, `/dev/zero` would be read until memory runs out): each is an
/// error naming the file, promptly.
#[test]
fn special_files_in_place_of_every_input() {
    let c = corpus();
    let mut sw = Sweep::new("special", 36);
    let kinds = ["fifo", "/dev/zero", "directory", "empty", "dangling link"];
    let files = [
        "capture.json",
        "keypoints.json",
        "cam0_color.png",
        "cam1_depth.png",
        "c.toml",
        "r.json",
        "m.json",
        "f.toml",
    ];
    let mut i = 0;
    for file in files {
        for kind in kinds {
            i += 1;
            let dir = sw.case_dir(0, i);
            copy_dir(&c.capture, &dir);
            let p = dir.join(file);
            let _ = std::fs::remove_file(&p);
            match kind {
                "fifo" => {
                    let ok = std::process::Command::new("mkfifo")
                        .arg(&p)
                        .status()
                        .expect("mkfifo");
                    assert!(ok.success(), "mkfifo");
                }
                "/dev/zero" => std::os::unix::fs::symlink("/dev/zero", &p).expect("symlink"),
                "directory" => std::fs::create_dir(&p).expect("dir"),
                "empty" => std::fs::write(&p, b"").expect("write"),
                _ => std::os::unix::fs::symlink("does-not-exist", &p).expect("symlink"),
            }
            let (argv, allowed): (Vec<String>, &[i32]) = match file {
                // An empty configuration is the defaults.
                "c.toml" if kind == "empty" => {
                    (args(&["--config", "c.toml", "localize", "."]), &[0])
                }
                "c.toml" => (args(&["--config", "c.toml", "localize", "."]), &[64]),
                "r.json" => (args(&["localize", ".", "--ratios", "r.json"]), &[64]),
                "m.json" => (args(&["localize", ".", "--target-model", "m.json"]), &[64]),
                "f.toml" if kind == "empty" => (
                    args(&[
                        "sim-ur",
                        "--fault-plan",
                        "f.toml",
                        "--seconds",
                        "0.1",
                        "--host",
                        "127.0.0.212",
                    ]),
                    &[0],
                ),
                "f.toml" => (
                    args(&[
                        "sim-ur",
                        "--fault-plan",
                        "f.toml",
                        "--seconds",
                        "0.1",
                        "--host",
                        "127.0.0.212",
                    ]),
                    &[64],
                ),
                _ => (args(&["localize", "."]), &[65]),
            };
            let what = format!("{file} is {kind}");
            sw.run((0, i), &what, &dir, &argv, allowed, |o| {
                if o.code != Some(0) && !o.stderr.contains(file) {
                    Err(format!("the error does not name {file}"))
                } else {
                    Ok(())
                }
            });
        }
    }
    sw.finish();
}

/// Values every numeric argument must refuse, with exit 64.
#[test]
fn every_numeric_argument_refuses_edge_values() {
    let c = corpus();
    let mut sw = Sweep::new("arguments", 60);
    let capture = c.capture.to_string_lossy().into_owned();
    let synth = c.synth.to_string_lossy().into_owned();
    let image = c
        .capture
        .join("cam0_color.png")
        .to_string_lossy()
        .into_owned();
    let bad = [
        "NaN",
        "inf",
        "-inf",
        "-1",
        "1e400",
        "18446744073709551616",
        "",
        "1,5",
        "0x10",
        " 1",
        "1 ",
    ];
    let mut cases: Vec<(Vec<String>, String)> = Vec::new();
    for v in bad {
        for (cmd, flag) in [
            (vec!["synth", "--out", "o"], "--subjects"),
            (vec!["synth", "--out", "o"], "--seed"),
            (vec!["synth", "--out", "o", "--subjects", "1"], "--first"),
            (
                vec!["eval", synth.as_str(), "--out", "e"],
                "--click-noise-px",
            ),
            (vec!["sim-ur", "--host", "127.0.0.213"], "--seconds"),
        ] {
            let mut a = args(&cmd);
            a.push(format!("{flag}={v}"));
            cases.push((a, format!("{flag}={v:?}")));
        }
    }
    #[cfg(feature = "onnx")]
    for b in [
        "1,2,3",
        "1,2,3,NaN",
        "0,0,0,0",
        "-1,0,10,10",
        "0,0,1e9,10",
        "0,0,10,10,10",
        "a,b,c,d",
        "0,0,641,10",
        "inf,0,10,10",
    ] {
        cases.push((args(&["pose", &image, "--box", b]), format!("--box {b}")));
    }
    for m in ["", "Default", "papers", "default,paper"] {
        cases.push((
            args(&["localize", &capture, "--mode", m]),
            format!("--mode {m:?}"),
        ));
    }
    let _ = image;
    for (i, (argv, what)) in cases.iter().enumerate() {
        let dir = sw.case_dir(0, i);
        sw.run((0, i), what, &dir, argv, &[64], |_| Ok(()));
    }
    sw.finish();
}
