//! The cell on simulated time: the hub's and the motion loop's real logic
//! (`pleura::coord`), the simulated arm, models of the journal's writer,
//! the blocking jobs, the channels between them and the STOP signal — the
//! daemon's parts, each turn of each taken in an order a seeded scheduler
//! draws. Time moves in control cycles of 2 ms; within one, the hub, the
//! journal, the jobs and the operator act in a drawn order around the
//! motion thread's turn.

use std::collections::VecDeque;

use pleura::config::PleuraConfig;
use pleura::coord::hub::{
    Captured, Commit, Hub, HubConfig, Job, JobResult, JournalState, Ports, Then,
};
use pleura::coord::motion::{Arm, MotionCmd, MotionLoop, MotionMsg};
use pleura::motion::envelope::Envelope;
use pleura::motion::executor::Executor;
use pleura::motion::plan::TargetFix;
use pleura::protocol::Command;
use pleura::session::{Session, SessionLimits};
use pleura::synth::rng::Rng;
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::{SimConfig, SimRobot};
use pleura_robot::{
    Lifecycle, Payload, Robot, RobotError, RobotState, ValidatedContact, ValidatedMove,
};
use serde_json::Value;

use super::fixture;

/// The control cycle (s).
pub const CYCLE_S: f64 = 0.002;
/// Wall time at the simulation's start (s since the Unix epoch).
pub const T0: f64 = 1.8e9;
/// The queues' bounds, as the daemon's.
const HUB_QUEUE: usize = 64;
const MOTION_QUEUE: usize = 4;
const MOTION_OUT: usize = 1024;
const JOURNAL_HIGH_WATER: usize = 3840;

/// A command that reached the driver, and when.
#[derive(Debug, Clone)]
pub struct Sent {
    pub step: u64,
    pub what: SentKind,
    /// The approach it belongs to, as the motion loop reported it.
    pub approach: Option<u64>,
    /// Matched with its report.
    pub labelled: bool,
}

#[derive(Debug, Clone)]
pub enum SentKind {
    Linear(ValidatedMove),
    Contact(ValidatedContact),
    Stop,
    Halt,
    ZeroFt,
}

/// A sensor fault the simulated arm's readings carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sensor {
    None,
    /// The force reads NaN for this many reads.
    NanForce(u32),
    /// The force reads this much more for this many reads (N).
    Spike(f64, u32),
}

/// The simulated arm, recording what reaches it.
pub struct SimArm {
    pub robot: Probe,
    /// The chest the last approach was given (point, unit normal).
    pub patient: Option<([f64; 3], [f64; 3])>,
}

/// The driver the motion loop holds: the simulator, its readings touched
/// by the sensor fault, every command logged.
pub struct Probe {
    pub sim: SimRobot,
    pub sensor: Sensor,
    pub sent: Vec<Sent>,
    pub step: u64,
    /// The patient's chest: a disc of skin at each localized target (its
    /// point and outward normal), 5 cm in radius — one body, not a plane
    /// that jumps with each approach (a plane through the next target
    /// could lie above where the arm rests).
    pub chest: Vec<([f64; 3], [f64; 3])>,
}

/// A disc of the chest reaches this far from its target (m).
const DISC_M: f64 = 0.05;

impl Probe {
    /// The skin under the tool: the disc it is over, if any.
    pub fn skin(&self) -> Option<ContactModel> {
        let t = self.sim.tcp_pose();
        self.chest.iter().find_map(|(p, n)| {
            let d = [t[0] - p[0], t[1] - p[1], t[2] - p[2]];
            let along = d[0] * n[0] + d[1] * n[1] + d[2] * n[2];
            let lateral = (0..3)
                .map(|i| (d[i] - along * n[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            (lateral <= DISC_M).then_some(ContactModel {
                surface_point: *p,
                normal: *n,
                stiffness_n_per_m: 25_000.0,
            })
        })
    }
}

impl Probe {
    fn log(&mut self, what: SentKind) {
        self.sent.push(Sent {
            step: self.step,
            what,
            approach: None,
            labelled: false,
        });
    }
}

impl Robot for Probe {
    fn name(&self) -> &'static str {
        "sim-probe"
    }
    fn lifecycle(&self) -> Lifecycle {
        self.sim.lifecycle()
    }
    fn connect(&mut self) -> Result<(), RobotError> {
        self.sim.connect()
    }
    fn activate(&mut self) -> Result<(), RobotError> {
        self.sim.activate()
    }
    fn deactivate(&mut self) -> Result<(), RobotError> {
        self.sim.deactivate()
    }
    fn shutdown(&mut self) {
        self.sim.shutdown();
    }
    fn cycle_s(&self) -> f64 {
        self.sim.cycle_s()
    }
    fn read_state(&mut self) -> Result<RobotState, RobotError> {
        let skin = self.skin();
        self.sim
            .set_patient(skin)
            .map_err(|e| RobotError::Config(e.to_string()))?;
        let mut s = self.sim.read_state()?;
        match &mut self.sensor {
            Sensor::None => {}
            Sensor::NanForce(n) => {
                s.tcp_force[2] = f64::NAN;
                *n -= 1;
                if *n == 0 {
                    self.sensor = Sensor::None;
                }
            }
            Sensor::Spike(f, n) => {
                s.tcp_force[2] += *f;
                *n -= 1;
                if *n == 0 {
                    self.sensor = Sensor::None;
                }
            }
        }
        Ok(s)
    }
    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.sim.start_linear(m)?;
        self.log(SentKind::Linear(*m));
        Ok(())
    }
    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.sim.start_guarded_linear(m)?;
        self.log(SentKind::Linear(*m));
        Ok(())
    }
    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError> {
        self.sim.start_contact(c)?;
        self.log(SentKind::Contact(*c));
        Ok(())
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        self.sim.stop()?;
        self.log(SentKind::Stop);
        Ok(())
    }
    fn halt(&mut self) -> Result<(), RobotError> {
        self.sim.halt()?;
        self.log(SentKind::Halt);
        Ok(())
    }
    fn zero_ft_sensor(&mut self) -> Result<(), RobotError> {
        self.sim.zero_ft_sensor()?;
        self.log(SentKind::ZeroFt);
        Ok(())
    }
    fn set_payload(&mut self, p: &Payload) -> Result<(), RobotError> {
        self.sim.set_payload(p)
    }
}

impl Arm for SimArm {
    fn robot(&mut self) -> &mut dyn Robot {
        &mut self.robot
    }
    fn place_patient(&mut self, fix: &TargetFix) -> Result<(), String> {
        let n = fix.normal_in_base.normalize();
        let p = fix.position_in_base;
        self.patient = Some(([p.x, p.y, p.z], [n.x, n.y, n.z]));
        Ok(())
    }
}

/// A reply slot: the number of the request it answers.
pub type ReplyTo = u64;

/// A reply as a client receives it.
#[derive(Debug, Clone)]
pub struct Delivered {
    pub request: ReplyTo,
    pub value: Value,
    /// It waited for its record's commit (else: sent at once).
    pub journaled: bool,
    pub step: u64,
}

/// A record waiting for the journal's writer.
type Record = (String, Value, Then<ReplyTo>);

/// What the hub's logic drives, modelled.
#[derive(Default)]
pub struct SimPorts {
    pub step: u64,
    pub journal_q: VecDeque<Record>,
    /// The writer fails every batch from now on (a full disk).
    pub journal_broken: bool,
    pub journal_failed: Option<String>,
    /// The journal's file system is below its free-space floor.
    pub disk_low: bool,
    /// Whether it was when the hub handled each request.
    pub disk_low_at: std::collections::HashMap<ReplyTo, bool>,
    /// Committed `approach` records: (approach, the commands' poses).
    pub plans: Vec<(u64, Vec<[f64; 6]>, u64)>,
    pub delivered: Vec<Delivered>,
    pub commits: VecDeque<(Commit, Result<(), String>)>,
    pub jobs: Vec<(u64, Job, f64)>,
    pub next_job_s: f64,
    pub motion_q: VecDeque<MotionCmd>,
    pub epoch: u64,
    pub halt: u64,
    /// The fast path told the hub (the daemon's `Notify`).
    pub notify: bool,
    /// When the hub sent each approach or recovery (approach, step).
    pub issued: Vec<(u64, u64)>,
    pub rng_delay: Option<Rng>,
}

impl Ports for SimPorts {
    type Reply = ReplyTo;
    fn journal(&mut self, kind: &str, body: Value, then: Then<ReplyTo>) {
        self.journal_q.push_back((kind.to_owned(), body, then));
    }
    fn journal_state(&self) -> JournalState {
        match &self.journal_failed {
            Some(e) => JournalState::Failed(e.clone()),
            None if self.disk_low => JournalState::DiskLow("below min_free_mb (injected)".into()),
            None if self.journal_q.len() >= JOURNAL_HIGH_WATER => JournalState::Backlogged,
            None => JournalState::Ok,
        }
    }
    fn reply_now(&mut self, to: ReplyTo, v: Value) {
        self.delivered.push(Delivered {
            request: to,
            value: v,
            journaled: false,
            step: self.step,
        });
    }
    fn broadcast(&mut self, _event: &Value) {}
    fn job(&mut self, id: u64, job: Job) {
        let rng = self.rng_delay.as_mut().expect("a delay generator");
        let d = match &job {
            Job::Capture { .. } | Job::CaptureForLocalization { .. } => rng.uniform(0.03, 0.2),
            Job::Localize { .. } => rng.uniform(0.04, 0.3),
            Job::CheckPatient { .. } => rng.uniform(0.02, 0.2),
            Job::CheckImages { .. } => rng.uniform(0.01, 0.05),
        };
        self.jobs.push((id, job, self.next_job_s + d));
    }
    fn motion(&mut self, cmd: MotionCmd) -> Result<(), String> {
        if let MotionCmd::Approach { approach, .. } | MotionCmd::Recover { approach, .. } = &cmd {
            self.issued.push((*approach, self.step));
        }
        if self.motion_q.len() >= MOTION_QUEUE {
            return Err("the motion thread is busy".into());
        }
        self.motion_q.push_back(cmd);
        Ok(())
    }
    fn stop(&mut self) -> u64 {
        self.epoch += 1;
        self.notify = true;
        self.epoch
    }
    fn halt(&mut self) -> u64 {
        self.epoch += 1;
        self.halt = self.epoch;
        self.notify = true;
        self.epoch
    }
    fn decorate_status(&self, _v: &mut Value) {}
}

/// What reaches the hub's request queue.
pub enum HubIn {
    Request {
        command: Command,
        reply: ReplyTo,
        stop_epoch: Option<u64>,
    },
    Job {
        id: u64,
        result: JobResult,
    },
}

/// The faults a seed injects into the world (the arm's are on the arm).
#[derive(Debug, Default, Clone)]
pub struct Faults {
    /// Captures fail while this many remain.
    pub camera_lost: u32,
    /// The next localization's pose estimate times out.
    pub pose_timeout: bool,
    /// The patient checks report a move of this much (m) while > 0 remain.
    pub patient_moves: u32,
}

/// How the motion loop is driven: as the daemon does, or with one of
/// 8c6cbe5's two faults put back — the mutations the simulation must
/// catch (`tests/cell_sim/main.rs`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loop {
    Daemon,
    /// 8c6cbe5's motion thread: commands never checked against the STOP
    /// epoch (a STOP on a resting arm is spent; the approach queued behind
    /// it runs) and begun at once, their record not waited for.
    Main8c6cbe5,
    /// Only the second of those: a plan begun at once.
    NoCommitWait,
}

/// The whole cell.
pub struct World {
    pub rng: Rng,
    pub step: u64,
    pub cycles: u64,
    pub hub: Hub<SimPorts>,
    pub ports: SimPorts,
    pub motion: MotionLoop,
    pub arm: SimArm,
    pub hub_q: VecDeque<HubIn>,
    pub motion_out: VecDeque<MotionMsg>,
    pub faults: Faults,
    pub mode: Loop,
    /// The motion loop ended (shutdown done).
    pub motion_ended: bool,
    /// The shutdown was handed to the motion loop.
    pub shutdown_sent: bool,
    /// Every motion message the hub got (the late-`finished` fault
    /// replays one).
    pub finished_seen: Vec<MotionMsg>,
    pub single_view: Option<String>,
    next_tick_s: f64,
    pub cfg: PleuraConfig,
    /// Every turn's message, when a seed is replayed alone.
    pub log: Option<Vec<String>>,
    /// A command reached the arm without the motion loop's report of it.
    pub unreported: Option<String>,
}

/// The configuration the simulation runs: the daemon's defaults, with a
/// short hold and a faster (still valid) search so each seed covers more.
pub fn config() -> PleuraConfig {
    let mut c = PleuraConfig::default();
    c.motion.approach.hold_s = 0.2;
    c.motion.envelope.approach_speed_mps = 0.03;
    c.robot.sim = SimConfig {
        cycle_s: CYCLE_S,
        ..SimConfig::default()
    };
    c
}

impl World {
    pub fn new(seed: u64, mode: Loop) -> Self {
        let cfg = config();
        let mut rng = Rng::new(&[0xce11, seed]);
        let env = Envelope::new(cfg.motion.envelope).expect("envelope");
        let exec = Executor::new(env, cfg.motion.approach, cfg.robot.checks.stop_decel_mps2)
            .expect("executor");
        let mut motion = MotionLoop::new(exec, cfg.motion.park, cfg.robot.payload);
        let mut sim = SimRobot::new(cfg.robot.sim.clone(), cfg.robot.checks).expect("sim");
        sim.connect().expect("connect");
        sim.activate().expect("activate");
        let mut arm = SimArm {
            robot: Probe {
                sim,
                sensor: Sensor::None,
                sent: Vec::new(),
                step: 0,
                chest: fixture::template()
                    .targets
                    .values()
                    .filter_map(|r| r.as_ref().ok())
                    .map(|f| {
                        let n = f.normal_in_base.normalize();
                        let p = f.position_in_base;
                        ([p.x, p.y, p.z], [n.x, n.y, n.z])
                    })
                    .collect(),
            },
            patient: None,
        };
        let mut out = Vec::new();
        motion.armed(&mut arm, &mut out);
        let hub = Hub::new(
            Session::new(SessionLimits {
                max_localization_age_s: cfg.motion.approach.max_localization_age_s,
                max_displacement_m: cfg.daemon.max_displacement_m,
            }),
            HubConfig {
                max_displacement_m: cfg.daemon.max_displacement_m,
                park_pose: cfg.motion.park.pose,
            },
        );
        let single_view = rng
            .chance(0.5)
            .then(|| ["T2", "T4", "T1L"][(rng.next_u64() % 3) as usize].to_owned());
        let ports = SimPorts {
            rng_delay: Some(Rng::new(&[0xde1a, seed])),
            ..SimPorts::default()
        };
        let mut w = Self {
            rng,
            step: 0,
            cycles: 0,
            hub,
            ports,
            motion,
            arm,
            hub_q: VecDeque::new(),
            motion_out: VecDeque::new(),
            faults: Faults::default(),
            mode,
            motion_ended: false,
            shutdown_sent: false,
            finished_seen: Vec::new(),
            single_view,
            next_tick_s: 0.1,
            cfg,
            log: None,
            unreported: None,
        };
        // The arming's commands (the force sensor zeroed) are reported too.
        w.label(&out);
        w.motion_out = out.into();
        w
    }

    fn note(&mut self, what: impl FnOnce() -> String) {
        if self.log.is_some() {
            let line = format!("{:8.3} s step {} {}", self.now_s(), self.step, what());
            if let Some(l) = self.log.as_mut() {
                l.push(line);
            }
        }
    }

    /// Simulated time (s since the start).
    pub fn now_s(&self) -> f64 {
        self.cycles as f64 * CYCLE_S
    }

    pub fn wall_s(&self) -> f64 {
        T0 + self.now_s()
    }

    fn next_step(&mut self) {
        self.step += 1;
        self.ports.step = self.step;
        self.arm.robot.step = self.step;
    }

    /// An operator's request through the server: a STOP or halt bumps the
    /// epoch at once (the fast path) and the hub hears of it; then the
    /// request is queued (a STOP is never refused for a full queue: it was
    /// acted on).
    pub fn submit(&mut self, command: Command, reply: ReplyTo) -> bool {
        self.next_step();
        let stop_epoch = match command {
            Command::Stop {} => Some(self.ports.stop()),
            Command::Halt {} => Some(self.ports.halt()),
            _ => None,
        };
        if self.hub_q.len() >= HUB_QUEUE {
            if stop_epoch.is_some() {
                self.ports.delivered.push(Delivered {
                    request: reply,
                    value: serde_json::json!({"ok": true, "note": "the arm was stopped; the session is busy"}),
                    journaled: false,
                    step: self.step,
                });
                return true;
            }
            return false; // back-pressure: the client waits (not sent)
        }
        self.hub_q.push_back(HubIn::Request {
            command,
            reply,
            stop_epoch,
        });
        true
    }

    /// One of the hub's turns: the STOP signal first when it is up, else
    /// one message from a queue drawn among those not empty.
    pub fn hub_turn(&mut self) -> bool {
        self.next_step();
        let now = self.wall_s();
        if self.ports.notify {
            let (e, h) = (self.ports.epoch, self.ports.halt);
            self.note(|| format!("hub <- stop signal {e} (halt {h})"));
            self.ports.notify = false;
            let (e, h) = (self.ports.epoch, self.ports.halt);
            let halt = h == e && h > 0;
            self.hub.stop_signal(&mut self.ports, e, halt, now);
            return true;
        }
        let ready: Vec<u8> = [
            (!self.motion_out.is_empty()).then_some(0),
            (!self.ports.commits.is_empty()).then_some(1),
            (!self.hub_q.is_empty()).then_some(2),
        ]
        .into_iter()
        .flatten()
        .collect();
        if ready.is_empty() {
            return false;
        }
        match ready[(self.rng.next_u64() % ready.len() as u64) as usize] {
            0 => {
                let m = self.motion_out.pop_front().expect("ready");
                if !matches!(
                    m,
                    MotionMsg::Alive { .. } | MotionMsg::Tcp { .. } | MotionMsg::Force { .. }
                ) {
                    self.note(|| format!("hub <- motion {m:?}"));
                }
                if let MotionMsg::Event {
                    event: pleura::motion::events::Event::Finished(_),
                    ..
                } = &m
                {
                    self.finished_seen.push(m.clone());
                }
                self.hub.motion_msg(&mut self.ports, m, now);
            }
            1 => {
                let (c, r) = self.ports.commits.pop_front().expect("ready");
                self.note(|| format!("hub <- commit {c:?} {r:?}"));
                self.hub.committed(&mut self.ports, c, r, now);
            }
            _ => match self.hub_q.pop_front().expect("ready") {
                HubIn::Request {
                    command,
                    reply,
                    stop_epoch,
                } => {
                    self.note(|| {
                        format!("hub <- request #{reply} {command:?} epoch {stop_epoch:?}")
                    });
                    self.ports.disk_low_at.insert(reply, self.ports.disk_low);
                    self.hub
                        .request(&mut self.ports, &command, reply, stop_epoch, now);
                }
                HubIn::Job { id, result } => {
                    self.note(|| {
                        format!("hub <- job {id} {result:?}")
                            .chars()
                            .take(300)
                            .collect()
                    });
                    self.hub.job_done(&mut self.ports, id, result, now);
                }
            },
        }
        let st = format!("{:?}", self.hub.session().state());
        self.note(|| format!("   session {st}"));
        if self.hub.exiting && !self.shutdown_sent {
            // The shell hands the shutdown to the motion thread.
            self.shutdown_sent = true;
            self.ports.motion_q.push_back(MotionCmd::Shutdown);
        }
        true
    }

    /// The journal's writer: one batch, committed (or failed).
    pub fn journal_turn(&mut self) {
        if self.ports.journal_q.is_empty() {
            return;
        }
        self.next_step();
        let n = 1 + (self.rng.next_u64() % 256) as usize;
        let n = n.min(self.ports.journal_q.len());
        let fail = self.ports.journal_broken;
        if fail && self.ports.journal_failed.is_none() {
            self.ports.journal_failed = Some("database or disk is full (injected)".into());
        }
        for _ in 0..n {
            let (kind, body, then) = self.ports.journal_q.pop_front().expect("n ≤ len");
            if !fail && kind == "approach" {
                let a = body["approach"].as_u64().unwrap_or(0);
                let poses = body["commands"]
                    .as_array()
                    .map(|c| {
                        c.iter()
                            .filter_map(|c| {
                                serde_json::from_value::<[f64; 6]>(c["pose"].clone()).ok()
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                self.ports.plans.push((a, poses, self.step));
            }
            match then {
                Then::Nothing => {}
                Then::Reply(to, v) => {
                    let value = if fail {
                        pleura::coord::hub::error(
                            "journal_unavailable",
                            "the record could not be written",
                        )
                    } else {
                        v
                    };
                    self.ports.delivered.push(Delivered {
                        request: to,
                        value,
                        journaled: !fail,
                        step: self.step,
                    });
                }
                Then::Commit(c) => self.ports.commits.push_back((
                    c,
                    if fail {
                        Err("the record could not be written".into())
                    } else {
                        Ok(())
                    },
                )),
            }
        }
    }

    /// Jobs whose time has come deliver their results.
    pub fn jobs_turn(&mut self) {
        self.ports.next_job_s = self.now_s();
        let now = self.now_s();
        let due: Vec<usize> = (0..self.ports.jobs.len())
            .filter(|&i| self.ports.jobs[i].2 <= now)
            .collect();
        let Some(&i) = due.first() else {
            return;
        };
        self.next_step();
        let (id, job, _) = self.ports.jobs.remove(i);
        let result = match job {
            Job::Capture { .. } | Job::CaptureForLocalization { .. } => {
                if self.faults.camera_lost > 0 {
                    self.faults.camera_lost -= 1;
                    JobResult::Captured(Err("camera cam1: no frame within 1.8 s (injected)".into()))
                } else {
                    JobResult::Captured(Ok(Captured {
                        at_s: self.wall_s(),
                        views: vec!["cam0".into(), "cam1".into()],
                    }))
                }
            }
            Job::Localize { id: lid, .. } => {
                if std::mem::take(&mut self.faults.pose_timeout) {
                    JobResult::Localized(Err(
                        "the pose worker did not answer within 2 s (injected)".into(),
                    ))
                } else {
                    // Captured a moment before now.
                    let at = self.wall_s() - 0.05;
                    JobResult::Localized(Ok(Box::new(fixture::localized(
                        &lid,
                        at,
                        self.single_view.as_deref(),
                    ))))
                }
            }
            Job::CheckPatient { .. } => {
                if self.faults.camera_lost > 0 {
                    self.faults.camera_lost -= 1;
                    JobResult::PatientChecked(Err("camera cam0 vanished (injected)".into()))
                } else if self.faults.patient_moves > 0 {
                    self.faults.patient_moves -= 1;
                    JobResult::PatientChecked(Ok(0.02))
                } else {
                    JobResult::PatientChecked(Ok(self.rng.uniform(0.0, 0.004)))
                }
            }
            Job::CheckImages { .. } => {
                JobResult::CheckImages(Ok(vec!["cam0_depth_on_color.png".into()]))
            }
        };
        self.hub_q.push_back(HubIn::Job { id, result });
    }

    /// Each command that reached the arm in this step is matched, in
    /// order, with the motion loop's report of it (which says the approach
    /// it belongs to); one that is not reported, or reported otherwise, is
    /// a broken invariant (c): it would not be journaled.
    fn label(&mut self, out: &[MotionMsg]) {
        let mut reports = out.iter().filter_map(|m| match m {
            MotionMsg::Commanded { approach, record } => Some((*approach, record)),
            _ => None,
        });
        for s in self.arm.robot.sent.iter_mut().filter(|s| !s.labelled) {
            s.labelled = true;
            let Some((approach, r)) = reports.next() else {
                self.unreported
                    .get_or_insert(format!("{:?} at step {}", s.what, s.step));
                continue;
            };
            let same = match &s.what {
                SentKind::Linear(m) => r.command == "linear" && r.pose == Some(m.target_pose6()),
                SentKind::Contact(c) => r.command == "contact" && r.pose == Some(c.deepest_pose6()),
                SentKind::Stop => r.command == "stop",
                SentKind::Halt => r.command == "halt",
                SentKind::ZeroFt => r.command == "zero_ft_sensor",
            };
            if !same {
                self.unreported
                    .get_or_insert(format!("{:?} reported as {r:?}", s.what));
            }
            s.approach = approach;
        }
    }

    fn deliver_motion(&mut self, out: Vec<MotionMsg>) {
        self.label(&out);
        let mut lost = false;
        for m in out {
            if self.motion_out.len() >= MOTION_OUT {
                lost = true;
            } else {
                self.motion_out.push_back(m);
            }
        }
        if lost {
            let mut again = Vec::new();
            self.motion.unwatched(&mut self.arm, &mut again);
            for m in again {
                if self.motion_out.len() < MOTION_OUT {
                    self.motion_out.push_back(m);
                }
            }
        }
    }

    fn signal(&mut self, out: &mut Vec<MotionMsg>) {
        let (e, h) = (self.ports.epoch, self.ports.halt);
        self.motion.signal(&mut self.arm, e, h, out);
    }

    /// The motion thread's top of its loop: the signal, then every queued
    /// command (each against the epoch as it runs). The legacy loop
    /// checks no epoch and begins a plan at once.
    pub fn motion_top(&mut self) {
        if self.motion_ended {
            return;
        }
        self.next_step();
        let mut out = Vec::new();
        self.signal(&mut out);
        while let Some(cmd) = self.ports.motion_q.pop_front() {
            self.note(|| format!("motion <- {cmd:?}").chars().take(200).collect());
            self.signal(&mut out);
            match self.mode {
                Loop::Daemon => {
                    let e = self.ports.epoch;
                    self.motion.command(&mut self.arm, cmd, e, &mut out);
                }
                Loop::Main8c6cbe5 | Loop::NoCommitWait => self.mutant_command(cmd, &mut out),
            }
        }
        self.deliver_motion(out);
    }

    fn mutant_command(&mut self, cmd: MotionCmd, out: &mut Vec<MotionMsg>) {
        let cmd = if self.mode == Loop::Main8c6cbe5 {
            let e = u64::MAX;
            match cmd {
                MotionCmd::Approach {
                    approach,
                    fix,
                    now_s,
                    ..
                } => MotionCmd::Approach {
                    approach,
                    fix,
                    now_s,
                    epoch: e,
                },
                MotionCmd::Go { approach, .. } => MotionCmd::Go { approach, epoch: e },
                MotionCmd::Abort { approach, .. } => MotionCmd::Abort { approach, epoch: e },
                MotionCmd::Recover { approach, .. } => MotionCmd::Recover { approach, epoch: e },
                c => c,
            }
        } else {
            cmd
        };
        self.legacy_command(cmd, out);
    }

    fn legacy_command(&mut self, cmd: MotionCmd, out: &mut Vec<MotionMsg>) {
        if matches!(cmd, MotionCmd::Go { .. }) {
            return; // begun already
        }
        let e = if self.mode == Loop::Main8c6cbe5 {
            0
        } else {
            self.ports.epoch
        };
        let mut mine = Vec::new();
        self.motion.command(&mut self.arm, cmd, e, &mut mine);
        let go: Vec<u64> = mine
            .iter()
            .filter_map(|m| match m {
                MotionMsg::Planned { approach, .. } => Some(*approach),
                _ => None,
            })
            .collect();
        out.extend(mine);
        for approach in go {
            let epoch = if self.mode == Loop::Main8c6cbe5 {
                u64::MAX
            } else {
                self.ports.epoch
            };
            self.motion
                .command(&mut self.arm, MotionCmd::Go { approach, epoch }, 0, out);
        }
    }

    /// The end of a control cycle: the motion thread wakes (a STOP during
    /// its wait was acted on at once), reads the arm, steps, sends.
    pub fn motion_cycle(&mut self) {
        self.cycles += 1;
        if self.motion_ended {
            return;
        }
        self.next_step();
        let mut out = Vec::new();
        self.signal(&mut out);
        self.motion.cycle(&mut self.arm, &mut out);
        self.deliver_motion(out);
        if self.motion.done() {
            self.motion_ended = true;
        }
    }

    /// The hub's periodic tick (100 ms).
    pub fn maybe_tick(&mut self) {
        if self.now_s() >= self.next_tick_s {
            self.next_tick_s += 0.1;
            self.next_step();
            let now = self.wall_s();
            self.hub.tick(&mut self.ports, now);
        }
    }

    /// Nothing is in flight anywhere: no message, no record, no job, no
    /// command, no run, no plan, no STOP waiting for its reply.
    pub fn quiet(&self) -> bool {
        self.hub_q.is_empty()
            && self.motion_out.is_empty()
            && self.ports.motion_q.is_empty()
            && self.ports.journal_q.is_empty()
            && self.ports.commits.is_empty()
            && self.ports.jobs.is_empty()
            && !self.ports.notify
            && self.motion.running().is_none()
            && self.motion.planned().is_none()
            && matches!(
                self.motion.executor().phase(),
                pleura::motion::events::Phase::Idle | pleura::motion::events::Phase::Faulted
            )
            && self.hub.stops_waiting() == 0
    }

    /// What keeps it from being quiet (for a failure's message).
    pub fn busy(&self) -> String {
        format!(
            "hub {} motion-in {} motion-out {} journal {} commits {} jobs {} notify {} running {:?} planned {:?} phase {:?} stops-waiting {} session {:?} outstanding {:?} exiting {} motion-ended {}",
            self.hub_q.len(),
            self.ports.motion_q.len(),
            self.motion_out.len(),
            self.ports.journal_q.len(),
            self.ports.commits.len(),
            self.ports.jobs.len(),
            self.ports.notify,
            self.motion.running(),
            self.motion.planned(),
            self.motion.executor().phase(),
            self.hub.stops_waiting(),
            self.hub.session().state(),
            self.hub.session().outstanding_approach(),
            self.hub.exiting,
            self.motion_ended,
        )
    }

    /// The arm's state, read without a cycle passing.
    pub fn tcp(&self) -> [f64; 6] {
        self.arm.robot.sim.tcp_pose()
    }
}
