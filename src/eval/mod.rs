//! The paper's evaluation: per-capture preparation, ratio fitting and
//! leave-one-out over subjects, with the paper's metrics (METHOD.md
//! "Fitting and evaluation"). Pure: captures in, reports out; the binary
//! reads folders and writes JSON and PNG.

pub mod fit;
pub mod linear;
pub mod plot;

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Point2, Point3};
use pleura_camera::TruthFile;
use serde::Serialize;

use crate::geometry::registration::register_depth_to_color;
use crate::geometry::transform::transform_point;
use crate::geometry::triangulate::{projection_matrix, triangulate};
use crate::method::{
    finish, prepare, LocalizeError, LocalizeOptions, Mode, Prepared, RatioSet, Ratios,
};
use crate::scene::{Posture, Scene};
use crate::synth::rng::{hash_words, normal_from_hash};
use crate::synth::truth_body::TruthBody;
use fit::{Kind, Sample, SgdOptions};

/// Solver for the side model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SideSolver {
    /// Stochastic gradient descent on the mean planar distance (the paper).
    Sgd,
    /// Levenberg–Marquardt on the squared planar distances.
    Lm,
}

impl std::str::FromStr for SideSolver {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sgd" => Ok(Self::Sgd),
            "lm" => Ok(Self::Lm),
            _ => Err(format!("side solver {s:?}: expected sgd or lm")),
        }
    }
}

/// Which target model `fit` fits and `eval` scores by leave-one-out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// The paper's two ratios per target.
    Ratios,
    /// The model past two ratios ([`linear`]; default mode only).
    Linear,
}

impl std::str::FromStr for ModelKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ratios" => Ok(Self::Ratios),
            "linear" => Ok(Self::Linear),
            _ => Err(format!("target model {s:?}: expected ratios or linear")),
        }
    }
}

impl SideSolver {
    /// The paper's solver in paper mode, LM otherwise.
    #[must_use]
    pub fn for_mode(mode: Mode) -> Self {
        match mode {
            Mode::Paper => Self::Sgd,
            Mode::Default => Self::Lm,
        }
    }
}

/// The protocol point a target's ratios belong to (mirrors share them).
#[must_use]
pub fn ratio_group(target: &str) -> &str {
    target.strip_suffix('L').unwrap_or(target)
}

fn kind_of(target: &str) -> Kind {
    if target.starts_with("T4") {
        Kind::Side
    } else {
        Kind::Front
    }
}

/// Ground-truth estimate of one target by one camera setup.
#[derive(Debug, Clone, Serialize)]
pub struct GtEstimate {
    /// `cam0`, `cam1` (single view: deproject the clicked pixel with its
    /// registered depth) or `two-view` (triangulate both clicks); both then
    /// take z from the fused surface's planar nearest neighbour, as the paper.
    pub setup: String,
    /// Back-projection error against the clicked pixel, per camera.
    pub pixel_error: BTreeMap<String, f64>,
    /// 3D distance to the truth (m).
    pub error_3d_m: f64,
}

/// One capture, prepared once for every fold.
pub struct Case {
    pub id: String,
    pub subject: String,
    pub posture: Posture,
    pub prepared: Prepared,
    /// The scene's cameras (depth images dropped).
    pub scene: Scene,
    pub truth: TruthFile,
    pub gt: Vec<(String, Vec<GtEstimate>)>,
    /// The synthetic body the truth describes (for the skin distance).
    pub body: Option<TruthBody>,
}

/// A placement farther than this from the true skin is off the body.
pub const OFF_BODY_MM: f64 = 10.0;

/// Why a capture cannot be scored.
#[derive(Debug, thiserror::Error)]
pub enum CaseError {
    #[error("localization failed: {0}")]
    Localize(#[from] LocalizeError),
    #[error("{0}")]
    Truth(String),
}

/// The subject a capture belongs to: `truth.subject.subject_id`, else
/// `truth.subject.id`, else the folder name up to its last `-`.
#[must_use]
pub fn subject_of(id: &str, truth: &TruthFile) -> String {
    let s = &truth.subject;
    for key in ["subject_id", "id"] {
        if let Some(v) = s.get(key).and_then(|v| v.as_str()) {
            return v.to_owned();
        }
    }
    id.rsplit_once('-').map_or(id, |(a, _)| a).to_owned()
}

/// Prepare one capture: triangulate, fuse and depth-correct once, and run
/// the single- vs two-view ground-truth comparison while the depth images
/// are at hand. `click_noise_px` adds simulated annotation noise to the
/// truth pixels (0 for annotated data).
pub fn prepare_case(
    id: &str,
    scene: &Scene,
    truth: TruthFile,
    opts: &LocalizeOptions,
    click_noise_px: f64,
) -> Result<Case, CaseError> {
    let body = TruthBody::from_truth(&truth.subject).map_err(CaseError::Truth)?;
    // Every case is kept for every fold: its surface fused whole, not by
    // patches that would keep the volume and the depth maps alive to grow
    // (the same answers, tests/patches.rs).
    let mut opts = *opts;
    opts.surface.patches = false;
    let opts = &opts;
    let prepared = prepare(scene, opts)?;
    let gt = ground_truth_setups(id, scene, &truth, &prepared, click_noise_px);
    let mut light = scene.clone();
    for v in &mut light.views {
        v.depth_raw = Vec::new();
    }
    Ok(Case {
        id: id.to_owned(),
        subject: subject_of(id, &truth),
        posture: scene.posture,
        prepared,
        scene: light,
        truth,
        gt,
        body,
    })
}

fn ground_truth_setups(
    id: &str,
    scene: &Scene,
    truth: &TruthFile,
    prepared: &Prepared,
    click_noise_px: f64,
) -> Vec<(String, Vec<GtEstimate>)> {
    let mut out = Vec::new();
    if truth.targets.is_empty() {
        return out;
    }
    let cams: Vec<_> = scene
        .views
        .iter()
        .filter_map(|v| {
            let cfb = v.base_from_color.try_inverse()?;
            Some((v, cfb, projection_matrix(&v.color_camera, &cfb)))
        })
        .collect();
    let registered: Vec<Vec<f32>> = cams
        .iter()
        .map(|(v, _, _)| {
            let cfd = v
                .color_from_depth
                .unwrap_or_else(nalgebra::Matrix4::identity);
            register_depth_to_color(
                &v.depth_raw,
                v.depth_scale_m,
                &v.depth_camera,
                &v.color_camera,
                &cfd,
            )
        })
        .collect();
    let id_hash = hash_words(&id.bytes().map(u64::from).collect::<Vec<_>>());
    for (name, t) in &truth.targets {
        let truth_p = Point3::from(t.position_in_base);
        let th = hash_words(&[
            id_hash,
            hash_words(&name.bytes().map(u64::from).collect::<Vec<_>>()),
        ]);
        // Clicked pixels (truth pixels plus simulated annotation noise).
        let clicks: Vec<Option<Point2<f64>>> = cams
            .iter()
            .enumerate()
            .map(|(k, (v, _, _))| {
                t.pixels.get(&v.name).map(|px| {
                    let nx = normal_from_hash(hash_words(&[th, k as u64, 1]));
                    let ny = normal_from_hash(hash_words(&[th, k as u64, 2]));
                    Point2::new(px[0] + click_noise_px * nx, px[1] + click_noise_px * ny)
                })
            })
            .collect();
        let corrected = |p: Point3<f64>| {
            prepared
                .surface
                .nearest_xy(&p)
                .map(|h| Point3::new(p.x, p.y, h.z))
        };
        let score = |setup: String, p: Point3<f64>| {
            let pixel_error = cams
                .iter()
                .zip(&clicks)
                .filter_map(|((v, cfb, _), c)| {
                    let c = (*c)?;
                    let px = v.color_camera.project(&transform_point(cfb, &p))?;
                    Some((v.name.clone(), (px - c).norm()))
                })
                .collect();
            GtEstimate {
                setup,
                pixel_error,
                error_3d_m: (p - truth_p).norm(),
            }
        };
        let mut estimates = Vec::new();
        for (k, ((v, _, _), c)) in cams.iter().zip(&clicks).enumerate() {
            let Some(c) = c else { continue };
            let (u, w) = (c.x.round(), c.y.round());
            if u < 0.0
                || w < 0.0
                || u >= f64::from(v.color_camera.width)
                || w >= f64::from(v.color_camera.height)
            {
                continue;
            }
            let z =
                f64::from(registered[k][w as usize * v.color_camera.width as usize + u as usize]);
            if z <= 0.0 {
                continue;
            }
            let pc = v.color_camera.deproject(c, z);
            let pb = transform_point(&v.base_from_color, &pc);
            if let Some(p) = corrected(pb) {
                estimates.push(score(v.name.clone(), p));
            }
        }
        let (proj, px): (Vec<_>, Vec<_>) = cams
            .iter()
            .zip(&clicks)
            .filter_map(|((_, _, p), c)| c.map(|c| (*p, c)))
            .unzip();
        if proj.len() >= 2 {
            if let Ok(p) = triangulate(&proj, &px) {
                if let Some(p) = corrected(p) {
                    estimates.push(score("two-view".to_owned(), p));
                }
            }
        }
        out.push((name.clone(), estimates));
    }
    out
}

/// Targets a case is scored on: those its mode places that have truth.
fn scored_targets(
    case: &Case,
    placed: &BTreeMap<String, crate::method::TargetResult>,
) -> Vec<String> {
    placed
        .keys()
        .filter(|n| case.truth.targets.contains_key(*n))
        .cloned()
        .collect()
}

/// Fitting samples of a case (model inputs come from any localization:
/// they do not depend on the ratios).
#[must_use]
pub fn case_samples(case: &Case, opts: &LocalizeOptions) -> Vec<(String, Sample)> {
    let loc = finish(&case.prepared, &case.scene, opts);
    let mut out = Vec::new();
    for name in scored_targets(case, &loc.targets) {
        let t = &loc.targets[&name];
        let Some(im) = &t.intermediate else { continue };
        let truth = case.truth.targets[&name].position_in_base;
        let d3 = [
            im.f2[0] - im.f1[0],
            im.f2[1] - im.f1[1],
            im.f2[2] - im.f1[2],
        ];
        let len = (d3[0] * d3[0] + d3[1] * d3[1] + d3[2] * d3[2]).sqrt();
        out.push((
            name.clone(),
            Sample {
                kind: kind_of(&name),
                p1: [im.f1[0], im.f1[1]],
                d: [d3[0], d3[1]],
                len,
                t2: [im.t2[0], im.t2[1]],
                truth: [truth[0], truth[1]],
                features: im.features,
            },
        ));
    }
    out
}

/// One protocol point's fit.
#[derive(Debug, Clone, Serialize)]
pub struct GroupFit {
    pub samples: usize,
    /// The ratios used (the solver's, or the start when there were no samples).
    pub ratios: [f64; 2],
    /// Front: least squares. Side: every solver, for the report.
    pub least_squares: Option<[f64; 2]>,
    pub sgd: Option<[f64; 2]>,
    pub levenberg_marquardt: Option<[f64; 2]>,
    pub closed_form: Option<[f64; 2]>,
    /// Mean and RMS planar distance (mm) of each solution.
    pub objective_mm: BTreeMap<String, [f64; 2]>,
}

/// A whole fit.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    pub ratios: RatioSet,
    pub side_solver: SideSolver,
    pub groups: BTreeMap<String, GroupFit>,
    pub warnings: Vec<String>,
}

fn arr(r: Ratios) -> [f64; 2] {
    [r.r1, r.r2]
}

/// Fit every protocol point on `samples` (target name, sample); mirrors are
/// pooled with their right-side twin. Points without samples keep `start`.
#[must_use]
pub fn fit_ratios(samples: &[(String, Sample)], start: &RatioSet, solver: SideSolver) -> FitReport {
    let mut groups = BTreeMap::new();
    let mut warnings = Vec::new();
    let mut out = *start;
    for group in ["T1", "T2", "T4"] {
        let s: Vec<Sample> = samples
            .iter()
            .filter(|(n, _)| ratio_group(n) == group)
            .map(|(_, s)| *s)
            .collect();
        let init = start.for_target(group).unwrap_or(start.t1);
        let mut g = GroupFit {
            samples: s.len(),
            ratios: arr(init),
            least_squares: None,
            sgd: None,
            levenberg_marquardt: None,
            closed_form: None,
            objective_mm: BTreeMap::new(),
        };
        let objective = |r: Ratios| {
            [
                fit::mean_planar_distance(&s, r) * 1e3,
                fit::rms_planar_distance(&s, r) * 1e3,
            ]
        };
        let chosen = if s.len() < 2 {
            warnings.push(format!(
                "{group}: {} sample(s), kept the starting ratios",
                s.len()
            ));
            None
        } else if group == "T4" {
            let sgd = fit::fit_sgd(&s, init, SgdOptions::default());
            let lm = fit::fit_levenberg_marquardt(&s, init);
            let cf = fit::fit_side_closed_form(&s);
            for (k, r) in [
                ("sgd", sgd),
                ("levenberg_marquardt", lm),
                ("closed_form", cf),
            ] {
                if let Some(r) = r {
                    g.objective_mm.insert(k.to_owned(), objective(r));
                }
            }
            g.sgd = sgd.map(arr);
            g.levenberg_marquardt = lm.map(arr);
            g.closed_form = cf.map(arr);
            match solver {
                SideSolver::Sgd => sgd,
                SideSolver::Lm => lm,
            }
        } else {
            let ls = fit::fit_front_least_squares(&s);
            if let Some(r) = ls {
                g.objective_mm
                    .insert("least_squares".to_owned(), objective(r));
            }
            g.least_squares = ls.map(arr);
            ls
        };
        g.objective_mm.insert("start".to_owned(), objective(init));
        if let Some(r) = chosen {
            g.ratios = arr(r);
            match group {
                "T1" => out.t1 = r,
                "T2" => out.t2 = r,
                _ => out.t4 = r,
            }
        }
        groups.insert(group.to_owned(), g);
    }
    FitReport {
        ratios: out,
        side_solver: solver,
        groups,
        warnings,
    }
}

/// One scored target of one capture.
#[derive(Debug, Clone, Serialize)]
pub struct TargetScore {
    pub case: String,
    pub subject: String,
    pub target: String,
    /// Placed and usable (default mode: passed every gate).
    pub ok: bool,
    pub error: Option<String>,
    pub position_error_mm: Option<f64>,
    pub planar_error_mm: Option<f64>,
    pub orientation_error_deg: Option<f64>,
    /// The orientation error decomposed. Pure normal estimation at the
    /// truth: the surface's normal queried at the truth's XY against the
    /// true normal there.
    pub normal_at_truth_deg: Option<f64>,
    /// Pure normal estimation at the placement: the estimated normal
    /// against the true skin's normal at the placement (synthetic bodies).
    pub normal_at_placement_deg: Option<f64>,
    /// What the position error costs: the true skin's normal at the
    /// placement against the true normal at the truth (synthetic bodies).
    pub normal_shift_deg: Option<f64>,
    /// Distance from the placement to the true skin (synthetic bodies).
    pub skin_distance_mm: Option<f64>,
    /// Placed (ok) farther than [`OFF_BODY_MM`] from the true skin.
    pub off_body: bool,
    /// Placed (ok) nearer its mirror's truth (T1 ↔ T1L …) than its own.
    pub wrong_side: bool,
    pub ratios: [f64; 2],
}

/// Statistics of one group of scores.
#[derive(Debug, Clone, Serialize)]
pub struct Stats {
    pub cases: usize,
    pub placed: usize,
    pub refused: usize,
    /// Placed targets off the body (> [`OFF_BODY_MM`] from the true skin).
    pub off_body: usize,
    /// Placed targets on the patient's other side (goal: 0).
    pub wrong_side: usize,
    pub position_mm: Summary,
    pub orientation_deg: Summary,
    /// The orientation error decomposed (placed targets; see
    /// [`TargetScore`]): estimation at the truth, estimation at the
    /// placement, and the true normal's change from truth to placement.
    pub normal_at_truth_deg: Summary,
    pub normal_at_placement_deg: Summary,
    pub normal_shift_deg: Summary,
    /// Share of *all* cases placed within each threshold (refusals fail).
    pub success: Vec<(f64, f64)>,
}

/// Mean, sd (sample), median, 90th percentile, max.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
    pub median: f64,
    pub p90: f64,
    pub max: f64,
}

impl Summary {
    #[must_use]
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self {
                n,
                mean: f64::NAN,
                sd: f64::NAN,
                median: f64::NAN,
                p90: f64::NAN,
                max: f64::NAN,
            };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        let mut s = values.to_vec();
        s.sort_by(f64::total_cmp);
        let q = |p: f64| {
            let x = p * (n - 1) as f64;
            let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
            s[lo] + (s[hi] - s[lo]) * (x - lo as f64)
        };
        Self {
            n,
            mean,
            sd,
            median: q(0.5),
            p90: q(0.9),
            max: s[n - 1],
        }
    }
}

/// The paper's thresholds: 5 to 50 mm in 5 mm steps.
#[must_use]
pub fn thresholds_mm() -> Vec<f64> {
    (1..=10).map(|i| 5.0 * f64::from(i)).collect()
}

#[must_use]
pub fn stats(scores: &[&TargetScore]) -> Stats {
    let placed: Vec<&&TargetScore> = scores.iter().filter(|s| s.ok).collect();
    let pos: Vec<f64> = placed.iter().filter_map(|s| s.position_error_mm).collect();
    let ori: Vec<f64> = placed
        .iter()
        .filter_map(|s| s.orientation_error_deg)
        .collect();
    let of = |f: fn(&TargetScore) -> Option<f64>| {
        Summary::of(&placed.iter().filter_map(|s| f(s)).collect::<Vec<_>>())
    };
    let success = thresholds_mm()
        .into_iter()
        .map(|t| {
            let k = pos.iter().filter(|e| **e <= t).count();
            (
                t,
                if scores.is_empty() {
                    f64::NAN
                } else {
                    k as f64 / scores.len() as f64
                },
            )
        })
        .collect();
    Stats {
        cases: scores.len(),
        placed: placed.len(),
        refused: scores.len() - placed.len(),
        off_body: placed.iter().filter(|s| s.off_body).count(),
        wrong_side: placed.iter().filter(|s| s.wrong_side).count(),
        position_mm: Summary::of(&pos),
        orientation_deg: Summary::of(&ori),
        normal_at_truth_deg: of(|s| s.normal_at_truth_deg),
        normal_at_placement_deg: of(|s| s.normal_at_placement_deg),
        normal_shift_deg: of(|s| s.normal_shift_deg),
        success,
    }
}

/// Score the targets of one case placed with `ratios`.
#[must_use]
pub fn score_case(case: &Case, opts: &LocalizeOptions) -> Vec<TargetScore> {
    let loc = finish(&case.prepared, &case.scene, opts);
    scored_targets(case, &loc.targets)
        .into_iter()
        .map(|name| {
            let t = &loc.targets[&name];
            let truth = &case.truth.targets[&name];
            let tp = Point3::from(truth.position_in_base);
            let tn = nalgebra::Vector3::from(truth.normal_in_base).normalize();
            let pos = t.position_in_base.map(Point3::from);
            let (position_error_mm, planar_error_mm) = pos.map_or((None, None), |p| {
                (
                    Some((p - tp).norm() * 1e3),
                    Some(((p.x - tp.x).powi(2) + (p.y - tp.y).powi(2)).sqrt() * 1e3),
                )
            });
            let est = t
                .normal_in_base
                .map(|n| nalgebra::Vector3::from(n).normalize());
            let orientation_error_deg = est.map(|n| angle_deg(&n, &tn));
            // The decomposition: the surface queried at the truth, and the
            // true skin's normal at the placement.
            let normal_at_truth_deg = case
                .prepared
                .surface
                .nearest_xy(&tp)
                .map(|h| angle_deg(&h.query_normal.normalize(), &tn));
            let skin_normal = pos
                .zip(case.body.as_ref())
                .and_then(|(p, b)| b.skin_normal_in_base(&p));
            let normal_at_placement_deg = est.zip(skin_normal).map(|(n, s)| angle_deg(&n, &s));
            let normal_shift_deg = skin_normal.map(|s| angle_deg(&s, &tn));
            let ok = t.usable && pos.is_some();
            let skin_distance_mm = pos
                .zip(case.body.as_ref())
                .map(|(p, b)| b.skin_distance_m(&p) * 1e3);
            let mirror = mirror_of(&name).and_then(|m| case.truth.targets.get(&m));
            let wrong_side = ok
                && pos.zip(mirror).is_some_and(|(p, m)| {
                    on_the_other_side(&p, &tp, &Point3::from(m.position_in_base))
                });
            TargetScore {
                case: case.id.clone(),
                subject: case.subject.clone(),
                target: name.clone(),
                ok,
                skin_distance_mm,
                off_body: ok && skin_distance_mm.is_some_and(|d| d > OFF_BODY_MM),
                wrong_side,
                error: (!t.refusals.is_empty())
                    .then(|| crate::method::refusal::joined(&t.refusals)),
                position_error_mm,
                planar_error_mm,
                orientation_error_deg,
                normal_at_truth_deg,
                normal_at_placement_deg,
                normal_shift_deg,
                ratios: t.ratios,
            }
        })
        .collect()
}

/// Angle between two unit vectors (°).
fn angle_deg(a: &nalgebra::Vector3<f64>, b: &nalgebra::Vector3<f64>) -> f64 {
    a.dot(b).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The generator's floor: an oracle's scores on the same targets
/// ([`TruthBody::oracle_targets`]: every measurement known, the per-side
/// intercostal draws not). Only cases with a synthetic body have one.
#[must_use]
pub fn oracle_scores(case: &Case, targets: &[&str]) -> Vec<TargetScore> {
    let Some(body) = &case.body else {
        return Vec::new();
    };
    let oracle = body.oracle_targets();
    targets
        .iter()
        .filter_map(|name| {
            let (p, n) = oracle.get(*name)?;
            let truth = case.truth.targets.get(*name)?;
            let tp = Point3::from(truth.position_in_base);
            let tn = nalgebra::Vector3::from(truth.normal_in_base).normalize();
            let d = p - tp;
            Some(TargetScore {
                case: case.id.clone(),
                subject: case.subject.clone(),
                target: (*name).to_owned(),
                ok: true,
                error: None,
                position_error_mm: Some(d.norm() * 1e3),
                planar_error_mm: Some(d.xy().norm() * 1e3),
                orientation_error_deg: Some(angle_deg(n, &tn)),
                normal_at_truth_deg: Some(0.0),
                normal_at_placement_deg: Some(0.0),
                normal_shift_deg: Some(angle_deg(n, &tn)),
                skin_distance_mm: Some(0.0),
                off_body: false,
                wrong_side: mirror_of(name)
                    .and_then(|m| case.truth.targets.get(&m))
                    .is_some_and(|m| on_the_other_side(p, &tp, &Point3::from(m.position_in_base))),
                ratios: [f64::NAN; 2],
            })
        })
        .collect()
}

/// Statistics of one set of scores: per target, all, and the paper's
/// targets (T1, T2, T4).
#[derive(Debug, Clone, Serialize)]
pub struct Grouped {
    pub per_target: BTreeMap<String, Stats>,
    pub overall: Stats,
    pub paper_targets: Stats,
}

impl Grouped {
    #[must_use]
    pub fn of(scores: &[TargetScore]) -> Self {
        let mut per_target = BTreeMap::new();
        let names: BTreeSet<&str> = scores.iter().map(|s| s.target.as_str()).collect();
        for n in names {
            let v: Vec<&TargetScore> = scores.iter().filter(|s| s.target == n).collect();
            per_target.insert(n.to_owned(), stats(&v));
        }
        let all: Vec<&TargetScore> = scores.iter().collect();
        let paper: Vec<&TargetScore> = scores
            .iter()
            .filter(|s| matches!(s.target.as_str(), "T1" | "T2" | "T4"))
            .collect();
        Self {
            per_target,
            overall: stats(&all),
            paper_targets: stats(&paper),
        }
    }
}

/// The target on the patient's other side: T1 ↔ T1L, T4 ↔ T4L, ….
#[must_use]
pub fn mirror_of(target: &str) -> Option<String> {
    if !target.starts_with('T') {
        return None;
    }
    Some(match target.strip_suffix('L') {
        Some(right) => right.to_owned(),
        None => format!("{target}L"),
    })
}

/// A placement `p` nearer its mirror's truth than its own.
#[must_use]
pub fn on_the_other_side(p: &Point3<f64>, own: &Point3<f64>, mirror: &Point3<f64>) -> bool {
    (p - mirror).norm() < (p - own).norm()
}

/// One leave-one-out fold.
#[derive(Debug, Clone, Serialize)]
pub struct Fold {
    pub held_out: String,
    /// Subjects whose samples the fit used (never `held_out`).
    pub trained_on: usize,
    pub ratios: RatioSet,
    /// The target model fitted on the same subjects (with
    /// [`Ratioing::LinearLeaveOneOut`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub linear: Option<crate::method::LinearModel>,
}

/// The leave-one-out fits: for every subject, the ratios fitted on every
/// *other* subject's samples.
#[must_use]
pub fn loo_fits(
    samples: &[(String, String, Sample)],
    start: &RatioSet,
    solver: SideSolver,
) -> Vec<(Fold, FitReport)> {
    let subjects: BTreeSet<&str> = samples.iter().map(|(s, _, _)| s.as_str()).collect();
    subjects
        .iter()
        .map(|held| {
            let train: Vec<(String, Sample)> = samples
                .iter()
                .filter(|(s, _, _)| s != held)
                .map(|(_, n, x)| (n.clone(), *x))
                .collect();
            let trained_on = samples
                .iter()
                .filter(|(s, _, _)| s != held)
                .map(|(s, _, _)| s.as_str())
                .collect::<BTreeSet<_>>()
                .len();
            let rep = fit_ratios(&train, start, solver);
            (
                Fold {
                    held_out: (*held).to_owned(),
                    trained_on,
                    ratios: rep.ratios,
                    linear: None,
                },
                rep,
            )
        })
        .collect()
}

/// The whole evaluation's result.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub mode: Mode,
    pub side_solver: SideSolver,
    pub ratioing: Ratioing,
    pub subjects: usize,
    pub captures: usize,
    pub per_target: BTreeMap<String, Stats>,
    /// Every scored target.
    pub overall: Stats,
    /// T1, T2, T4 only (the paper's targets).
    pub paper_targets: Stats,
    /// The generator's floor on the same targets ([`oracle_scores`]);
    /// `None` without synthetic bodies.
    pub floor: Option<Grouped>,
    /// The oracle's scores behind `floor`.
    pub floor_scores: Option<Vec<TargetScore>>,
    pub folds: Vec<Fold>,
    /// Single-view vs two-view ground truth: per setup, pixel error in its
    /// own camera(s) and 3D error.
    pub ground_truth_setups: BTreeMap<String, GtSetupStats>,
    pub scores: Vec<TargetScore>,
}

#[derive(Debug, Clone, Serialize)]
pub struct GtSetupStats {
    /// Back-projection error into each camera (px).
    pub pixel_error: BTreeMap<String, Summary>,
    pub error_3d_mm: Summary,
    /// The pixel errors themselves, per camera (for the figure).
    #[serde(skip)]
    pub pixel_errors: BTreeMap<String, Vec<f64>>,
}

/// Per ground-truth setup: pixel errors per camera, and 3D errors.
type Pooled = (BTreeMap<String, Vec<f64>>, Vec<f64>);

/// Leave-one-out over subjects (the paper's protocol): each subject's
/// captures are scored with ratios fitted on all other subjects.
#[must_use]
pub fn evaluate(cases: &[Case], opts: &LocalizeOptions, solver: SideSolver) -> EvalReport {
    evaluate_with(cases, opts, solver, Ratioing::LeaveOneOut)
}

/// Where the scored ratios come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Ratioing {
    /// Fitted on every other subject (the paper's protocol).
    LeaveOneOut,
    /// The target model past two ratios ([`linear::fit_linear`]), fitted
    /// on every other subject the same way.
    LinearLeaveOneOut,
    /// The options' ratios as given (the configured or a ratios file):
    /// what a deployment without fitting places.
    Given,
}

/// [`evaluate`], with the ratios from `ratioing`.
#[must_use]
pub fn evaluate_with(
    cases: &[Case],
    opts: &LocalizeOptions,
    solver: SideSolver,
    ratioing: Ratioing,
) -> EvalReport {
    let samples: Vec<(String, String, Sample)> = match ratioing {
        Ratioing::LeaveOneOut | Ratioing::LinearLeaveOneOut => cases
            .iter()
            .flat_map(|c| {
                case_samples(c, opts)
                    .into_iter()
                    .map(|(n, s)| (c.subject.clone(), n, s))
            })
            .collect(),
        Ratioing::Given => Vec::new(),
    };
    let mut fits = loo_fits(&samples, &opts.ratios, solver);
    if ratioing == Ratioing::LinearLeaveOneOut {
        for (fold, _) in &mut fits {
            let train: Vec<(String, String, Sample)> = samples
                .iter()
                .filter(|(s, _, _)| *s != fold.held_out)
                .cloned()
                .collect();
            fold.linear = Some(linear::fit_linear(&train, &opts.ratios).model);
        }
    }
    let subjects = cases
        .iter()
        .map(|c| c.subject.as_str())
        .collect::<BTreeSet<_>>()
        .len();
    let by_subject: BTreeMap<&str, &Fold> =
        fits.iter().map(|(f, _)| (f.held_out.as_str(), f)).collect();
    let mut scores = Vec::new();
    for c in cases {
        let mut o = *opts;
        if let Some(f) = by_subject.get(c.subject.as_str()) {
            o.ratios = f.ratios;
            if f.linear.is_some() {
                o.linear = f.linear;
            }
        }
        scores.extend(score_case(c, &o));
    }
    let grouped = Grouped::of(&scores);
    // The floor on exactly the targets scored.
    let mut oracle = Vec::new();
    for c in cases {
        let names: Vec<&str> = scores
            .iter()
            .filter(|s| s.case == c.id)
            .map(|s| s.target.as_str())
            .collect();
        oracle.extend(oracle_scores(c, &names));
    }
    let floor = (!oracle.is_empty()).then(|| Grouped::of(&oracle));
    let floor_scores = (!oracle.is_empty()).then_some(oracle);
    let mut gt: BTreeMap<String, Pooled> = BTreeMap::new();
    for c in cases {
        for (_, ests) in &c.gt {
            for e in ests {
                let entry = gt.entry(e.setup.clone()).or_default();
                for (cam, px) in &e.pixel_error {
                    entry.0.entry(cam.clone()).or_default().push(*px);
                }
                entry.1.push(e.error_3d_m * 1e3);
            }
        }
    }
    let ground_truth_setups = gt
        .into_iter()
        .map(|(k, (px, e3))| {
            (
                k,
                GtSetupStats {
                    pixel_error: px
                        .iter()
                        .map(|(c, v)| (c.clone(), Summary::of(v)))
                        .collect(),
                    error_3d_mm: Summary::of(&e3),
                    pixel_errors: px,
                },
            )
        })
        .collect();
    EvalReport {
        mode: opts.mode,
        side_solver: solver,
        ratioing,
        subjects,
        captures: cases.len(),
        per_target: grouped.per_target,
        overall: grouped.overall,
        paper_targets: grouped.paper_targets,
        floor,
        floor_scores,
        folds: fits.into_iter().map(|(f, _)| f).collect(),
        ground_truth_setups,
        scores,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(truth_x: f64) -> Sample {
        Sample {
            kind: Kind::Front,
            p1: [0.0, 0.0],
            d: [0.4, 0.0],
            len: 0.4,
            t2: [0.0, 1.0],
            truth: [truth_x, 0.05],
            features: [None; crate::method::model::FEATURES],
        }
    }

    #[test]
    fn leave_one_out_never_sees_the_held_out_subject() {
        // Three ordinary subjects and one whose truth is absurd: the fold
        // holding it out must equal a fit on the other three alone, and
        // every other fold must be pulled by it.
        let mut s = Vec::new();
        for (subj, x) in [("a", 0.12), ("b", 0.11), ("c", 0.13), ("z", 5.0)] {
            s.push((subj.to_owned(), "T1".to_owned(), sample(x)));
            s.push((subj.to_owned(), "T1L".to_owned(), sample(x)));
        }
        let start = RatioSet::REFERENCE_DEFAULT;
        let folds = loo_fits(&s, &start, SideSolver::Lm);
        assert_eq!(folds.len(), 4);
        for (f, _) in &folds {
            assert_eq!(f.trained_on, 3);
            let own: Vec<(String, Sample)> = s
                .iter()
                .filter(|(subj, _, _)| *subj != f.held_out)
                .map(|(_, n, x)| (n.clone(), *x))
                .collect();
            assert_eq!(f.ratios, fit_ratios(&own, &start, SideSolver::Lm).ratios);
            let r1 = f.ratios.t1.r1;
            if f.held_out == "z" {
                assert!((r1 - 0.3).abs() < 1e-9, "{r1}");
            } else {
                assert!(r1 > 1.0, "fold {} not pulled by z: {r1}", f.held_out);
            }
        }
    }

    #[test]
    fn stats_count_refusals_as_failures() {
        let mk = |ok: bool, e: Option<f64>| TargetScore {
            case: "c".into(),
            subject: "s".into(),
            target: "T1".into(),
            ok,
            error: None,
            position_error_mm: e,
            planar_error_mm: e,
            orientation_error_deg: e.map(|_| 1.0),
            normal_at_truth_deg: e.map(|_| 0.5),
            normal_at_placement_deg: e.map(|_| 0.25),
            normal_shift_deg: e.map(|_| 0.75),
            skin_distance_mm: e,
            off_body: ok && e.is_some_and(|e| e > OFF_BODY_MM),
            wrong_side: false,
            ratios: [0.3, 0.1],
        };
        let v = [
            mk(true, Some(4.0)),
            mk(true, Some(20.0)),
            mk(false, None),
            mk(false, Some(1.0)),
        ];
        let r: Vec<&TargetScore> = v.iter().collect();
        let st = stats(&r);
        assert_eq!((st.cases, st.placed, st.refused), (4, 2, 2));
        // Off the body only when placed: the refusal 1 mm off is not.
        assert_eq!((st.off_body, st.wrong_side), (1, 0));
        assert_eq!(st.success[0], (5.0, 0.25));
        assert_eq!(st.success[4], (25.0, 0.5));
        assert!((st.position_mm.mean - 12.0).abs() < 1e-12);
    }

    #[test]
    fn subjects_come_from_truth_or_the_folder_name() {
        let mut t = TruthFile {
            targets: BTreeMap::new(),
            keypoints_in_base: BTreeMap::new(),
            subject: serde_json::json!({"subject_id": "p17", "id": "other"}),
        };
        assert_eq!(subject_of("x-front", &t), "p17");
        t.subject = serde_json::json!({"id": "p18"});
        assert_eq!(subject_of("x-front", &t), "p18");
        t.subject = serde_json::Value::Null;
        assert_eq!(subject_of("s007-side", &t), "s007");
        assert_eq!(subject_of("case-a-b", &t), "case-a");
        assert_eq!(subject_of("plain", &t), "plain");
    }

    #[test]
    fn mirrors_and_the_other_side() {
        assert_eq!(mirror_of("T1").as_deref(), Some("T1L"));
        assert_eq!(mirror_of("T4L").as_deref(), Some("T4"));
        assert_eq!(mirror_of("nose"), None);
        let (own, mirror) = (Point3::new(0.1, 0.0, 0.0), Point3::new(-0.1, 0.0, 0.0));
        // 60 mm off towards the midline is still this side; past it is not.
        assert!(!on_the_other_side(
            &Point3::new(0.04, 0.0, 0.0),
            &own,
            &mirror
        ));
        assert!(on_the_other_side(
            &Point3::new(-0.01, 0.03, 0.0),
            &own,
            &mirror
        ));
    }

    #[test]
    fn summary_quantiles() {
        let s = Summary::of(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!((s.median, s.max), (3.0, 5.0));
        assert!((s.sd - 2.5f64.sqrt()).abs() < 1e-12);
        assert!((s.p90 - 4.6).abs() < 1e-12);
    }
}
