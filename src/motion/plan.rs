//! The approach to one scan target, planned before anything moves: a
//! transit from where the arm is to a stand-off pose on the surface
//! normal, a contact search along −normal that stops at the contact force
//! or at the deepest pose allowed past the localized skin, a hold, and a
//! retract back to the stand-off. Every command is a validated one: the
//! transit and the contact search here, the retract when it is needed
//! (from wherever the arm then is; checked here from the deepest pose, so
//! a plan whose retract the envelope would refuse is refused up front).
//! The localization must be fresh and consistent.

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::method::{Mode, TargetRefusal, TargetResult};

use super::envelope::{
    ContactRequest, Envelope, EnvelopeError, MoveKind, MoveRequest, ToolPose, ValidatedContact,
    ValidatedMove,
};

/// `[motion.approach]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApproachConfig {
    /// Stand-off distance along the normal (m).
    pub standoff_m: f64,
    /// Contact force that ends the approach (N); at most the envelope's
    /// `max_contact_force_n`, which is also the hard limit at any time.
    pub contact_force_n: f64,
    /// How far past the localized surface the approach may go before it
    /// gives up without contact (m).
    pub max_depth_m: f64,
    /// Acceleration of transit and of the approach (m/s²).
    pub transit_accel_mps2: f64,
    pub approach_accel_mps2: f64,
    /// A localization older than this is not moved on (s).
    pub max_localization_age_s: f64,
    /// The probe rests on the skin this long (s).
    pub hold_s: f64,
    /// A phase may take this much longer than its motion needs before it is
    /// an overrun (s, controller time).
    pub phase_margin_s: f64,
    /// A stop may take this much longer than its deceleration needs before
    /// it is escalated (s).
    pub stop_margin_s: f64,
    /// The transit arrives at a stand-off from this far above it (m, base
    /// z): it rises to that height first if the arm is lower (straight up,
    /// away from the patient), crosses at it, and descends onto the
    /// stand-off. Between two targets this is the clearance waypoint.
    pub clearance_m: f64,
    /// While a move runs, the tool may be this far from the straight path
    /// it was commanded along before the move is stopped as a fault (m).
    pub path_tolerance_m: f64,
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
            hold_s: 1.0,
            phase_margin_s: 2.0,
            stop_margin_s: 0.3,
            clearance_m: 0.05,
            path_tolerance_m: 0.005,
        }
    }
}

/// One usable localized target, as the planner takes it (made from a
/// localizer result by `TryFrom`, which refuses unusable ones).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetFix {
    pub name: String,
    pub position_in_base: Point3<f64>,
    /// Outward surface normal.
    pub normal_in_base: Vector3<f64>,
    /// The probe orientation at the target (tool z = −normal).
    pub base_from_tool: Matrix3<f64>,
    /// When the views it came from were captured (s since the Unix epoch,
    /// injected by whoever captured them).
    pub captured_at_s: f64,
    /// The joints it rests on that were placed from one view's depth (their
    /// depth under the skin assumed, not triangulated): moving on it needs
    /// the operator's confirmation.
    pub single_view_inputs: Vec<String>,
}

/// Why a localizer result cannot be moved on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FixRefusal {
    #[error(
        "target {target} was refused by the localizer: {}",
        crate::method::refusal::joined(refusals)
    )]
    Refused {
        target: String,
        refusals: Vec<TargetRefusal>,
    },
    #[error("target {target} comes from paper mode, which is for comparison only")]
    PaperMode { target: String },
    #[error("target {target}: the time its views were captured is unknown")]
    CaptureTimeUnknown { target: String },
    #[error("target {target}: {what}")]
    Inconsistent { target: String, what: &'static str },
}

impl FixRefusal {
    /// The stable name of the kind.
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Refused { .. } => "refused",
            Self::PaperMode { .. } => "paper_mode",
            Self::CaptureTimeUnknown { .. } => "capture_time_unknown",
            Self::Inconsistent { .. } => "inconsistent",
        }
    }
}

impl TryFrom<&TargetResult> for TargetFix {
    type Error = FixRefusal;

    /// Only a usable default-mode target of known capture time, with a
    /// finite position, a unit normal and a rotation that points the probe
    /// along −normal, becomes a fix.
    fn try_from(t: &TargetResult) -> Result<Self, FixRefusal> {
        let target = t.name.clone();
        if !t.refusals.is_empty() {
            return Err(FixRefusal::Refused {
                target,
                refusals: t.refusals.clone(),
            });
        }
        if t.mode != Mode::Default {
            return Err(FixRefusal::PaperMode { target });
        }
        let bad = |what| FixRefusal::Inconsistent {
            target: t.name.clone(),
            what,
        };
        if !t.usable {
            return Err(bad("not usable, with no refusal"));
        }
        let captured_at_s = t.captured_at_s.filter(|c| c.is_finite()).ok_or_else(|| {
            FixRefusal::CaptureTimeUnknown {
                target: t.name.clone(),
            }
        })?;
        let p = t.position_in_base.ok_or_else(|| bad("no position"))?;
        let n = t.normal_in_base.ok_or_else(|| bad("no normal"))?;
        let pose = t.probe_pose.ok_or_else(|| bad("no probe pose"))?;
        if !(p.iter().chain(&n).chain(&pose).all(|v| v.is_finite())) {
            return Err(bad("a non-finite number"));
        }
        let n = Vector3::from(n)
            .try_normalize(1e-9)
            .ok_or_else(|| bad("a zero normal"))?;
        let probe = ToolPose::from_pose6(&pose);
        // The probe pose must sit at the target and point along −normal.
        if (probe.position_in_base - Point3::from(p)).norm() > 1e-6 {
            return Err(bad("a probe pose away from the target"));
        }
        if probe.tool_z_in_base().dot(&-n) < (1e-3f64).cos() {
            return Err(bad("a probe axis off −normal"));
        }
        Ok(Self {
            name: target,
            position_in_base: Point3::from(p),
            normal_in_base: n,
            base_from_tool: probe.base_from_tool,
            captured_at_s,
            single_view_inputs: t
                .single_view_inputs
                .iter()
                .map(|s| (*s).to_owned())
                .collect(),
        })
    }
}

/// The whole approach to one target.
#[derive(Debug, Clone, PartialEq)]
pub struct ApproachPlan {
    pub target: String,
    /// The stand-off pose, where the approach starts and the retract ends.
    pub standoff: ToolPose,
    /// Unit outward normal.
    pub normal_in_base: Vector3<f64>,
    /// From where the arm was when planned to the stand-off, in legs: a
    /// rise (straight up to the clearance height, when the arm is below
    /// it), a crossing at that height (when the stand-off is not straight
    /// below), and the descent onto the stand-off (always). One to three
    /// legs, each validated, each ending where the next begins.
    pub transit: Vec<ValidatedMove>,
    /// From the stand-off towards the deepest pose allowed.
    pub contact: ValidatedContact,
    pub retract_speed_mps: f64,
    pub retract_accel_mps2: f64,
}

/// A retract shorter than this is not commanded: the probe is at its
/// stand-off already (m; a micrometre: below it a move has no direction).
pub const RETRACT_MIN_M: f64 = 1e-6;

impl ApproachPlan {
    /// How far the tool at `at` is below the stand-off's plane, along the
    /// normal (m; ≤ 0 at or above it).
    #[must_use]
    pub fn below_standoff_m(&self, at: &Point3<f64>) -> f64 {
        -(at - self.standoff.position_in_base).dot(&self.normal_in_base)
    }

    /// The retract from wherever the arm is, validated: straight out along
    /// the normal to the stand-off's plane, keeping the orientation the arm
    /// has — so a retract starts wherever an arrival may end (within the
    /// arrival tolerance of the plan's orientation) and never turns the
    /// probe on the skin. `None` when the tool is at or above the stand-off
    /// already (within [`RETRACT_MIN_M`]).
    pub fn retract_from(
        &self,
        env: &Envelope,
        at: ToolPose,
    ) -> Result<Option<ValidatedMove>, EnvelopeError> {
        let below = self.below_standoff_m(&at.position_in_base);
        if !below.is_finite() {
            return Err(EnvelopeError::NonFinite("position"));
        }
        if below < RETRACT_MIN_M {
            return Ok(None);
        }
        let target = ToolPose {
            position_in_base: at.position_in_base + self.normal_in_base * below,
            base_from_tool: at.base_from_tool,
        };
        env.validate_move(MoveRequest {
            kind: MoveKind::Retract,
            from: at,
            target,
            speed_mps: self.retract_speed_mps,
            accel_mps2: self.retract_accel_mps2,
            normal_in_base: Some(self.normal_in_base),
        })
        .map(Some)
    }
}

/// Why a target is not approached.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("bad approach configuration: {0}")]
    Config(String),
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
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64, max: f64| {
            if v > 0.0 && v <= max {
                Ok(())
            } else {
                Err(format!("{name} = {v} not in (0, {max}]"))
            }
        };
        positive("standoff_m", self.standoff_m, 0.2)?;
        positive(
            "contact_force_n",
            self.contact_force_n,
            0.5 * super::envelope::ISO_TS_15066_CHEST_N,
        )?;
        positive("max_depth_m", self.max_depth_m, 0.03)?;
        positive("transit_accel_mps2", self.transit_accel_mps2, 2.0)?;
        positive("approach_accel_mps2", self.approach_accel_mps2, 2.0)?;
        // The staleness check cannot be switched off: a patient breathes
        // and moves; two minutes is the most any site may allow.
        positive("max_localization_age_s", self.max_localization_age_s, 120.0)?;
        positive("hold_s", self.hold_s, 60.0)?;
        positive("phase_margin_s", self.phase_margin_s, 30.0)?;
        positive("stop_margin_s", self.stop_margin_s, 5.0)?;
        positive("clearance_m", self.clearance_m, 0.3)?;
        positive("path_tolerance_m", self.path_tolerance_m, 0.05)?;
        Ok(())
    }
}

/// Plan the approach to `t`, starting from the arm's pose `from`, at wall
/// time `now_s` (s since the Unix epoch; the caller's clock).
pub fn plan_approach(
    t: &TargetFix,
    from: &ToolPose,
    env: &Envelope,
    cfg: &ApproachConfig,
    now_s: f64,
) -> Result<ApproachPlan, PlanError> {
    cfg.validate().map_err(PlanError::Config)?;
    let inconsistent = |reason: &str| PlanError::Inconsistent {
        target: t.name.clone(),
        reason: reason.into(),
    };
    let age_s = now_s - t.captured_at_s;
    if !(age_s.is_finite() && age_s >= 0.0) {
        return Err(inconsistent("capture time unknown or in the future"));
    }
    if age_s > cfg.max_localization_age_s {
        return Err(PlanError::Stale {
            target: t.name.clone(),
            age_s,
            limit_s: cfg.max_localization_age_s,
        });
    }
    let n = t
        .normal_in_base
        .try_normalize(1e-9)
        .filter(|n| n.iter().all(|v| v.is_finite()))
        .ok_or_else(|| inconsistent("zero or non-finite normal"))?;
    let p = t.position_in_base;
    let r = t.base_from_tool;
    let envelope = |step: &'static str| {
        let target = t.name.clone();
        move |source| PlanError::Envelope {
            target,
            step,
            source,
        }
    };
    let pose = |p: Point3<f64>| ToolPose {
        position_in_base: p,
        base_from_tool: r,
    };
    let standoff = pose(p + n * cfg.standoff_m);
    let deepest = pose(p - n * cfg.max_depth_m);
    let transit = transit_legs(from, &standoff, &n, env, cfg).map_err(|(step, source)| {
        PlanError::Envelope {
            target: t.name.clone(),
            step,
            source,
        }
    })?;
    let contact = env
        .validate_contact(ContactRequest {
            from: standoff,
            deepest,
            normal_in_base: n,
            speed_mps: env.speed_limit(MoveKind::Approach),
            accel_mps2: cfg.approach_accel_mps2,
            force_limit_n: cfg.contact_force_n,
        })
        .map_err(envelope("contact search"))?;
    let plan = ApproachPlan {
        target: t.name.clone(),
        standoff,
        normal_in_base: n,
        transit,
        contact,
        retract_speed_mps: env.speed_limit(MoveKind::Retract),
        retract_accel_mps2: cfg.approach_accel_mps2,
    };
    plan.retract_from(env, deepest)
        .map_err(envelope("retract from the deepest pose"))?;
    // The arrival at the stand-off may end within the arrival tolerance of
    // the plan's orientation, and the retract keeps whatever orientation
    // the arm has: check one from a pose turned by that much too.
    let turned = ToolPose {
        position_in_base: deepest.position_in_base,
        base_from_tool: r * nalgebra::Rotation3::from_axis_angle(
            &Vector3::x_axis(),
            ARRIVAL_TURN_RAD,
        )
        .into_inner(),
    };
    plan.retract_from(env, turned).map_err(envelope(
        "retract from the deepest pose, turned as an arrival may be",
    ))?;
    Ok(plan)
}

/// The largest orientation error an arrival may have (the drivers'
/// default arrival tolerance, 0.5°, in rad): a plan's retract is checked
/// from a pose turned by this much.
const ARRIVAL_TURN_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// Legs shorter than this are left out (m).
const MIN_LEG_M: f64 = 1e-3;

/// The transit from `from` to `standoff` by way of the clearance height
/// `max(from z, stand-off z + clearance_m)`: rise (the arm's own
/// orientation: it only moves away from the patient), cross (turning to
/// the probe's orientation), descend (along base −z onto the stand-off,
/// the probe inside the approach cone).
fn transit_legs(
    from: &ToolPose,
    standoff: &ToolPose,
    n: &Vector3<f64>,
    env: &Envelope,
    cfg: &ApproachConfig,
) -> Result<Vec<ValidatedMove>, (&'static str, EnvelopeError)> {
    let f = from.position_in_base;
    let s = standoff.position_in_base;
    let z = f.z.max(s.z + cfg.clearance_m);
    let risen = ToolPose {
        position_in_base: Point3::new(f.x, f.y, z),
        base_from_tool: from.base_from_tool,
    };
    let above = ToolPose {
        position_in_base: Point3::new(s.x, s.y, z),
        base_from_tool: standoff.base_from_tool,
    };
    let leg = |step: &'static str, a: &ToolPose, b: &ToolPose, normal: Option<Vector3<f64>>| {
        env.validate_move(MoveRequest {
            kind: MoveKind::Transit,
            from: *a,
            target: *b,
            speed_mps: env.speed_limit(MoveKind::Transit),
            accel_mps2: cfg.transit_accel_mps2,
            normal_in_base: normal,
        })
        .map_err(|e| (step, e))
    };
    let mut legs = Vec::with_capacity(3);
    let mut at = *from;
    if z - f.z >= MIN_LEG_M {
        legs.push(leg("rise to the clearance height", &at, &risen, None)?);
        at = risen;
    }
    if (above.position_in_base - at.position_in_base).norm() >= MIN_LEG_M {
        legs.push(leg(
            "transit at the clearance height",
            &at,
            &above,
            Some(*n),
        )?);
        at = above;
    }
    legs.push(leg("descent to the stand-off", &at, standoff, Some(*n))?);
    Ok(legs)
}

/// `[motion.park]`: where the arm rests when the daemon stops.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParkConfig {
    /// Park the arm at shutdown (from rest only; a faulted arm stays put).
    pub enabled: bool,
    /// The park pose, base frame `[x, y, z, rx, ry, rz]` (m, rotation vector).
    pub pose: [f64; 6],
}

impl Default for ParkConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            pose: [0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0],
        }
    }
}

impl ParkConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.pose.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err("pose must be 6 finite numbers".into())
        }
    }
}

/// The way to the park pose from `from`, validated: up to
/// `max(arm z, park z)` (the arm's own orientation), across at that height
/// (turning to the park orientation), down onto the park pose. Empty when
/// the arm is already there (within 1 mm).
pub fn plan_park(
    from: &ToolPose,
    park: &ToolPose,
    env: &Envelope,
    cfg: &ApproachConfig,
) -> Result<Vec<ValidatedMove>, PlanError> {
    let f = from.position_in_base;
    let p = park.position_in_base;
    let z = f.z.max(p.z);
    let stops = [
        ToolPose {
            position_in_base: Point3::new(f.x, f.y, z),
            base_from_tool: from.base_from_tool,
        },
        ToolPose {
            position_in_base: Point3::new(p.x, p.y, z),
            base_from_tool: park.base_from_tool,
        },
        *park,
    ];
    let mut legs = Vec::with_capacity(3);
    let mut at = *from;
    for (i, next) in stops.iter().enumerate() {
        if (next.position_in_base - at.position_in_base).norm() < MIN_LEG_M {
            continue;
        }
        let m = env
            .validate_move(MoveRequest {
                kind: MoveKind::Transit,
                from: at,
                target: *next,
                speed_mps: env.speed_limit(MoveKind::Transit),
                accel_mps2: cfg.transit_accel_mps2,
                normal_in_base: None,
            })
            .map_err(|source| PlanError::Envelope {
                target: "park".into(),
                step: ["rise to park height", "transit to park", "descent to park"][i],
                source,
            })?;
        legs.push(m);
        at = *next;
    }
    Ok(legs)
}
