//! Simulated pose-model output: the true joint projections plus an error
//! whose spread follows the COCO keypoint similarity (OKS) model.
//!
//! COCO defines each keypoint's annotation spread as `σᵢ·s` (σᵢ the
//! per-keypoint constant, `s` the object scale = √(segment area)). A
//! model's error is taken as `q·σᵢ·s` (radial RMS), `q` its quality factor.
//! With perfect detection and this error alone, the COCO keypoint AP is a
//! function of `q` ([`ap_for_quality`]); each preset's `q` is the value at
//! which that AP equals the model's published COCO AP — an upper bound on
//! its error, since real AP also pays for detection and ranking.
//!
//! The error has a part shared by both views (a 3D offset of the joint,
//! the model's consistent idea of where the joint is) and an independent
//! per-view part; `shared_fraction` is the shared share of the variance.
//! Bottom-up `OpenPose` also misses or swaps hips in the side posture (the
//! paper: 2 faulty side-pose detections out of 30).

use serde::{Deserialize, Serialize};

use super::rng::Rng;

/// COCO-17 OKS sigmas (`cocoapi`, index order of [`super::anatomy::COCO_NAMES`]).
pub const COCO_SIGMAS: [f64; 17] = [
    0.026, 0.025, 0.025, 0.035, 0.035, 0.079, 0.079, 0.072, 0.072, 0.062, 0.062, 0.107, 0.107,
    0.087, 0.087, 0.089, 0.089,
];

/// The absolute scale: ViTPose-L (COCO AP 79.1) gets `q = 0.12`. On the
/// real capture `atp-vitpose-01` ViTPose-L's shoulders triangulate with
/// 0.8–2.1 px reprojection error (mean 1.4 px) at an object scale of
/// ≈ 450 px; with half the error variance shared by both views, a two-view
/// residual of 1.4 px means an independent radial error of ≈ 3 px and a
/// total of ≈ 4.2 px = 0.12 · 0.079 · 450. AP alone (perfect detection)
/// would imply q ≈ 1.2, ten times more: COCO's sigmas describe annotators
/// disagreeing on in-the-wild photographs, not a well-lit bare torso at
/// 0.7 m. The other presets keep the AP-implied ratios to this anchor.
pub const ANCHOR_AP: f64 = 79.1;
/// See [`ANCHOR_AP`].
pub const ANCHOR_QUALITY: f64 = 0.12;

/// One simulated pose model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseModel {
    /// File-name key: `keypoints-<key>.json`.
    pub key: String,
    /// Name written into `keypoints.json`.
    pub label: String,
    /// COCO keypoint AP the quality factor is derived from (0–100); ignored
    /// when `quality` is given.
    pub coco_ap: Option<f64>,
    /// Radial error in units of `σᵢ·s`; derived from `coco_ap` when absent.
    pub quality: Option<f64>,
    /// Share of the error variance common to both views.
    pub shared_fraction: f64,
    /// Side posture: chance per view that a hip is not found.
    pub side_hip_miss: f64,
    /// Side posture: chance per view that the hips are swapped.
    pub side_hip_swap: f64,
}

impl PoseModel {
    /// The presets: ViTPose-L (COCO AP 79.1), ViTPose-B (75.8), both
    /// top-down; `OpenPose` (61.8, bottom-up, with hip failures); `exact`
    /// (no error, to separate the method's own error from the model's).
    #[must_use]
    pub fn presets() -> Vec<PoseModel> {
        let m = |key: &str, label: &str, ap: Option<f64>, q: Option<f64>, miss: f64, swap: f64| {
            PoseModel {
                key: key.to_owned(),
                label: label.to_owned(),
                coco_ap: ap,
                quality: q,
                shared_fraction: 0.5,
                side_hip_miss: miss,
                side_hip_swap: swap,
            }
        };
        vec![
            m(
                "vitpose-l",
                "ViTPose-L-like (synthetic)",
                Some(79.1),
                None,
                0.0,
                0.0,
            ),
            m(
                "vitpose-b",
                "ViTPose-B-like (synthetic)",
                Some(75.8),
                None,
                0.0,
                0.0,
            ),
            m(
                "openpose",
                "OpenPose-like (synthetic)",
                Some(61.8),
                None,
                0.017,
                0.017,
            ),
            m(
                "exact",
                "exact joint projections (synthetic)",
                None,
                Some(0.0),
                0.0,
                0.0,
            ),
        ]
    }

    /// The quality factor in use: `quality`, or the anchor's scaled by the
    /// ratio of the AP-implied factors ([`quality_for_ap`]).
    #[must_use]
    pub fn q(&self) -> f64 {
        self.quality.unwrap_or_else(|| {
            let ap = self.coco_ap.unwrap_or(100.0) / 100.0;
            ANCHOR_QUALITY * quality_for_ap(ap) / quality_for_ap(ANCHOR_AP / 100.0)
        })
    }

    pub fn validate(&self) -> Result<(), String> {
        let key_ok = !self.key.is_empty()
            && self
                .key
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !key_ok {
            return Err(format!(
                "pose model key {:?}: use letters, digits, - and _",
                self.key
            ));
        }
        if self.quality.is_none() && self.coco_ap.is_none_or(|a| !(1.0..=99.9).contains(&a)) {
            return Err(format!(
                "pose model {}: give quality ≥ 0 or coco_ap in [1, 99.9]",
                self.key
            ));
        }
        if self.quality.is_some_and(|q| !(0.0..=10.0).contains(&q))
            || !(0.0..=1.0).contains(&self.shared_fraction)
            || !(0.0..=0.5).contains(&self.side_hip_miss)
            || !(0.0..=0.5).contains(&self.side_hip_swap)
        {
            return Err(format!("pose model {}: quality in [0, 10], shared_fraction in [0, 1], side_hip_* in [0, 0.5]", self.key));
        }
        Ok(())
    }
}

/// COCO keypoint AP (0–1) of a detector whose only error is Gaussian with
/// radial RMS `q·σᵢ·s` on all 17 keypoints: the mean over OKS thresholds
/// 0.50:0.05:0.95 of P(OKS > t). Per keypoint `d²/(σᵢ²s²) = q²·E`,
/// `E ~ Exp(1)`, and `OKS = mean exp(−d²/(2s²(2σᵢ)²)) = mean exp(−q²E/8)`,
/// so the result depends on `q` alone. Deterministic Monte Carlo.
#[must_use]
pub fn ap_for_quality(q: f64) -> f64 {
    let mut r = Rng::new(&[0x0C0C0]);
    let n = 4000;
    let mut oks = Vec::with_capacity(n);
    for _ in 0..n {
        let mut s = 0.0;
        for _ in 0..17 {
            let e = -(1.0 - r.unit()).ln();
            s += (-q * q * e / 8.0).exp();
        }
        oks.push(s / 17.0);
    }
    let thresholds: Vec<f64> = (0..10).map(|i| 0.5 + 0.05 * f64::from(i)).collect();
    thresholds
        .iter()
        .map(|t| oks.iter().filter(|o| *o > t).count() as f64 / n as f64)
        .sum::<f64>()
        / thresholds.len() as f64
}

/// The `q` at which [`ap_for_quality`] equals `ap` (bisection; AP falls
/// with `q`).
#[must_use]
pub fn quality_for_ap(ap: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 8.0);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if ap_for_quality(mid) > ap {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_falls_with_error_and_presets_reproduce_their_ap() {
        assert!((ap_for_quality(0.0) - 1.0).abs() < 1e-12);
        assert!(ap_for_quality(0.5) > ap_for_quality(1.0));
        assert!(ap_for_quality(1.0) > ap_for_quality(2.0));
        for m in PoseModel::presets() {
            if let Some(ap) = m.coco_ap {
                let raw = quality_for_ap(ap / 100.0);
                assert!((ap_for_quality(raw) * 100.0 - ap).abs() < 0.5, "{}", m.key);
            }
        }
        // Worse model, larger error; the anchor is exact.
        let p = PoseModel::presets();
        assert!(p[0].q() < p[1].q() && p[1].q() < p[2].q());
        assert!((p[0].q() - ANCHOR_QUALITY).abs() < 1e-12);
        assert!(p[3].q() == 0.0);
    }

    #[test]
    fn oks_of_the_simulated_error_matches_the_closed_form() {
        // E[exp(-q²E/8)] = 1/(1 + q²/8) for E ~ Exp(1): check the sampler.
        let q: f64 = 1.3;
        let mut r = Rng::new(&[5]);
        let n = 100_000;
        let m = (0..n)
            .map(|_| {
                // Radial error from two Gaussian axes of variance q²/2.
                let (a, b) = (r.normal() * q / 2f64.sqrt(), r.normal() * q / 2f64.sqrt());
                (-(a * a + b * b) / 8.0).exp()
            })
            .sum::<f64>()
            / f64::from(n);
        assert!((m - 1.0 / (1.0 + q * q / 8.0)).abs() < 0.003, "{m}");
    }
}
