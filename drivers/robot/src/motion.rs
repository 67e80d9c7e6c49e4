//! The kinematic model of the tool shared by the simulator and the fake
//! UR controller: straight-line moves with a trapezoidal speed profile
//! (orientation slerped along), contact searches against a linear-spring
//! chest, and stops at a given deceleration. These are the controller's
//! side of a command (what an arm executes), not a driver's API: drivers
//! take only the envelope's validated commands.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::{ContactSource, MotionStatus, Pose6};

/// A straight-line move of the tool, as a controller executes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearPath {
    pub pose: Pose6,
    pub speed_mps: f64,
    pub accel_mps2: f64,
}

/// A straight move towards `to` that ends when the force opposing it
/// reaches `force_limit_n`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactPath {
    pub to: Pose6,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    pub force_limit_n: f64,
    /// Reported as who detected the contact.
    pub detected_by: ContactSource,
}

/// One path an arm was set on, as the arm (the simulator or the fake
/// controller) executed it: from where the tool actually was to where it
/// was sent. What tests judge the motion by, below every driver: a driver
/// that computes its own end point, turns the probe or pushes blind is
/// seen here whatever it told the layer above.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Executed {
    /// Controller time the path began (s).
    pub at_s: f64,
    /// The tool's pose when the path began.
    pub from: Pose6,
    pub to: Pose6,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// The path ends on contact: the force it stops at (N) where the arm
    /// itself watches for it, and the direction the contact is watched
    /// along (base frame; `None`: along the path).
    pub contact: Option<ContactWatch>,
    /// Who set the arm on this path: the command a client sent, or the
    /// controller itself (its step back after a detected contact).
    pub by_controller: bool,
}

/// How a path that ends on contact watches for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactWatch {
    pub force_limit_n: f64,
    pub along: Option<[f64; 3]>,
}

/// A bounded record of executed paths (the first `capacity` kept; how many
/// more were left out counted, so a reader knows the record is whole).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExecutedLog {
    pub paths: Vec<Executed>,
    pub left_out: usize,
}

impl ExecutedLog {
    const CAPACITY: usize = 100_000;

    pub fn push(&mut self, e: Executed) {
        if self.paths.len() < Self::CAPACITY {
            self.paths.push(e);
        } else {
            self.left_out += 1;
        }
    }
}

/// A trapezoidal (or triangular) speed profile over a path of `length_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trapezoid {
    pub length_m: f64,
    pub peak_mps: f64,
    pub accel_mps2: f64,
    t_acc: f64,
    t_flat: f64,
}

impl Trapezoid {
    #[must_use]
    pub fn new(length_m: f64, speed_mps: f64, accel_mps2: f64) -> Self {
        let (v, a) = (speed_mps.max(1e-9), accel_mps2.max(1e-9));
        let peak = v.min((length_m.max(0.0) * a).sqrt());
        let t_acc = peak / a;
        let d_acc = 0.5 * a * t_acc * t_acc;
        let t_flat = ((length_m - 2.0 * d_acc) / peak.max(1e-12)).max(0.0);
        Self {
            length_m: length_m.max(0.0),
            peak_mps: peak,
            accel_mps2: a,
            t_acc,
            t_flat,
        }
    }

    #[must_use]
    pub fn duration_s(&self) -> f64 {
        2.0 * self.t_acc + self.t_flat
    }

    /// Distance travelled and speed at time `t` from the start.
    #[must_use]
    pub fn at(&self, t: f64) -> (f64, f64) {
        let (a, ta, tf) = (self.accel_mps2, self.t_acc, self.t_flat);
        if t <= 0.0 {
            (0.0, 0.0)
        } else if t < ta {
            (0.5 * a * t * t, a * t)
        } else if t < ta + tf {
            (0.5 * a * ta * ta + self.peak_mps * (t - ta), self.peak_mps)
        } else if t < 2.0 * ta + tf {
            let r = 2.0 * ta + tf - t;
            (self.length_m - 0.5 * a * r * r, a * r)
        } else {
            (self.length_m, 0.0)
        }
    }
}

/// A chest as a spring: force `stiffness × penetration` along the outward
/// normal once the tool is past the surface plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContactModel {
    /// A point of the skin surface (base frame, m).
    pub surface_point: [f64; 3],
    /// Outward normal (unit).
    pub normal: [f64; 3],
    /// N/m; ≈ 25 N/mm for the chest (ISO/TS 15066 body model).
    pub stiffness_n_per_m: f64,
}

impl ContactModel {
    /// Force on the tool (base frame, N) at position `p`.
    #[must_use]
    pub fn force(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let n = Vector3::from(self.normal);
        let depth = (Vector3::from(self.surface_point) - p).dot(&n);
        if depth > 0.0 {
            n * (self.stiffness_n_per_m * depth)
        } else {
            Vector3::zeros()
        }
    }
}

fn position(p: &Pose6) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

fn rotation(p: &Pose6) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(Vector3::new(p[3], p[4], p[5]))
}

fn pose_from(pos: &Vector3<f64>, q: &UnitQuaternion<f64>) -> Pose6 {
    let r = q.scaled_axis();
    [pos.x, pos.y, pos.z, r.x, r.y, r.z]
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Segment {
    Linear {
        from: Pose6,
        to: Pose6,
        profile: Trapezoid,
        t0: f64,
        /// The controller's contact detection in every direction: the move
        /// ends where a force opposing it reaches this (N).
        guard_n: Option<f64>,
    },
    Contact {
        from: Pose6,
        search: ContactPath,
        dir: Vector3<f64>,
        profile: Trapezoid,
        t0: f64,
    },
    Stopping {
        from: Vector3<f64>,
        dir: Vector3<f64>,
        v0: f64,
        decel: f64,
        t0: f64,
        orientation: UnitQuaternion<f64>,
        /// Where the interrupted path ended: a stop decelerates along the
        /// path and never runs past its end (as a controller's stopl).
        end: Vector3<f64>,
    },
}

/// The tool's motion over time.
#[derive(Debug, Clone, PartialEq)]
pub struct Kinematics {
    pose: Pose6,
    speed_mps: f64,
    segment: Option<Segment>,
    status: MotionStatus,
    force: Vector3<f64>,
}

impl Kinematics {
    #[must_use]
    pub fn new(pose: Pose6) -> Self {
        Self {
            pose,
            speed_mps: 0.0,
            segment: None,
            status: MotionStatus::Idle,
            force: Vector3::zeros(),
        }
    }

    #[must_use]
    pub fn pose(&self) -> Pose6 {
        self.pose
    }
    #[must_use]
    pub fn speed_mps(&self) -> f64 {
        self.speed_mps
    }
    #[must_use]
    pub fn status(&self) -> MotionStatus {
        self.status
    }
    #[must_use]
    pub fn force(&self) -> [f64; 3] {
        [self.force.x, self.force.y, self.force.z]
    }

    /// Start a linear move at time `now` (replaces any motion).
    pub fn start_linear(&mut self, m: &LinearPath, now: f64) {
        self.start_linear_watched(m, None, now);
    }

    /// Start a linear move that the controller's contact detection watches
    /// in every direction: a force opposing the motion of `guard_n` or more
    /// ends it at once, `Contact { detected_by: Controller }`.
    pub fn start_guarded_linear(&mut self, m: &LinearPath, guard_n: f64, now: f64) {
        self.start_linear_watched(m, Some(guard_n), now);
    }

    fn start_linear_watched(&mut self, m: &LinearPath, guard_n: Option<f64>, now: f64) {
        let length = (position(&m.pose) - position(&self.pose)).norm();
        self.segment = Some(Segment::Linear {
            from: self.pose,
            to: m.pose,
            profile: Trapezoid::new(length, m.speed_mps, m.accel_mps2),
            t0: now,
            guard_n,
        });
        self.status = MotionStatus::Moving;
    }

    /// Start a contact search at time `now`.
    pub fn start_contact(&mut self, c: &ContactPath, now: f64) {
        let d = position(&c.to) - position(&self.pose);
        self.segment = Some(Segment::Contact {
            from: self.pose,
            search: *c,
            dir: d.try_normalize(1e-12).unwrap_or_else(Vector3::zeros),
            profile: Trapezoid::new(d.norm(), c.speed_mps, c.accel_mps2),
            t0: now,
        });
        self.status = MotionStatus::Moving;
    }

    /// A segment is running.
    #[must_use]
    pub fn is_moving(&self) -> bool {
        self.status == MotionStatus::Moving
    }

    /// Decelerate to standstill from wherever the tool is.
    pub fn stop(&mut self, decel_mps2: f64, now: f64) {
        if self.status != MotionStatus::Moving {
            return;
        }
        let here = position(&self.pose);
        let (dir, end) = match self.segment {
            Some(Segment::Linear { from, to, .. }) => (
                (position(&to) - position(&from)).try_normalize(1e-12),
                position(&to),
            ),
            Some(Segment::Contact { dir, search, .. }) => (Some(dir), position(&search.to)),
            Some(Segment::Stopping {
                dir, end, decel, ..
            }) => {
                if decel >= decel_mps2 {
                    // Already stopping at least as hard.
                    return;
                }
                (Some(dir), end)
            }
            None => (None, here),
        };
        self.segment = Some(Segment::Stopping {
            from: here,
            dir: dir.unwrap_or_else(Vector3::zeros),
            v0: self.speed_mps,
            decel: decel_mps2.max(1e-6),
            t0: now,
            orientation: rotation(&self.pose),
            end,
        });
    }

    /// Advance to time `now`, with the contact model (if any) pushing back.
    pub fn step(&mut self, now: f64, contact: Option<&ContactModel>) {
        let force_at = |p: &Vector3<f64>| contact.map_or_else(Vector3::zeros, |c| c.force(p));
        match self.segment {
            None => {}
            Some(Segment::Linear {
                from,
                to,
                profile,
                t0,
                guard_n,
            }) => {
                let (s, v) = profile.at(now - t0);
                let f = if profile.length_m > 0.0 {
                    s / profile.length_m
                } else {
                    1.0
                };
                let p = position(&from) + (position(&to) - position(&from)) * f;
                let q = rotation(&from).slerp(&rotation(&to), f.clamp(0.0, 1.0));
                self.pose = pose_from(&p, &q);
                self.speed_mps = v;
                let dir = (position(&to) - position(&from)).try_normalize(1e-12);
                let opposing = dir.map_or(0.0, |d| -force_at(&p).dot(&d));
                if guard_n.is_some_and(|g| opposing >= g) {
                    self.speed_mps = 0.0;
                    self.segment = None;
                    self.status = MotionStatus::Contact {
                        travel_m: s,
                        force_n: opposing,
                        detected_by: ContactSource::Controller,
                    };
                } else if now - t0 >= profile.duration_s() {
                    self.pose = to;
                    self.speed_mps = 0.0;
                    self.segment = None;
                    self.status = MotionStatus::Reached;
                }
            }
            Some(Segment::Contact {
                from,
                search,
                dir,
                profile,
                t0,
            }) => {
                let (s, v) = profile.at(now - t0);
                let p = position(&from) + dir * s;
                let force = force_at(&p);
                // Force opposing the motion.
                let opposing = -force.dot(&dir);
                self.pose = pose_from(&p, &rotation(&from));
                self.speed_mps = v;
                if opposing >= search.force_limit_n {
                    self.speed_mps = 0.0;
                    self.segment = None;
                    self.status = MotionStatus::Contact {
                        travel_m: s,
                        force_n: opposing,
                        detected_by: search.detected_by,
                    };
                } else if now - t0 >= profile.duration_s() {
                    self.speed_mps = 0.0;
                    self.segment = None;
                    self.status = MotionStatus::NoContact { travel_m: s };
                }
            }
            Some(Segment::Stopping {
                from,
                dir,
                v0,
                decel,
                t0,
                orientation,
                end,
            }) => {
                let t = (now - t0).min(v0 / decel);
                let s = (v0 * t - 0.5 * decel * t * t).min((end - from).norm());
                self.pose = pose_from(&(from + dir * s), &orientation);
                self.speed_mps = (v0 - decel * t).max(0.0);
                if self.speed_mps <= 0.0 {
                    self.segment = None;
                    self.status = MotionStatus::Stopped;
                }
            }
        }
        self.force = force_at(&position(&self.pose));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trapezoid_and_triangle_profiles_integrate_to_the_length() {
        for (len, v, a) in [(0.3, 0.1, 0.5), (0.004, 0.1, 0.5), (0.0, 0.1, 0.5)] {
            let p = Trapezoid::new(len, v, a);
            assert!(p.peak_mps <= v + 1e-12);
            let (s, vend) = p.at(p.duration_s());
            assert!(
                (s - len).abs() < 1e-12 && vend.abs() < 1e-12,
                "{len}: {s} {vend}"
            );
            // Speed never above the limit, distance monotonic.
            let mut last = 0.0;
            for i in 0..=1000 {
                let (s, sp) = p.at(p.duration_s() * f64::from(i) / 1000.0);
                assert!(sp <= v + 1e-12 && s + 1e-15 >= last);
                last = s;
            }
        }
    }

    #[test]
    fn a_probe_pointing_down_keeps_its_orientation_along_a_move() {
        // 180° rotations: the pose must keep its rotation vector of norm π.
        let down = [std::f64::consts::PI, 0.0, 0.0];
        let mut k = Kinematics::new([0.3, 0.0, 0.3, down[0], down[1], down[2]]);
        k.start_linear(
            &LinearPath {
                pose: [0.3, 0.1, 0.2, down[0], down[1], down[2]],
                speed_mps: 0.1,
                accel_mps2: 0.5,
            },
            0.0,
        );
        for i in 1..200 {
            k.step(f64::from(i) * 0.002, None);
            let p = k.pose();
            let n = (p[3] * p[3] + p[4] * p[4] + p[5] * p[5]).sqrt();
            assert!((n - std::f64::consts::PI).abs() < 1e-9, "step {i}: {p:?}");
        }
    }

    #[test]
    fn contact_search_stops_at_the_force_limit_on_a_spring_chest() {
        let chest = ContactModel {
            surface_point: [0.3, 0.0, 0.0],
            normal: [0.0, 0.0, 1.0],
            stiffness_n_per_m: 25_000.0,
        };
        let mut k = Kinematics::new([0.3, 0.0, 0.05, std::f64::consts::PI, 0.0, 0.0]);
        k.start_contact(
            &ContactPath {
                to: [0.3, 0.0, 0.05 - 0.065, std::f64::consts::PI, 0.0, 0.0],
                speed_mps: 0.01,
                accel_mps2: 0.1,
                force_limit_n: 15.0,
                detected_by: ContactSource::Host,
            },
            0.0,
        );
        let mut t = 0.0;
        while k.status() == MotionStatus::Moving {
            t += 0.002;
            k.step(t, Some(&chest));
        }
        let MotionStatus::Contact {
            travel_m, force_n, ..
        } = k.status()
        else {
            panic!("{:?}", k.status());
        };
        // 15 N at 25 N/mm: 0.6 mm in, one 2 ms cycle at 10 mm/s of overshoot at most.
        assert!((travel_m - 0.0506).abs() < 0.00003, "{travel_m}");
        assert!(
            (15.0..15.0 + 25_000.0 * 0.00002 + 1e-9).contains(&force_n),
            "{force_n}"
        );
    }
}
