//! Where a start finds the arm: after a crash, a `kill -9` or a power cut
//! the probe may still be pressed on the patient. Given the journal's last
//! commanded approach (what the `approach` record keeps: the target, its
//! normal and probe orientation) and the arm's first reading, the daemon
//! either starts as usual, or comes up faulted with the retract along that
//! approach's normal planned (the operator's `clear_fault` runs it before
//! anything else), or — the arm below the stand-off plane but off the
//! approach's axis — refuses to move it at all and says where it is. The
//! force is reported, never judged: a sensor not zeroed since the restart
//! reads its bias. Pure: handed the
//! record, the reading, the envelope and the configuration.

use nalgebra::{Matrix3, Point3, Vector3};

use super::envelope::{ContactRequest, Envelope, MoveKind, ToolPose};
use super::plan::{ApproachConfig, ApproachPlan};

/// The journal's last commanded approach.
#[derive(Debug, Clone, PartialEq)]
pub struct LastApproach {
    pub target: String,
    pub position_in_base: Point3<f64>,
    /// Outward surface normal (unit).
    pub normal_in_base: Vector3<f64>,
    pub base_from_tool: Matrix3<f64>,
}

/// How far off the approach's axis (the line through the target along its
/// normal) the tool may be and still be that approach's (m): the contact
/// search runs on the axis, an arrival within the drivers' arrival
/// tolerance (a millimetre) of it; a patient's breathing or a bump moves it
/// by more, not by centimetres.
pub const AXIS_RADIUS_M: f64 = 0.03;

/// A tool this close below the stand-off's plane is at the stand-off (m):
/// a retract or an arrival there ends within the drivers' arrival
/// tolerance (1 mm); the skin is a stand-off distance further.
pub const AT_STANDOFF_M: f64 = 0.002;

/// What a start does about where the arm is.
#[derive(Debug, Clone, PartialEq)]
pub enum Resume {
    /// Nothing to explain: the tool is at or above the last approach's
    /// stand-off, or far from its axis (or no approach is journaled).
    Clear,
    /// The tool is below `plan`'s stand-off, on its axis:
    /// `interrupted_in_contact`, the retract along the normal to the
    /// stand-off planned from `plan` (`force_n`: what the sensor read, for
    /// the operator).
    InContact {
        plan: Box<ApproachPlan>,
        below_m: f64,
        force_n: f64,
    },
    /// The arm is where nothing journaled explains: it must not be moved
    /// by pleura (the operator frees it on the pendant).
    Unexplained(String),
}

/// The plan a recovery retracts by: the last approach's stand-off and
/// normal, its contact search validated again by today's envelope and
/// configuration (no transit: it only ever backs out).
pub fn recovery_plan(
    last: &LastApproach,
    env: &Envelope,
    cfg: &ApproachConfig,
) -> Result<ApproachPlan, String> {
    let n = last
        .normal_in_base
        .try_normalize(1e-9)
        .filter(|n| n.iter().all(|v| v.is_finite()))
        .ok_or("the journaled normal is zero or not finite")?;
    let pose = |p: Point3<f64>| ToolPose {
        position_in_base: p,
        base_from_tool: last.base_from_tool,
    };
    let standoff = pose(last.position_in_base + n * cfg.standoff_m);
    let contact = env
        .validate_contact(ContactRequest {
            from: standoff,
            deepest: pose(last.position_in_base - n * cfg.max_depth_m),
            normal_in_base: n,
            speed_mps: env.speed_limit(MoveKind::Approach),
            accel_mps2: cfg.approach_accel_mps2,
            force_limit_n: cfg.contact_force_n,
        })
        .map_err(|e| format!("the envelope refuses {}'s approach now: {e}", last.target))?;
    Ok(ApproachPlan {
        target: last.target.clone(),
        standoff,
        normal_in_base: n,
        transit: Vec::new(),
        contact,
        retract_speed_mps: env.speed_limit(MoveKind::Retract),
        retract_accel_mps2: cfg.approach_accel_mps2,
    })
}

/// Judge the arm's first reading (`tool`, the force `force_n` in N)
/// against the last approach.
#[must_use]
pub fn resume(
    last: Option<&LastApproach>,
    tool: &ToolPose,
    force_n: f64,
    env: &Envelope,
    cfg: &ApproachConfig,
) -> Resume {
    let at = tool.position_in_base;
    if !(at.iter().all(|v| v.is_finite()) && force_n.is_finite()) {
        return Resume::Unexplained("the arm's first reading is not finite".into());
    }
    // The force is reported, not judged: a sensor not zeroed since the
    // restart reads its bias (tens of newtons on a real F/T sensor, 40 N
    // in the fake's plan), so the geometry decides.
    let Some(last) = last else {
        return Resume::Clear;
    };
    let plan = match recovery_plan(last, env, cfg) {
        Ok(p) => p,
        Err(e) => {
            // Near the approach's axis and below its stand-off, yet the
            // retract cannot be planned: not moved. Anywhere else the
            // record explains nothing about the arm (a stale record must
            // not lock the cell out).
            let near = last.normal_in_base.try_normalize(1e-9).is_some_and(|n| {
                let rel = at - last.position_in_base;
                let below = cfg.standoff_m - rel.dot(&n);
                let off_axis = (rel - n * rel.dot(&n)).norm();
                below >= AT_STANDOFF_M
                    && below <= cfg.standoff_m + cfg.max_depth_m + AXIS_RADIUS_M
                    && off_axis <= 3.0 * AXIS_RADIUS_M
            });
            return if near {
                Resume::Unexplained(format!(
                    "the tool is below {}'s stand-off and {e}",
                    last.target
                ))
            } else {
                Resume::Clear
            };
        }
    };
    let below = plan.below_standoff_m(&at);
    let rel = at - last.position_in_base;
    let off_axis = (rel - plan.normal_in_base * rel.dot(&plan.normal_in_base)).norm();
    let deepest = cfg.standoff_m + cfg.max_depth_m + AXIS_RADIUS_M;
    let on_axis = off_axis <= AXIS_RADIUS_M && below <= deepest;
    if below >= AT_STANDOFF_M && on_axis {
        return Resume::InContact {
            plan: Box::new(plan),
            below_m: below,
            force_n,
        };
    }
    if below >= AT_STANDOFF_M && below <= deepest && off_axis <= 3.0 * AXIS_RADIUS_M {
        return Resume::Unexplained(format!(
            "the tool is {:.0} mm below {}'s stand-off but {:.0} mm off its axis",
            below * 1e3,
            last.target,
            off_axis * 1e3
        ));
    }
    Resume::Clear
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::envelope::EnvelopeConfig;

    fn setup() -> (Envelope, ApproachConfig, LastApproach) {
        let env = Envelope::new(EnvelopeConfig::default()).expect("envelope");
        let cfg = ApproachConfig::default();
        // A target on the chest, the normal tilted 20° from vertical, the
        // probe along −normal.
        let n = Vector3::new(20f64.to_radians().sin(), 0.0, 20f64.to_radians().cos());
        let z = -n;
        let x = Vector3::y().cross(&z).normalize();
        let y = z.cross(&x);
        let last = LastApproach {
            target: "T2".into(),
            position_in_base: Point3::new(0.35, 0.05, 0.0),
            normal_in_base: n,
            base_from_tool: Matrix3::from_columns(&[x, y, z]),
        };
        (env, cfg, last)
    }

    fn at(last: &LastApproach, p: Point3<f64>) -> ToolPose {
        ToolPose {
            position_in_base: p,
            base_from_tool: last.base_from_tool,
        }
    }

    #[test]
    fn a_tool_on_the_axis_below_the_standoff_is_in_contact_and_retracts_along_the_normal() {
        let (env, cfg, last) = setup();
        // Pressed 3 mm into the skin, 1 mm off the axis.
        let side = Vector3::y() * 0.001;
        let p = last.position_in_base - last.normal_in_base * 0.003 + side;
        let r = resume(Some(&last), &at(&last, p), 16.0, &env, &cfg);
        let Resume::InContact { plan, below_m, .. } = r else {
            panic!("{r:?}");
        };
        assert!(
            (below_m - (cfg.standoff_m + 0.003)).abs() < 1e-9,
            "{below_m}"
        );
        // The retract: straight out along the normal to the stand-off's
        // plane, by the test's own arithmetic, never a vertical rise.
        let m = plan
            .retract_from(&env, at(&last, p))
            .expect("validated")
            .expect("a retract");
        let end = m.target().position_in_base;
        let want = p + last.normal_in_base * (cfg.standoff_m + 0.003);
        assert!((end - want).norm() < 1e-9, "{end} vs {want}");
        let dir = (end - p).normalize();
        assert!(dir.dot(&last.normal_in_base) > 1.0 - 1e-9, "{dir}");
        assert!(dir.x.abs() > 0.3, "not a vertical rise: {dir}");
        // Between the stand-off and the skin, no force: still the
        // approach's (the probe may have been stopped on its way in).
        let mid = last.position_in_base + last.normal_in_base * (cfg.standoff_m / 2.0);
        assert!(matches!(
            resume(Some(&last), &at(&last, mid), 0.0, &env, &cfg),
            Resume::InContact { .. }
        ));
    }

    #[test]
    fn a_tool_clear_of_the_standoff_starts_as_usual() {
        let (env, cfg, last) = setup();
        let above = last.position_in_base + last.normal_in_base * (cfg.standoff_m + 0.01);
        assert_eq!(
            resume(Some(&last), &at(&last, above), 0.0, &env, &cfg),
            Resume::Clear
        );
        // A retract that ended at the stand-off within its 1 mm arrival
        // tolerance (below the plane by that much): at the stand-off.
        let retracted = last.position_in_base + last.normal_in_base * (cfg.standoff_m - 0.001);
        assert_eq!(
            resume(Some(&last), &at(&last, retracted), 0.0, &env, &cfg),
            Resume::Clear
        );
        let park = Point3::new(0.3, 0.0, 0.3);
        assert_eq!(
            resume(Some(&last), &at(&last, park), 0.0, &env, &cfg),
            Resume::Clear
        );
        assert_eq!(
            resume(None, &at(&last, park), 0.0, &env, &cfg),
            Resume::Clear
        );
    }

    #[test]
    fn an_arm_nothing_explains_is_not_moved() {
        let (env, cfg, last) = setup();
        // Below the stand-off plane, 50 mm off the axis.
        let p = last.position_in_base + Vector3::y() * 0.05;
        let r = resume(Some(&last), &at(&last, p), 0.0, &env, &cfg);
        assert!(
            matches!(&r, Resume::Unexplained(w) if w.contains("off its axis")),
            "{r:?}"
        );
        // A large force far from the last approach (or with none) is an
        // unzeroed sensor's bias as likely as a touch: the geometry
        // decides (40 N: the daemon test's biased sensor).
        let park = Point3::new(0.3, 0.0, 0.3);
        for last in [Some(&last), None] {
            let r = resume(last, &at(&setup().2, park), 40.0, &env, &cfg);
            assert_eq!(r, Resume::Clear);
        }
        // A record whose retract the envelope refuses now (its target
        // outside the workspace): not moved on its axis, clear elsewhere.
        let mut refused = last.clone();
        refused.position_in_base = Point3::new(5.0, 0.0, 0.0);
        let under = refused.position_in_base;
        assert!(
            matches!(resume(Some(&refused), &at(&last, under), 0.0, &env, &cfg),
                Resume::Unexplained(w) if w.contains("below T2's stand-off")),
            "a target outside the envelope, the tool on it"
        );
        assert_eq!(
            resume(Some(&refused), &at(&last, park), 0.0, &env, &cfg),
            Resume::Clear,
            "a record that explains nothing about the arm does not lock it"
        );
        // A reading that is not a number.
        let r = resume(
            Some(&last),
            &at(&last, Point3::new(f64::NAN, 0.0, 0.0)),
            0.0,
            &env,
            &cfg,
        );
        assert!(matches!(r, Resume::Unexplained(_)), "{r:?}");
    }
}
