//! The anatomical ratio models of METHOD.md step 5.
//!
//! Front (T1, T2): `t1 = (F2−F1)/‖F2−F1‖`, `F3 = F1 + r1·(F2−F1)`,
//! `T = F3 + r2·‖F2−F1‖·t2` with `t2 ⟂ t1`, parallel to the base XY plane.
//! Side (T4): `S3 = S1 + r1·(S2−S1)`, `T4 = S3 + r2·‖S3−S1‖·t2` with
//! `t2 ⟂ (S2−S1)`, parallel to XY (note ‖S3−S1‖: nonlinear in r1, r2).
//! Only the sign of `t2` differs between modes; see [`SignRule`].

use std::collections::BTreeMap;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// One target's two ratios.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ratios {
    /// Fraction along the keypoint segment (F1→F2 or S1→S2).
    pub r1: f64,
    /// Offset along `t2`, as a fraction of ‖F2−F1‖ (front) or ‖S3−S1‖ (side).
    pub r2: f64,
}

/// Ratios for T1, T2 and T4; mirrors (T1L, T2L, T4L) use the same values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RatioSet {
    #[serde(rename = "T1")]
    pub t1: Ratios,
    #[serde(rename = "T2")]
    pub t2: Ratios,
    #[serde(rename = "T4")]
    pub t4: Ratios,
}

impl RatioSet {
    /// The reference's active values (`compute_targets_all.py`).
    pub const REFERENCE_DEFAULT: Self = Self {
        t1: Ratios { r1: 0.3, r2: 0.1 },
        t2: Ratios { r1: 0.3, r2: 0.55 },
        t4: Ratios { r1: 0.35, r2: 0.1 },
    };
    /// The reference's fitted ViTPose-L values (paper, 30 subjects).
    pub const REFERENCE_FITTED: Self = Self {
        t1: Ratios {
            r1: 0.291_943_93,
            r2: 0.123_266_72,
        },
        t2: Ratios {
            r1: 0.275_884_55,
            r2: 0.576_797_19,
        },
        t4: Ratios {
            r1: 0.3438,
            r2: 0.1083,
        },
    };

    /// Ratios for a target name (mirrors map to their right-side twin).
    #[must_use]
    pub fn for_target(&self, name: &str) -> Option<Ratios> {
        match name {
            "T1" | "T1L" => Some(self.t1),
            "T2" | "T2L" => Some(self.t2),
            "T4" | "T4L" => Some(self.t4),
            _ => None,
        }
    }

    /// Parse a ratios file: JSON or TOML mapping `T1`, `T2`, `T4` to
    /// `[r1, r2]`. Every value must be finite and in [-2, 2]; unknown keys
    /// are rejected.
    pub fn parse(text: &str) -> Result<Self, String> {
        let map: BTreeMap<String, [f64; 2]> = if text.trim_start().starts_with('{') {
            serde_json::from_str(text).map_err(|e| format!("not a JSON ratios file: {e}"))?
        } else {
            crate::config::parse_toml(text)
                .map_err(|e| format!("ratios must map T1/T2/T4 to [r1, r2]: {e}"))?
        };
        let get = |k: &str| -> Result<Ratios, String> {
            let [r1, r2] = map.get(k).copied().ok_or_else(|| format!("missing {k}"))?;
            if !(r1.is_finite() && r2.is_finite() && r1.abs() <= 2.0 && r2.abs() <= 2.0) {
                return Err(format!(
                    "{k}: ratios [{r1}, {r2}] must be finite and within [-2, 2]"
                ));
            }
            Ok(Ratios { r1, r2 })
        };
        let set = Self {
            t1: get("T1")?,
            t2: get("T2")?,
            t4: get("T4")?,
        };
        if let Some(k) = map
            .keys()
            .find(|k| !matches!(k.as_str(), "T1" | "T2" | "T4"))
        {
            return Err(format!("unknown key {k:?} (expected T1, T2, T4)"));
        }
        Ok(set)
    }
}

/// How the sign of `t2` is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SignRule {
    /// The reference: negate unless `t2.x ≥ 0` (front) / `t2.y ≥ 0` (side),
    /// which only means something in the reference cell's base frame.
    PaperBaseFrame,
    /// Point `t2` along this anatomical direction (caudal for T1/T2,
    /// medial for T4).
    Towards(Vector3<f64>),
}

/// The unit vector ⟂ `d` and ⟂ base Z (the null space of `[dᵀ; ẑᵀ]`),
/// sign undetermined. `None` when `d` is vertical or zero.
#[must_use]
pub fn horizontal_perpendicular(d: &Vector3<f64>) -> Option<Vector3<f64>> {
    let c = d.cross(&Vector3::z());
    let n = c.norm();
    (n > 1e-12 * d.norm().max(1e-300)).then(|| c / n)
}

/// Intermediate quantities of one ratio-model evaluation (reported for
/// diagnostics and compared with the reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelTrace {
    pub p1: Point3<f64>,
    pub p2: Point3<f64>,
    pub p3: Point3<f64>,
    pub t1: Vector3<f64>,
    pub t2: Vector3<f64>,
    pub target: Point3<f64>,
}

fn choose_sign(t2: Vector3<f64>, rule: SignRule, paper_component: usize) -> Vector3<f64> {
    let flip = match rule {
        SignRule::PaperBaseFrame => t2[paper_component] < 0.0,
        SignRule::Towards(h) => t2.dot(&h) < 0.0,
    };
    if flip {
        -t2
    } else {
        t2
    }
}

/// Front model (T1, T2): `f1` the shoulder on the target's side, `f2` the
/// other shoulder.
#[must_use]
pub fn front_target(
    f1: &Point3<f64>,
    f2: &Point3<f64>,
    r: Ratios,
    rule: SignRule,
) -> Option<ModelTrace> {
    let d = f2 - f1;
    let len = d.norm();
    if len.is_nan() || len <= 1e-9 {
        return None;
    }
    let t1 = d / len;
    let t2 = choose_sign(horizontal_perpendicular(&t1)?, rule, 0);
    let p3 = f1 + d * r.r1;
    Some(ModelTrace {
        p1: *f1,
        p2: *f2,
        p3,
        t1,
        t2,
        target: p3 + t2 * (r.r2 * len),
    })
}

/// Side model (T4): `s1` the shoulder, `s2` the hip of the target's side.
#[must_use]
pub fn side_target(
    s1: &Point3<f64>,
    s2: &Point3<f64>,
    r: Ratios,
    rule: SignRule,
) -> Option<ModelTrace> {
    let d = s2 - s1;
    let len = d.norm();
    if len.is_nan() || len <= 1e-9 {
        return None;
    }
    let t1 = d / len;
    let t2 = choose_sign(horizontal_perpendicular(&t1)?, rule, 1);
    let p3 = s1 + d * r.r1;
    let l13 = (p3 - s1).norm();
    Some(ModelTrace {
        p1: *s1,
        p2: *s2,
        p3,
        t1,
        t2,
        target: p3 + t2 * (r.r2 * l13),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn front_model_by_hand() {
        // Shoulders 0.4 m apart along +x at z = 0; caudal is -y.
        let f1 = Point3::new(0.0, 0.0, 0.0);
        let f2 = Point3::new(0.4, 0.0, 0.0);
        let r = Ratios { r1: 0.3, r2: 0.5 };
        let m = front_target(&f1, &f2, r, SignRule::Towards(-Vector3::y())).expect("ok");
        assert!((m.target - Point3::new(0.12, -0.2, 0.0)).norm() < 1e-12);
        let p = front_target(&f1, &f2, r, SignRule::PaperBaseFrame).expect("ok");
        // t2 = ±y has x = 0 → not negated; the cross product gives -y here.
        assert!(p.t2.x.abs() < 1e-12);
    }

    #[test]
    fn paper_sign_rules() {
        let f1 = Point3::new(0.0, 0.0, 0.0);
        let f2 = Point3::new(0.1, 0.4, 0.0);
        let m = front_target(
            &f1,
            &f2,
            Ratios { r1: 0.5, r2: 0.5 },
            SignRule::PaperBaseFrame,
        )
        .expect("ok");
        assert!(m.t2.x >= 0.0);
        let s = side_target(
            &f1,
            &Point3::new(0.4, -0.1, 0.0),
            Ratios { r1: 0.5, r2: 0.5 },
            SignRule::PaperBaseFrame,
        )
        .expect("ok");
        assert!(s.t2.y >= 0.0);
    }

    #[test]
    fn side_model_scales_with_s1s3() {
        let s1 = Point3::new(0.0, 0.0, 0.0);
        let s2 = Point3::new(0.0, -0.5, 0.0);
        let m = side_target(
            &s1,
            &s2,
            Ratios { r1: 0.4, r2: 0.25 },
            SignRule::Towards(Vector3::x()),
        )
        .expect("ok");
        // S3 = (0, -0.2, 0); |S3 - S1| = 0.2; offset 0.05 along +x.
        assert!((m.target - Point3::new(0.05, -0.2, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn degenerate_inputs() {
        let p = Point3::new(0.1, 0.1, 0.1);
        assert!(front_target(
            &p,
            &p,
            Ratios { r1: 0.3, r2: 0.1 },
            SignRule::PaperBaseFrame
        )
        .is_none());
        let q = Point3::new(0.1, 0.1, 0.5);
        assert!(side_target(
            &p,
            &q,
            Ratios { r1: 0.3, r2: 0.1 },
            SignRule::PaperBaseFrame
        )
        .is_none());
    }

    #[test]
    fn ratio_files_parse_and_reject() {
        let j = r#"{"T1": [0.3, 0.1], "T2": [0.3, 0.55], "T4": [0.35, 0.1]}"#;
        assert_eq!(RatioSet::parse(j), Ok(RatioSet::REFERENCE_DEFAULT));
        let t = "T1 = [0.3, 0.1]\nT2 = [0.3, 0.55]\nT4 = [0.35, 0.1]\n";
        assert_eq!(RatioSet::parse(t), Ok(RatioSet::REFERENCE_DEFAULT));
        assert!(RatioSet::parse(r#"{"T1": [0.3, 0.1], "T2": [0.3, 0.55]}"#).is_err());
        assert!(
            RatioSet::parse(r#"{"T1": [0.3, 0.1], "T2": [0.3, 0.55], "T4": [0.35, 9.0]}"#).is_err()
        );
        assert!(RatioSet::parse(
            r#"{"T1": [0.3, 0.1], "T2": [0.3, 0.55], "T4": [0.35, 0.1], "T9": [0, 0]}"#
        )
        .is_err());
        assert!(RatioSet::parse("not = [valid").is_err());
    }
}
