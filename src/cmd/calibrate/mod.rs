//! `pleura calibrate`: eye-to-hand calibration with an AprilTag on the
//! gripper (docs/calibration.md).
//!
//! - `synth --out DIR`: a calibration folder rendered from a known cell
//!   (the real tag bitmap, a D415-like colour camera, corner noise, blur,
//!   sensor noise) with its `truth.json`;
//! - `solve DIR`: detect the tag in every image (feature `apriltag`), its
//!   pose by the square-tag PnP, the hand-eye closed form, the joint
//!   refinement, residuals and leave-one-out; writes a calibration file;
//! - `bench`: the table of every solver against noise on rendered data.

// Without detection only `synth` runs; the solver's imports idle.
#![cfg_attr(not(feature = "apriltag"), allow(unused_imports))]

#[cfg(feature = "apriltag")]
pub mod detect;
mod live;
mod stop_line;

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point2};
use pleura::calib::folder::{CameraFile, SampleEntry, SamplesFile, TruthFile};
use pleura::calib::handeye::{self, rows, Options, Sample, Solver};
use pleura::calib::poses::Truth;
use pleura::calib::render::{render, Look};
use pleura::calib::tag::{bitmap, Family, TagSpec};
use pleura::geometry::camera::PinholeCamera;
use pleura::synth::rng::Rng;
use pleura_camera::{DistortionModel, IntrinsicsMeta};

use super::Failure;
use pleura::coord::motion::Arm as _;

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: Sub,
}

#[derive(clap::Subcommand)]
pub enum Sub {
    /// Render a calibration folder from a known cell, with truth.json.
    Synth(SynthArgs),
    /// Solve a calibration folder (detection needs the `apriltag` feature).
    Solve(SolveArgs),
    /// Every solver against corner noise on rendered data (a table).
    Bench(BenchArgs),
    /// Well-spread gripper poses for one camera: in view, reachable,
    /// inside the envelope.
    Plan(PlanArgs),
    /// Move the arm through a plan (validated moves), take an image at
    /// each pose, write the calibration folder and solve it.
    Run(RunArgs),
    /// Overlay, on each image of a folder, the tag corners it shows
    /// (green) and where a calibration puts them (red); print the gaps.
    Check(CheckArgs),
}

#[derive(clap::Args)]
pub struct PlanArgs {
    /// The camera: a `[[cameras]]` name, or a camera of `[daemon]
    /// replay_front`'s capture.
    #[arg(long)]
    pub camera: String,
    /// Write the plan (JSON) here; otherwise print it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// The camera (`[[cameras]]` name, or a replay capture's camera).
    #[arg(long)]
    pub camera: String,
    /// The calibration folder to write (must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// A plan from `calibrate plan --out` (default: planned now).
    #[arg(long)]
    pub plan: Option<PathBuf>,
    /// Simulated cell: render the tag from the arm's reported pose through
    /// this truth (`{"base_from_camera", "gripper_from_tag"}`) instead of
    /// reading a camera.
    #[arg(long)]
    pub render_truth: Option<PathBuf>,
    #[arg(long, default_value = "park")]
    pub solver: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A live camera: wait this long (ms) after the arm reports arrival
    /// before taking the view (the arm rings down, exposure settles).
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    pub settle_ms: u64,
    /// Confirm that nobody lies on the stretcher and nothing is in the
    /// arm's way: the tag goes through the space a patient lies in. Refused
    /// without it.
    #[arg(long)]
    pub no_patient: bool,
    /// Go on with an interrupted run in `--out`: the samples it took are
    /// kept (they are written as they are taken) and the plan continues
    /// at the next pose.
    #[arg(long)]
    pub resume: bool,
}

#[derive(clap::Args)]
pub struct CheckArgs {
    /// A calibration folder (samples.json) or a pleura-capture/1 folder
    /// (capture.json); left out: the live camera and arm, now.
    pub dir: Option<PathBuf>,
    /// The calibration file (`calibrate solve --out`). Needed for a
    /// calibration folder; for a capture or the live cell it defaults to
    /// the camera's `base_from_color` (the capture's, or its
    /// `[[cameras]]` calibration) and `[calibration] gripper_from_tag`.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The camera: a capture's view, or a `[[cameras]]` entry (live).
    #[arg(long)]
    pub camera: Option<String>,
    /// The arm's TCP pose when the capture was taken, as the UR reports it:
    /// x,y,z,rx,ry,rz (m; rotation vector, rad). A capture needs it; the
    /// live cell reads it from the arm.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, num_args = 1)]
    pub tcp_pose: Option<Vec<f64>>,
    /// Where the overlay PNGs go.
    #[arg(long, required_unless_present = "history")]
    pub out: Option<PathBuf>,
    /// Exit 3 when the mean corner gap exceeds this (px).
    #[arg(long, default_value_t = 2.0)]
    pub max_px: f64,
    /// Print the checks made so far of this calibration (every check
    /// appends one line to `<calibration file>.history.jsonl`: the
    /// `--calibration` file, else the `--camera`'s `[[cameras]]`
    /// calibration file) instead of checking.
    #[arg(long)]
    pub history: bool,
}

#[derive(clap::Args)]
pub struct SynthArgs {
    /// The folder to write (must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Samples (gripper poses), 3 to 200.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(3..=200))]
    pub samples: u32,
    /// Corner noise σ (px): each corner displaced by that much per axis.
    #[arg(long, default_value_t = 0.0)]
    pub noise_px: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// tag36h11 or tagStandard41h12 (the reference's).
    #[arg(long, default_value = "tagStandard41h12")]
    pub family: String,
    /// Tag size (m): the side of its border square.
    #[arg(long, default_value_t = 0.072)]
    pub size_m: f64,
    /// Defocus: Gaussian blur σ (px).
    #[arg(long, default_value_t = 0.6)]
    pub blur_px: f64,
    /// Sensor noise: Gaussian σ in grey levels (0–255), added per pixel.
    #[arg(long, default_value_t = 2.0)]
    pub sensor_noise: f64,
}

#[derive(clap::Args)]
pub struct SolveArgs {
    pub dir: PathBuf,
    #[arg(long, default_value = "park")]
    pub solver: String,
    /// Skip the joint reprojection refinement (the closed form only).
    #[arg(long)]
    pub no_refine: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the calibration file (what `[[cameras]] calibration` reads).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(3..=200))]
    pub samples: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

pub fn run(args: &Args, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    match &args.command {
        Sub::Plan(a) => plan(a, cfg),
        // An interrupted run ends as a signal's would (128 + SIGINT), its
        // arm stopped first.
        Sub::Run(a) => run_cell(a, cfg).map_err(|f| {
            if interrupted() {
                Failure { code: 130, ..f }
            } else {
                f
            }
        }),
        Sub::Synth(a) => synth(a),
        Sub::Solve(a) => solve(a, &cfg.calibration),
        Sub::Bench(a) => bench(a),
        Sub::Check(a) => check(a, cfg),
    }
}

fn family(s: &str) -> Result<Family, Failure> {
    match s {
        "tag36h11" => Ok(Family::Tag36h11),
        "tagStandard41h12" => Ok(Family::TagStandard41h12),
        _ => Err(Failure::config(anyhow::anyhow!(
            "unknown tag family {s:?} (tag36h11, tagStandard41h12)"
        ))),
    }
}

/// The synthetic camera: the D415 colour intrinsics of the project's
/// capture (640 × 480, no distortion).
fn synth_camera() -> IntrinsicsMeta {
    IntrinsicsMeta {
        width: 640,
        height: 480,
        fx: 613.220_275_88,
        fy: 612.145_812_99,
        cx: 318.161_682_13,
        cy: 235.910_720_83,
        model: DistortionModel::None,
        coeffs: [0.0; 5],
    }
}

/// One rendered sample: the grey image, the gripper pose.
pub struct Rendered {
    pub grey: Vec<u8>,
    pub base_from_gripper: Isometry3<f64>,
}

/// `n` rendered samples of `truth` (poses whose tag lies well inside the
/// image, facing the camera, at least 40 px wide), corners displaced by
/// `noise_px`.
pub fn render_samples(
    truth: &Truth,
    k: &IntrinsicsMeta,
    spec: &TagSpec,
    n: usize,
    noise_px: f64,
    blur_px: f64,
    sensor_noise: f64,
    seed: u64,
) -> Result<Vec<Rendered>, String> {
    let cam = pleura::ingest::camera_from_meta(k);
    let bm = bitmap(spec.family, spec.id).ok_or_else(|| {
        format!(
            "no bitmap for {} id {} (ids 0-29 are carried)",
            spec.family.name(),
            spec.id
        )
    })?;
    let mut rng = Rng::new(&[seed, 0xc0_4e]);
    let pool = pleura::calib::poses::samples(truth, 20 * n, 35.0, 0.0, 0.0, seed);
    let mut out = Vec::with_capacity(n);
    for s in pool {
        if out.len() == n {
            break;
        }
        let obj = spec.corners();
        let mut px = [Point2::origin(); 4];
        let mut ok = true;
        for (i, o) in obj.iter().enumerate() {
            let q = s.camera_from_tag * o;
            match cam.project(&q) {
                Some(p)
                    if q.z > 0.1
                        && p.x > 20.0
                        && p.y > 20.0
                        && p.x < f64::from(k.width) - 20.0
                        && p.y < f64::from(k.height) - 20.0 =>
                {
                    px[i] = p;
                }
                _ => ok = false,
            }
        }
        // Facing the camera: the tag's z (into it) points away.
        let z = s.camera_from_tag.rotation * nalgebra::Vector3::z();
        let view = s.camera_from_tag.translation.vector.normalize();
        if !ok || z.dot(&view) < 0.3 || (px[0] - px[1]).norm() < 40.0 {
            continue;
        }
        for p in &mut px {
            p.x += rng.normal() * noise_px;
            p.y += rng.normal() * noise_px;
        }
        let grey = render(
            k.width,
            k.height,
            spec,
            &bm,
            &px,
            &Look {
                blur_px,
                noise_grey: sensor_noise,
                seed: seed.wrapping_mul(1000).wrapping_add(out.len() as u64),
            },
        )
        .ok_or("the tag's homography is degenerate")?;
        out.push(Rendered {
            grey,
            base_from_gripper: s.base_from_gripper,
        });
    }
    if out.len() < n {
        return Err(format!(
            "only {} of {n} poses put the tag well in view",
            out.len()
        ));
    }
    Ok(out)
}

/// Write through a temporary file and a rename: a crash leaves the old
/// file or the new, never half of one.
fn write_json_atomic(path: &Path, v: &impl serde::Serialize) -> Result<(), Failure> {
    let tmp = path.with_extension("json.tmp");
    write_json(&tmp, v)?;
    std::fs::rename(&tmp, path)
        .map_err(|e| Failure::other(anyhow::anyhow!("{}: {e}", path.display())))
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), Failure> {
    let text = serde_json::to_string_pretty(v).map_err(Failure::other)?;
    std::fs::write(path, text + "\n")
        .map_err(|e| Failure::other(anyhow::anyhow!("{}: {e}", path.display())))
}

fn synth(a: &SynthArgs) -> Result<u8, Failure> {
    if a.out.exists() && std::fs::read_dir(&a.out).map_or(true, |mut d| d.next().is_some()) {
        return Err(Failure::config(anyhow::anyhow!(
            "{} exists and is not empty",
            a.out.display()
        )));
    }
    if !(a.noise_px.is_finite() && (0.0..=10.0).contains(&a.noise_px)) {
        return Err(Failure::config(anyhow::anyhow!(
            "--noise-px {} not in [0, 10]",
            a.noise_px
        )));
    }
    if !(a.blur_px.is_finite() && (0.0..=5.0).contains(&a.blur_px)) {
        return Err(Failure::config(anyhow::anyhow!(
            "--blur-px {} not in [0, 5]",
            a.blur_px
        )));
    }
    if !(a.sensor_noise.is_finite() && (0.0..=50.0).contains(&a.sensor_noise)) {
        return Err(Failure::config(anyhow::anyhow!(
            "--sensor-noise {} not in [0, 50]",
            a.sensor_noise
        )));
    }
    let spec = TagSpec {
        family: family(&a.family)?,
        id: 0,
        size_m: a.size_m,
    };
    spec.validate()
        .map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let truth = Truth::reference_like();
    let k = synth_camera();
    let rendered = render_samples(
        &truth,
        &k,
        &spec,
        a.samples as usize,
        a.noise_px,
        a.blur_px,
        a.sensor_noise,
        a.seed,
    )
    .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    std::fs::create_dir_all(&a.out).map_err(Failure::other)?;
    let mut entries = Vec::new();
    for (i, r) in rendered.iter().enumerate() {
        let name = format!("{i:03}.png");
        let rgb: Vec<u8> = r.grey.iter().flat_map(|&g| [g, g, g]).collect();
        let img = image::RgbImage::from_raw(k.width, k.height, rgb)
            .ok_or_else(|| Failure::other(anyhow::anyhow!("image size")))?;
        img.save(a.out.join(&name)).map_err(Failure::other)?;
        let camera_from_tag =
            truth.base_from_camera.inverse() * r.base_from_gripper * truth.gripper_from_tag;
        entries.push(SampleEntry {
            image: name,
            base_from_gripper: rows(&r.base_from_gripper),
            tag_depth_m: Some(camera_from_tag.translation.z),
        });
    }
    write_json(
        &a.out.join("camera.json"),
        &CameraFile {
            serial: Some("821622000000".into()),
            intrinsics: k,
        },
    )?;
    write_json(&a.out.join("tag.json"), &spec)?;
    write_json(
        &a.out.join("samples.json"),
        &SamplesFile { samples: entries },
    )?;
    write_json(
        &a.out.join("truth.json"),
        &TruthFile {
            base_from_camera: rows(&truth.base_from_camera),
            gripper_from_tag: rows(&truth.gripper_from_tag),
        },
    )?;
    println!(
        "wrote {} ({} samples, {} id 0, {} m, corner noise {} px)",
        a.out.display(),
        rendered.len(),
        spec.family.name(),
        spec.size_m,
        a.noise_px
    );
    Ok(0)
}

#[cfg(feature = "apriltag")]
/// A solved calibration and what it rests on.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    pub solver: String,
    pub refined: bool,
    pub base_from_camera: [[f64; 4]; 4],
    /// The same, under the name `[[cameras]] calibration` reads (the
    /// camera frame is the colour sensor's).
    pub base_from_color: [[f64; 4]; 4],
    pub gripper_from_tag: [[f64; 4]; 4],
    pub samples_used: usize,
    pub skipped: Vec<(String, String)>,
    /// RMS over samples of the disagreement between the solution and the
    /// `base_from_camera` each sample implies.
    pub residual_translation_mm: f64,
    pub residual_rotation_deg: f64,
    /// RMS corner reprojection error of the solution (px).
    pub reprojection_px: f64,
    /// Leave-one-out: each sample predicted by the solution of the others
    /// (mean tag-pose error, mm and deg; mean corner error, px).
    pub loo_translation_mm: f64,
    pub loo_rotation_deg: f64,
    pub loo_reprojection_px: f64,
    pub rotation_span_deg: f64,
    pub pairs_used: usize,
    pub pairs_rejected: usize,
    pub per_sample: Vec<serde_json::Value>,
    pub warnings: Vec<String>,
    /// Why the calibration is refused (empty: accepted): over `[calibration]
    /// max_reprojection_px` or `max_loo_translation_mm`.
    pub rejected: Vec<String>,
    /// The camera the images came from (`camera.json`'s serial; the
    /// daemon refuses the file for another camera) and its colour stream
    /// (`[width, height]`: refused for another mode).
    pub camera_serial: Option<String>,
    pub stream: [u32; 2],
    /// When it was solved (Unix seconds).
    pub solved_at_unix_s: u64,
    /// The tag's distance by its poses over its distance by depth (median;
    /// `None`: no depth in samples.json).
    pub tag_depth_ratio: Option<f64>,
    /// Against truth.json, when the folder has one.
    pub truth_error: Option<serde_json::Value>,
}

#[cfg(feature = "apriltag")]
/// What detection gives: the samples and their corners, and the skipped.
pub struct Detected {
    pub samples: Vec<Sample>,
    pub observations: Vec<pleura::calib::refine::Observation>,
    pub names: Vec<String>,
    pub pnp_px: Vec<f64>,
    /// The detector's decision margin and corrected bits per sample.
    pub detection: Vec<(f32, usize)>,
    /// Per sample: the tag centre's distance along the optical axis by its
    /// pose from the corners, and by the depth image (when measured), m.
    pub tag_z_m: Vec<(f64, Option<f64>)>,
    pub skipped: Vec<(String, String)>,
}

#[cfg(feature = "apriltag")]
/// One image to detect in: its name, grey pixels, the gripper's pose and
/// the tag's measured depth (m).
pub struct Shot {
    pub name: String,
    pub grey: Vec<u8>,
    pub base_from_gripper: Isometry3<f64>,
    pub tag_depth_m: Option<f64>,
}

#[cfg(feature = "apriltag")]
/// Which detections are trusted (`[calibration]`).
#[derive(Debug, Clone, Copy)]
pub struct Gates {
    pub min_decision_margin: f64,
    pub max_bits_corrected: u32,
}

#[cfg(feature = "apriltag")]
impl Gates {
    #[must_use]
    pub fn of(c: &pleura::config::CalibrationConfig) -> Self {
        Self {
            min_decision_margin: c.min_decision_margin,
            max_bits_corrected: c.max_bits_corrected,
        }
    }
}

#[cfg(feature = "apriltag")]
impl Detected {
    /// The samples but those at `drop` (indices into the samples), each
    /// added to `skipped` with `why(index)`.
    fn without(&self, drop: &[usize], why: impl Fn(usize) -> String) -> Self {
        let keep = |i: &usize| !drop.contains(i);
        let pick = |n: usize| (0..n).filter(keep);
        let n = self.samples.len();
        let mut skipped = self.skipped.clone();
        skipped.extend(drop.iter().map(|&i| (self.names[i].clone(), why(i))));
        Self {
            samples: pick(n).map(|i| self.samples[i]).collect(),
            observations: pick(n).map(|i| self.observations[i]).collect(),
            names: pick(n).map(|i| self.names[i].clone()).collect(),
            pnp_px: pick(n).map(|i| self.pnp_px[i]).collect(),
            detection: pick(n).map(|i| self.detection[i]).collect(),
            tag_z_m: pick(n).map(|i| self.tag_z_m[i]).collect(),
            skipped,
        }
    }
}

#[cfg(feature = "apriltag")]
/// Solve detected samples: closed form, refinement, residuals, LOO.
pub fn solve_detected(
    d: &Detected,
    cam: &PinholeCamera,
    spec: &TagSpec,
    solver: Solver,
    refine: bool,
    truth: Option<&TruthFile>,
) -> Result<Report, String> {
    use pleura::calib::refine as rf;
    let opts = Options::default();
    let closed = handeye::solve(&d.samples, solver, &opts).map_err(|e| e.to_string())?;
    let obj = spec.corners();
    let (mut x, mut y) = (closed.base_from_camera, closed.gripper_from_tag);
    let mut refined = false;
    if refine {
        if let Some((rx, ry)) = rf::refine(cam, &obj, &d.observations, &x, &y) {
            x = rx;
            y = ry;
            refined = true;
        }
    }
    let mut per_sample = Vec::new();
    let (mut st, mut sr, mut sp) = (0.0, 0.0, 0.0);
    let res = rf::residuals(cam, &obj, &d.observations, &x, &y)
        .ok_or("a tag corner falls behind the camera")?;
    for (i, s) in d.samples.iter().enumerate() {
        let implied = s.base_from_gripper * y * s.camera_from_tag.inverse();
        let (t, r) = handeye::difference(&x, &implied);
        let px = (res[i * 8..i * 8 + 8].iter().map(|v| v * v).sum::<f64>() / 4.0).sqrt();
        st += t * t;
        sr += r * r;
        sp += px * px;
        per_sample.push(serde_json::json!({
            "image": d.names[i], "translation_mm": t, "rotation_deg": r,
            "reprojection_px": px, "pnp_px": d.pnp_px[i],
            "decision_margin": d.detection.get(i).map(|x| x.0), "bits_corrected": d.detection.get(i).map(|x| x.1),
            "outlier": closed.residuals[i].outlier,
        }));
    }
    let n = d.samples.len() as f64;
    // Leave-one-out with the same pipeline (closed form + refinement).
    let (mut lt, mut lr, mut lp) = (0.0, 0.0, 0.0);
    for i in 0..d.samples.len() {
        let rest: Vec<Sample> = d
            .samples
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, s)| *s)
            .collect();
        let obs: Vec<rf::Observation> = d
            .observations
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, o)| *o)
            .collect();
        let c = handeye::solve(&rest, solver, &opts)
            .map_err(|e| format!("leave-one-out without sample {i}: {e}"))?;
        let (mut xi, mut yi) = (c.base_from_camera, c.gripper_from_tag);
        if refine {
            if let Some((a, b)) = rf::refine(cam, &obj, &obs, &xi, &yi) {
                xi = a;
                yi = b;
            }
        }
        let s = &d.samples[i];
        let (t, r) = handeye::difference(&(s.base_from_gripper * yi), &(xi * s.camera_from_tag));
        let one = rf::residuals(cam, &obj, &d.observations[i..=i], &xi, &yi).unwrap_or_default();
        lt += t;
        lr += r;
        lp += (one.iter().map(|v| v * v).sum::<f64>() / 4.0).sqrt();
    }
    let mut warnings = closed.warnings.clone();
    let rms_t = (st / n).sqrt();
    let rms_px = (sp / n).sqrt();
    if rms_px > 1.0 || rms_t > 20.0 {
        warnings.push(format!(
            "large residuals ({rms_t:.1} mm, {rms_px:.2} px): check the tag's size (tag.json size_m), the intrinsics and the gripper poses"
        ));
    }
    if !d.skipped.is_empty() {
        warnings.push(format!("{} images skipped (see skipped)", d.skipped.len()));
    }
    let truth_error = truth.map(|t| {
        let (a, b) = handeye::difference(&x, &handeye::isometry(&t.base_from_camera));
        let (c, e) = handeye::difference(&y, &handeye::isometry(&t.gripper_from_tag));
        let (f, g) = handeye::difference(
            &closed.base_from_camera,
            &handeye::isometry(&t.base_from_camera),
        );
        serde_json::json!({
            "base_from_camera_mm": a, "base_from_camera_deg": b,
            "gripper_from_tag_mm": c, "gripper_from_tag_deg": e,
            "closed_form_base_from_camera_mm": f, "closed_form_base_from_camera_deg": g,
        })
    });
    Ok(Report {
        solver: solver.name().into(),
        refined,
        base_from_camera: rows(&x),
        base_from_color: rows(&x),
        gripper_from_tag: rows(&y),
        samples_used: d.samples.len(),
        skipped: d.skipped.clone(),
        residual_translation_mm: rms_t,
        residual_rotation_deg: (sr / n).sqrt(),
        reprojection_px: rms_px,
        loo_translation_mm: lt / n,
        loo_rotation_deg: lr / n,
        loo_reprojection_px: lp / n,
        rotation_span_deg: closed.rotation_span_deg,
        pairs_used: closed.pairs_used,
        pairs_rejected: closed.pairs_rejected,
        per_sample,
        warnings,
        rejected: Vec::new(),
        camera_serial: None,
        stream: [0, 0],
        solved_at_unix_s: 0,
        tag_depth_ratio: None,
        truth_error,
    })
}

#[cfg(feature = "apriltag")]
fn read_text(p: &Path) -> Result<String, Failure> {
    pleura_camera::read::read_text_bounded(p).map_err(Failure::data)
}

#[cfg(not(feature = "apriltag"))]
fn solve(_: &SolveArgs, _: &pleura::config::CalibrationConfig) -> Result<u8, Failure> {
    Err(Failure::config(anyhow::anyhow!(
        "tag detection needs a pleura built with the `apriltag` feature"
    )))
}

#[cfg(not(feature = "apriltag"))]
fn check(_: &CheckArgs, _: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    Err(Failure::config(anyhow::anyhow!(
        "tag detection needs a pleura built with the `apriltag` feature"
    )))
}

#[cfg(not(feature = "apriltag"))]
fn bench(_: &BenchArgs) -> Result<u8, Failure> {
    Err(Failure::config(anyhow::anyhow!(
        "tag detection needs a pleura built with the `apriltag` feature"
    )))
}

/// Detect and pose the tag in grey images.
#[cfg(feature = "apriltag")]
pub fn detect_all(
    images: &[Shot],
    k: &IntrinsicsMeta,
    spec: &TagSpec,
    gates: Gates,
) -> Result<Detected, String> {
    let cam = pleura::ingest::camera_from_meta(k);
    let mut det = detect::TagDetector::new(spec.family)?;
    let mut d = Detected {
        samples: Vec::new(),
        observations: Vec::new(),
        names: Vec::new(),
        pnp_px: Vec::new(),
        detection: Vec::new(),
        tag_z_m: Vec::new(),
        skipped: Vec::new(),
    };
    let obj = spec.corners();
    for shot in images {
        let name = &shot.name;
        let Some(f) = det.find(&shot.grey, k.width as usize, k.height as usize, spec)? else {
            d.skipped.push((
                name.clone(),
                format!("tag {} id {} not found", spec.family.name(), spec.id),
            ));
            continue;
        };
        // Glare, blur or a tag at the edge of view: not trusted.
        if f64::from(f.margin) < gates.min_decision_margin {
            d.skipped.push((
                name.clone(),
                format!(
                    "decision margin {:.0} below the {:.0} limit ([calibration] min_decision_margin): glare, blur or too oblique",
                    f.margin, gates.min_decision_margin
                ),
            ));
            continue;
        }
        if f.hamming > gates.max_bits_corrected as usize {
            d.skipped.push((
                name.clone(),
                format!(
                    "{} corrected bit(s), over the {} allowed ([calibration] max_bits_corrected)",
                    f.hamming, gates.max_bits_corrected
                ),
            ));
            continue;
        }
        let Some(p) = pleura::calib::pnp::square_pose(&cam, &obj, &f.corners) else {
            d.skipped
                .push((name.clone(), "no pose from the corners".into()));
            continue;
        };
        d.samples.push(Sample {
            base_from_gripper: shot.base_from_gripper,
            camera_from_tag: p.camera_from_tag,
        });
        d.observations.push(pleura::calib::refine::Observation {
            base_from_gripper: shot.base_from_gripper,
            corners_px: f.corners,
        });
        d.names.push(name.clone());
        d.pnp_px.push(p.rms_px);
        d.detection.push((f.margin, f.hamming));
        d.tag_z_m
            .push((p.camera_from_tag.translation.z, shot.tag_depth_m));
    }
    Ok(d)
}

#[cfg(feature = "apriltag")]
/// The tag's size against depth: the median of (distance by the pose from
/// the corners) / (distance in the depth image) over the samples that have
/// a depth, and how many had one; `None` when none had.
pub fn tag_depth_ratio(d: &Detected) -> Option<(f64, usize)> {
    let mut r: Vec<f64> = d
        .tag_z_m
        .iter()
        .filter_map(|&(z, depth)| depth.filter(|m| *m > 0.0).map(|m| z / m))
        .filter(|r| r.is_finite())
        .collect();
    if r.is_empty() {
        return None;
    }
    r.sort_by(f64::total_cmp);
    let n = r.len();
    let med = if n % 2 == 1 {
        r[n / 2]
    } else {
        0.5 * (r[n / 2 - 1] + r[n / 2])
    };
    Some((med, n))
}

#[cfg(feature = "apriltag")]
/// The samples a robust re-solve drops: reprojection over
/// `OUTLIER_FACTOR` × the median and over `OUTLIER_FLOOR_PX`, as long as
/// they are at most `MAX_OUTLIER_FRACTION` of the samples (more is not a
/// few bad samples but a bad set, which the limits refuse whole).
fn outliers(report: &Report) -> Vec<(usize, f64, f64)> {
    const OUTLIER_FACTOR: f64 = 4.0;
    const OUTLIER_FLOOR_PX: f64 = 1.0;
    const MAX_OUTLIER_FRACTION: f64 = 0.2;
    let px: Vec<f64> = report
        .per_sample
        .iter()
        .map(|s| s["reprojection_px"].as_f64().unwrap_or(f64::INFINITY))
        .collect();
    let mut sorted = px.clone();
    sorted.sort_by(f64::total_cmp);
    let Some(&median) = sorted.get(sorted.len() / 2) else {
        return Vec::new();
    };
    let bound = (OUTLIER_FACTOR * median).max(OUTLIER_FLOOR_PX);
    let out: Vec<(usize, f64, f64)> = px
        .iter()
        .enumerate()
        .filter(|(_, p)| p.is_nan() || **p > bound)
        .map(|(i, p)| (i, *p, median))
        .collect();
    if out.len() as f64 > MAX_OUTLIER_FRACTION * px.len() as f64 {
        return Vec::new();
    }
    out
}

#[cfg(feature = "apriltag")]
fn grey_of(img: &pleura_camera::ColorImage) -> Vec<u8> {
    img.rgb
        .chunks_exact(3)
        .map(|p| {
            ((299 * u32::from(p[0]) + 587 * u32::from(p[1]) + 114 * u32::from(p[2]) + 500) / 1000)
                as u8
        })
        .collect()
}

#[cfg(feature = "apriltag")]
fn solve(a: &SolveArgs, limits: &pleura::config::CalibrationConfig) -> Result<u8, Failure> {
    let solver: Solver = a
        .solver
        .parse()
        .map_err(|e: String| Failure::config(anyhow::anyhow!(e)))?;
    let dir = &a.dir;
    let cam = pleura::calib::folder::parse_camera(&read_text(&dir.join("camera.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let spec = pleura::calib::folder::parse_tag(&read_text(&dir.join("tag.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let samples = pleura::calib::folder::parse_samples(&read_text(&dir.join("samples.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let truth_path = dir.join("truth.json");
    let truth = if truth_path.exists() {
        Some(
            pleura::calib::folder::parse_truth(&read_text(&truth_path)?)
                .map_err(|e| Failure::data(anyhow::anyhow!(e)))?,
        )
    } else {
        None
    };
    let k = &cam.intrinsics;
    let mut images = Vec::new();
    for e in &samples.samples {
        let img = pleura_camera::replay::read_color(&dir.join(&e.image), k.width, k.height)
            .map_err(Failure::data)?;
        images.push(Shot {
            name: e.image.clone(),
            grey: grey_of(&img),
            base_from_gripper: handeye::isometry(&e.base_from_gripper),
            tag_depth_m: e.tag_depth_m,
        });
    }
    let mut d = detect_all(&images, k, &spec, Gates::of(limits))
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let pc = pleura::ingest::camera_from_meta(k);
    let solve_once = |d: &Detected| {
        solve_detected(d, &pc, &spec, solver, !a.no_refine, truth.as_ref())
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", dir.display())))
    };
    let mut report = solve_once(&d)?;
    // Robust: a few samples far off the rest (a bad detection, a pose read
    // while the arm moved) are dropped, named, and the rest re-solved.
    let drop = outliers(&report);
    if !drop.is_empty() && d.samples.len() - drop.len() >= 3 {
        let idx: Vec<usize> = drop.iter().map(|o| o.0).collect();
        d = d.without(&idx, |i| {
            let (_, px, med) = drop.iter().find(|o| o.0 == i).copied().unwrap_or_default();
            format!("outlier: reprojection {px:.2} px against the samples' median {med:.2} px; dropped and the rest re-solved")
        });
        report = solve_once(&d)?;
        report.warnings.push(format!(
            "{} outlier sample(s) dropped and the rest re-solved (see skipped)",
            idx.len()
        ));
    }
    // The tag's size against the depth at the tag: the poses from the
    // corners scale with the size, the depth does not.
    match tag_depth_ratio(&d) {
        Some((ratio, n)) => {
            report.tag_depth_ratio = Some(ratio);
            if !((1.0 - limits.max_tag_depth_error)..=(1.0 + limits.max_tag_depth_error))
                .contains(&ratio)
            {
                report.rejected.push(format!(
                    "tag size: the poses from the corners put the tag {ratio:.2}x as far as the depth image does (median of {n}), outside 1 ± {:.2} ([calibration] max_tag_depth_error): size_m {} m is wrong, about {:.4} m by the depth (a tagStandard41h12's size is its border square, 5/9 of the printed edge)",
                    limits.max_tag_depth_error,
                    spec.size_m,
                    spec.size_m / ratio
                ));
            }
        }
        None => report.warnings.push(
            "the tag's size is not checked against depth: samples.json has no tag_depth_m".into(),
        ),
    }
    report.camera_serial.clone_from(&cam.serial);
    report.stream = [k.width, k.height];
    report.solved_at_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    // A result past the limits is refused: written only as
    // `<out>.rejected.json`, never where a camera's calibration reads it.
    if report.reprojection_px.is_nan() || report.reprojection_px > limits.max_reprojection_px {
        report.rejected.push(format!(
            "reprojection {:.2} px over the {:.2} px limit ([calibration] max_reprojection_px): check the tag's size (a tagStandard41h12's is its border square, 5/9 of the printed edge), the intrinsics and the gripper poses",
            report.reprojection_px, limits.max_reprojection_px
        ));
    }
    if report.loo_translation_mm.is_nan()
        || report.loo_translation_mm > limits.max_loo_translation_mm
    {
        report.rejected.push(format!(
            "leave-one-out {:.2} mm over the {:.2} mm limit ([calibration] max_loo_translation_mm): the samples disagree",
            report.loo_translation_mm, limits.max_loo_translation_mm
        ));
    }
    let rejected = !report.rejected.is_empty();
    if let Some(out) = &a.out {
        if rejected {
            let stem = out.file_stem().map_or_else(
                || "calibration".to_owned(),
                |s| s.to_string_lossy().into_owned(),
            );
            let to = out.with_file_name(format!("{stem}.rejected.json"));
            write_json(&to, &report)?;
            // A stale accepted file would still be read: it goes.
            let _ = std::fs::remove_file(out);
            eprintln!("calibration refused, written to {} only", to.display());
        } else {
            write_json(out, &report)?;
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).map_err(Failure::other)?
        );
    } else {
        println!(
            "{} ({}), {} samples ({} skipped): residual {:.2} mm {:.3}°, reprojection {:.3} px; leave-one-out {:.2} mm {:.3}° {:.3} px; span {:.1}°",
            report.solver,
            if report.refined { "refined" } else { "closed form" },
            report.samples_used,
            report.skipped.len(),
            report.residual_translation_mm,
            report.residual_rotation_deg,
            report.reprojection_px,
            report.loo_translation_mm,
            report.loo_rotation_deg,
            report.loo_reprojection_px,
            report.rotation_span_deg
        );
        if let Some(t) = &report.truth_error {
            println!("against truth.json: {t}");
        }
        for w in &report.warnings {
            println!("warning: {w}");
        }
        for (name, why) in &report.skipped {
            println!("skipped {name}: {why}");
        }
    }
    if rejected {
        for r in &report.rejected {
            eprintln!("refused: {r}");
        }
        return Ok(crate::EXIT_REFUSED);
    }
    Ok(0)
}

#[cfg(feature = "apriltag")]
fn bench(a: &BenchArgs) -> Result<u8, Failure> {
    let truth = Truth::reference_like();
    let k = synth_camera();
    let spec = TagSpec {
        family: Family::TagStandard41h12,
        id: 0,
        size_m: 0.072,
    };
    let tf = TruthFile {
        base_from_camera: rows(&truth.base_from_camera),
        gripper_from_tag: rows(&truth.gripper_from_tag),
    };
    let pc = pleura::ingest::camera_from_meta(&k);
    println!(
        "calibrate bench: {} samples, tagStandard41h12 72 mm, D415-like colour camera 640x480, blur 0.6 px, seed {}",
        a.samples, a.seed
    );
    println!(
        "{:>9} {:>11} | {:>21} | {:>21} | {:>9}",
        "noise px", "solver", "closed form mm / deg", "refined mm / deg", "loo mm"
    );
    for noise in [0.0, 0.3, 1.0] {
        // Without noise is without any: no corner noise, no sensor noise.
        let sensor = if noise == 0.0 { 0.0 } else { 2.0 };
        let r = render_samples(
            &truth,
            &k,
            &spec,
            a.samples as usize,
            noise,
            0.6,
            sensor,
            a.seed,
        )
        .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
        let images: Vec<Shot> = r
            .into_iter()
            .enumerate()
            .map(|(i, s)| Shot {
                name: format!("{i:03}"),
                grey: s.grey,
                base_from_gripper: s.base_from_gripper,
                tag_depth_m: None,
            })
            .collect();
        let gates = Gates::of(&pleura::config::CalibrationConfig::default());
        let d = detect_all(&images, &k, &spec, gates)
            .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
        for solver in Solver::ALL {
            let rep = solve_detected(&d, &pc, &spec, solver, true, Some(&tf))
                .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
            let t = rep.truth_error.unwrap_or_default();
            let g = |k: &str| t[k].as_f64().unwrap_or(f64::NAN);
            println!(
                "{noise:>9.1} {:>11} | {:>9.3} / {:>9.4} | {:>9.3} / {:>9.4} | {:>9.3}{}",
                solver.name(),
                g("closed_form_base_from_camera_mm"),
                g("closed_form_base_from_camera_deg"),
                g("base_from_camera_mm"),
                g("base_from_camera_deg"),
                rep.loo_translation_mm,
                if d.skipped.is_empty() {
                    String::new()
                } else {
                    format!("  ({} not detected)", d.skipped.len())
                }
            );
        }
    }
    Ok(0)
}

#[cfg(feature = "apriltag")]
fn line(img: &mut pleura_camera::ColorImage, a: Point2<f64>, b: Point2<f64>, c: [u8; 3]) {
    let n = ((b - a).norm().ceil() as usize).clamp(1, 4000);
    for i in 0..=n {
        let p = a + (b - a) * (i as f64 / n as f64);
        img.put(p.x.round() as i64, p.y.round() as i64, c);
    }
}

/// One image to check: what it shows and where the arm was.
#[cfg(feature = "apriltag")]
struct CheckImage {
    name: String,
    image: pleura_camera::ColorImage,
    base_from_gripper: Isometry3<f64>,
}

/// What `check` compares: the images, the camera's intrinsics, the tag,
/// and the calibration (`base_from_camera`, `gripper_from_tag`).
#[cfg(feature = "apriltag")]
struct CheckSet {
    images: Vec<CheckImage>,
    intrinsics: IntrinsicsMeta,
    spec: TagSpec,
    x: Isometry3<f64>,
    y: Isometry3<f64>,
}

/// A calibration file's two transforms, validated.
#[cfg(feature = "apriltag")]
fn calibration_file(p: &Path) -> Result<(Isometry3<f64>, Isometry3<f64>), Failure> {
    #[derive(serde::Deserialize)]
    struct CalFile {
        base_from_camera: [[f64; 4]; 4],
        gripper_from_tag: [[f64; 4]; 4],
    }
    let cal: CalFile = serde_json::from_str(&read_text(p)?)
        .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", p.display())))?;
    for (m, f) in [
        (&cal.base_from_camera, "base_from_camera"),
        (&cal.gripper_from_tag, "gripper_from_tag"),
    ] {
        pleura_camera::format::validate_rigid(m, p, f).map_err(Failure::data)?;
    }
    Ok((
        handeye::isometry(&cal.base_from_camera),
        handeye::isometry(&cal.gripper_from_tag),
    ))
}

/// The TCP pose `x,y,z,rx,ry,rz` as `base_from_gripper`.
#[cfg(feature = "apriltag")]
fn tcp_pose(v: &[f64]) -> Result<Isometry3<f64>, Failure> {
    let ok = v.len() == 6
        && v.iter().all(|x| x.is_finite())
        && v[..3].iter().all(|x| x.abs() <= 2.0)
        && nalgebra::Vector3::new(v[3], v[4], v[5]).norm() <= 2.0 * std::f64::consts::PI;
    if !ok {
        return Err(Failure::config(anyhow::anyhow!(
            "--tcp-pose {v:?}: six finite numbers x,y,z (m, within 2 m of the base), rx,ry,rz (a rotation vector, rad)"
        )));
    }
    Ok(pose6_isometry(&[v[0], v[1], v[2], v[3], v[4], v[5]]))
}

#[cfg(feature = "apriltag")]
fn pose6_isometry(p: &[f64; 6]) -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::new(p[0], p[1], p[2]),
        nalgebra::UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(p[3], p[4], p[5])),
    )
}

/// A calibration folder: every image with its gripper pose.
#[cfg(feature = "apriltag")]
fn check_folder(dir: &Path, a: &CheckArgs) -> Result<CheckSet, Failure> {
    let cam = pleura::calib::folder::parse_camera(&read_text(&dir.join("camera.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let spec = pleura::calib::folder::parse_tag(&read_text(&dir.join("tag.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let samples = pleura::calib::folder::parse_samples(&read_text(&dir.join("samples.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let cal = a.calibration.as_ref().ok_or_else(|| {
        Failure::config(anyhow::anyhow!(
            "a calibration folder is checked against a calibration file: give --calibration"
        ))
    })?;
    let (x, y) = calibration_file(cal)?;
    let k = cam.intrinsics;
    let mut images = Vec::with_capacity(samples.samples.len());
    for e in &samples.samples {
        images.push(CheckImage {
            name: e.image.clone(),
            image: pleura_camera::replay::read_color(&dir.join(&e.image), k.width, k.height)
                .map_err(Failure::data)?,
            base_from_gripper: handeye::isometry(&e.base_from_gripper),
        });
    }
    Ok(CheckSet {
        images,
        intrinsics: k,
        spec,
        x,
        y,
    })
}

/// The calibration to check a capture or the live cell against: the file,
/// or the camera's own with the configured tag mounting (the live cell
/// then takes the solved mount from its camera's calibration file).
#[cfg(feature = "apriltag")]
fn calibration_or(
    a: &CheckArgs,
    cfg: &pleura::config::PleuraConfig,
    base_from_camera: &[[f64; 4]; 4],
) -> Result<(Isometry3<f64>, Isometry3<f64>), Failure> {
    match &a.calibration {
        Some(p) => calibration_file(p),
        None => Ok((
            handeye::isometry(base_from_camera),
            handeye::isometry(&cfg.calibration.gripper_from_tag),
        )),
    }
}

/// A pleura-capture/1 folder: the chosen view, the arm where `--tcp-pose`
/// says it was.
#[cfg(feature = "apriltag")]
fn check_capture(
    dir: &Path,
    a: &CheckArgs,
    cfg: &pleura::config::PleuraConfig,
) -> Result<CheckSet, Failure> {
    let capture = pleura_camera::read_capture(dir).map_err(Failure::data)?;
    let names: Vec<&str> = capture.views.iter().map(|v| v.meta.name.as_str()).collect();
    let view = match &a.camera {
        Some(c) => capture.views.iter().find(|v| &v.meta.name == c),
        None if capture.views.len() == 1 => capture.views.first(),
        None => None,
    }
    .ok_or_else(|| {
        Failure::config(anyhow::anyhow!(
            "{}: give --camera, one of {names:?}",
            dir.display()
        ))
    })?;
    let pose = a.tcp_pose.as_ref().ok_or_else(|| {
        Failure::config(anyhow::anyhow!(
            "a capture does not record the arm: give --tcp-pose x,y,z,rx,ry,rz (the pose the arm reported when it was taken)"
        ))
    })?;
    let (x, y) = calibration_or(a, cfg, &view.meta.base_from_color)?;
    Ok(CheckSet {
        images: vec![CheckImage {
            name: view.meta.name.clone(),
            image: view.color_image().map_err(Failure::data)?.clone(),
            base_from_gripper: tcp_pose(pose)?,
        }],
        intrinsics: view.meta.color_intrinsics.clone(),
        spec: cfg.calibration.tag(),
        x,
        y,
    })
}

/// The live cell: a view from the camera now, the pose the arm reports.
#[cfg(feature = "apriltag")]
fn check_live(a: &CheckArgs, cfg: &pleura::config::PleuraConfig) -> Result<CheckSet, Failure> {
    let name = a.camera.as_ref().ok_or_else(|| {
        Failure::config(anyhow::anyhow!(
            "give a folder to check, or --camera NAME to check the live cell"
        ))
    })?;
    if a.tcp_pose.is_some() {
        return Err(Failure::config(anyhow::anyhow!(
            "--tcp-pose belongs to a capture; the live cell reads the arm"
        )));
    }
    let mut camera = live::LiveCamera::open(cfg, name)?;
    let mut driver = super::daemon::motion::driver(cfg)
        .map_err(|e| Failure::config(anyhow::anyhow!("robot: {e}")))?;
    let state = driver
        .robot()
        .read_state()
        .map_err(|e| Failure::other(anyhow::anyhow!("the arm cannot be read: {e}")))?;
    // The arm held (read every cycle) while the view is taken; it must not
    // move meanwhile.
    let (f, moved_mm) = hold_while(driver.robot(), &state, || camera.grab())
        .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    let f = f?;
    if moved_mm > 0.5 {
        return Err(Failure::data(anyhow::anyhow!(
            "the arm moved {moved_mm:.1} mm while the view was taken: hold it still"
        )));
    }
    let (x, mut y) = calibration_or(a, cfg, &f.view.meta.base_from_color)?;
    // The camera's own calibration file carries the solved tag mount:
    // checked against the nominal one, the live cell would raise a false
    // drift alarm of however far the bracket sits from nominal.
    let own_file = cfg
        .cameras
        .iter()
        .find(|c| &c.name == name)
        .and_then(|c| c.calibration.clone());
    if let (None, Some(file)) = (&a.calibration, own_file) {
        let file = Path::new(".").join(file);
        let v: serde_json::Value = serde_json::from_str(&read_text(&file)?)
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", file.display())))?;
        if let Ok(m) = serde_json::from_value::<[[f64; 4]; 4]>(v["gripper_from_tag"].clone()) {
            pleura_camera::format::validate_rigid(&m, &file, "gripper_from_tag")
                .map_err(Failure::data)?;
            y = handeye::isometry(&m);
            println!("check: the tag mount solved in {}", file.display());
        }
    }
    Ok(CheckSet {
        images: vec![CheckImage {
            name: name.clone(),
            image: f.view.color_image().map_err(Failure::data)?.clone(),
            base_from_gripper: pose6_isometry(&state.tcp_pose),
        }],
        intrinsics: f.view.meta.color_intrinsics,
        spec: cfg.calibration.tag(),
        x,
        y,
    })
}

#[cfg(feature = "apriltag")]
/// Where the checks of a calibration are kept: beside its file.
fn history_file(a: &CheckArgs, cfg: &pleura::config::PleuraConfig) -> Option<PathBuf> {
    let file = a.calibration.clone().or_else(|| {
        let name = a.camera.as_deref()?;
        cfg.cameras
            .iter()
            .find(|c| c.name == name)?
            .calibration
            .clone()
    })?;
    let mut p = file.into_os_string();
    p.push(".history.jsonl");
    Some(PathBuf::from(p))
}

/// One line per check, appended; the file kept to its last 1000 lines.
fn append_history(path: &Path, line: &serde_json::Value) -> Result<(), String> {
    const KEEP: usize = 1000;
    let old = match crate::cmd::read_text_file(path, "check history") {
        Ok(t) => t,
        Err(_) if !path.exists() => String::new(),
        Err(e) => return Err(format!("{e:#}")),
    };
    let mut lines: Vec<&str> = old.lines().filter(|l| !l.trim().is_empty()).collect();
    let new = line.to_string();
    lines.push(&new);
    let from = lines.len().saturating_sub(KEEP);
    let text = lines[from..].join("\n") + "\n";
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| format!("{}: {e}", path.display()))
}

fn print_history(a: &CheckArgs, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    let Some(path) = history_file(a, cfg) else {
        return Err(Failure::config(anyhow::anyhow!(
            "--history: name the calibration (--calibration FILE, or --camera NAME with a [[cameras]] calibration file)"
        )));
    };
    if !path.exists() {
        println!("no checks of this calibration yet ({})", path.display());
        return Ok(0);
    }
    let text = crate::cmd::read_text_file(&path, "check history").map_err(Failure::data)?;
    println!(
        "{:<20} {:>10} {:>7} {:>8}  verdict",
        "checked (UTC)", "camera", "images", "gap px"
    );
    for l in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(l)
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", path.display())))?;
        let at = v["at_unix_s"].as_u64().unwrap_or(0);
        println!(
            "{:<20} {:>10} {:>7} {:>8.2}  {}",
            utc(at),
            v["camera"].as_str().unwrap_or("-"),
            v["images"].as_u64().unwrap_or(0),
            v["mean_px"].as_f64().unwrap_or(f64::NAN),
            if v["drifted"] == true {
                "drifted"
            } else {
                "ok"
            }
        );
    }
    Ok(0)
}

/// `YYYY-MM-DD HH:MM:SS` of Unix seconds (UTC; civil from days, Howard
/// Hinnant's algorithm).
fn utc(t: u64) -> String {
    let days = (t / 86_400) as i64;
    let secs = t % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

fn check(a: &CheckArgs, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    if a.history {
        return print_history(a, cfg);
    }
    let Some(out_dir) = a.out.clone() else {
        return Err(Failure::config(anyhow::anyhow!("--out is needed to check")));
    };
    let set = match &a.dir {
        Some(d) if d.join("samples.json").exists() => check_folder(d, a)?,
        Some(d) if d.join("capture.json").exists() => check_capture(d, a, cfg)?,
        Some(d) => {
            return Err(Failure::data(anyhow::anyhow!(
                "{}: neither a calibration folder (samples.json) nor a capture (capture.json)",
                d.display()
            )))
        }
        None => check_live(a, cfg)?,
    };
    let CheckSet {
        images,
        intrinsics: k,
        spec,
        x,
        y,
    } = set;
    let pc = pleura::ingest::camera_from_meta(&k);
    let mut det =
        detect::TagDetector::new(spec.family).map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    std::fs::create_dir_all(&out_dir).map_err(Failure::other)?;
    let obj = spec.corners();
    let (mut sum, mut n) = (0.0, 0usize);
    for CheckImage {
        name,
        mut image,
        base_from_gripper: g,
    } in images
    {
        if (image.width, image.height) != (k.width, k.height) {
            return Err(Failure::data(anyhow::anyhow!(
                "{name}: the image is {}x{}, the intrinsics {}x{}",
                image.width,
                image.height,
                k.width,
                k.height
            )));
        }
        let predicted: Vec<Option<Point2<f64>>> = obj
            .iter()
            .map(|p| pc.project(&(x.inverse() * g * y * p)))
            .collect();
        let found = det
            .find(&grey_of(&image), k.width as usize, k.height as usize, &spec)
            .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
        let mut gap = None;
        if let Some(f) = found {
            for i in 0..4 {
                line(
                    &mut image,
                    f.corners[i],
                    f.corners[(i + 1) % 4],
                    [0, 220, 0],
                );
            }
            let d: Vec<f64> = predicted
                .iter()
                .zip(&f.corners)
                .filter_map(|(p, c)| p.map(|p| (p - c).norm()))
                .collect();
            if d.len() == 4 {
                let m = d.iter().sum::<f64>() / 4.0;
                gap = Some(m);
                sum += m;
                n += 1;
            }
        }
        if predicted.iter().all(Option::is_some) {
            let p: Vec<Point2<f64>> = predicted.iter().flatten().copied().collect();
            for i in 0..4 {
                line(&mut image, p[i], p[(i + 1) % 4], [230, 0, 0]);
            }
        }
        let stem = name.rsplit_once('.').map_or(name.as_str(), |(s, _)| s);
        let out = out_dir.join(format!("{stem}_check.png"));
        let png = image::RgbImage::from_raw(image.width, image.height, image.rgb)
            .ok_or_else(|| Failure::other(anyhow::anyhow!("image size")))?;
        png.save(&out).map_err(Failure::other)?;
        match gap {
            Some(m) => println!("{name}: corners {m:.2} px from where the calibration puts them"),
            None => println!("{name}: tag not seen (only the calibration's corners drawn)"),
        }
    }
    if n == 0 {
        return Err(Failure::data(anyhow::anyhow!(
            "the tag was not seen in any image (overlays of where the calibration puts it in {})",
            out_dir.display()
        )));
    }
    let mean = sum / n as f64;
    println!(
        "mean corner gap {mean:.2} px over {n} image{}; overlays in {}",
        if n == 1 { "" } else { "s" },
        out_dir.display()
    );
    let drifted = mean > a.max_px;
    if let Some(h) = history_file(a, cfg) {
        let line = serde_json::json!({
            "at_unix_s": std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            "camera": a.camera,
            "from": a.dir.as_ref().map_or_else(|| "live".to_owned(), |d| d.display().to_string()),
            "images": n,
            "mean_px": mean,
            "max_px": a.max_px,
            "drifted": drifted,
        });
        match append_history(&h, &line) {
            Ok(()) => println!(
                "recorded in {} (pleura calibrate check --history)",
                h.display()
            ),
            Err(e) => eprintln!("warning: the check's history was not written: {e}"),
        }
    }
    if drifted {
        println!(
            "the calibration has drifted: mean gap {mean:.2} px > {} px",
            a.max_px
        );
        return Ok(crate::EXIT_REFUSED);
    }
    Ok(0)
}

/// Where a camera is and how it sees: a `[[cameras]]` entry (its
/// calibration, nominal D415 colour intrinsics for its mode) or a camera
/// of the replay capture (its recorded calibration and intrinsics).
pub fn placement(
    cfg: &pleura::config::PleuraConfig,
    name: &str,
) -> Result<(Isometry3<f64>, IntrinsicsMeta), Failure> {
    if let Some(c) = cfg.cameras.iter().find(|c| c.name == name) {
        let m = c.base_from_color(Path::new(".")).map_err(Failure::config)?;
        let (w, h) = (c.color.width, c.color.height);
        // A D415's colour camera sees 42.5° vertically in its 16:9 and
        // its 4:3 modes alike: fx ≈ fy ≈ (h/2) / tan(21.25°) ≈ 1.28 × h
        // (922 px at 1280 × 720, 614 px at 640 × 480).
        let f = 1.28 * f64::from(h);
        let k = IntrinsicsMeta {
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: f64::from(w) / 2.0,
            cy: f64::from(h) / 2.0,
            model: DistortionModel::None,
            coeffs: [0.0; 5],
        };
        return Ok((handeye::isometry(&m), k));
    }
    let dir = Path::new(&cfg.daemon.replay_front);
    if !cfg.daemon.replay_front.is_empty() {
        let p = dir.join("capture.json");
        let meta = pleura_camera::format::parse_capture_meta(&read_text_any(&p)?, &p)
            .map_err(Failure::data)?;
        if let Some(c) = meta.cameras.iter().find(|c| c.name == name) {
            return Ok((
                handeye::isometry(&c.base_from_color),
                c.color_intrinsics.clone(),
            ));
        }
    }
    Err(Failure::config(anyhow::anyhow!(
        "no camera {name:?} in [[cameras]] or in [daemon] replay_front's capture"
    )))
}

fn read_text_any(p: &Path) -> Result<String, Failure> {
    pleura_camera::read::read_text_bounded(p).map_err(Failure::data)
}

fn plan(a: &PlanArgs, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    let v = plan_json(cfg, &a.camera, a.seed)?;
    match &a.out {
        Some(out) => {
            write_json(out, &v)?;
            println!(
                "planned {} poses for camera {} (rotation span {:.1}°, from {} candidates): {}",
                v["poses"].as_array().map_or(0, Vec::len),
                a.camera,
                v["rotation_span_deg"].as_f64().unwrap_or(f64::NAN),
                v["candidates"],
                out.display()
            );
        }
        None => println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(Failure::other)?
        ),
    }
    Ok(0)
}

fn plan_json(
    cfg: &pleura::config::PleuraConfig,
    camera: &str,
    seed: u64,
) -> Result<serde_json::Value, Failure> {
    let (x, k) = placement(cfg, camera)?;
    let env = pleura_envelope::Envelope::new(cfg.motion.envelope)
        .map_err(|e| Failure::config(anyhow::anyhow!("{e}")))?;
    let c = &cfg.calibration;
    let spec = pleura::calib::plan::PlanSpec {
        samples: c.samples as usize,
        tilt_deg: c.tilt_deg,
        min_distance_m: c.min_distance_m,
        max_distance_m: c.max_distance_m,
        margin_px: 25.0,
        seed,
        min_gripper_z_m: c.floor_z_m + c.tag_reach_m(),
    };
    let y = handeye::isometry(&c.gripper_from_tag);
    let cam = pleura::ingest::camera_from_meta(&k);
    // Where the arm starts (the simulator's and the fake's start pose).
    let sp = &cfg.robot.sim.start_pose;
    let start = Isometry3::from_parts(
        nalgebra::Translation3::new(sp[0], sp[1], sp[2]),
        nalgebra::UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(sp[3], sp[4], sp[5])),
    );
    let p = pleura::calib::plan::plan(&env, &cam, &x, &y, &c.tag(), &spec, &start)
        .map_err(|e| Failure::data(anyhow::anyhow!("camera {camera}: {e}")))?;
    let poses: Vec<serde_json::Value> = p
        .base_from_gripper
        .iter()
        .map(|g| {
            let t = pleura_envelope::ToolPose {
                position_in_base: nalgebra::Point3::from(g.translation.vector),
                base_from_tool: g.rotation.to_rotation_matrix().into_inner(),
            };
            serde_json::json!({"base_from_gripper": rows(g), "pose6": t.to_pose6()})
        })
        .collect();
    Ok(serde_json::json!({
        "camera": camera,
        "tag": c.tag(),
        "base_from_camera_nominal": rows(&x),
        "intrinsics": k,
        "rotation_span_deg": p.rotation_span_deg,
        "candidates": p.candidates,
        "poses": poses,
    }))
}

/// Move the arm to `to` by validated legs (up to the higher height,
/// across, down), watching each: anything but "reached" in time stops it.
fn move_to(
    robot: &mut dyn pleura_robot::Robot,
    env: &pleura_envelope::Envelope,
    approach: &pleura::motion::plan::ApproachConfig,
    to: &pleura_envelope::ToolPose,
) -> Result<pleura_robot::RobotState, String> {
    use pleura_robot::MotionStatus;
    let s = robot
        .read_state()
        .map_err(|e| format!("the arm cannot be read: {e}"))?;
    let from = pleura_envelope::ToolPose::from_pose6(&s.tcp_pose);
    let legs =
        pleura::motion::plan::plan_park(&from, to, env, approach).map_err(|e| e.to_string())?;
    let period = std::time::Duration::from_secs_f64(robot.cycle_s());
    for leg in legs {
        // The controller's contact detection watches every leg (it stops
        // the arm where the tag meets something even if this process
        // freezes); the host's force limit below stays on top.
        robot
            .start_guarded_linear(&leg)
            .map_err(|e| format!("the move was refused: {e}"))?;
        let budget = leg.length_m() / leg.speed_mps()
            + leg.speed_mps() / leg.accel_mps2()
            + approach.phase_margin_s;
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(budget);
        loop {
            std::thread::sleep(period);
            if interrupted() {
                return Err(stop_for_interrupt(robot));
            }
            let s = match robot.read_state() {
                Ok(s) => s,
                Err(e) => {
                    let _ = robot.stop();
                    return Err(format!("the arm cannot be read: {e}"));
                }
            };
            if !s.safety.allows_motion() || !s.program_running {
                let _ = robot.stop();
                return Err(format!(
                    "safety {:?}, program running {}",
                    s.safety, s.program_running
                ));
            }
            // The tag meets nothing on its way: a force over the hard limit
            // (or none that can be read) stops the arm and the calibration.
            let limit = env.config().max_contact_force_n;
            if let Some(field) = s.non_finite() {
                let _ = robot.stop();
                return Err(format!("the controller reports a non-finite {field}"));
            }
            if s.force_n() > limit {
                let _ = robot.stop();
                return Err(format!(
                    "force {:.1} N over the {limit:.1} N limit: the arm met something; stopped",
                    s.force_n()
                ));
            }
            match s.motion {
                MotionStatus::Reached => break,
                MotionStatus::Contact {
                    travel_m,
                    force_n,
                    detected_by,
                } => {
                    let _ = robot.stop();
                    return Err(format!(
                        "contact detected by the {} at {force_n:.1} N after {:.0} mm of the leg: the arm met something; stopped",
                        match detected_by {
                            pleura_robot::ContactSource::Controller => "controller",
                            pleura_robot::ContactSource::Host => "host",
                        },
                        travel_m * 1e3
                    ));
                }
                MotionStatus::Moving if std::time::Instant::now() <= deadline => {}
                other => {
                    let _ = robot.stop();
                    return Err(format!("the move ended {other:?} (budget {budget:.1} s)"));
                }
            }
        }
    }
    robot
        .read_state()
        .map_err(|e| format!("the arm cannot be read: {e}"))
}

/// Where `calibrate run` gets its images.
enum Eye {
    /// A simulated cell: the tag rendered where the truth puts it.
    Rendered {
        truth: TruthFile,
        x: Isometry3<f64>,
        y: Isometry3<f64>,
        bitmap: pleura::calib::tag::Bitmap,
    },
    /// A configured camera; `seen`: the serial and colour intrinsics of the
    /// first view (every later view must match them).
    Live {
        camera: live::LiveCamera,
        settle: std::time::Duration,
        seen: Option<(Option<String>, IntrinsicsMeta)>,
    },
}

impl Eye {
    /// The image at the arm's reported pose `actual`.
    fn image(
        &mut self,
        actual: &Isometry3<f64>,
        k: &IntrinsicsMeta,
        spec: &TagSpec,
        seed: u64,
    ) -> Result<(pleura_camera::ColorImage, Option<f64>), Failure> {
        match self {
            Self::Rendered { x, y, bitmap, .. } => {
                let cam = pleura::ingest::camera_from_meta(k);
                let c = x.inverse() * actual * *y;
                let corners: Vec<Point2<f64>> = spec
                    .corners()
                    .iter()
                    .filter_map(|o| cam.project(&(c * o)))
                    .collect();
                let grey = if corners.len() == 4 {
                    render(
                        k.width,
                        k.height,
                        spec,
                        bitmap,
                        &[corners[0], corners[1], corners[2], corners[3]],
                        &Look {
                            seed,
                            ..Look::default()
                        },
                    )
                } else {
                    None
                }
                .unwrap_or_else(|| vec![110; (k.width * k.height) as usize]);
                // The simulated depth camera sees the tag where it is.
                Ok((
                    pleura_camera::ColorImage {
                        width: k.width,
                        height: k.height,
                        rgb: grey.iter().flat_map(|&v| [v, v, v]).collect(),
                    },
                    Some(c.translation.z),
                ))
            }
            Self::Live {
                camera,
                settle,
                seen,
            } => {
                std::thread::sleep(*settle);
                let f = camera.grab()?;
                let now = (
                    f.view.meta.serial.clone(),
                    f.view.meta.color_intrinsics.clone(),
                );
                match seen {
                    None => *seen = Some(now),
                    Some(first) if *first != now => {
                        return Err(Failure::data(anyhow::anyhow!(
                            "the camera changed mid-run (serial or colour intrinsics): {first:?} then {now:?}"
                        )))
                    }
                    Some(_) => {}
                }
                #[cfg(feature = "apriltag")]
                let depth = live::tag_depth_m(&f.view, spec);
                #[cfg(not(feature = "apriltag"))]
                let depth = None;
                let img = f.view.color_image().cloned().map_err(Failure::data)?;
                Ok((img, depth))
            }
        }
    }
}

/// Run `work` on a scoped thread while this one holds the arm: its state
/// read every control cycle (what kicks the controller's watchdog), a
/// safety or program change or an unreadable arm stops it and ends the
/// hold. Returns the work's result and how far (mm) the TCP drifted from
/// `at` meanwhile.
fn hold_while<T: Send>(
    robot: &mut dyn pleura_robot::Robot,
    at: &pleura_robot::RobotState,
    work: impl FnOnce() -> T + Send,
) -> Result<(T, f64), String> {
    let period = std::time::Duration::from_secs_f64(robot.cycle_s());
    let mut moved = 0.0f64;
    std::thread::scope(|scope| {
        let h = std::thread::Builder::new()
            .name("calibrate-image".into())
            .spawn_scoped(scope, work)
            .map_err(|e| format!("cannot start the image task: {e}"))?;
        let mut fault = None;
        while !h.is_finished() {
            std::thread::sleep(period);
            if interrupted() && fault.is_none() {
                fault = Some(stop_for_interrupt(robot));
            }
            match robot.read_state() {
                Ok(s) if !s.safety.allows_motion() || !s.program_running => {
                    let _ = robot.stop();
                    fault.get_or_insert(format!(
                        "while the image was taken: safety {:?}, program running {}",
                        s.safety, s.program_running
                    ));
                }
                Ok(s) => {
                    let d = (0..3)
                        .map(|i| (s.tcp_pose[i] - at.tcp_pose[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    moved = moved.max(d * 1e3);
                }
                Err(e) => {
                    let _ = robot.stop();
                    fault.get_or_insert(format!("the arm cannot be read: {e}"));
                }
            }
        }
        let out = h.join().map_err(|_| "the image task panicked".to_owned())?;
        match fault {
            Some(f) => Err(f),
            None => Ok((out, moved)),
        }
    })
}

/// Ctrl-C, SIGTERM or the operator's STOP during `calibrate run`: the arm
/// is stopped and the run ends (a signal no longer kills the process with
/// the arm moving).
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn interrupted() -> bool {
    INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst)
}

/// Take SIGINT and SIGTERM for the run: they set [`INTERRUPTED`], which
/// every wait of the run reads each control cycle. Returns once the
/// handlers are installed.
fn catch_interrupts() -> Result<(), Failure> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
    std::thread::Builder::new()
        .name("calibrate-signals".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    let _ = tx.send(Err(e.to_string()));
                    return;
                }
            };
            rt.block_on(async move {
                use tokio::signal::unix::{signal, SignalKind};
                let (mut int, mut term) = match (
                    signal(SignalKind::interrupt()),
                    signal(SignalKind::terminate()),
                ) {
                    (Ok(i), Ok(t)) => (i, t),
                    (Err(e), _) | (_, Err(e)) => {
                        let _ = tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = tx.send(Ok(()));
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                }
                INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst);
                eprintln!("calibrate run: interrupted: stopping the arm");
            });
        })
        .map_err(Failure::other)?;
    rx.recv()
        .map_err(Failure::other)?
        .map_err(|e| Failure::other(anyhow::anyhow!("cannot take SIGINT/SIGTERM: {e}")))
}

/// The arm is stopped on an interrupt; wait (bounded) for it to rest.
fn stop_for_interrupt(robot: &mut dyn pleura_robot::Robot) -> String {
    let stopped = robot.stop();
    let period = std::time::Duration::from_secs_f64(robot.cycle_s());
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(3);
    let mut rest = false;
    while std::time::Instant::now() < deadline {
        std::thread::sleep(period);
        if robot.read_state().is_ok_and(|s| s.tcp_speed_mps < 1e-3) {
            rest = true;
            break;
        }
    }
    match (stopped, rest) {
        (Ok(()), true) => "interrupted: the arm was stopped and is at rest".into(),
        (Ok(()), false) => {
            "interrupted: the arm was told to stop but was not seen at rest within 3 s".into()
        }
        (Err(e), _) => format!("interrupted: stopping the arm failed ({e})"),
    }
}

/// Every planned pose keeps the tag assembly above the calibration floor:
/// the gripper at least `min_z` high (the floor plus the tag's reach).
fn check_floor(poses: &[serde_json::Value], min_z: f64, floor: f64) -> Result<(), Failure> {
    for (i, p) in poses.iter().enumerate() {
        let z = p["base_from_gripper"][2][3]
            .as_f64()
            .ok_or_else(|| Failure::data(anyhow::anyhow!("plan pose {i}: no base_from_gripper")))?;
        if z.is_nan() || z < min_z {
            return Err(Failure::data(anyhow::anyhow!(
                "plan pose {i} puts the gripper at z = {z:.3} m: its tag could reach below the calibration floor ([calibration] floor_z_m = {floor:.3} m; the gripper must stay above {min_z:.3} m). Nothing moved"
            )));
        }
    }
    Ok(())
}

fn run_cell(a: &RunArgs, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    if !a.no_patient {
        return Err(Failure::config(anyhow::anyhow!(
            "calibrate run moves the tag through the space a patient lies in: clear the stretcher and the arm's way, then confirm with --no-patient"
        )));
    }
    // What an interrupted run already took (`--resume`), else a fresh folder.
    let done: Vec<SampleEntry> = if a.resume {
        let file = a.out.join("samples.json");
        let taken = pleura::calib::folder::parse_samples(&read_text(&file)?)
            .map_err(|e| Failure::data(anyhow::anyhow!("--resume: {e}")))?
            .samples;
        for e in &taken {
            if !a.out.join(&e.image).is_file() {
                return Err(Failure::data(anyhow::anyhow!(
                    "--resume: {} lists {}, which is not there",
                    file.display(),
                    e.image
                )));
            }
        }
        taken
    } else {
        if a.out.exists() && std::fs::read_dir(&a.out).map_or(true, |mut d| d.next().is_some()) {
            return Err(Failure::config(anyhow::anyhow!(
                "{} exists and is not empty (--resume goes on with an interrupted run)",
                a.out.display()
            )));
        }
        Vec::new()
    };
    let plan = match &a.plan {
        Some(p) => serde_json::from_str::<serde_json::Value>(&read_text_any(p)?)
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", p.display())))?,
        None => plan_json(cfg, &a.camera, a.seed)?,
    };
    let floor = cfg.calibration.floor_z_m;
    let min_z = floor + cfg.calibration.tag_reach_m();
    let poses = plan["poses"].as_array().cloned().unwrap_or_default();
    check_floor(&poses, min_z, floor)?;
    let (_, k) = placement(cfg, &a.camera)?;
    let spec = cfg.calibration.tag();
    let truth = match &a.render_truth {
        Some(p) => Some(
            pleura::calib::folder::parse_truth(&read_text_any(p)?)
                .map_err(|e| Failure::data(anyhow::anyhow!(e)))?,
        ),
        None => None,
    };
    // The eye: rendered through the truth (a simulated cell), or the
    // configured camera, opened before the arm moves.
    let mut eye = match truth {
        Some(truth) => Eye::Rendered {
            x: handeye::isometry(&truth.base_from_camera),
            y: handeye::isometry(&truth.gripper_from_tag),
            bitmap: bitmap(spec.family, spec.id).ok_or_else(|| {
                Failure::config(anyhow::anyhow!("no bitmap for tag id {}", spec.id))
            })?,
            truth,
        },
        None => Eye::Live {
            camera: live::LiveCamera::open(cfg, &a.camera)?,
            settle: std::time::Duration::from_millis(a.settle_ms),
            seen: None,
        },
    };
    let mut k = k;
    let env = pleura_envelope::Envelope::new(cfg.motion.envelope)
        .map_err(|e| Failure::config(anyhow::anyhow!("{e}")))?;
    catch_interrupts()?;
    // The arm (its lock first: a daemon driving it is named), then the
    // operator's STOP where `pleura ctl stop` sends it, before any move.
    let mut driver = super::daemon::motion::driver(cfg)
        .map_err(|e| Failure::config(anyhow::anyhow!("robot: {e}")))?;
    let stop_at = stop_line::listen(&cfg.server.listen, |peer| {
        INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst);
        eprintln!("calibrate run: STOP from {peer}: stopping the arm");
    })
    .map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    println!("calibrate run: STOP is taken on {stop_at} (pleura ctl stop)");
    println!(
        "calibrate run: camera {}, arm: {}",
        a.camera,
        driver.describe()
    );
    // The arm itself starts above the floor (its first leg rises from
    // where it is).
    let z = driver
        .robot()
        .read_state()
        .map_err(|e| Failure::other(anyhow::anyhow!("the arm cannot be read: {e}")))?
        .tcp_pose[2];
    if z.is_nan() || z < min_z {
        return Err(Failure::other(anyhow::anyhow!(
            "the arm is at z = {z:.3} m, below the calibration floor's {min_z:.3} m for the gripper ([calibration] floor_z_m = {floor:.3} m): move it up first. Nothing moved"
        )));
    }
    std::fs::create_dir_all(&a.out).map_err(Failure::other)?;
    if done.len() > poses.len() {
        return Err(Failure::data(anyhow::anyhow!(
            "--resume: {} samples taken, the plan has {} poses",
            done.len(),
            poses.len()
        )));
    }
    if !done.is_empty() {
        println!(
            "calibrate run: resuming at pose {} of {}",
            done.len(),
            poses.len()
        );
    }
    let mut entries = done;
    for (i, p) in poses.iter().enumerate().skip(entries.len()) {
        let m: [[f64; 4]; 4] = serde_json::from_value(p["base_from_gripper"].clone())
            .map_err(|e| Failure::data(anyhow::anyhow!("plan pose {i}: {e}")))?;
        let g = handeye::isometry(&m);
        let to = pleura_envelope::ToolPose {
            position_in_base: nalgebra::Point3::from(g.translation.vector),
            base_from_tool: g.rotation.to_rotation_matrix().into_inner(),
        };
        let s = move_to(driver.robot(), &env, &cfg.motion.approach, &to)
            .map_err(|e| Failure::other(anyhow::anyhow!("pose {i}: {e}")))?;
        // Where the arm says it is, not where it was sent.
        let at = pleura_envelope::ToolPose::from_pose6(&s.tcp_pose);
        let actual = Isometry3::from_parts(
            nalgebra::Translation3::from(at.position_in_base.coords),
            nalgebra::UnitQuaternion::from_rotation_matrix(
                &nalgebra::Rotation3::from_matrix_unchecked(at.base_from_tool),
            ),
        );
        // The image is taken while the arm is held: its state read every
        // cycle (the controller's watchdog is kicked by those reads; a pause
        // longer than its period stops the program), and it must not move.
        let seed = a.seed * 1000 + i as u64;
        let (img, moved_mm) =
            hold_while(driver.robot(), &s, || eye.image(&actual, &k, &spec, seed))
                .map_err(|e| Failure::other(anyhow::anyhow!("pose {i}: {e}")))?;
        let (img, tag_depth_m) = img?;
        if moved_mm > 0.5 {
            return Err(Failure::other(anyhow::anyhow!(
                "pose {i}: the arm moved {moved_mm:.1} mm while the image was taken"
            )));
        }
        let name = format!("{i:03}.png");
        image::RgbImage::from_raw(img.width, img.height, img.rgb)
            .ok_or_else(|| Failure::other(anyhow::anyhow!("image size")))?
            .save(a.out.join(&name))
            .map_err(Failure::other)?;
        entries.push(SampleEntry {
            image: name,
            base_from_gripper: rows(&actual),
            tag_depth_m,
        });
        // Written as taken (a stop at pose 27 of 30 keeps 27: `--resume`).
        write_json_atomic(
            &a.out.join("samples.json"),
            &SamplesFile {
                samples: entries.clone(),
            },
        )?;
        println!(
            "pose {i}: reached ({:+.3}, {:+.3}, {:+.3}) m",
            at.position_in_base.x, at.position_in_base.y, at.position_in_base.z
        );
    }
    // The intrinsics the images were taken with: the device's own for a
    // live camera.
    let serial = match &eye {
        Eye::Live {
            seen: Some((serial, intrinsics)),
            ..
        } => {
            k = intrinsics.clone();
            serial.clone()
        }
        _ => None,
    };
    write_json(
        &a.out.join("camera.json"),
        &CameraFile {
            serial,
            intrinsics: k.clone(),
        },
    )?;
    write_json(&a.out.join("tag.json"), &spec)?;
    write_json(
        &a.out.join("samples.json"),
        &SamplesFile { samples: entries },
    )?;
    if let Eye::Rendered { truth, .. } = &eye {
        write_json(&a.out.join("truth.json"), truth)?;
    }
    drop(eye);
    solve(
        &SolveArgs {
            dir: a.out.clone(),
            solver: a.solver.clone(),
            no_refine: false,
            json: false,
            out: Some(a.out.join("calibration.json")),
        },
        &cfg.calibration,
    )
}

#[cfg(test)]
mod tests {
    use pleura_robot::motion::ContactModel;
    use pleura_robot::sim::{SimConfig, SimRobot};
    use pleura_robot::Robot;

    /// A calibration move that meets something is stopped: by the
    /// controller's contact detection at its `tool_contact` force, and,
    /// were that to miss it (its threshold set above the host's), by the
    /// host's force limit (before, `move_to` watched safety and program
    /// state only: a tag pressed into whatever lay in its way went on to
    /// its pose).
    #[test]
    fn a_calibration_move_that_meets_something_is_stopped_on_the_force() {
        for (tool_contact_n, want) in [
            (10.0, "contact detected by the controller at "),
            (100.0, "over the 30.0 N limit"),
        ] {
            let mut r = SimRobot::new(
                SimConfig {
                    tool_contact_n,
                    ..SimConfig::default()
                },
                pleura_robot::checks::MotionChecks::default(),
            )
            .expect("sim");
            r.connect().expect("connect");
            r.activate().expect("activate");
            // Something 5 cm under the start pose, in the way down.
            r.set_patient(Some(ContactModel {
                surface_point: [0.3, 0.0, 0.25],
                normal: [0.0, 0.0, 1.0],
                stiffness_n_per_m: 25_000.0,
            }))
            .expect("patient");
            let env = pleura_envelope::Envelope::new(pleura_envelope::EnvelopeConfig::default())
                .expect("envelope");
            let here =
                pleura_envelope::ToolPose::from_pose6(&r.read_state().expect("read").tcp_pose);
            let to = pleura_envelope::ToolPose {
                position_in_base: nalgebra::Point3::new(0.3, 0.0, 0.15),
                ..here
            };
            let e = super::move_to(
                &mut r,
                &env,
                &pleura::motion::plan::ApproachConfig::default(),
                &to,
            )
            .expect_err("stopped");
            assert!(e.contains(want), "{tool_contact_n} N: {e}");
            let s = r.read_state().expect("read");
            assert!(
                s.tcp_pose[2] > 0.245,
                "stopped at the obstacle: {:?}",
                s.tcp_pose
            );
        }
    }
}
