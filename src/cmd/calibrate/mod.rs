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
}

#[derive(clap::Args)]
pub struct CheckArgs {
    pub dir: PathBuf,
    /// The calibration file (`calibrate solve --out`).
    #[arg(long)]
    pub calibration: PathBuf,
    /// Where the overlay PNGs go.
    #[arg(long)]
    pub out: PathBuf,
    /// Exit 3 when the mean corner gap exceeds this (px).
    #[arg(long, default_value_t = 2.0)]
    pub max_px: f64,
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
        Sub::Run(a) => run_cell(a, cfg),
        Sub::Synth(a) => synth(a),
        Sub::Solve(a) => solve(a),
        Sub::Bench(a) => bench(a),
        Sub::Check(a) => check(a),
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
                noise_grey: 2.0,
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
        entries.push(SampleEntry {
            image: name,
            base_from_gripper: rows(&r.base_from_gripper),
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
    pub skipped: Vec<(String, String)>,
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
        truth_error,
    })
}

#[cfg(feature = "apriltag")]
fn read_text(p: &Path) -> Result<String, Failure> {
    pleura_camera::read::read_text_bounded(p).map_err(Failure::data)
}

#[cfg(not(feature = "apriltag"))]
fn solve(_: &SolveArgs) -> Result<u8, Failure> {
    Err(Failure::config(anyhow::anyhow!(
        "tag detection needs a pleura built with the `apriltag` feature"
    )))
}

#[cfg(not(feature = "apriltag"))]
fn check(_: &CheckArgs) -> Result<u8, Failure> {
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
    images: &[(String, Vec<u8>, Isometry3<f64>)],
    k: &IntrinsicsMeta,
    spec: &TagSpec,
) -> Result<Detected, String> {
    let cam = pleura::ingest::camera_from_meta(k);
    let mut det = detect::TagDetector::new(spec.family)?;
    let mut d = Detected {
        samples: Vec::new(),
        observations: Vec::new(),
        names: Vec::new(),
        pnp_px: Vec::new(),
        detection: Vec::new(),
        skipped: Vec::new(),
    };
    let obj = spec.corners();
    for (name, grey, g) in images {
        match det.find(grey, k.width as usize, k.height as usize, spec)? {
            None => d.skipped.push((
                name.clone(),
                format!("tag {} id {} not found", spec.family.name(), spec.id),
            )),
            Some(f) => match pleura::calib::pnp::square_pose(&cam, &obj, &f.corners) {
                None => d
                    .skipped
                    .push((name.clone(), "no pose from the corners".into())),
                Some(p) => {
                    d.samples.push(Sample {
                        base_from_gripper: *g,
                        camera_from_tag: p.camera_from_tag,
                    });
                    d.observations.push(pleura::calib::refine::Observation {
                        base_from_gripper: *g,
                        corners_px: f.corners,
                    });
                    d.names.push(name.clone());
                    d.pnp_px.push(p.rms_px);
                    d.detection.push((f.margin, f.hamming));
                }
            },
        }
    }
    Ok(d)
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
fn solve(a: &SolveArgs) -> Result<u8, Failure> {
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
        images.push((
            e.image.clone(),
            grey_of(&img),
            handeye::isometry(&e.base_from_gripper),
        ));
    }
    let d = detect_all(&images, k, &spec).map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let pc = pleura::ingest::camera_from_meta(k);
    let report = solve_detected(&d, &pc, &spec, solver, !a.no_refine, truth.as_ref())
        .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", dir.display())))?;
    if let Some(out) = &a.out {
        write_json(out, &report)?;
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
        let r = render_samples(&truth, &k, &spec, a.samples as usize, noise, 0.6, a.seed)
            .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
        let images: Vec<(String, Vec<u8>, Isometry3<f64>)> = r
            .into_iter()
            .enumerate()
            .map(|(i, s)| (format!("{i:03}"), s.grey, s.base_from_gripper))
            .collect();
        let d = detect_all(&images, &k, &spec).map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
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

#[cfg(feature = "apriltag")]
fn check(a: &CheckArgs) -> Result<u8, Failure> {
    #[derive(serde::Deserialize)]
    struct CalFile {
        base_from_camera: [[f64; 4]; 4],
        gripper_from_tag: [[f64; 4]; 4],
    }
    let dir = &a.dir;
    let cam = pleura::calib::folder::parse_camera(&read_text(&dir.join("camera.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let spec = pleura::calib::folder::parse_tag(&read_text(&dir.join("tag.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let samples = pleura::calib::folder::parse_samples(&read_text(&dir.join("samples.json"))?)
        .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
    let cal: CalFile = serde_json::from_str(&read_text(&a.calibration)?)
        .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", a.calibration.display())))?;
    for (m, f) in [
        (&cal.base_from_camera, "base_from_camera"),
        (&cal.gripper_from_tag, "gripper_from_tag"),
    ] {
        pleura_camera::format::validate_rigid(m, &a.calibration, f).map_err(Failure::data)?;
    }
    let (x, y) = (
        handeye::isometry(&cal.base_from_camera),
        handeye::isometry(&cal.gripper_from_tag),
    );
    let k = &cam.intrinsics;
    let pc = pleura::ingest::camera_from_meta(k);
    let mut det =
        detect::TagDetector::new(spec.family).map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    std::fs::create_dir_all(&a.out).map_err(Failure::other)?;
    let obj = spec.corners();
    let (mut sum, mut n) = (0.0, 0usize);
    for e in &samples.samples {
        let mut img = pleura_camera::replay::read_color(&dir.join(&e.image), k.width, k.height)
            .map_err(Failure::data)?;
        let g = handeye::isometry(&e.base_from_gripper);
        let predicted: Vec<Option<Point2<f64>>> = obj
            .iter()
            .map(|p| pc.project(&(x.inverse() * g * y * p)))
            .collect();
        let found = det
            .find(&grey_of(&img), k.width as usize, k.height as usize, &spec)
            .map_err(|e| Failure::data(anyhow::anyhow!(e)))?;
        let mut gap = None;
        if let Some(f) = found {
            for i in 0..4 {
                line(&mut img, f.corners[i], f.corners[(i + 1) % 4], [0, 220, 0]);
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
                line(&mut img, p[i], p[(i + 1) % 4], [230, 0, 0]);
            }
        }
        let stem = e
            .image
            .rsplit_once('.')
            .map_or(e.image.as_str(), |(s, _)| s);
        let out = a.out.join(format!("{stem}_check.png"));
        let png = image::RgbImage::from_raw(img.width, img.height, img.rgb)
            .ok_or_else(|| Failure::other(anyhow::anyhow!("image size")))?;
        png.save(&out).map_err(Failure::other)?;
        match gap {
            Some(m) => println!(
                "{}: corners {m:.2} px from where the calibration puts them",
                e.image
            ),
            None => println!(
                "{}: tag not seen (only the calibration's corners drawn)",
                e.image
            ),
        }
    }
    if n == 0 {
        return Err(Failure::data(anyhow::anyhow!(
            "the tag was not seen in any image"
        )));
    }
    let mean = sum / n as f64;
    println!(
        "mean corner gap {mean:.2} px over {n} images; overlays in {}",
        a.out.display()
    );
    if mean > a.max_px {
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
        // A D415's colour camera in a 4:3 mode: fx ≈ fy ≈ 0.958 × width.
        let f = 0.958 * f64::from(w);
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
        robot
            .start_linear(&leg)
            .map_err(|e| format!("the move was refused: {e}"))?;
        let budget = leg.length_m() / leg.speed_mps()
            + leg.speed_mps() / leg.accel_mps2()
            + approach.phase_margin_s;
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(budget);
        loop {
            std::thread::sleep(period);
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
            match s.motion {
                MotionStatus::Reached => break,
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

fn run_cell(a: &RunArgs, cfg: &pleura::config::PleuraConfig) -> Result<u8, Failure> {
    if a.out.exists() && std::fs::read_dir(&a.out).map_or(true, |mut d| d.next().is_some()) {
        return Err(Failure::config(anyhow::anyhow!(
            "{} exists and is not empty",
            a.out.display()
        )));
    }
    let plan = match &a.plan {
        Some(p) => serde_json::from_str::<serde_json::Value>(&read_text_any(p)?)
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", p.display())))?,
        None => plan_json(cfg, &a.camera, a.seed)?,
    };
    let (_, k) = placement(cfg, &a.camera)?;
    let spec = cfg.calibration.tag();
    let truth = match &a.render_truth {
        Some(p) => Some(
            pleura::calib::folder::parse_truth(&read_text_any(p)?)
                .map_err(|e| Failure::data(anyhow::anyhow!(e)))?,
        ),
        None => None,
    };
    let Some(truth) = truth else {
        return Err(Failure::config(anyhow::anyhow!(
            "calibrate run reads the camera through --render-truth (a simulated cell) in this build; a live camera's capture is the next step (docs/calibration.md)"
        )));
    };
    let (tx, ty) = (
        handeye::isometry(&truth.base_from_camera),
        handeye::isometry(&truth.gripper_from_tag),
    );
    let bm = bitmap(spec.family, spec.id)
        .ok_or_else(|| Failure::config(anyhow::anyhow!("no bitmap for tag id {}", spec.id)))?;
    let cam = pleura::ingest::camera_from_meta(&k);
    let env = pleura_envelope::Envelope::new(cfg.motion.envelope)
        .map_err(|e| Failure::config(anyhow::anyhow!("{e}")))?;
    let mut driver = super::daemon::motion::driver(cfg)
        .map_err(|e| Failure::config(anyhow::anyhow!("robot: {e}")))?;
    println!(
        "calibrate run: camera {}, arm: {}",
        a.camera,
        driver.describe()
    );
    std::fs::create_dir_all(&a.out).map_err(Failure::other)?;
    let poses = plan["poses"].as_array().cloned().unwrap_or_default();
    let mut entries = Vec::new();
    for (i, p) in poses.iter().enumerate() {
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
        let c = tx.inverse() * actual * ty;
        let corners: Vec<Point2<f64>> = spec
            .corners()
            .iter()
            .filter_map(|o| cam.project(&(c * o)))
            .collect();
        let grey = if corners.len() == 4 {
            render(
                k.width,
                k.height,
                &spec,
                &bm,
                &[corners[0], corners[1], corners[2], corners[3]],
                &Look {
                    seed: a.seed * 1000 + i as u64,
                    ..Look::default()
                },
            )
        } else {
            None
        }
        .unwrap_or_else(|| vec![110; (k.width * k.height) as usize]);
        let name = format!("{i:03}.png");
        let rgb: Vec<u8> = grey.iter().flat_map(|&v| [v, v, v]).collect();
        image::RgbImage::from_raw(k.width, k.height, rgb)
            .ok_or_else(|| Failure::other(anyhow::anyhow!("image size")))?
            .save(a.out.join(&name))
            .map_err(Failure::other)?;
        entries.push(SampleEntry {
            image: name,
            base_from_gripper: rows(&actual),
        });
        println!(
            "pose {i}: reached ({:+.3}, {:+.3}, {:+.3}) m",
            at.position_in_base.x, at.position_in_base.y, at.position_in_base.z
        );
    }
    write_json(
        &a.out.join("camera.json"),
        &CameraFile {
            serial: None,
            intrinsics: k.clone(),
        },
    )?;
    write_json(&a.out.join("tag.json"), &spec)?;
    write_json(
        &a.out.join("samples.json"),
        &SamplesFile { samples: entries },
    )?;
    write_json(&a.out.join("truth.json"), &truth)?;
    solve(&SolveArgs {
        dir: a.out.clone(),
        solver: a.solver.clone(),
        no_refine: false,
        json: false,
        out: Some(a.out.join("calibration.json")),
    })
}
