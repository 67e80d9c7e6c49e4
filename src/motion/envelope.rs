//! The safety envelope: every pose the arm is commanded to passes
//! [`Envelope::validate`] first, and the only way to make a
//! [`ValidatedMove`] — the type drivers take — is through it. Checks, each a
//! typed refusal: finite numbers, a rotation matrix, inside the workspace
//! box, inside the reach sphere and outside the keep-out sphere about the
//! base, tool axis within a cone of the surface normal (for moves near the
//! patient), speed and acceleration within the limits of the move's kind.

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// A tool pose in the robot base frame: tool origin and `base_from_tool`
/// rotation (tool z = the probe's axis, pointing out of the flange).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolPose {
    pub position_in_base: Point3<f64>,
    pub base_from_tool: Matrix3<f64>,
}

impl ToolPose {
    /// The probe's axis (tool z) in the base frame.
    #[must_use]
    pub fn tool_z_in_base(&self) -> Vector3<f64> {
        self.base_from_tool.column(2).into_owned()
    }
}

/// What a move is for; sets its speed limit and whether the cone applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MoveKind {
    /// Between stand-off poses, away from the skin.
    Transit,
    /// Along the normal, from the stand-off towards the skin.
    Approach,
    /// Back out along the normal.
    Retract,
}

/// `[motion.envelope]`: the workspace and the limits (SI units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Axis-aligned box the tool origin must stay in (base frame, m).
    pub workspace_min_m: [f64; 3],
    pub workspace_max_m: [f64; 3],
    /// The tool origin stays within this distance of the base origin
    /// (`UR3e` reach 0.5 m, less a margin) …
    pub reach_m: f64,
    /// … and at least this far from the base's vertical axis (the arm
    /// cannot work inside its own column).
    pub keep_out_m: f64,
    /// Speed limits per kind (m/s). Near the patient 0.1 m/s at most.
    pub transit_speed_mps: f64,
    pub approach_speed_mps: f64,
    pub retract_speed_mps: f64,
    /// Hard ceiling for any move (m/s); the per-kind limits must be ≤ it.
    pub max_speed_mps: f64,
    /// Linear acceleration cap (m/s²).
    pub max_accel_mps2: f64,
    /// Approach and retract: the probe axis must lie within this angle of
    /// −normal (rad).
    pub cone_half_angle_rad: f64,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            workspace_min_m: [-0.45, -0.45, -0.25],
            workspace_max_m: [0.45, 0.45, 0.45],
            reach_m: 0.48,
            keep_out_m: 0.10,
            transit_speed_mps: 0.10,
            approach_speed_mps: 0.01,
            retract_speed_mps: 0.05,
            max_speed_mps: 0.10,
            max_accel_mps2: 0.5,
            cone_half_angle_rad: 10f64.to_radians(),
        }
    }
}

/// Why a move was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvelopeError {
    #[error("bad envelope configuration: {0}")]
    Config(String),
    #[error("the command has a non-finite value ({0})")]
    NonFinite(&'static str),
    #[error("the orientation is not a rotation (det {det:.3}, orthogonality error {ortho:.1e})")]
    NotARotation { det: f64, ortho: f64 },
    #[error(
        "tool position {value:.3} m on {axis} is outside the workspace [{min:.3}, {max:.3}] m"
    )]
    OutsideWorkspace {
        axis: char,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("tool position {distance_m:.3} m from the base is beyond the reach of {limit_m:.3} m")]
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
}

/// A requested move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveRequest {
    pub kind: MoveKind,
    pub target: ToolPose,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Outward surface normal at the target (approach and retract).
    pub normal_in_base: Option<Vector3<f64>>,
}

/// A move that passed the envelope. Only [`Envelope::validate`] makes one,
/// so a driver that takes it cannot be handed an unchecked pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidatedMove {
    request: MoveRequest,
}

impl ValidatedMove {
    #[must_use]
    pub fn request(&self) -> &MoveRequest {
        &self.request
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

impl Envelope {
    /// Check the configuration (rejected, never clamped).
    pub fn new(cfg: EnvelopeConfig) -> Result<Self, EnvelopeError> {
        let bad = |m: String| Err(EnvelopeError::Config(m));
        let nums = [
            cfg.reach_m,
            cfg.keep_out_m,
            cfg.transit_speed_mps,
            cfg.approach_speed_mps,
            cfg.retract_speed_mps,
            cfg.max_speed_mps,
            cfg.max_accel_mps2,
            cfg.cone_half_angle_rad,
        ];
        if !finite(&nums) || !finite(&cfg.workspace_min_m) || !finite(&cfg.workspace_max_m) {
            return bad("non-finite value".into());
        }
        for i in 0..3 {
            if cfg.workspace_min_m[i] >= cfg.workspace_max_m[i] {
                return bad(format!("workspace min ≥ max on axis {i}"));
            }
        }
        if cfg.reach_m <= 0.0 || cfg.reach_m > 0.5 {
            return bad(format!("reach_m {} not in (0, 0.5] (UR3e)", cfg.reach_m));
        }
        if cfg.keep_out_m < 0.0 || cfg.keep_out_m >= cfg.reach_m {
            return bad(format!("keep_out_m {} not in [0, reach_m)", cfg.keep_out_m));
        }
        for (name, v) in [
            ("transit_speed_mps", cfg.transit_speed_mps),
            ("approach_speed_mps", cfg.approach_speed_mps),
            ("retract_speed_mps", cfg.retract_speed_mps),
        ] {
            if v <= 0.0 || v > cfg.max_speed_mps {
                return bad(format!("{name} {v} not in (0, max_speed_mps]"));
            }
        }
        if cfg.max_speed_mps <= 0.0 || cfg.max_speed_mps > 0.25 {
            return bad(format!(
                "max_speed_mps {} not in (0, 0.25] (collaborative limit near a person)",
                cfg.max_speed_mps
            ));
        }
        if cfg.max_accel_mps2 <= 0.0 || cfg.max_accel_mps2 > 2.0 {
            return bad(format!(
                "max_accel_mps2 {} not in (0, 2]",
                cfg.max_accel_mps2
            ));
        }
        if cfg.cone_half_angle_rad <= 0.0 || cfg.cone_half_angle_rad > 45f64.to_radians() {
            return bad("cone_half_angle_rad not in (0, 45°]".into());
        }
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

    /// Is this point inside the workspace box, the reach and outside the keep-out?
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
        let d = p.coords.norm();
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

    /// Validate a move; the result is what drivers accept.
    pub fn validate(&self, m: MoveRequest) -> Result<ValidatedMove, EnvelopeError> {
        let r = &m.target.base_from_tool;
        if !finite(r.as_slice()) {
            return Err(EnvelopeError::NonFinite("orientation"));
        }
        if !(m.speed_mps.is_finite() && m.accel_mps2.is_finite()) {
            return Err(EnvelopeError::NonFinite("speed or acceleration"));
        }
        let det = r.determinant();
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if (det - 1.0).abs() > 1e-6 || ortho > 1e-6 {
            return Err(EnvelopeError::NotARotation { det, ortho });
        }
        self.check_position(&m.target.position_in_base)?;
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
        if matches!(m.kind, MoveKind::Approach | MoveKind::Retract) || m.normal_in_base.is_some() {
            let n = m.normal_in_base.ok_or(EnvelopeError::ZeroNormal)?;
            if !finite(n.as_slice()) {
                return Err(EnvelopeError::NonFinite("normal"));
            }
            let n = n.try_normalize(1e-9).ok_or(EnvelopeError::ZeroNormal)?;
            let cos = m.target.tool_z_in_base().dot(&-n).clamp(-1.0, 1.0);
            let angle = cos.acos();
            if angle > self.cfg.cone_half_angle_rad {
                return Err(EnvelopeError::OffNormal {
                    angle_deg: angle.to_degrees(),
                    limit_deg: self.cfg.cone_half_angle_rad.to_degrees(),
                });
            }
        }
        Ok(ValidatedMove { request: m })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::frame_from_z_and_x_hint;

    type Check = fn(&EnvelopeError) -> bool;

    fn pose(p: [f64; 3], z: Vector3<f64>) -> ToolPose {
        ToolPose {
            position_in_base: Point3::from(p),
            base_from_tool: frame_from_z_and_x_hint(&z, &Vector3::y()).expect("frame"),
        }
    }

    fn req(kind: MoveKind, p: [f64; 3], speed: f64) -> MoveRequest {
        MoveRequest {
            kind,
            target: pose(p, -Vector3::z()),
            speed_mps: speed,
            accel_mps2: 0.3,
            normal_in_base: Some(Vector3::z()),
        }
    }

    #[test]
    fn each_limit_is_its_own_typed_refusal() {
        let e = Envelope::new(EnvelopeConfig::default()).expect("valid");
        assert!(e
            .validate(req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01))
            .is_ok());
        let cases: Vec<(MoveRequest, Check)> = vec![
            (req(MoveKind::Transit, [0.3, 0.1, 0.5], 0.05), |e| {
                matches!(e, EnvelopeError::OutsideWorkspace { axis: 'z', .. })
            }),
            (req(MoveKind::Transit, [0.4, 0.3, 0.0], 0.05), |e| {
                matches!(e, EnvelopeError::OutOfReach { .. })
            }),
            (req(MoveKind::Transit, [0.05, 0.05, 0.2], 0.05), |e| {
                matches!(e, EnvelopeError::InsideKeepOut { .. })
            }),
            (req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.02), |e| {
                matches!(
                    e,
                    EnvelopeError::TooFast {
                        kind: MoveKind::Approach,
                        ..
                    }
                )
            }),
            (req(MoveKind::Transit, [0.3, 0.1, 0.05], f64::NAN), |e| {
                matches!(e, EnvelopeError::NonFinite(_))
            }),
            (req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.0), |e| {
                matches!(e, EnvelopeError::NotPositive { .. })
            }),
            (
                MoveRequest {
                    accel_mps2: 3.0,
                    ..req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.05)
                },
                |e| matches!(e, EnvelopeError::TooHardAccel { .. }),
            ),
            (
                MoveRequest {
                    target: pose([0.3, 0.1, 0.05], Vector3::new(0.3, 0.0, -1.0)),
                    ..req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01)
                },
                |e| matches!(e, EnvelopeError::OffNormal { .. }),
            ),
            (
                MoveRequest {
                    normal_in_base: Some(Vector3::zeros()),
                    ..req(MoveKind::Approach, [0.3, 0.1, 0.05], 0.01)
                },
                |e| matches!(e, EnvelopeError::ZeroNormal),
            ),
            (
                MoveRequest {
                    normal_in_base: None,
                    ..req(MoveKind::Retract, [0.3, 0.1, 0.05], 0.01)
                },
                |e| matches!(e, EnvelopeError::ZeroNormal),
            ),
        ];
        for (i, (m, ok)) in cases.into_iter().enumerate() {
            let err = e.validate(m).expect_err("refused");
            assert!(ok(&err), "case {i}: {err}");
        }
        let mut bad_rot = req(MoveKind::Transit, [0.3, 0.1, 0.05], 0.05);
        bad_rot.target.base_from_tool *= 1.01;
        assert!(matches!(
            e.validate(bad_rot),
            Err(EnvelopeError::NotARotation { .. })
        ));
    }

    #[test]
    fn bad_configurations_are_rejected_not_clamped() {
        let d = EnvelopeConfig::default();
        for c in [
            EnvelopeConfig { reach_m: 0.8, ..d },
            EnvelopeConfig {
                approach_speed_mps: 0.2,
                ..d
            },
            EnvelopeConfig {
                max_speed_mps: 1.0,
                transit_speed_mps: 1.0,
                ..d
            },
            EnvelopeConfig {
                workspace_min_m: [0.5, -0.45, -0.25],
                ..d
            },
            EnvelopeConfig {
                keep_out_m: 0.6,
                ..d
            },
            EnvelopeConfig {
                cone_half_angle_rad: f64::NAN,
                ..d
            },
        ] {
            assert!(
                matches!(Envelope::new(c), Err(EnvelopeError::Config(_))),
                "{c:?}"
            );
        }
    }
}
