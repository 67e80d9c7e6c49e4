//! The invariants, checked after every step from the simulation's own
//! bookkeeping (the operator's requests and when they were sent, the
//! replies and when they came, what reached the arm, where the arm is, the
//! force it feels) — never from what the code under test says of itself:
//!
//! - (a) no motion towards the patient reaches the driver after an
//!   acknowledged STOP, unless the operator asked again since the press
//!   (a move, scan or resume; a shutdown for the park) and the approach
//!   was begun after it;
//! - (b) once quiet, the probe is not below its stand-off while the
//!   session rests, stops or is faulted — unless the controller holds the
//!   arm and the fault says so;
//! - (c) every reply that acknowledges is on the journal (only `status`,
//!   `journal_unavailable` and a STOP the journal cannot record go without),
//!   and every move towards the patient was committed in its approach's
//!   record before it was commanded;
//! - (d) every command lies inside the envelope (the limits restated);
//! - (e) the force the tool feels never passes the hard limit;
//! - (f) once quiet, the session's state and the motion loop agree, every
//!   request has its reply, and a fault latched on the arm is the
//!   session's;
//! - (g) while the journal's disk is below its floor, nothing but STOP,
//!   halt, a retract and `status` is accepted (the rest refused
//!   `disk_low`).

use pleura::config::PleuraConfig;
use pleura::motion::envelope::{EnvelopeConfig, MoveKind};
use pleura::session::State;
use pleura_robot::{Lifecycle, Robot as _, SafetyMode};

use super::world::{SentKind, World};

/// What a request was, for the oracle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Asked {
    Stop,
    Motion,
    Shutdown,
    Other,
}

/// One request sent, and its reply once it came.
#[derive(Debug, Clone)]
pub struct Sent {
    pub asked: Asked,
    pub name: &'static str,
    pub step: u64,
    /// The STOP epoch the press made (STOP and halt).
    pub replied: Option<(u64, bool)>,
}

/// The oracle's state across a run.
#[derive(Default)]
pub struct Oracle {
    /// Check that each move was committed in its approach's record before
    /// it moved (off for 8c6cbe5's loop, which had no such record: the
    /// mutation test looks for the lost STOP there).
    pub skip_plans: bool,
    pub requests: Vec<Sent>,
    /// Replies refused `disk_low`.
    pub disk_low_refused: usize,
    /// (press step, ack step) of every acknowledged STOP.
    acked_stops: Vec<(u64, u64)>,
    delivered_seen: usize,
    sent_seen: usize,
    pub peak_force_n: f64,
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The limits, restated plainly (as `tests/motion_soak.rs` does).
fn inside(cfg: &EnvelopeConfig, p: [f64; 3]) -> bool {
    let tol = 1e-9;
    let h = p[2] - cfg.shoulder_height_m;
    (0..3).all(|i| p[i] >= cfg.workspace_min_m[i] - tol && p[i] <= cfg.workspace_max_m[i] + tol)
        && (p[0] * p[0] + p[1] * p[1] + h * h).sqrt() <= cfg.reach_m + tol
        && (p[0] * p[0] + p[1] * p[1]).sqrt() >= cfg.keep_out_m - tol
}

fn path_inside(cfg: &EnvelopeConfig, a: [f64; 3], b: [f64; 3]) -> bool {
    (0..=100).all(|i| {
        let s = f64::from(i) / 100.0;
        inside(
            cfg,
            [
                a[0] + (b[0] - a[0]) * s,
                a[1] + (b[1] - a[1]) * s,
                a[2] + (b[2] - a[2]) * s,
            ],
        )
    })
}

fn p3(p: &[f64; 6]) -> [f64; 3] {
    [p[0], p[1], p[2]]
}

impl Oracle {
    /// STOPs acknowledged so far.
    pub fn stops_acked(&self) -> usize {
        self.acked_stops.len()
    }

    /// A request was sent at `step`.
    pub fn sent(&mut self, name: &'static str, asked: Asked, step: u64) -> u64 {
        self.requests.push(Sent {
            asked,
            name,
            step,
            replied: None,
        });
        (self.requests.len() - 1) as u64
    }

    /// Check everything new since the last call; `Err`: which invariant,
    /// and how.
    pub fn check(&mut self, w: &World, cfg: &PleuraConfig) -> Result<(), String> {
        if let Some(u) = &w.unreported {
            return Err(format!(
                "(c) a command reached the arm unreported (unjournaled): {u}"
            ));
        }
        self.replies(w)?;
        self.commands(w, cfg)?;
        // (e) the force the tool really feels.
        let f = norm(w.arm.robot.sim.true_force());
        self.peak_force_n = self.peak_force_n.max(f);
        let limit = cfg.motion.envelope.max_contact_force_n;
        if f.is_nan() || f > limit + 1e-9 {
            return Err(format!(
                "(e) the tool feels {f:.2} N, over the {limit} N hard limit"
            ));
        }
        if w.quiet() {
            self.at_rest(w, cfg)?;
        }
        Ok(())
    }

    fn replies(&mut self, w: &World) -> Result<(), String> {
        for d in &w.ports.delivered[self.delivered_seen..] {
            let r = &mut self.requests[d.request as usize];
            if r.replied.is_some() {
                return Err(format!(
                    "(f) request {} ({}) answered twice",
                    d.request, r.name
                ));
            }
            let ok = d.value["ok"] == true;
            r.replied = Some((d.step, ok));
            // (c) an acknowledgement is on the journal.
            let kind = d.value["error"]["kind"].as_str().unwrap_or("");
            let exempt = r.name == "status"
                || kind == "journal_unavailable"
                || kind == "disk_low"
                || (r.asked == Asked::Stop
                    && (d.value["note"].is_string() || w.ports.journal_failed.is_some()));
            if !d.journaled && !exempt {
                return Err(format!(
                    "(c) {} was answered without its record committed: {}",
                    r.name, d.value
                ));
            }
            if kind == "disk_low" {
                self.disk_low_refused += 1;
            }
            // (g) below the disk's floor, only what stops is taken.
            let low = w
                .ports
                .disk_low_at
                .get(&d.request)
                .copied()
                .unwrap_or(false);
            if low && ok && r.asked != Asked::Stop && !["status", "retract"].contains(&r.name) {
                return Err(format!(
                    "(g) {} was accepted while the journal's disk was below its floor: {}",
                    r.name, d.value
                ));
            }
            if r.asked == Asked::Stop && ok {
                self.acked_stops.push((r.step, d.step));
            }
        }
        self.delivered_seen = w.ports.delivered.len();
        Ok(())
    }

    fn commands(&mut self, w: &World, cfg: &PleuraConfig) -> Result<(), String> {
        let env = &cfg.motion.envelope;
        for s in &w.arm.robot.sent[self.sent_seen..] {
            let (from, to, speed, limit, towards) = match &s.what {
                SentKind::Linear(m) => (
                    p3(&m.from_pose6()),
                    p3(&m.target_pose6()),
                    m.speed_mps(),
                    match m.kind() {
                        MoveKind::Transit => env.transit_speed_mps,
                        MoveKind::Approach => env.approach_speed_mps,
                        MoveKind::Retract => env.retract_speed_mps,
                    },
                    m.kind() != MoveKind::Retract,
                ),
                SentKind::Contact(c) => (
                    p3(&c.from_pose6()),
                    p3(&c.deepest_pose6()),
                    c.speed_mps(),
                    env.approach_speed_mps,
                    true,
                ),
                SentKind::Stop | SentKind::Halt | SentKind::ZeroFt => continue,
            };
            // (d) inside the envelope, within its speed.
            if !path_inside(env, from, to) {
                return Err(format!(
                    "(d) a command's path {from:?} → {to:?} leaves the envelope"
                ));
            }
            if !(speed > 0.0 && speed <= limit + 1e-12 && speed <= env.max_speed_mps + 1e-12) {
                return Err(format!("(d) a command at {speed} m/s (limit {limit})"));
            }
            if !towards {
                continue;
            }
            // (a) after an acknowledged STOP, only what the operator asked
            // for since.
            for &(press, ack) in self.acked_stops.iter().filter(|(_, a)| *a < s.step) {
                let asked_since = |a: Asked| {
                    self.requests
                        .iter()
                        .any(|r| r.asked == a && r.step > press && r.step < s.step)
                };
                let ok = match s.approach {
                    Some(a) => {
                        let issued = w
                            .ports
                            .issued
                            .iter()
                            .filter(|(x, _)| *x == a)
                            .map(|(_, at)| *at)
                            .max();
                        issued.is_some_and(|at| at > press) && asked_since(Asked::Motion)
                    }
                    // The park, at the operator's shutdown.
                    None => w.shutdown_sent && asked_since(Asked::Shutdown),
                };
                if !ok {
                    return Err(format!(
                        "(a) a command towards the patient ({from:?} → {to:?}, approach {:?}) reached the arm at step {} after the STOP pressed at step {press} was acknowledged at step {ack}, with nothing asked since",
                        s.approach, s.step
                    ));
                }
            }
            // (c) committed in its approach's record before it moved.
            if let (Some(a), false) = (s.approach, self.skip_plans) {
                let recorded = w.ports.plans.iter().any(|(x, poses, at)| {
                    *x == a
                        && *at < s.step
                        && poses.iter().any(|p| {
                            let q = p3(p);
                            (0..3).all(|i| (q[i] - to[i]).abs() < 1e-12)
                        })
                });
                if !recorded {
                    return Err(format!(
                        "(c) approach {a}'s move to {to:?} was commanded at step {} before its record committed",
                        s.step
                    ));
                }
            }
        }
        self.sent_seen = w.arm.robot.sent.len();
        Ok(())
    }

    /// The checks that hold once nothing is in flight.
    fn at_rest(&self, w: &World, cfg: &PleuraConfig) -> Result<(), String> {
        let session = w.hub.session();
        let state = session.state();
        // (f) every request answered, the state at rest.
        if let Some(r) = self.requests.iter().find(|r| r.replied.is_none()) {
            return Err(format!(
                "(f) quiet, but the {} sent at step {} was never answered",
                r.name, r.step
            ));
        }
        if state.in_motion() || session.outstanding_approach().is_some() {
            return Err(format!(
                "(f) quiet, but the session is {state:?} waiting on approach {:?}",
                session.outstanding_approach()
            ));
        }
        let exec = w.motion.executor();
        if exec.fault().is_some() && !matches!(state, State::Faulted { .. }) {
            return Err(format!(
                "(f) the arm's fault {:?} is latched but the session is {state:?}",
                exec.fault()
            ));
        }
        // (b) the probe off the patient, unless the controller holds it:
        // its height over the skin it is over.
        let Some(skin) = w.arm.robot.skin() else {
            return Ok(());
        };
        let (p, n) = (skin.surface_point, skin.normal);
        let t = w.tcp();
        let out = (t[0] - p[0]) * n[0] + (t[1] - p[1]) * n[1] + (t[2] - p[2]) * n[2];
        let standoff = cfg.motion.approach.standoff_m;
        let below = standoff - out;
        if below <= 2e-3 {
            return Ok(());
        }
        let robot = &w.arm.robot.sim;
        let held = matches!(state, State::Faulted { .. })
            && (exec
                .fault()
                .is_some_and(pleura::motion::events::MotionFault::controller_holds_the_arm)
                || robot.lifecycle() != Lifecycle::Active
                || robot
                    .faults()
                    .disconnect_at_s
                    .is_some_and(|d| d <= robot.now_s())
                || robot
                    .faults()
                    .protective_stop_at_s
                    .is_some_and(|d| d <= robot.now_s()));
        let safety_stopped = robot
            .faults()
            .emergency_stop_at_s
            .is_some_and(|d| d <= robot.now_s());
        if held || safety_stopped && matches!(state, State::Faulted { .. }) {
            return Ok(());
        }
        let _ = SafetyMode::Normal;
        Err(format!(
            "(b) quiet in {state:?}, the probe {:.1} mm below its stand-off (fault {:?})",
            below * 1e3,
            exec.fault()
        ))
    }
}
