//! A loop owner for the state machine, for the CLI, benchmarks and tests
//! (the daemon has its own, on its motion thread): poll the operator, read
//! the arm, step, send the commands; a failed command is stepped at once.
//! Pacing is injected (`pace`), so the simulator runs at full speed and
//! the real arm at its control cycle. Bounded: the machine's deadlines end
//! every approach, and a cap on the steps backs them up.

use pleura_robot::Robot;

use super::events::{Command, Event, MotionError, Observation, OperatorInput, Outcome, Step};
use super::executor::Executor;
use super::plan::TargetFix;

/// Send one step's commands in order; the first failure stops the rest
/// and is returned as the observation to step with.
#[allow(clippy::result_large_err)] // handed straight to the next step
pub fn apply(robot: &mut dyn Robot, commands: &[Command]) -> Result<(), Observation> {
    for c in commands {
        let r = match c {
            Command::Linear(m) => robot.start_linear(m),
            Command::Contact(s) => robot.start_contact(s),
            Command::Stop => robot.stop(),
            Command::Halt => robot.halt(),
            Command::ZeroFt => robot.zero_ft_sensor(),
        };
        if let Err(error) = r {
            tracing::warn!("{:?} failed: {error}", c.kind());
            return Err(Observation::CommandFailed {
                command: c.kind(),
                error,
            });
        }
    }
    Ok(())
}

/// The hooks of one run.
pub struct Hooks<'a> {
    /// The operator's input, polled before every read.
    pub input: &'a mut dyn FnMut() -> OperatorInput,
    /// Wait for the next cycle (nothing for the simulator).
    pub pace: &'a mut dyn FnMut(),
    /// Every event, as it happens.
    pub event: &'a mut dyn FnMut(&Event),
}

/// Run the approach to `fix` to its end. `now_s`: wall time (s since the
/// Unix epoch) for the localization's age.
pub fn run_approach(
    exec: &mut Executor,
    robot: &mut dyn Robot,
    fix: &TargetFix,
    now_s: f64,
    hooks: &mut Hooks<'_>,
) -> Result<Outcome, MotionError> {
    let s = robot
        .read_state()
        .map_err(|e| MotionError::NotReady(e.to_string()))?;
    let mut step = exec.begin(fix, &s, now_s)?;
    // Generous: ten minutes of cycles; the machine's own deadlines end an
    // approach long before.
    let cap = (600.0 / robot.cycle_s()) as u64;
    let mut n = 0u64;
    loop {
        if let Some(o) = dispatch(&step, hooks) {
            return Ok(o);
        }
        if let Err(failed) = apply(robot, &step.commands) {
            step = exec.step(&failed, OperatorInput::None);
            continue;
        }
        n += 1;
        (hooks.pace)();
        let input = (hooks.input)();
        if input != OperatorInput::None {
            // Acted on before the read: the stop goes out at once.
            step = exec.step(&Observation::NoRead, input);
            if let Some(o) = dispatch(&step, hooks) {
                return Ok(o);
            }
            if let Err(failed) = apply(robot, &step.commands) {
                step = exec.step(&failed, OperatorInput::None);
                continue;
            }
        }
        let obs = if n > cap {
            Observation::ReadFailed(pleura_robot::RobotError::Timeout {
                what: "the approach".into(),
                after_s: 600.0,
            })
        } else {
            match robot.read_state() {
                Ok(s) => Observation::State(s),
                Err(e) => Observation::ReadFailed(e),
            }
        };
        // (An input was acted on before the read, not again with it.)
        step = exec.step(&obs, OperatorInput::None);
    }
}

fn dispatch(step: &Step, hooks: &mut Hooks<'_>) -> Option<Outcome> {
    for e in &step.events {
        (hooks.event)(e);
    }
    step.finished().cloned()
}
