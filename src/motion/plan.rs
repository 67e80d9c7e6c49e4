//! The approach to one scan target, planned before anything moves: a
//! transit to a stand-off pose on the surface normal, a slow linear
//! approach along −normal that stops at the contact-force limit or past
//! the planned depth, a hold, and a retract back to the stand-off. Every
//! pose on the way (and the straight segments between them) passes the
//! [`Envelope`]; the localization must be usable, fresh and consistent.

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::envelope::{Envelope, EnvelopeError, MoveKind, MoveRequest, ToolPose, ValidatedMove};

/// `[motion.approach]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApproachConfig {
    /// Stand-off distance along the normal (m).
    pub standoff_m: f64,
    /// Contact force that ends the approach (N): well under the ISO/TS
    /// 15066 quasi-static chest limit of 140 N.
    pub contact_force_n: f64,
    /// How far past the localized surface the approach may go before it
    /// gives up without contact (m).
    pub max_depth_m: f64,
    /// Acceleration of transit and of the approach (m/s²).
    pub transit_accel_mps2: f64,
    pub approach_accel_mps2: f64,
    /// A localization older than this is not moved on (s).
    pub max_localization_age_s: f64,
}

impl Default for ApproachConfig {
    fn default() -> Self {
        Self {
            standoff_m: 0.05,
            contact_force_n: 15.0,
            max_depth_m: 0.015,
            transit_accel_mps2: 0.3,
            approach_accel_mps2: 0.1,
            max_localization_age_s: 30.0,
        }
    }
}

/// ISO/TS 15066 quasi-static limit for the chest (N).
pub const ISO_TS_15066_CHEST_N: f64 = 140.0;

/// One localized target as the planner takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetFix {
    pub name: String,
    /// `None` when the localizer refused it (with `refusal`).
    pub position_in_base: Option<Point3<f64>>,
    pub normal_in_base: Option<Vector3<f64>>,
    /// The probe orientation at the target (tool z = −normal).
    pub base_from_tool: Option<Matrix3<f64>>,
    pub refusal: Option<String>,
    /// Seconds since the capture it came from.
    pub age_s: f64,
}

/// The slow approach along −normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactMove {
    /// Unit direction of travel (−normal).
    pub direction_in_base: Vector3<f64>,
    /// The deepest pose allowed (surface + `max_depth_m` in), validated.
    pub limit: ValidatedMove,
    /// Travel from the stand-off to `limit` (m).
    pub max_travel_m: f64,
    /// Stop when the force along the tool axis reaches this (N).
    pub force_limit_n: f64,
}

/// The whole approach to one target.
#[derive(Debug, Clone, PartialEq)]
pub struct ApproachPlan {
    pub target: String,
    pub standoff: ValidatedMove,
    pub contact: ContactMove,
    pub retract: ValidatedMove,
}

/// Why a target is not approached.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("bad approach configuration: {0}")]
    Config(String),
    #[error("target {target} was refused by the localizer: {reason}")]
    Refused { target: String, reason: String },
    #[error("target {target}: localization is {age_s:.1} s old (limit {limit_s:.1} s)")]
    Stale {
        target: String,
        age_s: f64,
        limit_s: f64,
    },
    #[error("target {target}: inconsistent localization: {reason}")]
    Inconsistent { target: String, reason: String },
    #[error("target {target}: {step} refused by the envelope: {source}")]
    Envelope {
        target: String,
        step: &'static str,
        source: EnvelopeError,
    },
}

impl ApproachConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        let bad = |m: &str| Err(PlanError::Config(m.into()));
        if !(self.standoff_m > 0.0 && self.standoff_m <= 0.2) {
            return bad("standoff_m not in (0, 0.2]");
        }
        if !(self.contact_force_n > 0.0 && self.contact_force_n <= 0.5 * ISO_TS_15066_CHEST_N) {
            return bad("contact_force_n not in (0, 70] N (half the ISO/TS 15066 chest limit)");
        }
        if !(self.max_depth_m > 0.0 && self.max_depth_m <= 0.03) {
            return bad("max_depth_m not in (0, 0.03]");
        }
        if !(self.transit_accel_mps2 > 0.0 && self.approach_accel_mps2 > 0.0) {
            return bad("accelerations must be > 0");
        }
        if !(self.max_localization_age_s > 0.0 && self.max_localization_age_s.is_finite()) {
            return bad("max_localization_age_s must be > 0");
        }
        Ok(())
    }
}

fn pose_at(p: Point3<f64>, r: Matrix3<f64>) -> ToolPose {
    ToolPose {
        position_in_base: p,
        base_from_tool: r,
    }
}

/// Plan the approach to `t`, starting from the current tool pose `from`.
pub fn plan_approach(
    t: &TargetFix,
    from: &ToolPose,
    env: &Envelope,
    cfg: &ApproachConfig,
) -> Result<ApproachPlan, PlanError> {
    cfg.validate()?;
    let name = t.name.clone();
    if let Some(reason) = &t.refusal {
        return Err(PlanError::Refused {
            target: name,
            reason: reason.clone(),
        });
    }
    let inconsistent = |reason: &str| PlanError::Inconsistent {
        target: t.name.clone(),
        reason: reason.into(),
    };
    if !(t.age_s.is_finite() && t.age_s >= 0.0) {
        return Err(inconsistent("capture time unknown or in the future"));
    }
    if t.age_s > cfg.max_localization_age_s {
        return Err(PlanError::Stale {
            target: name,
            age_s: t.age_s,
            limit_s: cfg.max_localization_age_s,
        });
    }
    let (Some(p), Some(n), Some(r)) = (t.position_in_base, t.normal_in_base, t.base_from_tool)
    else {
        return Err(inconsistent(
            "marked usable but missing position, normal or orientation",
        ));
    };
    let n = n
        .try_normalize(1e-9)
        .filter(|n| n.iter().all(|v| v.is_finite()))
        .ok_or_else(|| inconsistent("zero or non-finite normal"))?;
    let envelope = |step: &'static str| {
        let target = t.name.clone();
        move |source| PlanError::Envelope {
            target,
            step,
            source,
        }
    };
    let standoff_p = p + n * cfg.standoff_m;
    let deepest_p = p - n * cfg.max_depth_m;
    let transit = MoveRequest {
        kind: MoveKind::Transit,
        target: pose_at(standoff_p, r),
        speed_mps: env.speed_limit(MoveKind::Transit),
        accel_mps2: cfg.transit_accel_mps2,
        normal_in_base: Some(n),
    };
    env.check_segment(&from.position_in_base, &standoff_p)
        .map_err(envelope("transit to the stand-off"))?;
    let standoff = env.validate(transit).map_err(envelope("stand-off pose"))?;
    let approach = MoveRequest {
        kind: MoveKind::Approach,
        target: pose_at(deepest_p, r),
        speed_mps: env.speed_limit(MoveKind::Approach),
        accel_mps2: cfg.approach_accel_mps2,
        normal_in_base: Some(n),
    };
    env.check_segment(&standoff_p, &deepest_p)
        .map_err(envelope("approach"))?;
    let limit = env
        .validate(approach)
        .map_err(envelope("deepest approach pose"))?;
    let retract = env
        .validate(MoveRequest {
            kind: MoveKind::Retract,
            target: pose_at(standoff_p, r),
            speed_mps: env.speed_limit(MoveKind::Retract),
            accel_mps2: cfg.approach_accel_mps2,
            normal_in_base: Some(n),
        })
        .map_err(envelope("retract pose"))?;
    Ok(ApproachPlan {
        target: name,
        standoff,
        contact: ContactMove {
            direction_in_base: -n,
            limit,
            max_travel_m: cfg.standoff_m + cfg.max_depth_m,
            force_limit_n: cfg.contact_force_n,
        },
        retract,
    })
}
