//! Eye-to-hand calibration as AX = XB: the camera fixed in the cell, a tag
//! on the gripper.
//!
//! Each sample pairs the gripper's pose in the base frame `G_i`
//! (`base_from_gripper`, from the arm) with the tag's pose in the camera
//! `C_i` (`camera_from_tag`, from the image). The tag is rigid on the
//! gripper (`Y = gripper_from_tag`) and the camera fixed (`X =
//! base_from_camera`), so `G_i Y = X C_i` for every sample. For a pair
//! (i, j): `A X = X B` with `A = G_j G_i⁻¹` (the gripper's motion, base
//! frame) and `B = C_j C_i⁻¹` (the tag's motion seen by the camera).
//!
//! Three classical closed forms solve it, all implemented here on nalgebra:
//! Park & Martin (1994; the paper's, rotation from the Lie-algebra
//! correspondences `α = R_X β`, solved as an orthogonal Procrustes problem),
//! Tsai & Lenz (1989; modified Rodrigues vectors), Daniilidis (1999; dual
//! quaternions, rotation and translation at once). The translation of
//! Park and Tsai is the linear least squares of
//! `(R_A − I) t_X = R_X t_B − t_A`. Then `Y` is the average of
//! `G_i⁻¹ X C_i`. Pure: no I/O.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// One calibration sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The gripper (tool flange) in the robot base frame.
    pub base_from_gripper: Isometry3<f64>,
    /// The tag in the camera frame.
    pub camera_from_tag: Isometry3<f64>,
}

/// The closed-form solvers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Solver {
    Park,
    Tsai,
    Daniilidis,
}

impl Solver {
    pub const ALL: [Self; 3] = [Self::Park, Self::Tsai, Self::Daniilidis];

    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Park => "park",
            Self::Tsai => "tsai",
            Self::Daniilidis => "daniilidis",
        }
    }
}

impl std::str::FromStr for Solver {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "park" => Ok(Self::Park),
            "tsai" => Ok(Self::Tsai),
            "daniilidis" => Ok(Self::Daniilidis),
            _ => Err(format!("unknown solver {s:?} (park, tsai, daniilidis)")),
        }
    }
}

/// What makes data usable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// A pair whose relative rotation (either side) is smaller than this
    /// carries no information about the rotation and amplifies noise in
    /// the translation: rejected (degrees).
    pub min_pair_rotation_deg: f64,
    /// Below this spread of the gripper's orientations the result is
    /// warned about (degrees).
    pub min_span_deg: f64,
    /// A sample whose residual exceeds this many times the median
    /// residual (and 1 mm / 0.1°) is flagged an outlier.
    pub outlier_factor: f64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            min_pair_rotation_deg: 5.0,
            min_span_deg: 30.0,
            outlier_factor: 3.0,
        }
    }
}

/// Why data cannot be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("{found} samples: a hand-eye calibration needs at least 3 (and 15 or more for a trustworthy one)")]
    TooFewSamples { found: usize },
    #[error("sample {index}: {what} is not finite")]
    NotFinite { index: usize, what: &'static str },
    #[error("degenerate motion: {0}")]
    Degenerate(String),
}

/// How well one sample agrees with the solution: the `base_from_camera`
/// it implies with the solved tag mounting, against the solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residual {
    pub translation_mm: f64,
    pub rotation_deg: f64,
    pub outlier: bool,
}

/// A solution.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub solver: Solver,
    pub base_from_camera: Isometry3<f64>,
    pub gripper_from_tag: Isometry3<f64>,
    /// Motion pairs used, and rejected as near-degenerate.
    pub pairs_used: usize,
    pub pairs_rejected: usize,
    /// The largest angle between two of the gripper's orientations (deg).
    pub rotation_span_deg: f64,
    /// Per sample, in input order.
    pub residuals: Vec<Residual>,
    /// Root mean square of the residuals.
    pub rms_translation_mm: f64,
    pub rms_rotation_deg: f64,
    /// Things that do not stop the solution but make it less trustworthy.
    pub warnings: Vec<String>,
}

/// One motion pair: the gripper's motion A and the tag's B.
type Pair = (Isometry3<f64>, Isometry3<f64>);

/// The angle of a rotation (deg), robust near 0 and 180°.
fn quat_angle_deg(q: &UnitQuaternion<f64>) -> f64 {
    let q = q.quaternion();
    (2.0 * q.imag().norm().atan2(q.w.abs())).to_degrees()
}

/// The relative motions of every pair (i < j) whose rotation is large
/// enough: (A, B); and how many were rejected.
fn pairs(samples: &[Sample], opts: &Options) -> (Vec<Pair>, usize) {
    let mut out = Vec::new();
    let mut rejected = 0;
    for i in 0..samples.len() {
        for j in i + 1..samples.len() {
            let a = samples[j].base_from_gripper * samples[i].base_from_gripper.inverse();
            let b = samples[j].camera_from_tag * samples[i].camera_from_tag.inverse();
            let (ra, rb) = (quat_angle_deg(&a.rotation), quat_angle_deg(&b.rotation));
            if ra.min(rb) < opts.min_pair_rotation_deg {
                rejected += 1;
            } else {
                out.push((a, b));
            }
        }
    }
    (out, rejected)
}

/// The nearest rotation to a 3×3 matrix (polar decomposition by SVD).
fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Rotation3::identity();
    };
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    Rotation3::from_matrix_unchecked(r)
}

/// Park & Martin's rotation: `R_X` maximising `Σ αᵢ · R βᵢ`, with α, β the
/// rotation vectors of A and B (`α = R_X β`).
fn park_rotation(pairs: &[Pair]) -> Rotation3<f64> {
    let mut h = Matrix3::zeros();
    for (a, b) in pairs {
        let alpha = a.rotation.scaled_axis();
        let beta = b.rotation.scaled_axis();
        h += alpha * beta.transpose();
    }
    nearest_rotation(&h)
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Tsai & Lenz's rotation from modified Rodrigues vectors
/// `P = 2 sin(θ/2) n`: `skew(P_A + P_B) P' = P_B − P_A`, then
/// `P_X = 2 P' / √(1 + |P'|²)`.
fn tsai_rotation(pairs: &[Pair]) -> Option<Rotation3<f64>> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (a, b) in pairs {
        let p = |q: &UnitQuaternion<f64>| {
            let (axis, angle) = q
                .axis_angle()
                .map_or((Vector3::x(), 0.0), |(ax, an)| (ax.into_inner(), an));
            axis * (2.0 * (angle / 2.0).sin())
        };
        let (pa, pb) = (p(&a.rotation), p(&b.rotation));
        let m = skew(&(pa + pb));
        let rhs = pb - pa;
        ata += m.transpose() * m;
        atb += m.transpose() * rhs;
    }
    let pp = ata.try_inverse()? * atb;
    let px = pp * (2.0 / (1.0 + pp.norm_squared()).sqrt());
    let n2 = px.norm_squared();
    let r = Matrix3::identity() * (1.0 - n2 / 2.0)
        + 0.5 * (px * px.transpose() + (4.0 - n2).max(0.0).sqrt() * skew(&px));
    Some(nearest_rotation(&r))
}

/// The translation for a known rotation: least squares of
/// `(R_A − I) t = R_X t_B − t_A`.
fn translation(pairs: &[Pair], rx: &Rotation3<f64>) -> Option<Vector3<f64>> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (a, b) in pairs {
        let m = a.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        let rhs = rx * b.translation.vector - a.translation.vector;
        ata += m.transpose() * m;
        atb += m.transpose() * rhs;
    }
    Some(ata.try_inverse()? * atb)
}

/// Daniilidis: the dual quaternion of X from the null space of the stacked
/// motion equations.
fn daniilidis(pairs: &[Pair]) -> Option<Isometry3<f64>> {
    // Accumulate TᵀT (8×8) of the 6×8 blocks; its smallest two
    // eigenvectors span the solutions.
    let mut tt = nalgebra::SMatrix::<f64, 8, 8>::zeros();
    for (a, b) in pairs {
        let dq = |m: &Isometry3<f64>| {
            let mut q = *m.rotation.quaternion();
            if q.w < 0.0 {
                q = -q;
            }
            let t = Quaternion::from_parts(0.0, m.translation.vector);
            let qd = t * q * 0.5;
            (q, qd)
        };
        let ((qa, qad), (qb, qbd)) = (dq(a), dq(b));
        let (av, bv, adv, bdv) = (qa.imag(), qb.imag(), qad.imag(), qbd.imag());
        let mut t = nalgebra::SMatrix::<f64, 6, 8>::zeros();
        let d1 = av - bv;
        let s1 = skew(&(av + bv));
        let d2 = adv - bdv;
        let s2 = skew(&(adv + bdv));
        for r in 0..3 {
            t[(r, 0)] = d1[r];
            t[(r + 3, 0)] = d2[r];
            t[(r + 3, 4)] = d1[r];
            for c in 0..3 {
                t[(r, 1 + c)] = s1[(r, c)];
                t[(r + 3, 1 + c)] = s2[(r, c)];
                t[(r + 3, 5 + c)] = s1[(r, c)];
            }
        }
        tt += t.transpose() * t;
    }
    let eig = tt.symmetric_eigen();
    let mut idx: Vec<usize> = (0..8).collect();
    idx.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let v7 = eig.eigenvectors.column(idx[0]).into_owned();
    let v8 = eig.eigenvectors.column(idx[1]).into_owned();
    let (u1, w1) = (
        v7.fixed_rows::<4>(0).into_owned(),
        v7.fixed_rows::<4>(4).into_owned(),
    );
    let (u2, w2) = (
        v8.fixed_rows::<4>(0).into_owned(),
        v8.fixed_rows::<4>(4).into_owned(),
    );
    // λ1 v7 + λ2 v8 with |q| = 1 and q · q' = 0.
    let (a, b, c) = (u1.dot(&w1), u1.dot(&w2) + u2.dot(&w1), u2.dot(&w2));
    let ss: Vec<f64> = if a.abs() < 1e-15 {
        if b.abs() < 1e-15 {
            return None;
        }
        vec![-c / b]
    } else {
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 {
            return None;
        }
        let r = disc.sqrt();
        vec![(-b + r) / (2.0 * a), (-b - r) / (2.0 * a)]
    };
    let best = ss
        .iter()
        .map(|&s| (s, s * s * u1.dot(&u1) + 2.0 * s * u1.dot(&u2) + u2.dot(&u2)))
        .max_by(|x, y| x.1.total_cmp(&y.1))?;
    if best.1 <= 0.0 {
        return None;
    }
    let l2 = 1.0 / best.1.sqrt();
    let l1 = best.0 * l2;
    let q = u1 * l1 + u2 * l2;
    let qd = w1 * l1 + w2 * l2;
    // Vector layout: (w, x, y, z) as the blocks above were built.
    let q = Quaternion::new(q[0], q[1], q[2], q[3]);
    let qd = Quaternion::new(qd[0], qd[1], qd[2], qd[3]);
    let t = qd * q.conjugate() * 2.0;
    let rot = UnitQuaternion::from_quaternion(q);
    Some(Isometry3::from_parts(Translation3::from(t.imag()), rot))
}

/// The mean of rigid transforms: chordal mean of the rotations, mean of
/// the translations.
fn mean_isometry(v: &[Isometry3<f64>]) -> Isometry3<f64> {
    let mut r = Matrix3::zeros();
    let mut t = Vector3::zeros();
    for m in v {
        r += m.rotation.to_rotation_matrix().into_inner();
        t += m.translation.vector;
    }
    let n = v.len().max(1) as f64;
    let rot = UnitQuaternion::from_rotation_matrix(&nearest_rotation(&(r / n)));
    Isometry3::from_parts(Translation3::from(t / n), rot)
}

/// The difference of two transforms: translation (mm), rotation (deg).
#[must_use]
pub fn difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (
        (a.translation.vector - b.translation.vector).norm() * 1e3,
        quat_angle_deg(&d.rotation),
    )
}

fn check_finite(samples: &[Sample]) -> Result<(), CalibError> {
    for (index, s) in samples.iter().enumerate() {
        let ok = |m: &Isometry3<f64>| m.to_homogeneous().iter().all(|v| v.is_finite());
        if !ok(&s.base_from_gripper) {
            return Err(CalibError::NotFinite {
                index,
                what: "base_from_gripper",
            });
        }
        if !ok(&s.camera_from_tag) {
            return Err(CalibError::NotFinite {
                index,
                what: "camera_from_tag",
            });
        }
    }
    Ok(())
}

/// The largest angle between two of the gripper's orientations (deg).
#[must_use]
pub fn rotation_span_deg(samples: &[Sample]) -> f64 {
    let mut span: f64 = 0.0;
    for i in 0..samples.len() {
        for j in i + 1..samples.len() {
            let d = samples[i].base_from_gripper.rotation.inverse()
                * samples[j].base_from_gripper.rotation;
            span = span.max(quat_angle_deg(&d));
        }
    }
    span
}

/// Whether the used pairs' rotation axes span more than one direction:
/// a single axis leaves the rotation about it (and the translation along
/// it) undetermined.
fn axes_spread(pairs: &[Pair]) -> f64 {
    let mut best: f64 = 0.0;
    let axes: Vec<Vector3<f64>> = pairs
        .iter()
        .filter_map(|(a, _)| a.rotation.axis().map(nalgebra::Unit::into_inner))
        .collect();
    for i in 0..axes.len() {
        for j in i + 1..axes.len() {
            best = best.max(axes[i].cross(&axes[j]).norm());
        }
    }
    best.asin().to_degrees()
}

/// Solve without residuals (the closed forms and Y).
fn solve_core(
    samples: &[Sample],
    solver: Solver,
    opts: &Options,
) -> Result<(Isometry3<f64>, Isometry3<f64>, usize, usize), CalibError> {
    if samples.len() < 3 {
        return Err(CalibError::TooFewSamples {
            found: samples.len(),
        });
    }
    check_finite(samples)?;
    let (pairs, rejected) = pairs(samples, opts);
    if pairs.len() < 2 {
        return Err(CalibError::Degenerate(format!(
            "{} of {} motion pairs rotate less than {}°: the gripper must turn between samples",
            rejected,
            rejected + pairs.len(),
            opts.min_pair_rotation_deg
        )));
    }
    let spread = axes_spread(&pairs);
    if spread < 2.0 {
        return Err(CalibError::Degenerate(format!(
            "every motion turns about one axis (the axes spread {spread:.2}°): rotate the gripper about at least two non-parallel axes"
        )));
    }
    let x = match solver {
        Solver::Park | Solver::Tsai => {
            let r = if solver == Solver::Park {
                park_rotation(&pairs)
            } else {
                tsai_rotation(&pairs).ok_or_else(|| {
                    CalibError::Degenerate("Tsai's rotation system is singular".into())
                })?
            };
            let t = translation(&pairs, &r).ok_or_else(|| {
                CalibError::Degenerate("the translation system is singular".into())
            })?;
            Isometry3::from_parts(
                Translation3::from(t),
                UnitQuaternion::from_rotation_matrix(&r),
            )
        }
        Solver::Daniilidis => daniilidis(&pairs).ok_or_else(|| {
            CalibError::Degenerate("Daniilidis' dual-quaternion system has no solution".into())
        })?,
    };
    let ys: Vec<Isometry3<f64>> = samples
        .iter()
        .map(|s| s.base_from_gripper.inverse() * x * s.camera_from_tag)
        .collect();
    let y = mean_isometry(&ys);
    Ok((x, y, pairs.len(), rejected))
}

fn residuals(samples: &[Sample], x: &Isometry3<f64>, y: &Isometry3<f64>) -> Vec<(f64, f64)> {
    samples
        .iter()
        .map(|s| {
            let implied = s.base_from_gripper * y * s.camera_from_tag.inverse();
            difference(x, &implied)
        })
        .collect()
}

fn flag(res: &[(f64, f64)], factor: f64) -> Vec<Residual> {
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let mt = med(res.iter().map(|r| r.0).collect());
    let mr = med(res.iter().map(|r| r.1).collect());
    res.iter()
        .map(|&(t, r)| Residual {
            translation_mm: t,
            rotation_deg: r,
            outlier: (t > factor * mt && t > 1.0) || (r > factor * mr && r > 0.1),
        })
        .collect()
}

/// Solve AX = XB with `solver`; residuals per sample, warnings.
pub fn solve(samples: &[Sample], solver: Solver, opts: &Options) -> Result<Solution, CalibError> {
    let (x, y, used, rejected) = solve_core(samples, solver, opts)?;
    let res = residuals(samples, &x, &y);
    let residuals = flag(&res, opts.outlier_factor);
    let n = res.len() as f64;
    let rms_t = (res.iter().map(|r| r.0 * r.0).sum::<f64>() / n).sqrt();
    let rms_r = (res.iter().map(|r| r.1 * r.1).sum::<f64>() / n).sqrt();
    let span = rotation_span_deg(samples);
    let mut warnings = Vec::new();
    if samples.len() < 15 {
        warnings.push(format!(
            "only {} samples: 15 or more give a trustworthy calibration (the reference cell used 31-40)",
            samples.len()
        ));
    }
    if span < opts.min_span_deg {
        warnings.push(format!(
            "the gripper's orientations span only {span:.1}° (less than {}°): the rotation is poorly determined",
            opts.min_span_deg
        ));
    }
    if rejected > 0 {
        warnings.push(format!(
            "{rejected} motion pairs rotate less than {}° and were not used",
            opts.min_pair_rotation_deg
        ));
    }
    let outliers: Vec<usize> = residuals
        .iter()
        .enumerate()
        .filter(|(_, r)| r.outlier)
        .map(|(i, _)| i)
        .collect();
    if !outliers.is_empty() {
        warnings.push(format!(
            "outlier samples (residual over {}× the median): {outliers:?}",
            opts.outlier_factor
        ));
    }
    Ok(Solution {
        solver,
        base_from_camera: x,
        gripper_from_tag: y,
        pairs_used: used,
        pairs_rejected: rejected,
        rotation_span_deg: span,
        residuals,
        rms_translation_mm: rms_t,
        rms_rotation_deg: rms_r,
        warnings,
    })
}

/// Leave-one-out: for each sample, solve on the others and measure how
/// far that solution puts the left-out tag from where the camera saw it
/// (`G_i Y` against `X C_i`: mm, deg). An honest accuracy estimate: no
/// sample judges a solution it helped make.
pub fn leave_one_out(
    samples: &[Sample],
    solver: Solver,
    opts: &Options,
) -> Result<Vec<(f64, f64)>, CalibError> {
    let mut out = Vec::with_capacity(samples.len());
    for i in 0..samples.len() {
        let rest: Vec<Sample> = samples
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, s)| *s)
            .collect();
        let (x, y, _, _) = solve_core(&rest, solver, opts)?;
        let s = &samples[i];
        out.push(difference(
            &(s.base_from_gripper * y),
            &(x * s.camera_from_tag),
        ));
    }
    Ok(out)
}

/// A 4×4 row-major matrix as a rigid transform (the caller checked it is
/// one).
#[must_use]
pub fn isometry(m: &[[f64; 4]; 4]) -> Isometry3<f64> {
    let m4 = Matrix4::from_fn(|r, c| m[r][c]);
    let r = Matrix3::from_fn(|r, c| m4[(r, c)]);
    let rot = UnitQuaternion::from_rotation_matrix(&nearest_rotation(&r));
    Isometry3::from_parts(Translation3::new(m4[(0, 3)], m4[(1, 3)], m4[(2, 3)]), rot)
}

/// A rigid transform as a 4×4 row-major matrix.
#[must_use]
pub fn rows(m: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let h = m.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| h[(r, c)]))
}
