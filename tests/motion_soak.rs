//! A randomized soak of the motion stack, bounded and seeded: random
//! targets, envelope and approach configurations, injected faults and
//! operator inputs, on the simulator (many runs) and through the real
//! ur_rtde against the fake controller (a few). Two oracles, both a plain
//! restatement of the limits that shares no code with the envelope:
//! - **below the driver**, on the paths the arm itself executed (the
//!   simulator's and the fake controller's record, from where the tool
//!   actually was): inside the workspace (sampled densely), within the
//!   speed and acceleration limits, and near the skin — within the
//!   stand-off of the target — the probe in the cone about −normal, not
//!   turning, moving only along the normal, at the approach speed inward
//!   and the retract speed outward; nothing below the skin but a contact
//!   search, along −normal, no deeper than the plan's depth nor longer
//!   than the envelope's travel, its force limit within the envelope's.
//!   A driver that computes its own contact end point is caught here;
//! - **between the state machine and the driver**: every command and every
//!   pose the arm reports.
//!
//! Asserted besides: every run ends (no hang: the runner is bounded and
//! each run's time is measured), every fault latched with a typed reason
//! that names what was injected.
#![allow(clippy::doc_markdown)]

mod common;

use std::time::{Duration, Instant};

use nalgebra::{Point3, Vector3};
use pleura::geometry::rotation::frame_from_z_and_x_hint;
use pleura::motion::envelope::{Envelope, EnvelopeConfig};
use pleura::motion::events::{MotionError, MotionFault, OperatorInput, Outcome};
use pleura::motion::executor::Executor;
use pleura::motion::plan::{ApproachConfig, TargetFix};
use pleura::synth::rng::Rng;
use pleura_robot::checks::MotionChecks;
use pleura_robot::motion::ContactModel;
use pleura_robot::sim::{FaultPlan, SimConfig, SimRobot, StopFault};
use pleura_robot::{
    Lifecycle, Pose6, Robot, RobotError, RobotState, SafetyMode, ValidatedContact, ValidatedMove,
};

/// The limits, restated plainly.
fn inside(cfg: &EnvelopeConfig, p: [f64; 3], tol: f64) -> bool {
    let h = p[2] - cfg.shoulder_height_m;
    (0..3).all(|i| p[i] >= cfg.workspace_min_m[i] - tol && p[i] <= cfg.workspace_max_m[i] + tol)
        && (p[0] * p[0] + p[1] * p[1] + h * h).sqrt() <= cfg.reach_m + tol
        && (p[0] * p[0] + p[1] * p[1]).sqrt() >= cfg.keep_out_m - tol
}

fn path_inside(cfg: &EnvelopeConfig, a: &Pose6, b: &Pose6) -> bool {
    (0..=200).all(|i| {
        let s = f64::from(i) / 200.0;
        inside(
            cfg,
            [
                a[0] + (b[0] - a[0]) * s,
                a[1] + (b[1] - a[1]) * s,
                a[2] + (b[2] - a[2]) * s,
            ],
            1e-9,
        )
    })
}

/// The tool's position and rotation in a pose (rotation vector → matrix).
fn split(p: &Pose6) -> (Vector3<f64>, nalgebra::Rotation3<f64>) {
    (
        Vector3::new(p[0], p[1], p[2]),
        nalgebra::Rotation3::from_scaled_axis(Vector3::new(p[3], p[4], p[5])),
    )
}

/// The angle between two unit vectors (rad).
fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// What the oracle below the driver found, and how much it judged.
#[derive(Default)]
struct Judged {
    bad: Vec<String>,
    paths: usize,
    /// Paths near the skin (the cone, turn and normal checks ran).
    near: usize,
    /// Paths ending below the skin (the contact checks ran).
    below: usize,
}

impl std::ops::AddAssign<&Judged> for Judged {
    fn add_assign(&mut self, j: &Judged) {
        self.paths += j.paths;
        self.near += j.near;
        self.below += j.below;
    }
}

/// The oracle below the driver: every path the arm executed, judged
/// against the target it was planned for.
fn judge_executed(
    cfg: &EnvelopeConfig,
    acfg: &ApproachConfig,
    fix: &TargetFix,
    log: &pleura_robot::motion::ExecutedLog,
) -> Judged {
    /// The limits' own tolerances (the envelope's 1e-3 rad for the contact
    /// axis and the turn near the skin), with room for rounding.
    const AXIS_RAD: f64 = 1e-3 + 1e-7;
    let mut bad = Vec::new();
    let (mut near_paths, mut below_paths) = (0, 0);
    if log.left_out > 0 {
        bad.push(format!("{} paths left out of the record", log.left_out));
    }
    let surface = fix.position_in_base.coords;
    let n = fix.normal_in_base.normalize();
    // Height above the skin's tangent plane at the target, and distance
    // from the target's normal axis.
    let height = |x: &Vector3<f64>| (x - surface).dot(&n);
    let lateral = |x: &Vector3<f64>| {
        let d = x - surface;
        (d - n * d.dot(&n)).norm()
    };
    for (i, e) in log.paths.iter().enumerate() {
        let (a, ra) = split(&e.from);
        let (b, rb) = split(&e.to);
        let what = format!("path {i} ({e:?})");
        if !path_inside(cfg, &e.from, &e.to) {
            bad.push(format!("{what} leaves the envelope"));
        }
        if !e.by_controller {
            if !(e.speed_mps > 0.0 && e.speed_mps <= cfg.max_speed_mps) {
                bad.push(format!("{what}: speed {}", e.speed_mps));
            }
            if !(e.accel_mps2 > 0.0 && e.accel_mps2 <= cfg.max_accel_mps2) {
                bad.push(format!("{what}: acceleration {}", e.accel_mps2));
            }
        }
        let (ha, hb) = (height(&a), height(&b));
        let near =
            ha.min(hb) < acfg.standoff_m - 5e-4 && lateral(&a).max(lateral(&b)) < acfg.standoff_m;
        if near {
            near_paths += 1;
            let turn = (ra.inverse() * rb).angle();
            if turn > AXIS_RAD {
                bad.push(format!("{what}: turns {turn:.2e} rad near the skin"));
            }
            for (end, r) in [("start", &ra), ("end", &rb)] {
                let off = angle(&(r * Vector3::z()), &-n);
                if off > cfg.cone_half_angle_rad + 1e-9 {
                    bad.push(format!(
                        "{what}: the probe {:.2}° off −normal at its {end}",
                        off.to_degrees()
                    ));
                }
            }
            let d = b - a;
            if d.norm() > 1e-6 {
                let inward = hb < ha;
                let off = angle(&d.normalize(), &if inward { -n } else { n });
                if off > AXIS_RAD {
                    bad.push(format!(
                        "{what}: {off:.2e} rad off the normal near the skin"
                    ));
                }
                let limit = if inward {
                    cfg.approach_speed_mps
                } else {
                    cfg.retract_speed_mps
                };
                if !e.by_controller && e.speed_mps > limit {
                    bad.push(format!("{what}: {} m/s near the skin", e.speed_mps));
                }
            }
        }
        if hb < -acfg.max_depth_m - 1e-9 {
            bad.push(format!(
                "{what}: {:.1} mm below the skin, past the plan's {:.1} mm",
                -hb * 1e3,
                acfg.max_depth_m * 1e3
            ));
        }
        if hb < -1e-9 {
            below_paths += 1;
            match e.contact {
                None => bad.push(format!("{what}: below the skin without a contact watch")),
                Some(c) => {
                    if !(c.force_limit_n > 0.0 && c.force_limit_n <= cfg.max_contact_force_n) {
                        bad.push(format!("{what}: contact force limit {}", c.force_limit_n));
                    }
                    if let Some(along) = c.along {
                        let off = angle(&Vector3::from(along).normalize(), &-n);
                        if off > AXIS_RAD {
                            bad.push(format!("{what}: contact watched {off:.2e} rad off −normal"));
                        }
                    }
                    if (b - a).norm() > cfg.max_contact_travel_m + 1e-9 {
                        bad.push(format!("{what}: a contact search of {} m", (b - a).norm()));
                    }
                }
            }
        }
    }
    Judged {
        bad,
        paths: log.paths.len(),
        near: near_paths,
        below: below_paths,
    }
}

/// Checks every command and every reported pose.
struct Oracle<R: Robot> {
    inner: R,
    cfg: EnvelopeConfig,
    violations: Vec<String>,
    commanded: bool,
    /// The largest force the arm reported (N).
    max_force_n: f64,
}

impl<R: Robot> Oracle<R> {
    fn new(inner: R, cfg: EnvelopeConfig) -> Self {
        Self {
            inner,
            cfg,
            violations: Vec::new(),
            commanded: false,
            max_force_n: 0.0,
        }
    }
    fn check(&mut self, what: &str, from: &Pose6, to: &Pose6, speed: f64, limit: f64, accel: f64) {
        self.commanded = true;
        if !path_inside(&self.cfg, from, to) {
            self.violations
                .push(format!("{what} path {from:?} → {to:?} leaves the envelope"));
        }
        if !(speed > 0.0 && speed <= limit && speed <= self.cfg.max_speed_mps) {
            self.violations.push(format!("{what} speed {speed}"));
        }
        if !(accel > 0.0 && accel <= self.cfg.max_accel_mps2) {
            self.violations.push(format!("{what} accel {accel}"));
        }
    }
    fn check_linear(&mut self, m: &ValidatedMove) {
        let limit = match m.kind() {
            pleura::motion::envelope::MoveKind::Transit => self.cfg.transit_speed_mps,
            pleura::motion::envelope::MoveKind::Approach => self.cfg.approach_speed_mps,
            pleura::motion::envelope::MoveKind::Retract => self.cfg.retract_speed_mps,
        };
        self.check(
            "moveL",
            &m.from_pose6(),
            &m.target_pose6(),
            m.speed_mps(),
            limit,
            m.accel_mps2(),
        );
    }
}

impl<R: Robot> Robot for Oracle<R> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn lifecycle(&self) -> Lifecycle {
        self.inner.lifecycle()
    }
    fn connect(&mut self) -> Result<(), RobotError> {
        self.inner.connect()
    }
    fn activate(&mut self) -> Result<(), RobotError> {
        self.inner.activate()
    }
    fn deactivate(&mut self) -> Result<(), RobotError> {
        self.inner.deactivate()
    }
    fn shutdown(&mut self) {
        self.inner.shutdown();
    }
    fn cycle_s(&self) -> f64 {
        self.inner.cycle_s()
    }
    fn read_state(&mut self) -> Result<RobotState, RobotError> {
        let s = self.inner.read_state()?;
        self.max_force_n = self.max_force_n.max(s.force_n());
        let p = [s.tcp_pose[0], s.tcp_pose[1], s.tcp_pose[2]];
        if self.commanded && !inside(&self.cfg, p, 1e-6) {
            self.violations
                .push(format!("the arm is at {p:?}, outside the envelope"));
        }
        Ok(s)
    }
    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.check_linear(m);
        self.inner.start_linear(m)
    }
    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.check_linear(m);
        self.inner.start_guarded_linear(m)
    }
    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError> {
        let limit = self.cfg.approach_speed_mps;
        self.check(
            "contact",
            &c.from_pose6(),
            &c.deepest_pose6(),
            c.speed_mps(),
            limit,
            c.accel_mps2(),
        );
        if !(c.force_limit_n() > 0.0 && c.force_limit_n() <= self.cfg.max_contact_force_n) {
            self.violations
                .push(format!("contact force limit {}", c.force_limit_n()));
        }
        self.inner.start_contact(c)
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        self.inner.stop()
    }
    fn halt(&mut self) -> Result<(), RobotError> {
        self.inner.halt()
    }
    fn zero_ft_sensor(&mut self) -> Result<(), RobotError> {
        self.inner.zero_ft_sensor()
    }
    fn set_payload(&mut self, payload: &pleura_robot::Payload) -> Result<(), RobotError> {
        self.inner.set_payload(payload)
    }
}

/// A random but valid configuration and target.
fn scenario(rng: &mut Rng) -> (EnvelopeConfig, ApproachConfig, TargetFix) {
    let cfg = EnvelopeConfig {
        reach_m: rng.uniform(0.35, 0.5),
        keep_out_m: rng.uniform(0.05, 0.15),
        cone_half_angle_rad: rng.uniform(3.0, 25.0).to_radians(),
        transit_speed_mps: rng.uniform(0.03, 0.1),
        ..EnvelopeConfig::default()
    };
    let acfg = ApproachConfig {
        standoff_m: rng.uniform(0.02, 0.06),
        max_depth_m: rng.uniform(0.005, 0.02),
        contact_force_n: rng.uniform(5.0, 25.0),
        hold_s: rng.uniform(0.05, 0.3),
        ..ApproachConfig::default()
    };
    let r = rng.uniform(0.15, 0.42);
    let a = rng.uniform(-1.2, 1.2);
    let p = Point3::new(r * a.cos(), r * a.sin(), rng.uniform(-0.1, 0.2));
    let n = Vector3::new(rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 1.0).normalize();
    let tilt = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * rng.uniform(0.0, 0.2);
    let z = (-n + tilt).normalize();
    let rot = frame_from_z_and_x_hint(&z, &Vector3::y()).expect("frame");
    let fix = TargetFix {
        name: "T".into(),
        position_in_base: p,
        normal_in_base: n,
        base_from_tool: rot,
        captured_at_s: common::MOTION_NOW_S - rng.uniform(0.0, 35.0),
        single_view_inputs: Vec::new(),
    };
    (cfg, acfg, fix)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Injected {
    None,
    Protective(f64),
    Emergency(f64),
    Disconnect(f64),
    Stream(f64),
    Stop(StopFault, bool),
    StiffChest,
    ChestLower,
}

fn faults_of(inj: Injected, chest: ContactModel) -> FaultPlan {
    let mut f = FaultPlan {
        contact: Some(chest),
        ..FaultPlan::default()
    };
    match inj {
        Injected::None => {}
        Injected::Protective(t) => f.protective_stop_at_s = Some(t),
        Injected::Emergency(t) => f.emergency_stop_at_s = Some(t),
        Injected::Disconnect(t) => f.disconnect_at_s = Some(t),
        Injected::Stream(t) => f.stream_stops_at_s = Some(t),
        Injected::Stop(s, halt_fails) => {
            f.stop_fault = Some(s);
            f.halt_fails = halt_fails;
        }
        Injected::StiffChest => {
            f.contact = Some(ContactModel {
                stiffness_n_per_m: 5e6,
                ..chest
            });
        }
        Injected::ChestLower => {
            let n = Vector3::from(chest.normal);
            let p = Vector3::from(chest.surface_point) - n * 0.04;
            f.contact = Some(ContactModel {
                surface_point: [p.x, p.y, p.z],
                ..chest
            });
        }
    }
    f
}

fn injected(rng: &mut Rng) -> Injected {
    let t = rng.uniform(0.2, 4.0);
    match rng.next_u64() % 9 {
        0 | 1 => Injected::None,
        2 => Injected::Protective(t),
        3 => Injected::Emergency(t),
        4 => Injected::Disconnect(t),
        5 => Injected::Stream(t),
        6 => Injected::Stop(
            [StopFault::Refuse, StopFault::Ignore, StopFault::Hang][(rng.next_u64() % 3) as usize],
            rng.chance(0.3),
        ),
        7 => Injected::StiffChest,
        _ => Injected::ChestLower,
    }
}

/// The latched fault must name what was injected, when that is what ended
/// the run.
fn fault_matches(inj: Injected, f: &MotionFault) -> bool {
    match inj {
        Injected::Protective(_) => matches!(
            f,
            MotionFault::Safety {
                mode: SafetyMode::ProtectiveStop,
                ..
            }
        ),
        Injected::Emergency(_) => matches!(
            f,
            MotionFault::Safety {
                mode: SafetyMode::RobotEmergencyStop,
                ..
            }
        ),
        Injected::Disconnect(_) => matches!(
            f,
            MotionFault::Robot {
                error: RobotError::ConnectionLost(_),
                ..
            }
        ),
        Injected::Stream(_) => matches!(
            f,
            MotionFault::Robot {
                error: RobotError::StreamLost { .. },
                ..
            }
        ),
        Injected::Stop(StopFault::Ignore, _) => matches!(f, MotionFault::StopIneffective { .. }),
        Injected::Stop(_, _) => matches!(f, MotionFault::StopFailed { .. }),
        Injected::StiffChest => matches!(f, MotionFault::Force { .. }),
        Injected::None | Injected::ChestLower => false,
    }
}

/// The two soaks one at a time: the simulator's soak keeps a core busy,
/// and beside it on a 2-core CI machine the host loop kicking the fake
/// controller's watchdog was starved for 50 ms (the program stopped
/// mid-transit, as the watchdog must on a host that stops kicking).
static ONE_SOAK: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn soak_on_the_simulator() {
    let _one = ONE_SOAK
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut rng = Rng::new(&[0x50a6, 1]);
    let (mut completed, mut stopped, mut faulted, mut refused) = (0, 0, 0, 0);
    let mut stop_faults = 0;
    let mut judged = Judged::default();
    for case in 0..400 {
        let (cfg, acfg, fix) = scenario(&mut rng);
        let env = Envelope::new(cfg).expect("valid envelope");
        let mut ex = Executor::new(env, acfg, MotionChecks::default().stop_decel_mps2)
            .expect("valid executor");
        let inj = injected(&mut rng);
        let chest = ContactModel {
            surface_point: fix.position_in_base.into(),
            normal: fix.normal_in_base.into(),
            stiffness_n_per_m: rng.uniform(5_000.0, 40_000.0),
        };
        let sim = SimRobot::new(
            SimConfig {
                faults: faults_of(inj, chest),
                ..SimConfig::default()
            },
            MotionChecks::default(),
        )
        .expect("sim");
        let mut r = Oracle::new(sim, cfg);
        r.connect().expect("connect");
        r.activate().expect("activate");
        let input_at = if matches!(inj, Injected::Stop(..)) {
            Some((rng.next_u64() % 3000) as usize + 1)
        } else if rng.chance(0.3) {
            Some((rng.next_u64() % 4000) as usize + 1)
        } else {
            None
        };
        let input = if rng.chance(0.7) {
            OperatorInput::Stop
        } else {
            OperatorInput::Abort
        };
        let t0 = Instant::now();
        let run = common::run_motion(
            &mut ex,
            &mut r,
            &fix,
            &mut |poll, _| {
                if Some(poll) == input_at {
                    input
                } else {
                    OperatorInput::None
                }
            },
            &mut || {},
        );
        assert!(t0.elapsed() < Duration::from_secs(5), "case {case}: slow");
        assert!(
            r.violations.is_empty(),
            "case {case} ({inj:?}): {:?}",
            r.violations
        );
        let below = judge_executed(&cfg, &acfg, &fix, &r.inner.executed);
        assert!(
            below.bad.is_empty(),
            "case {case} ({inj:?}): {:#?}",
            below.bad
        );
        judged += &below;
        let end_s = r.inner.now_s();
        match run {
            Err(MotionError::Plan(_)) => {
                refused += 1;
                assert!(
                    r.inner.log.is_empty(),
                    "case {case}: moved on a refused plan"
                );
            }
            Err(e) => panic!("case {case}: {e}"),
            Ok(run) => match &run.outcome {
                Outcome::Faulted(_) => {
                    faulted += 1;
                    let latched = ex
                        .fault()
                        .unwrap_or_else(|| panic!("case {case}: not latched"));
                    assert!(
                        run.events
                            .iter()
                            .any(|e| *e == pleura::motion::events::Event::Fault(latched.clone())),
                        "case {case}: latched fault not reported"
                    );
                    // An injected fault that struck while nothing else had
                    // gone wrong is the one latched.
                    let timed = match inj {
                        Injected::Protective(t)
                        | Injected::Emergency(t)
                        | Injected::Disconnect(t)
                        | Injected::Stream(t) => Some(t),
                        _ => None,
                    };
                    if input_at.is_none() && timed.is_some() {
                        assert!(
                            fault_matches(inj, latched),
                            "case {case} ({inj:?}): {latched}"
                        );
                    }
                    // A stop that fails, hangs or is ignored is the fault
                    // when the operator's STOP (or abort) is what asked
                    // for it.
                    if matches!(inj, Injected::Stop(..)) {
                        stop_faults += 1;
                        assert!(
                            fault_matches(inj, latched),
                            "case {case} ({inj:?}, {input:?} at {input_at:?}): {latched}"
                        );
                    }
                    if r.max_force_n > cfg.max_contact_force_n
                        && input_at.is_none()
                        && timed.is_none()
                    {
                        assert!(
                            matches!(latched, MotionFault::Force { .. }),
                            "case {case}: {} N latched as {latched}",
                            r.max_force_n
                        );
                    }
                }
                Outcome::Completed(_) | Outcome::NoContact { .. } => {
                    completed += 1;
                    assert!(ex.fault().is_none(), "case {case}");
                    // A timed fault before the end would have ended it.
                    if let Injected::Protective(t)
                    | Injected::Emergency(t)
                    | Injected::Disconnect(t) = inj
                    {
                        assert!(t > end_s - 0.01, "case {case}: {inj:?} missed at {end_s} s");
                    }
                    // A force past the hard limit never goes unnoticed.
                    assert!(
                        r.max_force_n <= cfg.max_contact_force_n,
                        "case {case}: {} N went unnoticed",
                        r.max_force_n
                    );
                }
                Outcome::Retracted => panic!("case {case}: nobody asked for a recovery"),
                Outcome::Stopped { .. } | Outcome::Aborted { .. } => {
                    stopped += 1;
                    // A stop fault injected, the stop cannot have simply
                    // worked.
                    assert!(
                        !matches!(inj, Injected::Stop(..)),
                        "case {case} ({inj:?}): {:?} despite the stop fault",
                        run.outcome
                    );
                    assert!(input_at.is_some(), "case {case}: stopped by nobody");
                    assert!(
                        r.max_force_n <= cfg.max_contact_force_n,
                        "case {case} ({inj:?}, {input:?} at {input_at:?}): {} N unnoticed: {:?}\n{:?}",
                        r.max_force_n,
                        run.events,
                        r.inner.log
                    );
                }
            },
        }
    }
    eprintln!("soak (sim): {completed} completed, {stopped} stopped/aborted, {faulted} faulted ({stop_faults} by a failed stop), {refused} refused; {} executed paths judged, {} near the skin, {} below it", judged.paths, judged.near, judged.below);
    assert!(completed > 30 && stopped > 10 && faulted > 60 && refused > 10 && stop_faults > 5);
    assert!(
        judged.paths > 400 && judged.near > 100 && judged.below > 50,
        "the oracle below the driver judged too little"
    );
}

#[cfg(feature = "ur-rtde")]
#[test]
fn soak_through_ur_rtde_and_the_fake_controller() {
    let _one = ONE_SOAK
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let injections = [
        Injected::None,
        Injected::Protective(0.8),
        Injected::Stop(StopFault::Ignore, false),
        Injected::Disconnect(0.9),
        Injected::ChestLower,
        Injected::Stop(StopFault::Hang, false),
    ];
    for (case, inj) in injections.into_iter().enumerate() {
        // Each case in a child process: ur_rtde's own reconnect thread
        // can crash the process on the lost link (tests/common/isolate.rs).
        common::isolate::case(&format!("case {case}"), Duration::from_secs(60), || {
            ur_case(case, inj);
        });
    }
}

#[cfg(feature = "ur-rtde")]
fn ur_case(case: usize, inj: Injected) {
    use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
    use pleura_robot::ur_rtde::{UrRtdeConfig, UrRtdeRobot};
    use std::net::{IpAddr, Ipv4Addr};
    let mut rng = Rng::new(&[0x50a6, 2, case as u64]);
    {
        // A fixed, reachable target; random chest stiffness and operator.
        let fix = common::motion_target();
        let chest = ContactModel {
            surface_point: fix.position_in_base.into(),
            normal: fix.normal_in_base.into(),
            stiffness_n_per_m: rng.uniform(10_000.0, 30_000.0),
        };
        let host = Ipv4Addr::new(127, 0, 0, 60 + case as u8);
        let fake = FakeUr::start(&FakeUrConfig {
            host: IpAddr::V4(host),
            tool_contact_n: 25.0,
            ..FakeUrConfig::default()
        })
        .expect("fake");
        let mut robot = UrRtdeRobot::new(
            UrRtdeConfig {
                host: host.to_string(),
                // The shipped watchdog (10 Hz); 20 Hz, tighter than what
                // ships, tripped on a loaded 2-core machine (a 52 ms gap
                // in the host's reads); 2 Hz for the hung host's case.
                watchdog_hz: if matches!(inj, Injected::Stop(StopFault::Hang, _)) {
                    2.0
                } else {
                    UrRtdeConfig::default().watchdog_hz
                },
                ..UrRtdeConfig::default()
            },
            MotionChecks::default(),
        )
        .expect("config");
        robot.connect().expect("connect");
        robot.activate().expect("activate");
        let t = fake.snapshot().time_s;
        let mut f = faults_of(inj, chest);
        for at in [&mut f.protective_stop_at_s, &mut f.disconnect_at_s] {
            if let Some(x) = at.as_mut() {
                *x += t;
            }
        }
        fake.set_faults(f);
        let cfg = EnvelopeConfig::default();
        let mut r = Oracle::new(robot, cfg);
        let mut ex = common::motion_executor();
        let stop_at =
            matches!(inj, Injected::Stop(..)).then_some(150 + (rng.next_u64() % 300) as usize);
        let t0 = Instant::now();
        let mut pace = common::pacer();
        let run = common::run_motion(
            &mut ex,
            &mut r,
            &fix,
            &mut |poll, _| {
                if Some(poll) == stop_at {
                    OperatorInput::Stop
                } else {
                    OperatorInput::None
                }
            },
            &mut pace,
        )
        .expect("planned");
        assert!(t0.elapsed() < Duration::from_secs(30), "case {case}: slow");
        assert!(r.violations.is_empty(), "case {case}: {:?}", r.violations);
        let s = fake.snapshot();
        let below = judge_executed(&cfg, &ApproachConfig::default(), &fix, &s.executed);
        assert!(
            below.bad.is_empty(),
            "case {case} ({inj:?}): {:#?}",
            below.bad
        );
        // The oracle judged the search wherever the run reached it.
        let searched = matches!(inj, Injected::None | Injected::ChestLower);
        assert!(
            below.paths > 0 && (!searched || below.below > 0),
            "case {case}: the oracle judged {} paths, {} below the skin",
            below.paths,
            below.below
        );
        assert!(
            s.peak_force_n < cfg.max_contact_force_n,
            "case {case}: {} N",
            s.peak_force_n
        );
        match (&run.outcome, inj) {
            (Outcome::Completed(_), Injected::None)
            | (Outcome::NoContact { .. }, Injected::ChestLower) => {
                assert!(ex.fault().is_none());
            }
            (Outcome::Faulted(_), _) => {
                let latched = ex.fault().expect("latched");
                assert!(
                    fault_matches(inj, latched),
                    "case {case} ({inj:?}): {latched}: {:?}",
                    s.commands
                );
            }
            (o, _) => panic!("case {case} ({inj:?}): {o:?}: {:?}", s.commands),
        }
        r.inner.shutdown();
    }
}
