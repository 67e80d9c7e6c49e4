//! The approach as a state machine the loop owner steps once per control
//! cycle: `step(observation, operator_input) -> commands + events`. Pure:
//! no driver calls, no sleeping, no clock but the controller's timestamps
//! in the observations; every wait is a deadline in that clock, and a
//! deadline that passes is a fault, never a hang. STOP works in every
//! phase; a stop that fails or does not stop the arm is retried, then
//! escalated to a halt; every fault is latched until an operator clears it.

use nalgebra::Point3;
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
    /// The fault the first of them latched: the one a blind run ends with
    /// (not the stop's or halt's phase it reached since).
    blind_fault: Option<MotionFault>,
    /// When the controller's program was first seen stopped with the
    /// safety mode still normal (the two arrive on different RTDE streams:
    /// the cause may show a cycle later).
    program_stopped_since: Option<f64>,
    /// The straight path the arm was last commanded along (start, end):
    /// the tool must stay within `path_tolerance_m` of it while it moves.
    path: Option<(Point3<f64>, Point3<f64>)>,
    /// The force went over the hard limit while the remedy (a retract, a
    /// halt) was already running: said once.
    force_told: bool,
}

/// The motion task's state across commands.
#[derive(Debug, Clone)]
pub struct Executor {
    envelope: Envelope,
    cfg: ApproachConfig,
    /// Deceleration the driver stops at (to bound how long a stop takes).
    stop_decel_mps2: f64,
    fault: Option<MotionFault>,
    /// The first fault latched during the run now going (a fault latched
    /// before it — the recovery retract runs faulted — is not how it ends).
    run_fault: Option<MotionFault>,
    run: Option<Run>,
    /// The last approach's plan, kept after it ended: the operator's
    /// retract after a stop or a fault backs out to its stand-off, and the
    /// idle force watch knows whether the probe may be on the patient.
    last_plan: Option<ApproachPlan>,
    /// The idle force watch acted on this excursion over the limit (reset
    /// once the force is back under it).
    idle_force_acted: bool,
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
            run_fault: None,
            run: None,
            last_plan: None,
            idle_force_acted: false,
        })
    }

    /// The last approach's plan (kept after it ended).
    #[must_use]
    pub fn last_plan(&self) -> Option<&ApproachPlan> {
        self.last_plan.as_ref()
    }

    /// A start found the probe below `plan`'s stand-off (the journal's last
    /// approach, [`crate::motion::resume`]): that is the plan a retract
    /// backs out along from now on, as if it had just run.
    pub fn resume_interrupted(&mut self, plan: ApproachPlan) {
        self.last_plan = Some(plan);
    }

    /// How far the tool at `s` is below the last approach's stand-off (m;
    /// `None` without one, ≤ 0 at or above it).
    #[must_use]
    pub fn below_standoff_m(&self, s: &RobotState) -> Option<f64> {
        self.last_plan
            .as_ref()
            .map(|p| p.below_standoff_m(&tool_pose(s).position_in_base))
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
        let plan = self.plan(fix, s, now_s)?;
        self.start(plan, s)
    }

    /// Plan the approach to `fix` from the arm's state `s` without moving
    /// (the loop owner records the plan before [`Executor::start`]).
    /// Refused when faulted, busy, the arm is not operational, or the plan
    /// is refused.
    pub fn plan(
        &self,
        fix: &TargetFix,
        s: &RobotState,
        now_s: f64,
    ) -> Result<ApproachPlan, MotionError> {
        self.ready(s)?;
        Ok(plan_approach(
            fix,
            &tool_pose(s),
            &self.envelope,
            &self.cfg,
            now_s,
        )?)
    }

    /// Whether an approach may begin from the arm's state `s`: never from
    /// below the last approach's stand-off (its transit would rise
    /// vertically off the skin; leaving the skin is the retract's, along
    /// the normal).
    fn ready(&self, s: &RobotState) -> Result<(), MotionError> {
        if let Some(f) = &self.fault {
            return Err(MotionError::Faulted(f.clone()));
        }
        if self.run.is_some() {
            return Err(MotionError::Busy);
        }
        arm_can_move(s)?;
        if let (Some(below), Some(p)) = (self.below_standoff_m(s), &self.last_plan) {
            if below >= crate::motion::resume::AT_STANDOFF_M {
                return Err(MotionError::NotReady(format!(
                    "the probe is {:.0} mm below {}'s stand-off: retract first (a probe leaves the skin along the normal, never by a transit's rise)",
                    below * 1e3,
                    p.target
                )));
            }
        }
        Ok(())
    }

    /// Begin a planned approach from the arm's state `s` (the arm must
    /// still be where it was planned from: the driver refuses a start that
    /// drifted). Refused as [`Executor::plan`] is.
    pub fn start(&mut self, plan: ApproachPlan, s: &RobotState) -> Result<Step, MotionError> {
        self.ready(s)?;
        let t = s.timestamp_s;
        let Some(&m) = plan.transit.first() else {
            return Err(MotionError::NotReady("a transit with no leg".into()));
        };
        let deadline_s = t + self.leg_budget(&m);
        self.last_plan = Some(plan.clone());
        Ok(self.begin_run(
            plan,
            Stage::Transit { deadline_s, leg: 0 },
            Phase::Transit,
            t,
            m,
        ))
    }

    /// A run begins at `t` in `stage` (`phase`) with the move `m`.
    fn begin_run(
        &mut self,
        plan: ApproachPlan,
        stage: Stage,
        phase: Phase,
        t: f64,
        m: super::envelope::ValidatedMove,
    ) -> Step {
        self.run_fault = None;
        self.run = Some(Run {
            plan,
            stage,
            phase,
            phase_since_s: t,
            phases: Vec::new(),
            contact: None,
            last_s: t,
            blind: 0,
            blind_fault: None,
            program_stopped_since: None,
            path: Some(segment(&m)),
            force_told: false,
        });
        Step {
            commands: vec![Command::Linear(m)],
            events: vec![Event::Phase { phase, at_s: t }],
        }
    }

    /// The operator's retract after a stop or a fault: back out along the
    /// normal of the last approach to its stand-off, from wherever the arm
    /// rests. Allowed with a fault latched (the fault stays); refused while
    /// an approach runs, without a last approach, when the arm cannot move,
    /// or when the probe is at or above its stand-off already.
    pub fn begin_retract(&mut self, s: &RobotState) -> Result<Step, MotionError> {
        if self.run.is_some() {
            return Err(MotionError::Busy);
        }
        if let Some(field) = s.non_finite() {
            return Err(MotionError::NotReady(format!(
                "the controller reports a non-finite {field}"
            )));
        }
        let Some(plan) = self.last_plan.clone() else {
            return Err(MotionError::NothingToRetract(
                "no approach has run since the daemon started".into(),
            ));
        };
        arm_can_move(s)?;
        let m = match plan.retract_from(&self.envelope, tool_pose(s)) {
            Ok(Some(m)) => m,
            Ok(None) => {
                return Err(MotionError::NothingToRetract(format!(
                    "the probe is at or above {}'s stand-off",
                    plan.target
                )))
            }
            Err(e) => {
                return Err(MotionError::NotReady(format!(
                    "the envelope refuses it: {e}"
                )))
            }
        };
        let t = s.timestamp_s;
        let deadline_s = t + move_budget(
            m.length_m(),
            m.speed_mps(),
            m.accel_mps2(),
            self.cfg.phase_margin_s,
        );
        Ok(self.begin_run(
            plan,
            Stage::Retract {
                deadline_s,
                then: Outcome::Retracted,
            },
            Phase::Retract,
            t,
            m,
        ))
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
            self.idle(obs, input, &mut out);
            return out;
        };
        let keep = self.advance(&mut run, obs, input, &mut out);
        if keep {
            self.run = Some(run);
        }
        out
    }

    /// No approach runs: a STOP is still passed on (harmless on a resting
    /// arm), a halt halts; and the force is watched — the probe may rest on
    /// the patient after a fault, and a patient may move into it.
    fn idle(&mut self, obs: &Observation, input: OperatorInput, out: &mut Step) {
        match input {
            OperatorInput::Stop => out.commands.push(Command::Stop),
            OperatorInput::Halt => {
                out.commands.push(Command::Halt);
                self.latch(MotionFault::OperatorHalt { phase: Phase::Idle }, out);
                self.run_fault = None;
            }
            OperatorInput::Abort | OperatorInput::None => {}
        }
        let Observation::State(s) = obs else {
            return;
        };
        if let Some(field) = s.non_finite() {
            if self.fault.is_none() {
                let f = MotionFault::Robot {
                    phase: Phase::Idle,
                    error: RobotError::NonFinite { field },
                };
                self.latch(f, out);
                self.run_fault = None;
                out.commands.push(Command::Stop);
            }
            return;
        }
        let limit = self.envelope.config().max_contact_force_n;
        let force = s.force_n();
        if force <= limit {
            self.idle_force_acted = false;
            return;
        }
        if self.idle_force_acted {
            return;
        }
        self.idle_force_acted = true;
        let f = MotionFault::Force {
            phase: Phase::Idle,
            force_n: force,
            limit_n: limit,
        };
        self.latch(f.clone(), out);
        // Back the probe out if it is below its stand-off (a fault latched
        // before stays latched); else hold the arm still.
        match self.begin_retract(s) {
            Ok(step) => {
                self.run_fault = Some(f);
                out.commands.extend(step.commands);
                out.events.extend(step.events);
            }
            Err(e) => {
                self.run_fault = None;
                out.events.push(Event::Warning(format!(
                    "force {force:.1} N over the {limit:.1} N limit at rest; not retracting: {e}"
                )));
                out.commands.push(Command::Stop);
            }
        }
    }

    fn latch(&mut self, f: MotionFault, out: &mut Step) {
        tracing::error!("motion fault: {f}");
        out.events.push(Event::Fault(f.clone()));
        if self.fault.is_none() {
            self.fault = Some(f.clone());
        }
        // Taken out of `self.run` while it is advanced: the run's own first
        // fault is kept here.
        self.run_fault.get_or_insert(f);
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
        let o = match (&o, &self.run_fault) {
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
        self.run_fault = None;
        false
    }

    /// The probe may be on the skin (or about to be): a stop there is
    /// followed by a retract. (A retract running is the safe state itself:
    /// STOP lets it go on; a fault in it stops it where it is.)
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
        // STOP, halt and abort act before anything else, with or without a
        // read.
        match input {
            OperatorInput::Halt => {
                if !matches!(run.stage, Stage::Halting { .. }) {
                    let f = MotionFault::OperatorHalt { phase };
                    self.latch(f.clone(), out);
                    Self::begin_halt(run, Outcome::Faulted(f), out);
                }
                if matches!(obs, Observation::NoRead) {
                    return true;
                }
            }
            OperatorInput::Stop => {
                match &run.stage {
                    Stage::Stopping { .. } | Stage::Halting { .. } => {}
                    Stage::Retract { deadline_s, then } => {
                        // The retract is the safe state: a STOP does not
                        // leave the probe on the skin. It goes on (a halt
                        // freezes it); the outcome says STOP ended the run.
                        let then = match then {
                            Outcome::Faulted(_) | Outcome::Retracted => then.clone(),
                            _ => Outcome::Stopped {
                                phase: Phase::Retract,
                                retracted: true,
                            },
                        };
                        run.stage = Stage::Retract {
                            deadline_s: *deadline_s,
                            then,
                        };
                        out.events.push(Event::Warning(
                            "STOP during the retract: the probe goes on backing out to its stand-off (halt freezes it)".into(),
                        ));
                    }
                    Stage::Transit { .. } => {
                        let stopped = Outcome::Stopped {
                            phase,
                            retracted: false,
                        };
                        Self::begin_stop(run, After::Finish(stopped), out);
                    }
                    Stage::ContactSearch { .. } | Stage::Hold { .. } => {
                        // Near the skin the probe then backs out.
                        let stopped = Outcome::Stopped {
                            phase,
                            retracted: true,
                        };
                        Self::begin_stop(run, After::Retract(stopped), out);
                    }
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
                if let Some(field) = s.non_finite() {
                    // A NaN says nothing about where the arm is or how fast
                    // it goes: the arm cannot be seen.
                    return self.read_failed(run, &RobotError::NonFinite { field }, out);
                }
                run.blind = 0;
                run.blind_fault = None;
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
            CommandKind::Linear | CommandKind::Contact | CommandKind::ZeroFt => {
                let f = MotionFault::Robot {
                    phase,
                    error: error.clone(),
                };
                self.latch(f.clone(), out);
                let then = if Self::near_skin(&run.stage) {
                    After::Retract(Outcome::Faulted(f))
                } else {
                    After::Finish(Outcome::Faulted(f))
                };
                Self::begin_stop(run, then, out);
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
        let f = run
            .blind_fault
            .get_or_insert_with(|| MotionFault::Robot {
                phase: run.phase,
                error: e.clone(),
            })
            .clone();
        if run.blind == 1 {
            self.latch(f.clone(), out);
            match &run.stage {
                Stage::Halting { .. } | Stage::Stopping { .. } => {}
                stage => {
                    // Near the skin the probe backs out once the arm is
                    // seen again (the retract is planned from that read).
                    let then = if Self::near_skin(stage) {
                        After::Retract(Outcome::Faulted(f))
                    } else {
                        After::Finish(Outcome::Faulted(f))
                    };
                    Self::begin_stop(run, then, out);
                }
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
        if force <= limit {
            return None;
        }
        // Over the hard limit, whatever was latched before: back the probe
        // out along the normal — unless that (or the halt) is what runs.
        let remedy = matches!(
            run.stage,
            Stage::Retract { .. }
                | Stage::Halting { .. }
                | Stage::Stopping {
                    then: After::Retract(_),
                    ..
                }
        );
        if remedy {
            if !run.force_told {
                run.force_told = true;
                out.events.push(Event::Warning(format!(
                    "force {force:.1} N over the {limit:.1} N limit during {phase:?}: the probe is already backing out"
                )));
            }
            return None;
        }
        let f = MotionFault::Force {
            phase,
            force_n: force,
            limit_n: limit,
        };
        self.latch(f.clone(), out);
        Self::begin_stop(run, After::Retract(Outcome::Faulted(f)), out);
        Some(true)
    }
}

/// A command's straight path, start to end.
/// The controller's state lets a move begin: finite, safety and robot mode
/// allow motion, the program runs, the arm is at rest.
fn arm_can_move(s: &RobotState) -> Result<(), MotionError> {
    if let Some(field) = s.non_finite() {
        return Err(MotionError::NotReady(format!(
            "the controller reports a non-finite {field}"
        )));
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
    Ok(())
}

fn segment(m: &super::envelope::ValidatedMove) -> (Point3<f64>, Point3<f64>) {
    (m.from().position_in_base, m.target().position_in_base)
}

/// How far `p` is from the segment `a → b` (m).
fn off_path_m(p: &Point3<f64>, (a, b): &(Point3<f64>, Point3<f64>)) -> f64 {
    let d = b - a;
    let len2 = d.norm_squared();
    let s = if len2 > 0.0 {
        ((p - a).dot(&d) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + d * s)).norm()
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
