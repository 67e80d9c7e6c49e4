//! The motion thread (`pleura-motion`): a dedicated OS thread that owns the
//! robot driver and the steppable executor, paced by the driver's control
//! cycle. STOP is a flag it reads before anything else every cycle, set by
//! whoever receives a STOP (no queue to wait behind); other commands come
//! over a bounded channel. Its events go to the session over a bounded
//! channel without ever blocking the loop: if the session cannot take them
//! the arm is stopped (it would be moving with nobody watching).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pleura::config::PleuraConfig;
use pleura::motion::envelope::Envelope;
use pleura::motion::envelope::ToolPose;
use pleura::motion::events::{
    Command, Event, MotionError, Observation, OperatorInput, Phase, Step,
};
use pleura::motion::executor::Executor;
use pleura::motion::plan::{plan_park, ParkConfig, TargetFix};
use pleura::motion::runner::apply;
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::SimRobot;
use pleura_robot::{Lifecycle, MotionStatus, Robot};
use tokio::sync::mpsc;

/// What the motion thread is asked.
#[derive(Debug)]
pub enum MotionCmd {
    Approach {
        fix: TargetFix,
        now_s: f64,
    },
    Input(OperatorInput),
    /// The operator cleared the fault: the executor may begin again.
    ClearFault,
    /// Bring the arm to rest and end the thread.
    Shutdown,
}

/// What it reports.
#[derive(Debug, Clone)]
pub enum MotionMsg {
    Event(Event),
    Begun {
        target: String,
    },
    Refused {
        target: String,
        kind: &'static str,
        message: String,
    },
    /// The tool force during contact (10 Hz).
    Force {
        force_n: f64,
        at_s: f64,
    },
    /// Where the tool is while the arm works (10 Hz, any phase but idle).
    Tcp {
        pose: [f64; 6],
        at_s: f64,
    },
    /// The arm cannot be seen (reads failing) or is not ready.
    Fault(String),
    /// A command sent to the arm: every commanded pose is journaled.
    Commanded {
        command: &'static str,
        /// Transit, approach or retract (a linear move).
        kind: Option<String>,
        /// Where it goes (a contact search: its deepest pose), base frame,
        /// `[x, y, z, rx, ry, rz]`.
        pose: Option<[f64; 6]>,
        speed_mps: Option<f64>,
    },
    /// Parking at shutdown ended: `Ok` at the park pose, or why not.
    Parked(Result<(), String>),
    /// The loop's heartbeat: cycles run so far.
    Alive {
        cycles: u64,
        phase: Phase,
    },
}

/// Handle to the motion thread.
pub struct MotionHandle {
    tx: SyncSender<MotionCmd>,
    stop: Stopper,
    cycles: Arc<AtomicU64>,
    join: Option<JoinHandle<()>>,
}

/// STOP for the motion thread from anywhere: sets the flag the loop reads
/// first and wakes the loop from its wait for the next cycle, so a STOP is
/// acted on at once rather than at the next cycle boundary.
#[derive(Clone)]
pub struct Stopper {
    flag: Arc<AtomicBool>,
    /// The motion thread.
    thread: std::thread::Thread,
}

impl Stopper {
    pub fn stop(&self) {
        self.flag.store(true, Ordering::SeqCst);
        self.thread.unpark();
    }
}

/// Commands waiting for the loop (STOP never waits here).
const QUEUE: usize = 4;
/// Reads failing this many cycles in a row while idle is a robot fault.
const IDLE_READ_FAILURES: u32 = 50;

impl MotionHandle {
    /// STOP: seen by the loop at once (it is woken), whatever else is
    /// queued.
    pub fn stop(&self) {
        self.stop.stop();
    }

    /// Queue a command; a full queue is refused at once (the caller tells
    /// the operator: the arm is busy).
    pub fn send(&self, c: MotionCmd) -> Result<(), String> {
        self.tx.try_send(c).map_err(|e| match e {
            std::sync::mpsc::TrySendError::Full(_) => "the motion thread is busy".to_owned(),
            std::sync::mpsc::TrySendError::Disconnected(_) => {
                "the motion thread has ended".to_owned()
            }
        })
    }

    /// STOP itself, for a fast path that must not wait on anyone.
    pub fn stopper(&self) -> Stopper {
        self.stop.clone()
    }

    /// Cycles the loop has run (its heartbeat).
    pub fn cycles(&self) -> u64 {
        self.cycles.load(Ordering::SeqCst)
    }

    /// Ask the thread to bring the arm to rest and end.
    pub fn begin_shutdown(&self) {
        self.stop();
        let _ = self.tx.try_send(MotionCmd::Shutdown);
    }

    /// The thread has ended.
    pub fn is_finished(&self) -> bool {
        self.join.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// Wait for an ended thread.
    pub fn join(mut self) {
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// The robot the daemon drives (a driver behind the trait, plus what only
/// a simulated arm needs: where the replayed patient lies).
pub enum Driver {
    Sim(SimRobot),
    #[cfg(feature = "ur-rtde")]
    Ur {
        robot: pleura_robot::ur_rtde::UrRtdeRobot,
        /// The in-process fake controller (`driver = "fake-ur"`) and its
        /// fault plan; `None`: a real arm.
        fake: Option<(pleura_robot::fake_ur::FakeUr, pleura_robot::sim::FaultPlan)>,
    },
}

impl Driver {
    pub fn robot(&mut self) -> &mut dyn Robot {
        match self {
            Self::Sim(r) => r,
            #[cfg(feature = "ur-rtde")]
            Self::Ur { robot, .. } => robot,
        }
    }

    /// What `STATUS=` and the journal call it.
    pub fn describe(&self) -> &'static str {
        match self {
            Self::Sim(_) => "simulated arm (in-process)",
            #[cfg(feature = "ur-rtde")]
            Self::Ur { fake: Some(_), .. } => {
                "fake UR controller (in-process, loopback) through ur_rtde"
            }
            #[cfg(feature = "ur-rtde")]
            Self::Ur { fake: None, .. } => "UR3e through ur_rtde",
        }
    }

    /// A simulated arm: put its chest at the target (a plane through it,
    /// normal to the localized normal) before an approach. A real arm has
    /// a real patient.
    fn place_patient(&mut self, fix: &TargetFix) -> Result<(), String> {
        let chest = ContactModel {
            surface_point: fix.position_in_base.coords.into(),
            normal: fix.normal_in_base.normalize().into(),
            stiffness_n_per_m: 25_000.0,
        };
        match self {
            Self::Sim(r) => r.set_patient(Some(chest)).map_err(|e| e.to_string()),
            #[cfg(feature = "ur-rtde")]
            Self::Ur {
                fake: Some((fake, faults)),
                ..
            } => {
                fake.set_faults(pleura_robot::sim::FaultPlan {
                    contact: Some(chest),
                    ..faults.clone()
                });
                Ok(())
            }
            #[cfg(feature = "ur-rtde")]
            Self::Ur { fake: None, .. } => Ok(()),
        }
    }
}

fn sim(cfg: &PleuraConfig) -> Result<Driver, String> {
    let mut r =
        SimRobot::new(cfg.robot.sim.clone(), cfg.robot.checks).map_err(|e| e.to_string())?;
    r.connect().map_err(|e| e.to_string())?;
    r.activate().map_err(|e| e.to_string())?;
    Ok(Driver::Sim(r))
}

/// Build the configured driver, connected and active.
pub fn driver(cfg: &PleuraConfig) -> Result<Driver, String> {
    use pleura::config::RobotDriver;
    match cfg.robot.driver {
        RobotDriver::Sim => sim(cfg),
        #[cfg(not(feature = "ur-rtde"))]
        RobotDriver::FakeUr => {
            tracing::warn!("driver = \"fake-ur\" in a build without the ur-rtde feature: the in-process simulator stands in");
            sim(cfg)
        }
        #[cfg(not(feature = "ur-rtde"))]
        RobotDriver::UrRtde => {
            Err("[robot] driver = \"ur-rtde\" needs pleura built with --features ur-rtde".into())
        }
        #[cfg(feature = "ur-rtde")]
        RobotDriver::UrRtde => ur(cfg, None),
        #[cfg(feature = "ur-rtde")]
        RobotDriver::FakeUr => {
            use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
            let host: std::net::IpAddr = cfg.robot.ur_rtde.host.parse().map_err(|e| {
                format!(
                    "[robot.ur_rtde] host = {:?}: the fake controller needs an IP address ({e})",
                    cfg.robot.ur_rtde.host
                )
            })?;
            if !host.is_loopback() {
                return Err(format!(
                    "[robot.ur_rtde] host = {host}: the fake controller listens on loopback only"
                ));
            }
            let faults = cfg.robot.sim.faults.clone();
            let fake = FakeUr::start(&FakeUrConfig {
                host,
                start_pose: cfg.robot.sim.start_pose,
                faults: faults.clone(),
                ..FakeUrConfig::default()
            })
            .map_err(|e| format!("the fake UR controller cannot listen on {host}: {e}"))?;
            ur(cfg, Some((fake, faults)))
        }
    }
}

#[cfg(feature = "ur-rtde")]
fn ur(
    cfg: &PleuraConfig,
    fake: Option<(pleura_robot::fake_ur::FakeUr, pleura_robot::sim::FaultPlan)>,
) -> Result<Driver, String> {
    let mut robot =
        pleura_robot::ur_rtde::UrRtdeRobot::new(cfg.robot.ur_rtde.clone(), cfg.robot.checks)
            .map_err(|e| e.to_string())?;
    robot
        .connect()
        .map_err(|e| format!("connecting to {}: {e}", cfg.robot.ur_rtde.host))?;
    robot.activate().map_err(|e| format!("activating: {e}"))?;
    Ok(Driver::Ur { robot, fake })
}

/// Start the motion thread on `driver`.
pub fn spawn(
    cfg: &PleuraConfig,
    driver: Driver,
    events: mpsc::Sender<MotionMsg>,
) -> Result<MotionHandle, String> {
    let envelope = Envelope::new(cfg.motion.envelope).map_err(|e| e.to_string())?;
    let exec = Executor::new(
        envelope,
        cfg.motion.approach,
        cfg.robot.checks.stop_decel_mps2,
    )?;
    let park = cfg.motion.park;
    let (tx, rx) = sync_channel(QUEUE);
    let stop = Arc::new(AtomicBool::new(false));
    let cycles = Arc::new(AtomicU64::new(0));
    let (s2, c2) = (stop.clone(), cycles.clone());
    let join = std::thread::Builder::new()
        .name("pleura-motion".into())
        .spawn(move || run(driver, exec, park, &rx, &s2, &c2, &events))
        .map_err(|e| format!("cannot start the motion thread: {e}"))?;
    Ok(MotionHandle {
        tx,
        stop: Stopper {
            flag: stop,
            thread: join.thread().clone(),
        },
        cycles,
        join: Some(join),
    })
}

struct Loop<'a> {
    driver: Driver,
    exec: Executor,
    events: &'a mpsc::Sender<MotionMsg>,
    /// The session could not take an event: stop the arm.
    overflowed: bool,
}

impl Loop<'_> {
    fn emit(&mut self, m: MotionMsg) {
        if self.events.try_send(m).is_err() {
            self.overflowed = true;
        }
    }

    /// Apply a step's commands and report its events; a failed command is
    /// stepped at once.
    fn carry_out(&mut self, mut step: Step) {
        for _ in 0..8 {
            for e in &step.events {
                self.emit(MotionMsg::Event(e.clone()));
            }
            match apply(self.driver.robot(), &step.commands) {
                Ok(()) => {
                    for c in &step.commands {
                        self.emit(commanded(c));
                    }
                    return;
                }
                Err(failed) => step = self.exec.step(&failed, OperatorInput::None),
            }
        }
    }
}

/// What the journal keeps of a command sent.
fn commanded(c: &Command) -> MotionMsg {
    let (command, kind, pose, speed_mps) = match c {
        Command::Linear(m) => (
            "linear",
            Some(format!("{:?}", m.kind()).to_lowercase()),
            Some(m.target_pose6()),
            Some(m.speed_mps()),
        ),
        Command::Contact(m) => (
            "contact",
            None,
            Some(m.deepest_pose6()),
            Some(m.speed_mps()),
        ),
        Command::Stop => ("stop", None, None, None),
        Command::Halt => ("halt", None, None, None),
    };
    MotionMsg::Commanded {
        command,
        kind,
        pose,
        speed_mps,
    }
}

fn run(
    driver: Driver,
    exec: Executor,
    park: ParkConfig,
    rx: &Receiver<MotionCmd>,
    stop: &AtomicBool,
    cycles: &AtomicU64,
    events: &mpsc::Sender<MotionMsg>,
) {
    let mut l = Loop {
        driver,
        exec,
        events,
        overflowed: false,
    };
    let period = Duration::from_secs_f64(l.driver.robot().cycle_s());
    let mut next = Instant::now() + period;
    let mut failures = 0u32;
    let mut last_force = Instant::now();
    let mut last_alive = Instant::now();
    let mut shutting_down = false;
    loop {
        // STOP first, before any queued command.
        if stop.swap(false, Ordering::SeqCst) || l.overflowed {
            l.overflowed = false;
            let step = l.exec.step(&Observation::NoRead, OperatorInput::Stop);
            l.carry_out(step);
        }
        match rx.try_recv() {
            Ok(MotionCmd::Approach { fix, now_s }) => begin(&mut l, &fix, now_s),
            Ok(MotionCmd::Input(i)) => {
                let step = l.exec.step(&Observation::NoRead, i);
                l.carry_out(step);
            }
            Ok(MotionCmd::ClearFault) => {
                // The operator's command is what re-arms the arm (never
                // done automatically): a driver that lost its activation
                // (a reconnect, a halt) is activated again here.
                if l.exec.clear_fault() && l.driver.robot().lifecycle() != Lifecycle::Active {
                    if let Err(e) = l.driver.robot().activate() {
                        l.emit(MotionMsg::Fault(format!("the arm cannot be re-armed: {e}")));
                    }
                }
            }
            Ok(MotionCmd::Shutdown) | Err(TryRecvError::Disconnected) => shutting_down = true,
            Err(TryRecvError::Empty) => {}
        }
        // At rest (a latched fault is at rest too): park (from rest
        // only: a faulted arm is not moved), then the thread may end.
        if shutting_down && matches!(l.exec.phase(), Phase::Idle | Phase::Faulted) {
            if l.exec.phase() == Phase::Idle && park.enabled {
                let r = park_arm(&mut l, stop, &park);
                if let Err(e) = &r {
                    tracing::warn!("the arm was not parked: {e}");
                }
                l.emit(MotionMsg::Parked(r));
            }
            l.driver.robot().shutdown();
            return;
        }
        // Pace to the control cycle. A STOP wakes the wait (the stopper
        // unparks this thread) and is acted on at once, at the top; the
        // cycle boundary stays where it was.
        let now = Instant::now();
        if next > now {
            if !sleep_until_or_stop(next, stop) {
                continue;
            }
            next += period;
        } else {
            next = now + period;
        }
        let n = cycles.fetch_add(1, Ordering::SeqCst) + 1;
        let obs = match l.driver.robot().read_state() {
            Ok(s) => {
                failures = 0;
                let phase = l.exec.phase();
                if !matches!(phase, Phase::Idle | Phase::Faulted)
                    && last_force.elapsed() >= Duration::from_millis(100)
                {
                    last_force = Instant::now();
                    l.emit(MotionMsg::Tcp {
                        pose: s.tcp_pose,
                        at_s: s.timestamp_s,
                    });
                    if matches!(phase, Phase::ContactSearch | Phase::Hold) {
                        l.emit(MotionMsg::Force {
                            force_n: s.force_n(),
                            at_s: s.timestamp_s,
                        });
                    }
                }
                Observation::State(s)
            }
            Err(e) => {
                failures += 1;
                if matches!(l.exec.phase(), Phase::Idle | Phase::Faulted)
                    && failures == IDLE_READ_FAILURES
                {
                    l.emit(MotionMsg::Fault(format!("the arm cannot be read: {e}")));
                }
                Observation::ReadFailed(e)
            }
        };
        let step = l.exec.step(&obs, OperatorInput::None);
        l.carry_out(step);
        if last_alive.elapsed() >= Duration::from_millis(500) {
            last_alive = Instant::now();
            let phase = l.exec.phase();
            l.emit(MotionMsg::Alive { cycles: n, phase });
        }
    }
}

/// Sleep until `at` unless STOP comes first (the [`Stopper`] unparks this
/// thread); `false` when STOP ended the wait.
fn sleep_until_or_stop(at: Instant, stop: &AtomicBool) -> bool {
    while !stop.load(Ordering::SeqCst) {
        match at.checked_duration_since(Instant::now()) {
            Some(w) if !w.is_zero() => std::thread::park_timeout(w),
            _ => return true,
        }
    }
    false
}

/// Drive the arm to the park pose, leg by leg (each validated by the
/// envelope), watching every cycle: a STOP, a read that fails, a safety or
/// program state that forbids motion, an unexpected status or an overrun
/// stops the arm and ends the parking with the reason.
fn park_arm(l: &mut Loop<'_>, stop: &AtomicBool, park: &ParkConfig) -> Result<(), String> {
    // The shutdown's own STOP has been served (the arm is at rest); any
    // STOP from here on ends the parking.
    stop.store(false, Ordering::SeqCst);
    let robot = l.driver.robot();
    let s = robot
        .read_state()
        .map_err(|e| format!("the arm cannot be read: {e}"))?;
    let from = ToolPose::from_pose6(&s.tcp_pose);
    let to = ToolPose::from_pose6(&park.pose);
    let legs =
        plan_park(&from, &to, l.exec.envelope(), l.exec.config()).map_err(|e| e.to_string())?;
    let period = Duration::from_secs_f64(robot.cycle_s());
    let margin = l.exec.config().phase_margin_s;
    for leg in legs {
        l.driver
            .robot()
            .start_linear(&leg)
            .map_err(|e| format!("the park move was refused: {e}"))?;
        l.emit(commanded(&Command::Linear(leg)));
        let budget = leg.length_m() / leg.speed_mps() + leg.speed_mps() / leg.accel_mps2() + margin;
        let deadline = Instant::now() + Duration::from_secs_f64(budget);
        loop {
            sleep_until_or_stop(Instant::now() + period, stop);
            let robot = l.driver.robot();
            let halt = |robot: &mut dyn Robot, why: String| {
                let _ = robot.stop();
                Err(why)
            };
            if stop.swap(false, Ordering::SeqCst) {
                return halt(robot, "STOP while parking".into());
            }
            let s = match robot.read_state() {
                Ok(s) => s,
                Err(e) => return halt(robot, format!("the arm cannot be read while parking: {e}")),
            };
            if !s.safety.allows_motion() || !s.program_running {
                return halt(
                    robot,
                    format!(
                        "safety {:?}, program running {} while parking",
                        s.safety, s.program_running
                    ),
                );
            }
            match s.motion {
                MotionStatus::Reached => break,
                MotionStatus::Moving if Instant::now() <= deadline => {}
                MotionStatus::Moving => {
                    return halt(
                        robot,
                        format!("the park move took longer than {budget:.1} s"),
                    )
                }
                other => return halt(robot, format!("the park move ended {other:?}")),
            }
        }
    }
    Ok(())
}

fn begin(l: &mut Loop<'_>, fix: &TargetFix, now_s: f64) {
    let refuse = |l: &mut Loop<'_>, kind, message: String| {
        l.emit(MotionMsg::Refused {
            target: fix.name.clone(),
            kind,
            message,
        });
    };
    let s = match l.driver.robot().read_state() {
        Ok(s) => s,
        Err(e) => return refuse(l, "robot", format!("the arm cannot be read: {e}")),
    };
    if let Err(e) = l.driver.place_patient(fix) {
        return refuse(l, "robot", e);
    }
    match l.exec.begin(fix, &s, now_s) {
        Ok(step) => {
            l.emit(MotionMsg::Begun {
                target: fix.name.clone(),
            });
            l.carry_out(step);
        }
        Err(e) => {
            let kind = match &e {
                MotionError::Plan(_) => "plan_refused",
                MotionError::Faulted(_) => "faulted",
                MotionError::Busy => "busy",
                MotionError::NotReady(_) => "robot_not_ready",
            };
            refuse(l, kind, e.to_string());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loop's wait for the next cycle ends at STOP, not at the cycle
    /// boundary (before, a STOP waited out the rest of the cycle). A 60 s
    /// "cycle" stands in so the check has no timing margin to speak of.
    #[test]
    fn stop_wakes_the_wait_for_the_next_cycle() {
        let flag = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let f = flag.clone();
        let t = std::thread::spawn(move || {
            let r = sleep_until_or_stop(Instant::now() + Duration::from_secs(60), &f);
            let _ = tx.send(r);
        });
        let stopper = Stopper {
            flag,
            thread: t.thread().clone(),
        };
        // Not woken by anything else.
        assert!(rx.recv_timeout(Duration::from_millis(200)).is_err());
        stopper.stop();
        let woke = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the wait did not end at STOP");
        assert!(!woke, "the wait reported the deadline, not the STOP");
        t.join().expect("join");
        // Without STOP the wait ends at its deadline and says so.
        let f = AtomicBool::new(false);
        assert!(sleep_until_or_stop(
            Instant::now() + Duration::from_millis(5),
            &f
        ));
    }
}
