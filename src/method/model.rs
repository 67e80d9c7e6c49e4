//! A target model past two ratios: each protocol point's two model
//! coefficients as a linear function of body proportions the keypoints
//! measure (`pleura fit --target-model linear` writes it, `localize` and
//! the daemon read it).
//!
//! The geometry stays the paper's (METHOD.md step 5): front targets
//! `T = P1 + x1·d + x2·‖d‖·t2`, side targets `T = S1 + x1·d + x2·‖d‖·t2`
//! (the side model with `x1 = r1`, `x2 = r1·r2`, so that it is linear
//! too). What changes is that `x1` and `x2` are not constants but
//! `c0 + Σ cᵢ·zᵢ` over standardised features `zᵢ`: the shoulder width,
//! the hip width and the chest's breadth (measured on the segmented
//! depth, [`super::breadth`]), each over the torso length (dimensionless,
//! so the model scales with the body as the ratios do). With no feature
//! selected a group is exactly the two-ratio model.
//!
//! Features are read from the same keypoints the target uses (gated,
//! depth-corrected); where one is missing the model takes that feature at
//! the fitted population's mean, and where one lies outside the range it
//! was fitted on it is clamped to that range — both with a warning on the
//! target, never silently.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::keypoints::Joint;
use super::targets::Ratios;

/// Number of candidate features.
pub const FEATURES: usize = 3;

/// The candidate features' names, in order.
pub const FEATURE_NAMES: [&str; FEATURES] = [
    "shoulder_width/torso",
    "hip_width/torso",
    "chest_breadth/torso",
];

/// Each feature's value, or why it is missing.
pub type Features = [Result<f64, String>; FEATURES];

/// Body proportions from the four joints and the chest's breadth:
/// shoulder width, hip width and `chest_breadth(shoulders' midpoint,
/// hips' midpoint)`, each over the torso length (the mean of the two
/// sides' shoulder→hip distances), all in 3-D. A missing joint leaves
/// every feature missing; a breadth not measured, that one.
pub fn body_features(
    good: impl Fn(Joint) -> Option<Point3<f64>>,
    chest_breadth: impl FnOnce(&Point3<f64>, &Point3<f64>) -> Result<f64, String>,
) -> Features {
    let joints = || -> Result<_, String> {
        let get = |j: Joint| good(j).ok_or_else(|| format!("{} not usable", j.name()));
        let (rs, ls) = (get(Joint::RightShoulder)?, get(Joint::LeftShoulder)?);
        let (rh, lh) = (get(Joint::RightHip)?, get(Joint::LeftHip)?);
        let torso = 0.5 * ((rs - rh).norm() + (ls - lh).norm());
        if !(torso.is_finite() && torso > 1e-3) {
            return Err("the torso length is degenerate".to_owned());
        }
        Ok((rs, ls, rh, lh, torso))
    };
    match joints() {
        Err(why) => std::array::from_fn(|_| Err(why.clone())),
        Ok((rs, ls, rh, lh, torso)) => [
            Ok((rs - ls).norm() / torso),
            Ok((rh - lh).norm() / torso),
            chest_breadth(&nalgebra::center(&rs, &ls), &nalgebra::center(&rh, &lh))
                .map(|b| b / torso),
        ],
    }
}

/// The features' values (`None` where missing).
#[must_use]
pub fn values(f: &Features) -> [Option<f64>; FEATURES] {
    std::array::from_fn(|i| f[i].as_ref().ok().copied())
}

/// Features all measured (as the fit has them).
pub fn measured(f: [f64; FEATURES]) -> Features {
    f.map(Ok)
}

/// One protocol point's linear model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearTarget {
    /// Which candidate features it uses (by measured value, see `fit`).
    pub used: [bool; FEATURES],
    /// Standardisation: `z = (f − mean) / scale`.
    pub mean: [f64; FEATURES],
    pub scale: [f64; FEATURES],
    /// The range of each feature in the fitting samples (clamped to it).
    pub min: [f64; FEATURES],
    pub max: [f64; FEATURES],
    /// `x1 = c[0] + Σ c[1 + i]·zᵢ` (unused features' coefficients are 0).
    pub x1: [f64; FEATURES + 1],
    pub x2: [f64; FEATURES + 1],
    /// The ridge penalty it was fitted with (for the record).
    pub lambda: f64,
}

/// What evaluating a model on one target's features gave.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluated {
    pub ratios: Ratios,
    /// Why the features were not used as measured (missing, clamped).
    pub warnings: Vec<String>,
}

impl LinearTarget {
    /// The two-ratio model as a linear target (no feature).
    #[must_use]
    pub fn constant(x1: f64, x2: f64) -> Self {
        Self {
            used: [false; FEATURES],
            mean: [0.0; FEATURES],
            scale: [1.0; FEATURES],
            min: [0.0; FEATURES],
            max: [0.0; FEATURES],
            x1: [x1, 0.0, 0.0, 0.0],
            x2: [x2, 0.0, 0.0, 0.0],
            lambda: 0.0,
        }
    }

    /// Standardised features (0 where unused), with warnings for a
    /// missing or clamped feature.
    #[must_use]
    pub fn standardise(&self, features: &Features) -> ([f64; FEATURES], Vec<String>) {
        let mut z = [0.0; FEATURES];
        let mut warnings = Vec::new();
        for i in 0..FEATURES {
            if !self.used[i] {
                continue;
            }
            match &features[i] {
                Err(why) => warnings.push(format!(
                    "target model: {why}: {} taken at the fitted population's mean",
                    FEATURE_NAMES[i]
                )),
                Ok(f) => {
                    let v = f.clamp(self.min[i], self.max[i]);
                    if *f < self.min[i] || *f > self.max[i] {
                        warnings.push(format!(
                            "target model: {} {f:.3} outside the fitted {:.3}–{:.3}: clamped",
                            FEATURE_NAMES[i], self.min[i], self.max[i]
                        ));
                    }
                    z[i] = (v - self.mean[i]) / self.scale[i];
                }
            }
        }
        (z, warnings)
    }

    /// `(x1, x2)` at standardised features `z`.
    #[must_use]
    pub fn coefficients(&self, z: &[f64; FEATURES]) -> (f64, f64) {
        let dot = |c: &[f64; FEATURES + 1]| {
            c[0] + (0..FEATURES)
                .filter(|&i| self.used[i])
                .map(|i| c[1 + i] * z[i])
                .sum::<f64>()
        };
        (dot(&self.x1), dot(&self.x2))
    }

    /// The model's ratios for one target: front `(x1, x2)`, side
    /// `(x1, x2 / x1)`. `None` for a side model whose `x1` is not positive
    /// (its `r2` would be undefined).
    #[must_use]
    pub fn ratios(&self, side: bool, features: &Features) -> Option<Evaluated> {
        let (z, warnings) = self.standardise(features);
        let (x1, x2) = self.coefficients(&z);
        let ratios = if side {
            if x1 <= 1e-9 {
                return None;
            }
            Ratios {
                r1: x1,
                r2: x2 / x1,
            }
        } else {
            Ratios { r1: x1, r2: x2 }
        };
        (ratios.r1.is_finite() && ratios.r2.is_finite()).then_some(Evaluated { ratios, warnings })
    }

    fn validate(&self, group: &str) -> Result<(), String> {
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !(finite(&self.mean)
            && finite(&self.scale)
            && finite(&self.min)
            && finite(&self.max)
            && finite(&self.x1)
            && finite(&self.x2)
            && self.lambda.is_finite()
            && self.lambda >= 0.0)
        {
            return Err(format!("{group}: every value must be finite (lambda ≥ 0)"));
        }
        #[allow(clippy::needless_range_loop)] // i indexes six arrays
        for i in 0..FEATURES {
            if self.used[i] && !(self.scale[i] > 0.0 && self.min[i] <= self.max[i]) {
                return Err(format!(
                    "{group}: {} needs scale > 0 and min ≤ max",
                    FEATURE_NAMES[i]
                ));
            }
            if !self.used[i] && (self.x1[1 + i] != 0.0 || self.x2[1 + i] != 0.0) {
                return Err(format!(
                    "{group}: {} is not used but has coefficients",
                    FEATURE_NAMES[i]
                ));
            }
        }
        if [self.x1[0], self.x2[0]].iter().any(|c| c.abs() > 2.0) {
            return Err(format!("{group}: intercepts must lie within [-2, 2]"));
        }
        Ok(())
    }
}

/// The linear model for T1, T2 and T4 (mirrors use their twin's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearModel {
    #[serde(rename = "T1")]
    pub t1: LinearTarget,
    #[serde(rename = "T2")]
    pub t2: LinearTarget,
    #[serde(rename = "T4")]
    pub t4: LinearTarget,
}

/// The file `pleura fit --target-model linear` writes.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    /// Always `"linear"`.
    model: String,
    /// The candidate features, in the order of every array.
    features: Vec<String>,
    #[serde(flatten)]
    targets: LinearModel,
}

impl LinearModel {
    /// The group's model for a target name (mirrors map to their twin).
    #[must_use]
    pub fn for_target(&self, name: &str) -> Option<&LinearTarget> {
        match name {
            "T1" | "T1L" => Some(&self.t1),
            "T2" | "T2L" => Some(&self.t2),
            "T4" | "T4L" => Some(&self.t4),
            _ => None,
        }
    }

    /// Whether any group uses a feature.
    #[must_use]
    pub fn uses_features(&self) -> bool {
        [self.t1, self.t2, self.t4]
            .iter()
            .any(|g| g.used.iter().any(|u| *u))
    }

    /// Reject non-finite or inconsistent values.
    pub fn validate(&self) -> Result<(), String> {
        self.t1.validate("T1")?;
        self.t2.validate("T2")?;
        self.t4.validate("T4")
    }

    /// Parse a model file (JSON, as `to_json` writes it).
    pub fn parse(text: &str) -> Result<Self, String> {
        // The features first: a file of another build's features has
        // arrays of another length.
        #[derive(Deserialize)]
        struct Named {
            features: Vec<String>,
        }
        if let Ok(n) = serde_json::from_str::<Named>(text) {
            if n.features != FEATURE_NAMES {
                return Err(format!(
                    "features {:?}: this build's are {FEATURE_NAMES:?} (fit the model again)",
                    n.features
                ));
            }
        }
        let f: ModelFile =
            serde_json::from_str(text).map_err(|e| format!("not a target-model file: {e}"))?;
        if f.model != "linear" {
            return Err(format!("model {:?}: only \"linear\" is known", f.model));
        }
        if f.features != FEATURE_NAMES {
            return Err(format!(
                "features {:?}: this build's are {FEATURE_NAMES:?}",
                f.features
            ));
        }
        f.targets.validate()?;
        Ok(f.targets)
    }

    /// The model file's text.
    #[must_use]
    pub fn to_json(&self) -> String {
        let f = ModelFile {
            model: "linear".to_owned(),
            features: FEATURE_NAMES.iter().map(|s| (*s).to_owned()).collect(),
            targets: *self,
        };
        serde_json::to_string_pretty(&f).unwrap_or_default() + "\n"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> LinearModel {
        let g = LinearTarget {
            used: [true, false, false],
            mean: [0.8, 0.6, 0.0],
            scale: [0.1, 1.0, 1.0],
            min: [0.6, 0.0, 0.0],
            max: [1.0, 0.0, 0.0],
            x1: [0.3, 0.02, 0.0, 0.0],
            x2: [0.5, -0.05, 0.0, 0.0],
            lambda: 0.01,
        };
        LinearModel {
            t1: g,
            t2: g,
            t4: LinearTarget::constant(0.35, 0.035),
        }
    }

    #[test]
    fn features_are_widths_over_the_torso() {
        let p = |j: Joint| {
            Some(match j {
                Joint::RightShoulder => Point3::new(0.0, 0.0, 0.0),
                Joint::LeftShoulder => Point3::new(0.4, 0.0, 0.0),
                Joint::RightHip => Point3::new(0.05, -0.5, 0.0),
                Joint::LeftHip => Point3::new(0.35, -0.5, 0.0),
            })
        };
        // The breadth is measured between the shoulders' and the hips'
        // midpoints.
        let breadth = |s: &Point3<f64>, h: &Point3<f64>| {
            assert!((s - Point3::new(0.2, 0.0, 0.0)).norm() < 1e-12, "{s}");
            assert!((h - Point3::new(0.2, -0.5, 0.0)).norm() < 1e-12, "{h}");
            Ok(0.33)
        };
        let f = values(&body_features(p, breadth));
        let torso = (0.05f64.powi(2) + 0.25).sqrt();
        let want = [0.4 / torso, 0.3 / torso, 0.33 / torso];
        for k in 0..FEATURES {
            assert!((f[k].expect("measured") - want[k]).abs() < 1e-12, "{k}");
        }
        let unmeasured = body_features(p, |_, _| Err("no outline".to_owned()));
        assert_eq!(unmeasured[2], Err("no outline".to_owned()));
        assert!(unmeasured[0].is_ok() && unmeasured[1].is_ok());
        let missing = body_features(
            |j| (j != Joint::LeftHip).then(|| p(j)).flatten(),
            |_, _| unreachable!("no axis without the hips"),
        );
        for m in missing {
            assert_eq!(m, Err("left_hip not usable".to_owned()));
        }
    }

    #[test]
    fn evaluation_by_hand_with_missing_and_clamped_features() {
        let m = model();
        let none = |why: &str| -> Features { std::array::from_fn(|_| Err(why.to_owned())) };
        // z = (0.9 − 0.8)/0.1 = 1: x1 = 0.32, x2 = 0.45.
        let e = m.t1.ratios(false, &measured([0.9, 7.0, 3.0])).expect("ok");
        assert!((e.ratios.r1 - 0.32).abs() < 1e-12 && (e.ratios.r2 - 0.45).abs() < 1e-12);
        assert!(e.warnings.is_empty(), "the unused feature is not read");
        // Beyond the fitted range: clamped to 1.0 (z = 2), said so.
        let c = m.t1.ratios(false, &measured([1.4, 0.5, 0.5])).expect("ok");
        assert!((c.ratios.r1 - 0.34).abs() < 1e-12);
        assert!(c.warnings[0].contains("clamped"), "{:?}", c.warnings);
        // Missing: the intercept, said so.
        let n =
            m.t1.ratios(false, &none("left_hip not usable"))
                .expect("ok");
        assert_eq!(n.ratios, Ratios { r1: 0.3, r2: 0.5 });
        assert!(n.warnings[0].contains("left_hip not usable"));
        // One feature missing, the others used: only it at the mean.
        let mut two = m.t1;
        two.used = [true, false, true];
        two.mean[2] = 0.6;
        two.max[2] = 1.0;
        two.x1[3] = 0.5;
        let f = [Ok(0.9), Ok(0.6), Err("no outline".to_owned())];
        let o = two.ratios(false, &f).expect("ok");
        assert!((o.ratios.r1 - 0.32).abs() < 1e-12, "{:?}", o.ratios);
        assert_eq!(o.warnings.len(), 1);
        assert!(o.warnings[0].contains("no outline") && o.warnings[0].contains("chest_breadth"));
        // Side: r2 = x2 / x1; a constant model warns about nothing.
        let s = m.t4.ratios(true, &none("x")).expect("ok");
        assert!((s.ratios.r1 - 0.35).abs() < 1e-12 && (s.ratios.r2 - 0.1).abs() < 1e-12);
        assert!(s.warnings.is_empty());
        let bad = LinearTarget::constant(0.0, 0.1);
        assert!(bad.ratios(true, &measured([0.8, 0.6, 0.5])).is_none());
    }

    #[test]
    fn model_files_round_trip_and_reject() {
        let m = model();
        assert_eq!(LinearModel::parse(&m.to_json()), Ok(m));
        let text = m.to_json();
        assert!(LinearModel::parse(&text.replace("\"linear\"", "\"cubic\"")).is_err());
        assert!(LinearModel::parse(&text.replace("hip_width/torso", "bmi"))
            .is_err_and(|e| e.contains("fit the model again")));
        // The previous build's file: two features, arrays of three.
        let old = r#"{"model": "linear", "features": ["shoulder_width/torso", "hip_width/torso"]}"#;
        assert!(LinearModel::parse(old).is_err_and(|e| e.contains("fit the model again")));
        let mut bad = m;
        bad.t2.x1[2] = 0.1; // a coefficient on an unused feature
        assert!(LinearModel::parse(&bad.to_json()).is_err());
        let mut bad = m;
        bad.t1.scale[0] = 0.0;
        assert!(LinearModel::parse(&bad.to_json()).is_err());
        assert!(LinearModel::parse("{\"T1\": [0.3, 0.1]}").is_err());
    }
}
