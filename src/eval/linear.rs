//! Fitting the target model past two ratios ([`crate::method::model`]).
//!
//! Per protocol point (mirrors pooled), the two coefficients of the
//! paper's geometry become ridge-regularised linear functions of
//! standardised body features; the planar residual is linear in every
//! coefficient, so each fit is one small linear solve. Which features and
//! which penalty are chosen by measured value: every candidate (no
//! feature, every subset of the features; each at every penalty of
//! [`LAMBDAS`]) is scored by leave-one-*subject*-out mean planar error on
//! the training samples only, and the best is refitted on all of them.
//! With no feature the fit is the two-ratio least squares exactly (the
//! front model's, and the side model's closed form in `(r1, r1·r2)`).

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{DMatrix, DVector, Vector2};
use serde::Serialize;

use super::fit::{Kind, Sample};
use super::ratio_group;
use crate::method::model::{measured, LinearModel, LinearTarget, FEATURES, FEATURE_NAMES};
use crate::method::RatioSet;

/// The ridge penalties tried, relative to the samples' own scale (a
/// penalty of λ weighs a standardised coefficient like λ·n samples would).
pub const LAMBDAS: [f64; 4] = [1e-3, 1e-2, 1e-1, 1.0];

/// One candidate's inner leave-one-subject-out score.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    pub features: Vec<&'static str>,
    pub lambda: f64,
    /// Mean planar error (mm) over the held-out subjects' samples.
    pub loo_mean_mm: f64,
    /// Its excess over the best candidate's, subject by subject (mm; the
    /// mean of the per-subject differences), and that mean's standard
    /// error.
    pub over_best_mm: f64,
    pub over_best_se_mm: f64,
}

/// One protocol point's fit.
#[derive(Debug, Clone, Serialize)]
pub struct LinearGroupFit {
    pub samples: usize,
    pub subjects: usize,
    /// Samples left out because a feature was missing.
    pub without_features: usize,
    pub chosen: Vec<&'static str>,
    pub lambda: f64,
    /// Every candidate, best first: their differences are each feature's
    /// measured contribution.
    pub candidates: Vec<Candidate>,
    pub model: LinearTarget,
}

/// A whole fit.
#[derive(Debug, Clone, Serialize)]
pub struct LinearFit {
    pub model: LinearModel,
    pub groups: BTreeMap<String, LinearGroupFit>,
    pub warnings: Vec<String>,
}

/// A sample of one subject with its features.
type Row<'a> = (&'a str, &'a Sample, [f64; FEATURES]);

/// A sample's features when every one was measured (the fit compares
/// candidates on the same samples).
fn all_measured(f: &[Option<f64>; FEATURES]) -> Option<[f64; FEATURES]> {
    let mut out = [0.0; FEATURES];
    for (o, v) in out.iter_mut().zip(f) {
        *o = (*v)?;
    }
    Some(out)
}

/// The model's planar prediction for a sample at standardised features.
fn predict(s: &Sample, m: &LinearTarget, f: &[f64; FEATURES]) -> Vector2<f64> {
    let (z, _) = m.standardise(&measured(*f));
    let (x1, x2) = m.coefficients(&z);
    let v = |a: [f64; 2]| Vector2::new(a[0], a[1]);
    v(s.p1) + v(s.d) * x1 + v(s.t2) * (x2 * s.len)
}

fn planar_error(s: &Sample, m: &LinearTarget, f: &[f64; FEATURES]) -> f64 {
    (predict(s, m, f) - Vector2::new(s.truth[0], s.truth[1])).norm()
}

/// Ridge least squares of one candidate on `rows`. `None` when a used
/// feature does not vary or the system is singular.
#[must_use]
pub fn solve(rows: &[Row<'_>], used: [bool; FEATURES], lambda: f64) -> Option<LinearTarget> {
    let n = rows.len();
    if n == 0 {
        return None;
    }
    let mut m = LinearTarget::constant(0.0, 0.0);
    m.used = used;
    m.lambda = lambda;
    #[allow(clippy::needless_range_loop)] // i indexes five arrays
    for i in 0..FEATURES {
        let vals: Vec<f64> = rows.iter().map(|r| r.2[i]).collect();
        let mean = vals.iter().sum::<f64>() / n as f64;
        let sd = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        m.min[i] = vals.iter().copied().fold(f64::INFINITY, f64::min);
        m.max[i] = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        m.mean[i] = mean;
        m.scale[i] = 1.0;
        if used[i] {
            if sd.is_nan() || sd <= 1e-12 {
                return None;
            }
            m.scale[i] = sd;
        } else {
            m.min[i] = 0.0;
            m.max[i] = 0.0;
            m.mean[i] = 0.0;
        }
    }
    let idx: Vec<usize> = (0..FEATURES).filter(|&i| used[i]).collect();
    let p = 1 + idx.len();
    let mut ata = DMatrix::<f64>::zeros(2 * p, 2 * p);
    let mut atb = DVector::<f64>::zeros(2 * p);
    let mut scale2 = 0.0;
    for (_, s, f) in rows {
        let mut phi = vec![1.0];
        phi.extend(idx.iter().map(|&i| (f[i] - m.mean[i]) / m.scale[i]));
        let mut a = DMatrix::<f64>::zeros(2, 2 * p);
        for (j, ph) in phi.iter().enumerate() {
            for k in 0..2 {
                a[(k, j)] = ph * s.d[k];
                a[(k, p + j)] = ph * s.len * s.t2[k];
            }
        }
        let b = DVector::from_vec(vec![s.truth[0] - s.p1[0], s.truth[1] - s.p1[1]]);
        ata += a.transpose() * &a;
        atb += a.transpose() * b;
        scale2 += s.len * s.len;
    }
    let penalty = lambda * scale2;
    for j in 1..p {
        ata[(j, j)] += penalty;
        ata[(p + j, p + j)] += penalty;
    }
    let theta = ata.lu().solve(&atb)?;
    if theta.iter().any(|v| !v.is_finite()) {
        return None;
    }
    m.x1[0] = theta[0];
    m.x2[0] = theta[p];
    for (j, &i) in idx.iter().enumerate() {
        m.x1[1 + i] = theta[1 + j];
        m.x2[1 + i] = theta[p + 1 + j];
    }
    Some(m)
}

/// Leave-one-subject-out planar error (mm) of a candidate on `rows`: the
/// mean over the held-out samples, and each subject's own mean (subjects
/// in order).
fn inner_loo(rows: &[Row<'_>], used: [bool; FEATURES], lambda: f64) -> Option<(f64, Vec<f64>)> {
    let subjects: BTreeSet<&str> = rows.iter().map(|r| r.0).collect();
    let (mut sum, mut n) = (0.0, 0usize);
    let mut per_subject = Vec::new();
    for held in &subjects {
        let train: Vec<Row<'_>> = rows.iter().filter(|r| r.0 != *held).copied().collect();
        let m = solve(&train, used, lambda)?;
        let (mut s_sum, mut s_n) = (0.0, 0usize);
        for (_, s, f) in rows.iter().filter(|r| r.0 == *held) {
            s_sum += planar_error(s, &m, f) * 1e3;
            s_n += 1;
        }
        sum += s_sum;
        n += s_n;
        per_subject.push(s_sum / s_n as f64);
    }
    (n > 0 && per_subject.len() >= 2).then(|| (sum / n as f64, per_subject))
}

/// Mean and standard error of `a − b`, paired by subject.
fn paired(a: &[f64], b: &[f64]) -> (f64, f64) {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let k = d.len() as f64;
    let mean = d.iter().sum::<f64>() / k;
    let var = d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (k - 1.0).max(1.0);
    (mean, (var / k).sqrt())
}

/// The candidate feature sets: every subset (none, each alone, …, all).
fn feature_sets() -> Vec<[bool; FEATURES]> {
    (0..1usize << FEATURES)
        .map(|bits| std::array::from_fn(|i| bits & (1 << i) != 0))
        .collect()
}

fn names(used: [bool; FEATURES]) -> Vec<&'static str> {
    (0..FEATURES)
        .filter(|&i| used[i])
        .map(|i| FEATURE_NAMES[i])
        .collect()
}

/// The two ratios as the model's constant (side: `x2 = r1·r2`).
fn constant_of(start: &RatioSet, group: &str) -> LinearTarget {
    let r = start.for_target(group).unwrap_or(start.t1);
    if group == "T4" {
        LinearTarget::constant(r.r1, r.r1 * r.r2)
    } else {
        LinearTarget::constant(r.r1, r.r2)
    }
}

/// Fit every protocol point on `samples` (subject, target name, sample).
/// A point with samples of fewer than three subjects keeps `start`'s
/// ratios (warned).
#[must_use]
pub fn fit_linear(samples: &[(String, String, Sample)], start: &RatioSet) -> LinearFit {
    let mut groups = BTreeMap::new();
    let mut warnings = Vec::new();
    let mut model = LinearModel {
        t1: constant_of(start, "T1"),
        t2: constant_of(start, "T2"),
        t4: constant_of(start, "T4"),
    };
    for group in ["T1", "T2", "T4"] {
        let all: Vec<&(String, String, Sample)> = samples
            .iter()
            .filter(|(_, n, _)| ratio_group(n) == group)
            .collect();
        debug_assert!(all
            .iter()
            .all(|(_, _, s)| (s.kind == Kind::Side) == (group == "T4")));
        let rows: Vec<Row<'_>> = all
            .iter()
            .filter_map(|(sub, _, s)| all_measured(&s.features).map(|f| (sub.as_str(), s, f)))
            .collect();
        let subjects = rows.iter().map(|r| r.0).collect::<BTreeSet<_>>().len();
        let without = all.len() - rows.len();
        if subjects < 3 {
            warnings.push(format!(
                "{group}: samples of {subjects} subject(s) with features: kept the starting ratios"
            ));
            continue;
        }
        let mut scored = Vec::new();
        for used in feature_sets() {
            let lambdas: &[f64] = if used.iter().any(|u| *u) {
                &LAMBDAS
            } else {
                &[0.0]
            };
            for &lambda in lambdas {
                if let Some((e, per_subject)) = inner_loo(&rows, used, lambda) {
                    scored.push((used, lambda, e, per_subject));
                }
            }
        }
        // Best first. The one-standard-error rule, paired by subject: the
        // fewest features whose error exceeds the best's by no more than
        // one standard error of the difference (a feature must pay more
        // than the noise of measuring what it pays).
        scored.sort_by(|a, b| a.2.total_cmp(&b.2));
        let best = scored.first().map(|s| s.3.clone()).unwrap_or_default();
        let candidates: Vec<([bool; FEATURES], Candidate)> = scored
            .iter()
            .map(|(used, lambda, e, per_subject)| {
                let (d, se) = paired(per_subject, &best);
                (
                    *used,
                    Candidate {
                        features: names(*used),
                        lambda: *lambda,
                        loo_mean_mm: *e,
                        over_best_mm: d,
                        over_best_se_mm: se,
                    },
                )
            })
            .collect();
        let mut eligible: Vec<&([bool; FEATURES], Candidate)> = candidates
            .iter()
            .filter(|(_, c)| c.over_best_mm <= c.over_best_se_mm)
            .collect();
        eligible.sort_by(|a, b| {
            a.1.features
                .len()
                .cmp(&b.1.features.len())
                .then(a.1.loo_mean_mm.total_cmp(&b.1.loo_mean_mm))
        });
        let Some(fitted) = eligible
            .iter()
            .find_map(|(used, c)| solve(&rows, *used, c.lambda).map(|m| (c.clone(), m)))
        else {
            warnings.push(format!(
                "{group}: no candidate could be fitted: kept the starting ratios"
            ));
            continue;
        };
        let (best, m) = fitted;
        match group {
            "T1" => model.t1 = m,
            "T2" => model.t2 = m,
            _ => model.t4 = m,
        }
        groups.insert(
            group.to_owned(),
            LinearGroupFit {
                samples: rows.len(),
                subjects,
                without_features: without,
                chosen: best.features.clone(),
                lambda: best.lambda,
                candidates: candidates.into_iter().map(|(_, c)| c).collect(),
                model: m,
            },
        );
    }
    LinearFit {
        model,
        groups,
        warnings,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::fit::{fit_front_least_squares, fit_side_closed_form};
    use crate::synth::rng::Rng;

    /// Samples whose truth follows a known model in the first feature
    /// (front: shoulders along x, caudal −y), with planar noise.
    fn samples(kind: Kind, noise_m: f64, seed: u64) -> Vec<(String, String, Sample)> {
        let mut rng = Rng::new(&[seed]);
        let mut out = Vec::new();
        for subj in 0..40 {
            let len = 0.3 + 0.1 * rng.unit();
            let f = [
                0.7 + 0.3 * rng.unit(),
                0.5 + 0.3 * rng.unit(),
                0.9 + 0.2 * rng.unit(),
            ];
            let (x1, x2) = (0.3 + 0.2 * (f[0] - 0.85), 0.5 - 0.6 * (f[0] - 0.85));
            for _ in 0..2 {
                let p1 = [rng.unit(), rng.unit()];
                let t = [
                    p1[0] + x1 * len + noise_m * rng.normal(),
                    p1[1] - x2 * len + noise_m * rng.normal(),
                ];
                out.push((
                    format!("s{subj:02}"),
                    if kind == Kind::Side { "T4" } else { "T1" }.to_owned(),
                    Sample {
                        kind,
                        p1,
                        d: [len, 0.0],
                        len,
                        t2: [0.0, -1.0],
                        truth: t,
                        features: f.map(Some),
                    },
                ));
            }
        }
        out
    }

    #[test]
    fn recovers_a_known_linear_model_and_chooses_its_feature() {
        let s = samples(Kind::Front, 0.002, 3);
        let fit = fit_linear(&s, &RatioSet::REFERENCE_DEFAULT);
        let g = &fit.groups["T1"];
        assert_eq!(g.chosen, vec!["shoulder_width/torso"], "{:?}", g.candidates);
        let m = fit.model.t1;
        // At the features' mean z = 0: x = the model at f0 = mean.
        let at = |f0: f64| {
            let (z, _) = m.standardise(&measured([f0, 0.6, 1.0]));
            m.coefficients(&z)
        };
        for f0 in [0.75, 0.85, 0.95] {
            let (x1, x2) = at(f0);
            assert!((x1 - (0.3 + 0.2 * (f0 - 0.85))).abs() < 0.01, "{x1}");
            assert!((x2 - (0.5 - 0.6 * (f0 - 0.85))).abs() < 0.01, "{x2}");
        }
        // The candidates' scores: the true feature beats the constant.
        let constant = g
            .candidates
            .iter()
            .find(|c| c.features.is_empty())
            .expect("scored");
        assert!(constant.loo_mean_mm > g.candidates[0].loo_mean_mm + 1.0);
    }

    #[test]
    fn pure_noise_features_are_not_chosen_and_the_constant_is_least_squares() {
        // Truth from constant ratios: the features carry nothing.
        let mut s = samples(Kind::Front, 0.01, 5);
        let mut rng = Rng::new(&[9]);
        for (_, _, x) in &mut s {
            x.truth = [
                x.p1[0] + 0.3 * x.len + 0.01 * rng.normal(),
                x.p1[1] - 0.5 * x.len + 0.01 * rng.normal(),
            ];
        }
        let fit = fit_linear(&s, &RatioSet::REFERENCE_DEFAULT);
        assert!(
            fit.groups["T1"].chosen.is_empty(),
            "{:?}",
            fit.groups["T1"].candidates
        );
        let plain: Vec<Sample> = s.iter().map(|x| x.2).collect();
        let ls = fit_front_least_squares(&plain).expect("ls");
        let m = fit.model.t1;
        assert!((m.x1[0] - ls.r1).abs() < 1e-12 && (m.x2[0] - ls.r2).abs() < 1e-12);
    }

    #[test]
    fn the_side_constant_is_the_closed_form() {
        let s = samples(Kind::Side, 0.002, 7);
        let plain: Vec<Sample> = s.iter().map(|x| x.2).collect();
        let cf = fit_side_closed_form(&plain).expect("cf");
        let rows: Vec<Row<'_>> = s
            .iter()
            .map(|(a, _, x)| (a.as_str(), x, all_measured(&x.features).expect("features")))
            .collect();
        let m = solve(&rows, [false; FEATURES], 0.0).expect("solved");
        let r = m
            .ratios(true, &measured([0.8, 0.6, 1.0]))
            .expect("ratios")
            .ratios;
        assert!((r.r1 - cf.r1).abs() < 1e-12 && (r.r2 - cf.r2).abs() < 1e-12);
    }

    /// The selection rule's false-positive rate: over 40 data sets whose
    /// features carry nothing, a feature is chosen rarely (the plain
    /// minimum of the leave-one-out errors chooses one most of the time:
    /// some candidate always wins by chance).
    #[test]
    fn noise_features_are_rarely_chosen() {
        let mut chosen = 0;
        for seed in 0..40u64 {
            let mut s = samples(Kind::Front, 0.01, 100 + seed);
            let mut rng = Rng::new(&[seed, 9]);
            for (_, _, x) in &mut s {
                x.truth = [
                    x.p1[0] + 0.3 * x.len + 0.01 * rng.normal(),
                    x.p1[1] - 0.5 * x.len + 0.01 * rng.normal(),
                ];
            }
            let fit = fit_linear(&s, &RatioSet::REFERENCE_DEFAULT);
            if !fit.groups["T1"].chosen.is_empty() {
                chosen += 1;
            }
        }
        assert!(chosen <= 8, "a noise feature chosen in {chosen} of 40 sets");
    }

    #[test]
    fn too_few_subjects_keep_the_start() {
        let s: Vec<_> = samples(Kind::Front, 0.002, 3)
            .into_iter()
            .filter(|x| x.0 == "s00" || x.0 == "s01")
            .collect();
        let fit = fit_linear(&s, &RatioSet::REFERENCE_DEFAULT);
        assert_eq!(fit.model.t1, LinearTarget::constant(0.3, 0.1));
        assert!(fit.warnings.iter().any(|w| w.starts_with("T1:")));
    }
}
