//! The checks: [`Envelope::validate_move`] and
//! [`Envelope::validate_contact`] are the only makers of [`ValidatedMove`]
//! and [`ValidatedContact`], the only commands a robot driver accepts.

use nalgebra::{Matrix3, Point3, Vector3};

use crate::config::{EnvelopeConfig, MoveKind};
use crate::pose::{Pose6, ToolPose};

/// The most a move near the skin (approach, retract, contact search) may
/// turn the probe between its two ends (rad): those moves are straight
/// lines along the normal with the probe held still.
pub const NEAR_SKIN_MAX_TURN_RAD: f64 = 1e-3;

/// The most a contact search's direction may deviate from −normal (rad).
pub const CONTACT_AXIS_TOLERANCE_RAD: f64 = 1e-3;

/// Why a move was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvelopeError {
    #[error("bad envelope configuration: {0}")]
    Config(String),
    #[error("the command has a non-finite value ({0})")]
    NonFinite(&'static str),
    #[error(
        "the {which} orientation is not a rotation (det {det:.3}, orthogonality error {ortho:.1e})"
    )]
    NotARotation {
        which: &'static str,
        det: f64,
        ortho: f64,
    },
    #[error(
        "tool position {value:.3} m on {axis} is outside the workspace [{min:.3}, {max:.3}] m"
    )]
    OutsideWorkspace {
        axis: char,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error(
        "tool position {distance_m:.3} m from the shoulder is beyond the reach of {limit_m:.3} m"
    )]
    OutOfReach { distance_m: f64, limit_m: f64 },
    #[error(
        "tool position {distance_m:.3} m from the base axis is inside the {limit_m:.3} m keep-out"
    )]
    InsideKeepOut { distance_m: f64, limit_m: f64 },
    #[error("the probe axis is {angle_deg:.1}° off the surface normal (limit {limit_deg:.1}°)")]
    OffNormal { angle_deg: f64, limit_deg: f64 },
    #[error("the surface normal has zero length")]
    ZeroNormal,
    #[error("{kind:?} speed {speed_mps:.3} m/s exceeds the {limit_mps:.3} m/s limit")]
    TooFast {
        kind: MoveKind,
        speed_mps: f64,
        limit_mps: f64,
    },
    #[error("acceleration {accel_mps2:.3} m/s² exceeds the {limit_mps2:.3} m/s² limit")]
    TooHardAccel { accel_mps2: f64, limit_mps2: f64 },
    #[error("speed and acceleration must be > 0 (got {speed_mps} m/s, {accel_mps2} m/s²)")]
    NotPositive { speed_mps: f64, accel_mps2: f64 },
    #[error("a {kind:?} move near the skin would turn the probe by {angle_deg:.2}°; it must keep its orientation")]
    TurnsNearSkin { kind: MoveKind, angle_deg: f64 },
    #[error("the contact search has no length")]
    ZeroTravel,
    #[error("the contact search runs {angle_deg:.2}° off −normal")]
    OffAxisContact { angle_deg: f64 },
    #[error("the contact search travels {travel_m:.3} m (limit {limit_m:.3} m)")]
    TooLongContact { travel_m: f64, limit_m: f64 },
    #[error("contact force limit {force_n} N not in (0, {limit_n}] N")]
    ContactForce { force_n: f64, limit_n: f64 },
    #[error(
        "a retract must move the probe out along +normal; this one runs {angle_deg:.2}° off it"
    )]
    RetractNotOutward { angle_deg: f64 },
}

/// A requested straight-line move, from where the arm is now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveRequest {
    pub kind: MoveKind,
    /// The pose the move starts from (the arm's actual pose when planned):
    /// the path from it to `target` is what is checked, and a driver
    /// refuses the move when the arm is no longer there.
    pub from: ToolPose,
    pub target: ToolPose,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Outward surface normal at the target (approach and retract).
    pub normal_in_base: Option<Vector3<f64>>,
}

/// A move that passed the envelope. Only [`Envelope::validate_move`] makes
/// one (private fields, no `Default`, no `Deserialize`), so a driver that
/// takes it cannot be handed an unchecked pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidatedMove {
    request: MoveRequest,
}

impl ValidatedMove {
    #[must_use]
    pub fn kind(&self) -> MoveKind {
        self.request.kind
    }
    /// The validated start (the driver checks the arm is there).
    #[must_use]
    pub fn from(&self) -> &ToolPose {
        &self.request.from
    }
    #[must_use]
    pub fn target(&self) -> &ToolPose {
        &self.request.target
    }
    #[must_use]
    pub fn from_pose6(&self) -> Pose6 {
        self.request.from.to_pose6()
    }
    /// The pose to command, in the controller's form.
    #[must_use]
    pub fn target_pose6(&self) -> Pose6 {
        self.request.target.to_pose6()
    }
    #[must_use]
    pub fn speed_mps(&self) -> f64 {
        self.request.speed_mps
    }
    #[must_use]
    pub fn accel_mps2(&self) -> f64 {
        self.request.accel_mps2
    }
    #[must_use]
    pub fn normal_in_base(&self) -> Option<Vector3<f64>> {
        self.request.normal_in_base
    }
    /// Straight-line length (m).
    #[must_use]
    pub fn length_m(&self) -> f64 {
        (self.request.target.position_in_base - self.request.from.position_in_base).norm()
    }
}

/// A requested contact search: a slow straight move from the stand-off
/// along −normal towards the deepest pose allowed, ended by the force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactRequest {
    /// The stand-off the search starts from.
    pub from: ToolPose,
    /// The deepest pose allowed (the localized skin plus the allowed depth).
    pub deepest: ToolPose,
    /// Outward surface normal.
    pub normal_in_base: Vector3<f64>,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Stop when the force opposing the motion reaches this (N).
    pub force_limit_n: f64,
}

/// A contact search that passed the envelope; only
/// [`Envelope::validate_contact`] makes one. A driver commands exactly
/// `deepest` (never a pose of its own making) and stops on the force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidatedContact {
    request: ContactRequest,
    direction: Vector3<f64>,
    travel_m: f64,
    normal: Vector3<f64>,
}

impl ValidatedContact {
    /// The validated start (the driver checks the arm is there).
    #[must_use]
    pub fn from(&self) -> &ToolPose {
        &self.request.from
    }
    #[must_use]
    pub fn deepest(&self) -> &ToolPose {
        &self.request.deepest
    }
    #[must_use]
    pub fn from_pose6(&self) -> Pose6 {
        self.request.from.to_pose6()
    }
    /// The pose the search moves towards, in the controller's form.
    #[must_use]
    pub fn deepest_pose6(&self) -> Pose6 {
        self.request.deepest.to_pose6()
    }
    /// Unit direction of travel (−normal).
    #[must_use]
    pub fn direction_in_base(&self) -> Vector3<f64> {
        self.direction
    }
    /// Unit outward normal.
    #[must_use]
    pub fn normal_in_base(&self) -> Vector3<f64> {
        self.normal
    }
    #[must_use]
    pub fn max_travel_m(&self) -> f64 {
        self.travel_m
    }
    #[must_use]
    pub fn speed_mps(&self) -> f64 {
        self.request.speed_mps
    }
    #[must_use]
    pub fn accel_mps2(&self) -> f64 {
        self.request.accel_mps2
    }
    #[must_use]
    pub fn force_limit_n(&self) -> f64 {
        self.request.force_limit_n
    }
}

/// The envelope, from a validated configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    cfg: EnvelopeConfig,
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn check_rotation(which: &'static str, r: &Matrix3<f64>) -> Result<(), EnvelopeError> {
    if !finite(r.as_slice()) {
        return Err(EnvelopeError::NonFinite(which));
    }
    let det = r.determinant();
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if (det - 1.0).abs() > 1e-6 || ortho > 1e-6 {
        return Err(EnvelopeError::NotARotation { which, det, ortho });
    }
    Ok(())
}

/// Angle between two rotation matrices (rad).
fn turn(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = ((a.transpose() * b).trace() - 1.0) / 2.0;
    c.clamp(-1.0, 1.0).acos()
}

impl Envelope {
    /// Check the configuration (rejected, never clamped).
    pub fn new(cfg: EnvelopeConfig) -> Result<Self, EnvelopeError> {
        cfg.validate().map_err(EnvelopeError::Config)?;
        Ok(Self { cfg })
    }

    #[must_use]
    pub fn config(&self) -> &EnvelopeConfig {
        &self.cfg
    }

    /// The speed limit of a kind of move.
    #[must_use]
    pub fn speed_limit(&self, kind: MoveKind) -> f64 {
        match kind {
            MoveKind::Transit => self.cfg.transit_speed_mps,
            MoveKind::Approach => self.cfg.approach_speed_mps,
            MoveKind::Retract => self.cfg.retract_speed_mps,
        }
    }

    /// Is this point inside the workspace box and the reach (measured from
    /// the shoulder), and outside the keep-out?
    pub fn check_position(&self, p: &Point3<f64>) -> Result<(), EnvelopeError> {
        if !finite(p.coords.as_slice()) {
            return Err(EnvelopeError::NonFinite("position"));
        }
        for (i, axis) in ['x', 'y', 'z'].into_iter().enumerate() {
            let (min, max) = (self.cfg.workspace_min_m[i], self.cfg.workspace_max_m[i]);
            if p[i] < min || p[i] > max {
                return Err(EnvelopeError::OutsideWorkspace {
                    axis,
                    value: p[i],
                    min,
                    max,
                });
            }
        }
        let d = (p.coords - Vector3::new(0.0, 0.0, self.cfg.shoulder_height_m)).norm();
        if d > self.cfg.reach_m {
            return Err(EnvelopeError::OutOfReach {
                distance_m: d,
                limit_m: self.cfg.reach_m,
            });
        }
        let radial = p.x.hypot(p.y);
        if radial < self.cfg.keep_out_m {
            return Err(EnvelopeError::InsideKeepOut {
                distance_m: radial,
                limit_m: self.cfg.keep_out_m,
            });
        }
        Ok(())
    }

    /// Is the straight segment `a → b` inside? The box and the reach ball
    /// are convex, so the ends decide; the keep-out cylinder is not, so the
    /// segment's closest approach to the base axis is checked too.
    pub fn check_segment(&self, a: &Point3<f64>, b: &Point3<f64>) -> Result<(), EnvelopeError> {
        self.check_position(a)?;
        self.check_position(b)?;
        let (ax, ay, dx, dy) = (a.x, a.y, b.x - a.x, b.y - a.y);
        let len2 = dx * dx + dy * dy;
        let s = if len2 > 0.0 {
            (-(ax * dx + ay * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let radial = (ax + s * dx).hypot(ay + s * dy);
        if radial < self.cfg.keep_out_m {
            return Err(EnvelopeError::InsideKeepOut {
                distance_m: radial,
                limit_m: self.cfg.keep_out_m,
            });
        }
        Ok(())
    }

    /// The probe axis within the cone about −normal.
    fn check_cone(&self, pose: &ToolPose, n: &Vector3<f64>) -> Result<(), EnvelopeError> {
        let cos = pose.tool_z_in_base().dot(&-n).clamp(-1.0, 1.0);
        let angle = cos.acos();
        if angle > self.cfg.cone_half_angle_rad {
            return Err(EnvelopeError::OffNormal {
                angle_deg: angle.to_degrees(),
                limit_deg: self.cfg.cone_half_angle_rad.to_degrees(),
            });
        }
        Ok(())
    }

    fn unit_normal(n: &Vector3<f64>) -> Result<Vector3<f64>, EnvelopeError> {
        if !finite(n.as_slice()) {
            return Err(EnvelopeError::NonFinite("normal"));
        }
        n.try_normalize(1e-9).ok_or(EnvelopeError::ZeroNormal)
    }

    /// Validate a move; the result is what drivers accept. The whole
    /// straight path from `from` to `target` must be inside; near the skin
    /// (approach, retract) the probe must lie in the cone about −normal and
    /// keep its orientation.
    pub fn validate_move(&self, m: MoveRequest) -> Result<ValidatedMove, EnvelopeError> {
        check_rotation("target", &m.target.base_from_tool)?;
        check_rotation("start", &m.from.base_from_tool)?;
        if !(m.speed_mps.is_finite() && m.accel_mps2.is_finite()) {
            return Err(EnvelopeError::NonFinite("speed or acceleration"));
        }
        self.check_segment(&m.from.position_in_base, &m.target.position_in_base)?;
        if m.speed_mps <= 0.0 || m.accel_mps2 <= 0.0 {
            return Err(EnvelopeError::NotPositive {
                speed_mps: m.speed_mps,
                accel_mps2: m.accel_mps2,
            });
        }
        let limit = self.speed_limit(m.kind);
        if m.speed_mps > limit {
            return Err(EnvelopeError::TooFast {
                kind: m.kind,
                speed_mps: m.speed_mps,
                limit_mps: limit,
            });
        }
        if m.accel_mps2 > self.cfg.max_accel_mps2 {
            return Err(EnvelopeError::TooHardAccel {
                accel_mps2: m.accel_mps2,
                limit_mps2: self.cfg.max_accel_mps2,
            });
        }
        let near_skin = matches!(m.kind, MoveKind::Approach | MoveKind::Retract);
        if near_skin || m.normal_in_base.is_some() {
            let n = Self::unit_normal(&m.normal_in_base.ok_or(EnvelopeError::ZeroNormal)?)?;
            self.check_cone(&m.target, &n)?;
        }
        if m.kind == MoveKind::Retract {
            // Only away from the patient: out along the normal.
            let n = Self::unit_normal(&m.normal_in_base.ok_or(EnvelopeError::ZeroNormal)?)?;
            let d = m.target.position_in_base - m.from.position_in_base;
            let out = d
                .try_normalize(1e-9)
                .map_or(std::f64::consts::PI, |u| u.dot(&n).clamp(-1.0, 1.0).acos());
            if out > CONTACT_AXIS_TOLERANCE_RAD {
                return Err(EnvelopeError::RetractNotOutward {
                    angle_deg: out.to_degrees(),
                });
            }
        }
        if near_skin {
            let t = turn(&m.from.base_from_tool, &m.target.base_from_tool);
            if t > NEAR_SKIN_MAX_TURN_RAD {
                return Err(EnvelopeError::TurnsNearSkin {
                    kind: m.kind,
                    angle_deg: t.to_degrees(),
                });
            }
        }
        Ok(ValidatedMove { request: m })
    }

    /// Validate a contact search: the straight path from the stand-off to
    /// the deepest pose as an approach move (workspace, cone, speed, a
    /// still probe), along −normal, no longer than the limit, with a force
    /// limit within the envelope's.
    pub fn validate_contact(&self, c: ContactRequest) -> Result<ValidatedContact, EnvelopeError> {
        let n = Self::unit_normal(&c.normal_in_base)?;
        self.validate_move(MoveRequest {
            kind: MoveKind::Approach,
            from: c.from,
            target: c.deepest,
            speed_mps: c.speed_mps,
            accel_mps2: c.accel_mps2,
            normal_in_base: Some(n),
        })?;
        self.check_cone(&c.from, &n)?;
        let d = c.deepest.position_in_base - c.from.position_in_base;
        let travel = d.norm();
        let direction = d.try_normalize(1e-9).ok_or(EnvelopeError::ZeroTravel)?;
        let off = direction.dot(&-n).clamp(-1.0, 1.0).acos();
        if off > CONTACT_AXIS_TOLERANCE_RAD {
            return Err(EnvelopeError::OffAxisContact {
                angle_deg: off.to_degrees(),
            });
        }
        if travel > self.cfg.max_contact_travel_m {
            return Err(EnvelopeError::TooLongContact {
                travel_m: travel,
                limit_m: self.cfg.max_contact_travel_m,
            });
        }
        if !(c.force_limit_n > 0.0 && c.force_limit_n <= self.cfg.max_contact_force_n) {
            return Err(EnvelopeError::ContactForce {
                force_n: c.force_limit_n,
                limit_n: self.cfg.max_contact_force_n,
            });
        }
        Ok(ValidatedContact {
            request: c,
            direction,
            travel_m: travel,
            normal: n,
        })
    }
}
