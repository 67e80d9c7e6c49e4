//! The motion thread (`pleura-motion`): a dedicated OS thread that owns the
//! robot driver and steps the motion loop ([`pleura::coord::motion`]) once
//! per control cycle. STOP is the [`Signal`]: an epoch anyone may bump,
//! which wakes the thread's wait for the next cycle, and which the loop
//! acts on before any command; other commands come over a bounded channel,
//! each checked against the epoch as it runs. However many STOPs come, the
//! thread reads the arm at every cycle boundary (the wait goes on after
//! each is acted on). Its messages go to the session task over a bounded
//! channel without ever blocking the loop: if the session cannot take them
//! the arm is stopped (it would be moving with nobody watching).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pleura::config::PleuraConfig;
use pleura::coord::motion::{Arm, MotionCmd, MotionLoop, MotionMsg};
use pleura::motion::envelope::Envelope;
use pleura::motion::executor::Executor;
use pleura::motion::plan::TargetFix;
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::SimRobot;
use pleura_robot::{Lifecycle, Robot};
use tokio::sync::{mpsc, Notify};

/// The STOP epoch and the halt epoch, and whom to wake when they move: the
/// motion thread (its wait for the next cycle) and the session task.
pub struct Signal {
    epoch: AtomicU64,
    halt: AtomicU64,
    thread: std::sync::OnceLock<std::thread::Thread>,
    /// The session task hears of every STOP, even one whose request could
    /// not be queued.
    pub hub: Notify,
}

impl Signal {
    fn new() -> Arc<Self> {
        Arc::new(Self {
            epoch: AtomicU64::new(0),
            halt: AtomicU64::new(0),
            thread: std::sync::OnceLock::new(),
            hub: Notify::new(),
        })
    }

    fn wake(&self) {
        if let Some(t) = self.thread.get() {
            t.unpark();
        }
        self.hub.notify_one();
    }

    /// STOP: a new epoch, acted on at once by the motion thread (whatever
    /// is queued) and told to the session task. Returns the epoch.
    pub fn stop(&self) -> u64 {
        let e = self.epoch.fetch_add(1, Ordering::SeqCst) + 1;
        self.wake();
        e
    }

    /// Halt: a new stop epoch that is also a halt. Returns the epoch.
    pub fn halt(&self) -> u64 {
        let e = self.epoch.fetch_add(1, Ordering::SeqCst) + 1;
        self.halt.fetch_max(e, Ordering::SeqCst);
        self.wake();
        e
    }

    /// The stop and halt epochs now.
    pub fn read(&self) -> (u64, u64) {
        // The halt after the epoch: a halt's epoch is bumped before its
        // halt mark, so a halt seen is never newer than the epoch seen.
        let e = self.epoch.load(Ordering::SeqCst);
        let h = self.halt.load(Ordering::SeqCst);
        (e, h.min(e))
    }
}

/// Handle to the motion thread.
pub struct MotionHandle {
    tx: SyncSender<MotionCmd>,
    signal: Arc<Signal>,
    cycles: Arc<AtomicU64>,
    join: Option<JoinHandle<()>>,
}

/// Commands waiting for the loop (STOP never waits here).
const QUEUE: usize = 4;

impl MotionHandle {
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

    /// The STOP signal, for fast paths that must not wait on anyone.
    pub fn signal(&self) -> Arc<Signal> {
        self.signal.clone()
    }

    /// Cycles the loop has run (its heartbeat).
    pub fn cycles(&self) -> u64 {
        self.cycles.load(Ordering::SeqCst)
    }

    /// Ask the thread to bring the arm to rest (backed out, parked) and
    /// end.
    pub fn begin_shutdown(&self) {
        // A full queue still gets it: the thread takes one command a cycle.
        let mut c = MotionCmd::Shutdown;
        for _ in 0..50 {
            match self.tx.try_send(c) {
                Ok(()) | Err(std::sync::mpsc::TrySendError::Disconnected(_)) => return,
                Err(std::sync::mpsc::TrySendError::Full(back)) => {
                    c = back;
                    std::thread::sleep(Duration::from_millis(2));
                }
            }
        }
        tracing::error!("the motion thread did not take the shutdown");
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
        /// This process owns the arm while the driver lives.
        _lock: super::arm_lock::ArmLock,
    },
}

impl Driver {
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
}

impl Arm for Driver {
    fn robot(&mut self) -> &mut dyn Robot {
        match self {
            Self::Sim(r) => r,
            #[cfg(feature = "ur-rtde")]
            Self::Ur { robot, .. } => robot,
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
        RobotDriver::UrRtde => ur(cfg, None, take_arm(cfg)?),
        #[cfg(feature = "ur-rtde")]
        RobotDriver::FakeUr => {
            use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
            // The arm first: a second process on this address is refused
            // saying who holds it, before anything listens or connects.
            let lock = take_arm(cfg)?;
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
            ur(cfg, Some((fake, faults)), lock)
        }
    }
}

/// Take the lock of the arm at `[robot.ur_rtde] host` for this process
/// (its command line says who holds it to the one refused).
#[cfg(feature = "ur-rtde")]
fn take_arm(cfg: &PleuraConfig) -> Result<super::arm_lock::ArmLock, String> {
    let mut who: String = std::env::args()
        .map(|a| {
            std::path::Path::new(&a)
                .file_name()
                .map_or(a.clone(), |n| n.to_string_lossy().into_owned())
        })
        .take(8)
        .collect::<Vec<_>>()
        .join(" ");
    who.truncate(200);
    let lock = super::arm_lock::acquire(
        &super::arm_lock::lock_dir(&cfg.robot.lock_dir),
        &cfg.robot.ur_rtde.host,
        &who,
    )?;
    tracing::info!("this process owns the arm: {}", lock.path.display());
    Ok(lock)
}

#[cfg(feature = "ur-rtde")]
fn ur(
    cfg: &PleuraConfig,
    fake: Option<(pleura_robot::fake_ur::FakeUr, pleura_robot::sim::FaultPlan)>,
    lock: super::arm_lock::ArmLock,
) -> Result<Driver, String> {
    let mut robot =
        pleura_robot::ur_rtde::UrRtdeRobot::new(cfg.robot.ur_rtde.clone(), cfg.robot.checks)
            .map_err(|e| e.to_string())?;
    robot
        .connect()
        .map_err(|e| format!("connecting to {}: {e}", cfg.robot.ur_rtde.host))?;
    robot.activate().map_err(|e| format!("activating: {e}"))?;
    Ok(Driver::Ur {
        robot,
        fake,
        _lock: lock,
    })
}

/// Start the motion thread on `driver`.
pub fn spawn(
    cfg: &PleuraConfig,
    driver: Driver,
    last: Option<pleura::motion::resume::LastApproach>,
    events: mpsc::Sender<MotionMsg>,
) -> Result<MotionHandle, String> {
    let envelope = Envelope::new(cfg.motion.envelope).map_err(|e| e.to_string())?;
    let exec = Executor::new(
        envelope,
        cfg.motion.approach,
        cfg.robot.checks.stop_decel_mps2,
    )?;
    let core = MotionLoop::new(exec, cfg.motion.park, cfg.robot.payload);
    let (tx, rx) = sync_channel(QUEUE);
    let signal = Signal::new();
    let cycles = Arc::new(AtomicU64::new(0));
    let (s2, c2) = (signal.clone(), cycles.clone());
    let join = std::thread::Builder::new()
        .name("pleura-motion".into())
        .spawn(move || {
            let mut t = Thread {
                driver,
                core,
                events,
                signal: s2,
                out: Vec::new(),
            };
            t.run(last, &rx, &c2);
        })
        .map_err(|e| format!("cannot start the motion thread: {e}"))?;
    let _ = signal.thread.set(join.thread().clone());
    // A STOP pressed before the thread was known is seen at its first
    // cycle (it reads the signal first).
    Ok(MotionHandle {
        tx,
        signal,
        cycles,
        join: Some(join),
    })
}

/// The thread's state.
struct Thread {
    driver: Driver,
    core: MotionLoop,
    events: mpsc::Sender<MotionMsg>,
    signal: Arc<Signal>,
    out: Vec<MotionMsg>,
}

impl Thread {
    /// Hand the messages to the session task; if it cannot take one, the
    /// arm is stopped.
    fn deliver(&mut self) {
        let mut lost = false;
        for m in self.out.drain(..) {
            lost |= self.events.try_send(m).is_err();
        }
        if lost {
            tracing::error!(
                "the session task cannot take the motion thread's messages: stopping the arm"
            );
            self.core.unwatched(&mut self.driver, &mut self.out);
            for m in self.out.drain(..) {
                let _ = self.events.try_send(m);
            }
        }
    }

    fn signal(&mut self) {
        let (e, h) = self.signal.read();
        self.core.signal(&mut self.driver, e, h, &mut self.out);
    }

    fn run(
        &mut self,
        last: Option<pleura::motion::resume::LastApproach>,
        rx: &Receiver<MotionCmd>,
        cycles: &AtomicU64,
    ) {
        self.core.start(&mut self.driver, last, &mut self.out);
        let period = Duration::from_secs_f64(self.driver.robot().cycle_s());
        let mut next = Instant::now() + period;
        loop {
            // STOP first, before any queued command; then the commands,
            // each against the epoch as it runs.
            self.signal();
            loop {
                match rx.try_recv() {
                    Ok(cmd) => {
                        self.signal();
                        let (e, _) = self.signal.read();
                        self.core.command(&mut self.driver, cmd, e, &mut self.out);
                    }
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => {
                        let (e, _) = self.signal.read();
                        self.core
                            .command(&mut self.driver, MotionCmd::Shutdown, e, &mut self.out);
                        break;
                    }
                }
            }
            self.deliver();
            if self.core.done() {
                if self.driver.robot().lifecycle() != Lifecycle::Finalized {
                    self.driver.robot().shutdown();
                }
                return;
            }
            // Pace to the control cycle. A STOP wakes the wait and is acted
            // on at once; the wait then goes on to the cycle boundary, so
            // however many come the arm is read every cycle.
            loop {
                let (e, _) = self.signal.read();
                if e > self.core.acted_epoch() {
                    self.signal();
                    self.deliver();
                }
                match next.checked_duration_since(Instant::now()) {
                    Some(w) if !w.is_zero() => std::thread::park_timeout(w),
                    _ => break,
                }
            }
            let now = Instant::now();
            next = if next + period > now {
                next + period
            } else {
                now + period
            };
            self.core.cycle(&mut self.driver, &mut self.out);
            cycles.store(self.core.cycles(), Ordering::SeqCst);
            self.deliver();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A STOP bumps the epoch once per press and wakes the thread's wait
    /// at once; a halt is a stop epoch marked as a halt.
    #[test]
    fn the_signal_counts_presses_and_wakes_the_thread() {
        let s = Signal::new();
        let (tx, rx) = std::sync::mpsc::channel();
        let s2 = s.clone();
        let t = std::thread::spawn(move || {
            // Wait "a minute" for the epoch to move.
            let until = Instant::now() + Duration::from_secs(60);
            while s2.read().0 == 0 && Instant::now() < until {
                std::thread::park_timeout(until - Instant::now());
            }
            let _ = tx.send(s2.read());
        });
        let _ = s.thread.set(t.thread().clone());
        assert!(rx.recv_timeout(Duration::from_millis(200)).is_err());
        assert_eq!(s.stop(), 1);
        let seen = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the wait did not end at STOP");
        assert_eq!(seen, (1, 0));
        t.join().expect("join");
        assert_eq!(s.halt(), 2);
        assert_eq!(s.read(), (2, 2));
        assert_eq!(s.stop(), 3);
        assert_eq!(s.read(), (3, 2));
    }
}
