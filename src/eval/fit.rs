//! Fitting the ratio models on the planar objective of METHOD.md.
//!
//! A sample is one target's model inputs (P1, the segment P1→P2, its
//! length and the sign-chosen `t2`, all from one localization) and the
//! ground truth's planar position. Front (linear): `T = P1 + r1·d + r2·L·t2`
//! — least squares. Side (nonlinear): `T = P1 + r1·d + r2·|r1|·L·t2` —
//! the paper's SGD on the mean planar distance, and Levenberg–Marquardt on
//! the sum of squared planar residuals. With `a = r1`, `b = r1·r2` the side
//! model is linear too ([`fit_side_closed_form`]), which checks the
//! nonlinear solvers exactly.

use nalgebra::{Matrix2, Vector2};
use serde::Serialize;

use super::super::synth::rng::Rng;
use crate::method::Ratios;

/// Which model a sample belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Front,
    Side,
}

/// One planar fitting sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    pub kind: Kind,
    /// P1 (x, y).
    pub p1: [f64; 2],
    /// P2 − P1 (x, y).
    pub d: [f64; 2],
    /// ‖P2 − P1‖ in 3D (the model's scale).
    pub len: f64,
    /// Unit `t2` (x, y), sign already chosen.
    pub t2: [f64; 2],
    /// Ground truth (x, y).
    pub truth: [f64; 2],
    /// The target model's body features the localization read (`None`
    /// where missing; [`crate::method::model::body_features`]).
    pub features: [Option<f64>; crate::method::model::FEATURES],
}

impl Sample {
    /// The model's planar prediction.
    #[must_use]
    pub fn predict(&self, r: Ratios) -> Vector2<f64> {
        let (p1, d, t2) = (v(self.p1), v(self.d), v(self.t2));
        let scale = match self.kind {
            Kind::Front => self.len,
            Kind::Side => r.r1.abs() * self.len,
        };
        p1 + d * r.r1 + t2 * (r.r2 * scale)
    }

    fn residual(&self, r: Ratios) -> Vector2<f64> {
        self.predict(r) - v(self.truth)
    }

    /// ∂prediction/∂(r1, r2), columns.
    fn jacobian(&self, r: Ratios) -> Matrix2<f64> {
        let (d, t2) = (v(self.d), v(self.t2));
        let (c1, c2) = match self.kind {
            Kind::Front => (d, t2 * self.len),
            Kind::Side => (
                d + t2 * (r.r2 * r.r1.signum() * self.len),
                t2 * (r.r1.abs() * self.len),
            ),
        };
        Matrix2::from_columns(&[c1, c2])
    }
}

fn v(a: [f64; 2]) -> Vector2<f64> {
    Vector2::new(a[0], a[1])
}

/// The paper's objective: mean planar distance (m).
#[must_use]
pub fn mean_planar_distance(samples: &[Sample], r: Ratios) -> f64 {
    if samples.is_empty() {
        return f64::NAN;
    }
    samples.iter().map(|s| s.residual(r).norm()).sum::<f64>() / samples.len() as f64
}

/// Root-mean-square planar distance (m): what least squares minimises.
#[must_use]
pub fn rms_planar_distance(samples: &[Sample], r: Ratios) -> f64 {
    if samples.is_empty() {
        return f64::NAN;
    }
    (samples
        .iter()
        .map(|s| s.residual(r).norm_squared())
        .sum::<f64>()
        / samples.len() as f64)
        .sqrt()
}

/// Least squares of `T − P1 = x1·d + x2·L·t2` over the samples (the front
/// model, and the side model in `(r1, r1·r2)`). `None` if degenerate.
fn linear_least_squares(samples: &[Sample]) -> Option<Vector2<f64>> {
    let (mut ata, mut atb) = (Matrix2::zeros(), Vector2::zeros());
    for s in samples {
        let a = Matrix2::from_columns(&[v(s.d), v(s.t2) * s.len]);
        ata += a.transpose() * a;
        atb += a.transpose() * (v(s.truth) - v(s.p1));
    }
    Some(ata.try_inverse()? * atb)
}

/// Linear least squares for the front model. `None` if degenerate.
#[must_use]
pub fn fit_front_least_squares(samples: &[Sample]) -> Option<Ratios> {
    linear_least_squares(samples).map(|x| Ratios { r1: x[0], r2: x[1] })
}

/// Closed form for the side model through `a = r1`, `b = r1·r2` (valid for
/// r1 > 0): linear least squares in (a, b), then `r2 = b / a`.
#[must_use]
pub fn fit_side_closed_form(samples: &[Sample]) -> Option<Ratios> {
    let x = linear_least_squares(samples)?;
    (x[0].abs() > 1e-12).then(|| Ratios {
        r1: x[0],
        r2: x[1] / x[0],
    })
}

/// Levenberg–Marquardt on the sum of squared planar residuals.
#[must_use]
pub fn fit_levenberg_marquardt(samples: &[Sample], start: Ratios) -> Option<Ratios> {
    if samples.is_empty() {
        return None;
    }
    let cost = |r: Ratios| {
        samples
            .iter()
            .map(|s| s.residual(r).norm_squared())
            .sum::<f64>()
    };
    let mut r = start;
    let mut c = cost(r);
    let mut lambda = 1e-3;
    for _ in 0..200 {
        let (mut jtj, mut jtr) = (Matrix2::zeros(), Vector2::zeros());
        for s in samples {
            let j = s.jacobian(r);
            jtj += j.transpose() * j;
            jtr += j.transpose() * s.residual(r);
        }
        let mut improved = false;
        for _ in 0..20 {
            let damped = jtj + Matrix2::from_diagonal(&jtj.diagonal()) * lambda;
            let Some(inv) = damped.try_inverse() else {
                lambda *= 10.0;
                continue;
            };
            let step = -(inv * jtr);
            let cand = Ratios {
                r1: r.r1 + step[0],
                r2: r.r2 + step[1],
            };
            let cc = cost(cand);
            if cc < c {
                let rel = (c - cc) / c.max(1e-300);
                r = cand;
                c = cc;
                lambda = (lambda / 10.0).max(1e-12);
                improved = true;
                if rel < 1e-15 || step.norm() < 1e-14 {
                    return Some(r);
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some(r)
}

/// SGD settings (the reference's are not published; these are documented
/// choices: one sample at a time, shuffled each epoch, step decaying as
/// `lr / (1 + epoch/10)`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SgdOptions {
    pub epochs: usize,
    pub learning_rate: f64,
    pub seed: u64,
}

impl Default for SgdOptions {
    fn default() -> Self {
        Self {
            epochs: 300,
            learning_rate: 0.05,
            seed: 1,
        }
    }
}

/// Stochastic gradient descent on the mean planar distance (the paper's
/// objective and solver for the side model).
#[must_use]
pub fn fit_sgd(samples: &[Sample], start: Ratios, opts: SgdOptions) -> Option<Ratios> {
    if samples.is_empty() {
        return None;
    }
    let mut rng = Rng::new(&[opts.seed, 0x56D]);
    let mut order: Vec<usize> = (0..samples.len()).collect();
    let mut r = start;
    // Normalise the step by the typical segment length so that the rate
    // means the same for any body size.
    let scale = samples.iter().map(|s| s.len).sum::<f64>() / samples.len() as f64;
    for epoch in 0..opts.epochs {
        for i in (1..order.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let lr = opts.learning_rate / (1.0 + epoch as f64 / 10.0) / scale.max(1e-9);
        for &k in &order {
            let s = &samples[k];
            let res = s.residual(r);
            let n = res.norm();
            if n < 1e-12 {
                continue;
            }
            let g = s.jacobian(r).transpose() * (res / n);
            r.r1 -= lr * g[0] * scale;
            r.r2 -= lr * g[1] * scale;
        }
    }
    Some(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples generated by the models themselves from known ratios.
    fn exact_samples(kind: Kind, r: Ratios, n: usize) -> Vec<Sample> {
        let mut rng = Rng::new(&[42]);
        (0..n)
            .map(|_| {
                let p1 = [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)];
                let ang = rng.uniform(0.0, std::f64::consts::TAU);
                let l = rng.uniform(0.3, 0.6);
                let dz = rng.uniform(-0.05, 0.05);
                let d = [l * ang.cos(), l * ang.sin()];
                let sgn = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let t2 = [-ang.sin() * sgn, ang.cos() * sgn];
                let mut s = Sample {
                    kind,
                    p1,
                    d,
                    len: (l * l + dz * dz).sqrt(),
                    t2,
                    truth: [0.0; 2],
                    features: [None; crate::method::model::FEATURES],
                };
                let t = s.predict(r);
                s.truth = [t.x, t.y];
                s
            })
            .collect()
    }

    #[test]
    fn least_squares_recovers_known_front_ratios_exactly() {
        let r = Ratios {
            r1: 0.291_943_93,
            r2: 0.123_266_72,
        };
        let f = fit_front_least_squares(&exact_samples(Kind::Front, r, 20)).expect("fit");
        assert!(
            (f.r1 - r.r1).abs() < 1e-12 && (f.r2 - r.r2).abs() < 1e-12,
            "{f:?}"
        );
    }

    #[test]
    fn side_solvers_recover_known_ratios() {
        let r = Ratios {
            r1: 0.3438,
            r2: 0.1083,
        };
        let s = exact_samples(Kind::Side, r, 30);
        let start = Ratios { r1: 0.35, r2: 0.1 };
        let cf = fit_side_closed_form(&s).expect("closed form");
        let lm = fit_levenberg_marquardt(&s, start).expect("lm");
        let sgd = fit_sgd(&s, start, SgdOptions::default()).expect("sgd");
        for (name, f, tol) in [("closed", cf, 1e-12), ("lm", lm, 1e-9), ("sgd", sgd, 2e-3)] {
            assert!(
                (f.r1 - r.r1).abs() < tol && (f.r2 - r.r2).abs() < tol,
                "{name}: {f:?}"
            );
        }
    }

    #[test]
    fn lm_matches_the_closed_form_on_noisy_side_samples() {
        let r = Ratios { r1: 0.33, r2: 0.12 };
        let mut s = exact_samples(Kind::Side, r, 40);
        let mut rng = Rng::new(&[9]);
        for x in &mut s {
            x.truth[0] += 0.01 * rng.normal();
            x.truth[1] += 0.01 * rng.normal();
        }
        let cf = fit_side_closed_form(&s).expect("closed form");
        let lm = fit_levenberg_marquardt(&s, Ratios { r1: 0.35, r2: 0.1 }).expect("lm");
        assert!((cf.r1 - lm.r1).abs() < 1e-8 && (cf.r2 - lm.r2).abs() < 1e-8);
        // SGD minimises the mean distance, LM the squared: each wins its own.
        let sgd = fit_sgd(&s, Ratios { r1: 0.35, r2: 0.1 }, SgdOptions::default()).expect("sgd");
        assert!(mean_planar_distance(&s, sgd) <= mean_planar_distance(&s, lm) + 1e-5);
        assert!(rms_planar_distance(&s, lm) <= rms_planar_distance(&s, sgd) + 1e-12);
    }
}
