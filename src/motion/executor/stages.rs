//! Each stage's per-cycle logic: what a state read means in transit, in
//! the contact search, in the hold, in the retract, while stopping and
//! while halting; every wait measured against a deadline in controller
//! time.

use pleura_robot::{MotionStatus, RobotState};

use super::{
    move_budget, off_path_m, segment, tool_pose, unexpected, After, Executor, Run, Stage,
    AT_REST_MPS,
};
use crate::motion::events::{ApproachReport, Command, Event, MotionFault, Outcome, Phase, Step};

impl Executor {
    pub(super) fn on_state(&mut self, run: &mut Run, s: &RobotState, out: &mut Step) -> bool {
        let t = s.timestamp_s;
        let phase = run.phase;
        let overrun = |limit_s: f64| MotionFault::Overrun { phase, limit_s };
        // A move that leaves its straight path is stopped: the envelope
        // validated the path, not wherever the arm goes instead.
        let moving = matches!(
            run.stage,
            Stage::Transit { .. } | Stage::ContactSearch { .. } | Stage::Retract { .. }
        );
        if let (true, Some(path)) = (moving, &run.path) {
            let off = off_path_m(&tool_pose(s).position_in_base, path);
            if off.is_nan() || off > self.cfg.path_tolerance_m {
                let f = MotionFault::PathDeviation {
                    phase,
                    deviation_m: off,
                    limit_m: self.cfg.path_tolerance_m,
                };
                return self.fault_and_stop(run, f, out);
            }
        }
        match run.stage.clone() {
            Stage::Transit { deadline_s, leg } => match s.motion {
                MotionStatus::Moving if t <= deadline_s => true,
                MotionStatus::Reached if leg + 1 < run.plan.transit.len() => {
                    let m = run.plan.transit[leg + 1];
                    out.commands.push(Command::Linear(m));
                    run.path = Some(segment(&m));
                    run.stage = Stage::Transit {
                        deadline_s: t + self.leg_budget(&m),
                        leg: leg + 1,
                    };
                    true
                }
                MotionStatus::Reached => {
                    let c = run.plan.contact;
                    let budget = move_budget(
                        c.max_travel_m(),
                        c.speed_mps(),
                        c.accel_mps2(),
                        self.cfg.phase_margin_s,
                    );
                    // At rest at the stand-off, touching nothing: the
                    // force sensor is zeroed here, so its drift moves
                    // neither the contact force nor the hard limit.
                    out.commands.push(Command::ZeroFt);
                    out.commands.push(Command::Contact(c));
                    run.path = Some((c.from().position_in_base, c.deepest().position_in_base));
                    run.stage = Stage::ContactSearch {
                        deadline_s: t + budget,
                    };
                    Self::set_phase(run, Phase::ContactSearch, out);
                    true
                }
                MotionStatus::Moving => {
                    self.fault_and_stop(run, overrun(deadline_s - run.phase_since_s), out)
                }
                other => self.fault_and_stop(run, unexpected(phase, other), out),
            },
            Stage::ContactSearch { deadline_s } => match s.motion {
                MotionStatus::Moving if t <= deadline_s => true,
                MotionStatus::Contact {
                    travel_m,
                    force_n,
                    detected_by,
                } => {
                    run.contact = Some((travel_m, force_n, detected_by));
                    out.events.push(Event::Contact {
                        travel_m,
                        force_n,
                        detected_by,
                    });
                    run.stage = Stage::Hold {
                        until_s: t + self.cfg.hold_s,
                    };
                    Self::set_phase(run, Phase::Hold, out);
                    true
                }
                MotionStatus::NoContact { travel_m } => {
                    out.events.push(Event::Warning(format!(
                        "no contact after {:.1} mm: the surface is not where it was localized",
                        travel_m * 1e3
                    )));
                    self.retract(
                        run,
                        s,
                        Outcome::NoContact {
                            travel_m,
                            retracted: true,
                        },
                        out,
                    )
                }
                MotionStatus::Moving => {
                    self.fault_and_stop(run, overrun(deadline_s - run.phase_since_s), out)
                }
                other => self.fault_and_stop(run, unexpected(phase, other), out),
            },
            Stage::Hold { until_s } => {
                if t < until_s {
                    return true;
                }
                let (travel, force, by) =
                    run.contact
                        .unwrap_or((0.0, 0.0, pleura_robot::ContactSource::Host));
                let report = ApproachReport {
                    target: run.plan.target.clone(),
                    contact_travel_m: travel,
                    contact_force_n: force,
                    detected_by: by,
                    phases: Vec::new(),
                };
                self.retract(run, s, Outcome::Completed(report), out)
            }
            Stage::Retract { deadline_s, then } => match s.motion {
                MotionStatus::Moving if t <= deadline_s => true,
                MotionStatus::Reached => {
                    let then = match then {
                        Outcome::Completed(mut r) => {
                            run.phases.push((run.phase, t - run.phase_since_s));
                            run.phase_since_s = t;
                            r.phases.clone_from(&run.phases);
                            Outcome::Completed(r)
                        }
                        o => o,
                    };
                    self.finish(run, then, out)
                }
                MotionStatus::Moving => {
                    self.fault_and_stop(run, overrun(deadline_s - run.phase_since_s), out)
                }
                other => self.fault_and_stop(run, unexpected(phase, other), out),
            },
            Stage::Stopping {
                deadline_s,
                then,
                tries,
            } => {
                let deadline = deadline_s.unwrap_or_else(|| {
                    t + s.tcp_speed_mps / self.stop_decel_mps2 + self.cfg.stop_margin_s
                });
                run.stage = Stage::Stopping {
                    deadline_s: Some(deadline),
                    then: then.clone(),
                    tries,
                };
                if s.motion != MotionStatus::Moving && s.tcp_speed_mps < AT_REST_MPS {
                    return match then {
                        After::Finish(o) => self.finish(run, o, out),
                        After::Retract(o) => self.retract(run, s, o, out),
                    };
                }
                if t > deadline {
                    let f = MotionFault::StopIneffective {
                        phase: run.phases.last().map_or(Phase::Transit, |p| p.0),
                        speed_mps: s.tcp_speed_mps,
                    };
                    self.latch(f.clone(), out);
                    Self::begin_halt(run, Outcome::Faulted(f), out);
                }
                true
            }
            Stage::Halting { deadline_s, then } => {
                let deadline = deadline_s.unwrap_or(t + 1.0 + self.cfg.stop_margin_s);
                run.stage = Stage::Halting {
                    deadline_s: Some(deadline),
                    then: then.clone(),
                };
                // By speed alone: a halted controller need not report the
                // interrupted operation as ended.
                if s.tcp_speed_mps < AT_REST_MPS {
                    return self.finish(run, then, out);
                }
                if t > deadline {
                    let f = MotionFault::DoesNotStop {
                        speed_mps: s.tcp_speed_mps,
                    };
                    self.latch(f.clone(), out);
                    return self.finish(run, Outcome::Faulted(f), out);
                }
                true
            }
        }
    }

    fn fault_and_stop(&mut self, run: &mut Run, f: MotionFault, out: &mut Step) -> bool {
        self.latch(f.clone(), out);
        let then = if Self::near_skin(&run.stage) {
            After::Retract(Outcome::Faulted(f))
        } else {
            After::Finish(Outcome::Faulted(f))
        };
        Self::begin_stop(run, then, out);
        true
    }

    /// Back out to the stand-off from where the arm is, validated now
    /// (nothing to do at or above it).
    fn retract(&mut self, run: &mut Run, s: &RobotState, then: Outcome, out: &mut Step) -> bool {
        match run.plan.retract_from(&self.envelope, tool_pose(s)) {
            Ok(None) => self.finish(run, then, out),
            Ok(Some(m)) => {
                run.path = Some(segment(&m));
                let budget = move_budget(
                    m.length_m(),
                    m.speed_mps(),
                    m.accel_mps2(),
                    self.cfg.phase_margin_s,
                );
                out.commands.push(Command::Linear(m));
                run.stage = Stage::Retract {
                    deadline_s: s.timestamp_s + budget,
                    then,
                };
                Self::set_phase(run, Phase::Retract, out);
                true
            }
            Err(e) => {
                let f = MotionFault::RetractRefused(e);
                self.latch(f.clone(), out);
                self.finish(run, Outcome::Faulted(f), out)
            }
        }
    }
}
