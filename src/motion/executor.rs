//! The approach as a state machine the loop owner steps once per control
//! cycle: `step(observation, operator_input) -> commands + events`. Pure:
//! no driver calls, no sleeping, no clock but the controller's timestamps
//! in the observations; every wait is a deadline in that clock, and a
//! deadline that passes is a fault, never a hang. STOP works in every
//! phase; a stop that fails or does not stop the arm is retried, then
//! escalated to a halt; every fault is latched until an operator clears it.

use pleura_robot::{MotionStatus, RobotError, RobotState};

use super::envelope::{Envelope, ToolPose};
use super::events::{
    Command, CommandKind, Event, MotionError, MotionFault, Observation, OperatorInput, Outcome,
    Phase, Step,
};
use super::plan::{plan_approach, ApproachConfig, ApproachPlan, TargetFix};

/// How long a stopped program may wait for its cause to show in the safety
/// mode before it is reported as a program stop (s, controller time).
const PROGRAM_STOP_GRACE_S: f64 = 0.02;

/// Below this TCP speed a stopped arm is at rest (m/s).
const AT_REST_MPS: f64 = 1e-3;

/// What follows once a stop has brought the arm to rest.
#[derive(Debug, Clone, PartialEq)]
enum After {
    /// Back out along the normal, then finish with this.
    Retract(Outcome),
    Finish(Outcome),
}

#[derive(Debug, Clone, PartialEq)]
enum Stage {
    /// On transit leg `leg` (see [`ApproachPlan::transit`]).
    Transit {
        deadline_s: f64,
        leg: usize,
    },
    ContactSearch {
        deadline_s: f64,
    },
    Hold {
        until_s: f64,
    },
    Retract {
        deadline_s: f64,
        then: Outcome,
    },
    /// Waiting for rest after a stop (`tries` stop commands sent so far).
    Stopping {
        deadline_s: Option<f64>,
        then: After,
        tries: u32,
    },
    Halting {
        deadline_s: Option<f64>,
        then: Outcome,
    },
}

#[derive(Debug, Clone)]
struct Run {
    plan: ApproachPlan,
    stage: Stage,
    phase: Phase,
    phase_since_s: f64,
    phases: Vec<(Phase, f64)>,
    contact: Option<(f64, f64, pleura_robot::ContactSource)>,
    last_s: f64,
    /// Consecutive failed reads.
    blind: u32,
    /// When the controller's program was first seen stopped with the
    /// safety mode still normal (the two arrive on different RTDE streams:
    /// the cause may show a cycle later).
    program_stopped_since: Option<f64>,
}

/// The motion task's state across commands.
#[derive(Debug, Clone)]
pub struct Executor {
    envelope: Envelope,
    cfg: ApproachConfig,
    /// Deceleration the driver stops at (to bound how long a stop takes).
    stop_decel_mps2: f64,
    fault: Option<MotionFault>,
    run: Option<Run>,
}

fn tool_pose(s: &RobotState) -> ToolPose {
    ToolPose::from_pose6(&s.tcp_pose)
}

/// How long a straight move of `len` at `v`, `a` takes, plus a margin (s).
fn move_budget(len: f64, v: f64, a: f64, margin: f64) -> f64 {
    len / v + v / a + margin
}

impl Executor {
    /// An idle executor; the configuration is checked.
    pub fn new(
        envelope: Envelope,
        cfg: ApproachConfig,
        stop_decel_mps2: f64,
    ) -> Result<Self, String> {
        cfg.validate()?;
        if cfg.contact_force_n > envelope.config().max_contact_force_n {
            return Err(format!(
                "contact_force_n = {} exceeds the envelope's max_contact_force_n = {}",
                cfg.contact_force_n,
                envelope.config().max_contact_force_n
            ));
        }
        if !(stop_decel_mps2.is_finite() && stop_decel_mps2 > 0.0) {
            return Err(format!("stop deceleration {stop_decel_mps2} must be > 0"));
        }
        Ok(Self {
            envelope,
            cfg,
            stop_decel_mps2,
            fault: None,
            run: None,
        })
    }

    #[must_use]
    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    #[must_use]
    pub fn config(&self) -> &ApproachConfig {
        &self.cfg
    }

    /// The fault that blocks motion, if any.
    #[must_use]
    pub fn fault(&self) -> Option<&MotionFault> {
        self.fault.as_ref()
    }

    /// The phase now.
    #[must_use]
    pub fn phase(&self) -> Phase {
        match (&self.run, &self.fault) {
            (Some(r), _) => r.phase,
            (None, Some(_)) => Phase::Faulted,
            (None, None) => Phase::Idle,
        }
    }

    /// An operator command clears the fault (the arm still does not move
    /// until the next approach is commanded). Refused while an approach is
    /// still winding down.
    pub fn clear_fault(&mut self) -> bool {
        if self.run.is_some() {
            return false;
        }
        self.fault = None;
        true
    }

    /// Plan and begin the approach to `fix` from the arm's state `s`, at
    /// wall time `now_s` (s since the Unix epoch). Refused — nothing
    /// commanded — when faulted, busy, the arm is not operational, or the
    /// plan is refused.
    pub fn begin(
        &mut self,
        fix: &TargetFix,
        s: &RobotState,
        now_s: f64,
    ) -> Result<Step, MotionError> {
        if let Some(f) = &self.fault {
            return Err(MotionError::Faulted(f.clone()));
        }
        if self.run.is_some() {
            return Err(MotionError::Busy);
        }
        if !s.safety.allows_motion() || !s.robot_mode.allows_motion() || !s.program_running {
            return Err(MotionError::NotReady(format!(
                "safety {:?}, robot mode {:?}, program running {}",
                s.safety, s.robot_mode, s.program_running
            )));
        }
        if s.motion == MotionStatus::Moving {
            return Err(MotionError::NotReady("the arm is still moving".into()));
        }
        let plan = plan_approach(fix, &tool_pose(s), &self.envelope, &self.cfg, now_s)?;
        let t = s.timestamp_s;
        let Some(&m) = plan.transit.first() else {
            return Err(MotionError::NotReady("a transit with no leg".into()));
        };
        let deadline_s = t + self.leg_budget(&m);
        self.run = Some(Run {
            plan,
            stage: Stage::Transit { deadline_s, leg: 0 },
            phase: Phase::Transit,
            phase_since_s: t,
            phases: Vec::new(),
            contact: None,
            last_s: t,
            blind: 0,
            program_stopped_since: None,
        });
        Ok(Step {
            commands: vec![Command::Linear(m)],
            events: vec![Event::Phase {
                phase: Phase::Transit,
                at_s: t,
            }],
        })
    }

    /// How long one transit leg may take (s).
    fn leg_budget(&self, m: &super::envelope::ValidatedMove) -> f64 {
        move_budget(
            m.length_m(),
            m.speed_mps(),
            m.accel_mps2(),
            self.cfg.phase_margin_s,
        )
    }

    /// One step.
    pub fn step(&mut self, obs: &Observation, input: OperatorInput) -> Step {
        let mut out = Step::default();
        let Some(mut run) = self.run.take() else {
            // Idle: a STOP is still passed on (harmless on a resting arm).
            if input == OperatorInput::Stop {
                out.commands.push(Command::Stop);
            }
            return out;
        };
        let keep = self.advance(&mut run, obs, input, &mut out);
        if keep {
            self.run = Some(run);
        }
        out
    }

    fn latch(&mut self, f: MotionFault, out: &mut Step) {
        tracing::error!("motion fault: {f}");
        out.events.push(Event::Fault(f.clone()));
        if self.fault.is_none() {
            self.fault = Some(f);
        }
    }

    fn set_phase(run: &mut Run, p: Phase, out: &mut Step) {
        if run.phase != p {
            run.phases.push((run.phase, run.last_s - run.phase_since_s));
            run.phase = p;
            run.phase_since_s = run.last_s;
            out.events.push(Event::Phase {
                phase: p,
                at_s: run.last_s,
            });
        }
    }

    /// Stop now; what comes after depends on where the arm is.
    fn begin_stop(run: &mut Run, then: After, out: &mut Step) {
        out.commands.push(Command::Stop);
        run.stage = Stage::Stopping {
            deadline_s: None,
            then,
            tries: 1,
        };
        Self::set_phase(run, Phase::Stopping, out);
    }

    fn begin_halt(run: &mut Run, then: Outcome, out: &mut Step) {
        out.commands.push(Command::Halt);
        run.stage = Stage::Halting {
            deadline_s: None,
            then,
        };
        Self::set_phase(run, Phase::Halting, out);
    }

    fn finish(&mut self, run: &mut Run, o: Outcome, out: &mut Step) -> bool {
        // A fault latched during this run is how it ended, whatever came
        // after (an operator STOP during the retract from a force fault).
        let o = match (&o, &self.fault) {
            (Outcome::Faulted(_), _) | (_, None) => o,
            (_, Some(f)) => {
                out.events
                    .push(Event::Warning(format!("ended after the fault: {o:?}")));
                Outcome::Faulted(f.clone())
            }
        };
        let p = if matches!(o, Outcome::Faulted(_)) {
            Phase::Faulted
        } else {
            Phase::Done
        };
        Self::set_phase(run, p, out);
        out.events.push(Event::Finished(o));
        false
    }

    fn near_skin(stage: &Stage) -> bool {
        matches!(stage, Stage::ContactSearch { .. } | Stage::Hold { .. })
    }

    /// Advance; `false` when the approach is over.
    fn advance(
        &mut self,
        run: &mut Run,
        obs: &Observation,
        input: OperatorInput,
        out: &mut Step,
    ) -> bool {
        let phase = run.phase;
        // Commands that failed: stops escalate, the rest fault and stop.
        if let Observation::CommandFailed { command, error } = obs {
            return self.command_failed(run, *command, error, out);
        }
        // STOP (and abort) act before anything else, with or without a read.
        match input {
            OperatorInput::Stop => {
                if !matches!(run.stage, Stage::Stopping { .. } | Stage::Halting { .. }) {
                    // Near the skin the probe then backs out; in transit or
                    // in a retract it just stops.
                    let retract = Self::near_skin(&run.stage);
                    let stopped = Outcome::Stopped {
                        phase,
                        retracted: retract,
                    };
                    let then = if retract {
                        After::Retract(stopped)
                    } else {
                        After::Finish(stopped)
                    };
                    Self::begin_stop(run, then, out);
                }
                if matches!(obs, Observation::NoRead) {
                    return true;
                }
            }
            OperatorInput::Abort => {
                let aborted = |retracted| Outcome::Aborted { phase, retracted };
                match &run.stage {
                    Stage::Transit { .. } => {
                        Self::begin_stop(run, After::Finish(aborted(false)), out);
                    }
                    Stage::ContactSearch { .. } | Stage::Hold { .. } => {
                        Self::begin_stop(run, After::Retract(aborted(true)), out);
                    }
                    Stage::Retract { deadline_s, .. } => {
                        run.stage = Stage::Retract {
                            deadline_s: *deadline_s,
                            then: aborted(true),
                        };
                    }
                    Stage::Stopping { .. } | Stage::Halting { .. } => {}
                }
            }
            OperatorInput::None => {}
        }
        let s = match obs {
            Observation::State(s) => {
                run.blind = 0;
                run.last_s = s.timestamp_s;
                s
            }
            Observation::NoRead | Observation::CommandFailed { .. } => return true,
            Observation::ReadFailed(e) => return self.read_failed(run, e, out),
        };
        if let Some(keep) = self.check_faults(run, s, out) {
            return keep;
        }
        self.on_state(run, s, out)
    }

    fn command_failed(
        &mut self,
        run: &mut Run,
        command: CommandKind,
        error: &RobotError,
        out: &mut Step,
    ) -> bool {
        let phase = run.phase;
        match command {
            CommandKind::Linear | CommandKind::Contact => {
                let f = MotionFault::Robot {
                    phase,
                    error: error.clone(),
                };
                self.latch(f.clone(), out);
                Self::begin_stop(run, After::Finish(Outcome::Faulted(f)), out);
                true
            }
            CommandKind::Stop => {
                let tries = match &run.stage {
                    Stage::Stopping { tries, .. } => *tries,
                    _ => 1,
                };
                out.events
                    .push(Event::Warning(format!("stop failed ({error})")));
                if tries < 2 {
                    // One retry on the same path, then the escalation.
                    out.commands.push(Command::Stop);
                    if let Stage::Stopping { tries, .. } = &mut run.stage {
                        *tries += 1;
                    }
                    return true;
                }
                let f = MotionFault::StopFailed {
                    phase,
                    error: error.clone(),
                };
                self.latch(f.clone(), out);
                Self::begin_halt(run, Outcome::Faulted(f), out);
                true
            }
            CommandKind::Halt => {
                let f = MotionFault::HaltFailed {
                    error: error.clone(),
                };
                self.latch(f.clone(), out);
                self.finish(run, Outcome::Faulted(f), out)
            }
        }
    }

    /// The arm cannot be seen: stop; if it stays unseen, halt.
    fn read_failed(&mut self, run: &mut Run, e: &RobotError, out: &mut Step) -> bool {
        run.blind += 1;
        let f = MotionFault::Robot {
            phase: run.phase,
            error: e.clone(),
        };
        if run.blind == 1 {
            self.latch(f.clone(), out);
            if !matches!(run.stage, Stage::Halting { .. }) {
                Self::begin_stop(run, After::Finish(Outcome::Faulted(f)), out);
            }
            return true;
        }
        if !matches!(run.stage, Stage::Halting { .. }) {
            Self::begin_halt(run, Outcome::Faulted(f), out);
            return true;
        }
        // Blind through the halt too: nothing more can be done from here.
        self.finish(run, Outcome::Faulted(f), out)
    }

    /// Safety mode, program, force: `Some(keep)` when they ended the step.
    fn check_faults(&mut self, run: &mut Run, s: &RobotState, out: &mut Step) -> Option<bool> {
        let phase = run.phase;
        let halting = matches!(run.stage, Stage::Halting { .. });
        if !s.safety.allows_motion() {
            // The controller has stopped the arm itself. After a halt this
            // is its confirmation.
            if halting {
                return None;
            }
            let f = MotionFault::Safety {
                phase,
                mode: s.safety,
            };
            self.latch(f.clone(), out);
            return Some(self.finish(run, Outcome::Faulted(f), out));
        }
        if !s.program_running && !halting {
            let since = *run.program_stopped_since.get_or_insert(s.timestamp_s);
            if s.timestamp_s - since < PROGRAM_STOP_GRACE_S {
                // The controller stops the arm itself; wait for the cause.
                return Some(true);
            }
            let f = MotionFault::ProgramStopped { phase };
            self.latch(f.clone(), out);
            return Some(self.finish(run, Outcome::Faulted(f), out));
        }
        run.program_stopped_since = None;
        let limit = self.envelope.config().max_contact_force_n;
        let force = s.force_n();
        let over = force > limit || force.is_nan();
        if over && self.fault.is_none() {
            let f = MotionFault::Force {
                phase,
                force_n: force,
                limit_n: limit,
            };
            self.latch(f.clone(), out);
            // Back the probe out along the normal (best effort; latched).
            Self::begin_stop(run, After::Retract(Outcome::Faulted(f)), out);
            return Some(true);
        }
        None
    }
}

fn unexpected(phase: Phase, status: MotionStatus) -> MotionFault {
    MotionFault::Unexpected {
        phase,
        status: format!("{status:?}"),
    }
}

mod stages;
#[cfg(test)]
mod tests;
