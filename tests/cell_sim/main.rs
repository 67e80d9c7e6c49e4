//! A deterministic simulation of the cell, seeded: the session, the hub
//! and the motion loop (the daemon's own logic, `pleura::coord`), the
//! simulated arm and the replay camera's localization, on simulated time,
//! with a scheduler that draws the order of every turn (the hub's, the
//! journal writer's, the jobs', the motion thread's, the operator's) and
//! injects operator inputs and faults at random points. After every step
//! the invariants of `oracle.rs` are checked. A failing seed prints itself
//! and replays exactly:
//!
//! ```sh
//! PLEURA_SIM_SEED=1234 cargo test --test cell_sim -- --nocapture   # one seed, with its trace
//! PLEURA_SIM_SEEDS=100000 cargo test --release --test cell_sim     # more seeds
//! ```
//!
//! Two mutation tests show the oracle bites: with 8c6cbe5's motion thread
//! put back (no epochs, a plan begun at once) it finds the lost STOP, and
//! with only a plan begun before its record, the unrecorded motion.
//! The anchors: `FoundationDB`'s and `TigerBeetle`'s simulation testing.

#[path = "../common/mod.rs"]
mod common;
mod fixture;
mod oracle;
mod world;

use pleura::protocol::Command;
use pleura::session::Posture;
use pleura::synth::rng::Rng;

use oracle::{Asked, Oracle};
use world::{Loop, Sensor, World};

/// How a seed ended.
#[derive(Debug)]
struct Failure {
    seed: u64,
    message: String,
    trace: Vec<String>,
}

/// The operator's side: one client of the protocol.
struct Operator {
    rng: Rng,
    localization: Option<String>,
    localize_requests: Vec<u64>,
    seen: usize,
}

impl Operator {
    fn learn(&mut self, w: &World) {
        for d in &w.ports.delivered[self.seen..] {
            if self.localize_requests.contains(&d.request) && d.value["ok"] == true {
                self.localization = d.value["localization_id"].as_str().map(str::to_owned);
            }
        }
        self.seen = w.ports.delivered.len();
    }

    fn id(&mut self) -> String {
        match &self.localization {
            Some(l) if !self.rng.chance(0.05) => l.clone(),
            _ => "L0-0".into(),
        }
    }

    /// A request drawn as an operator (and a clumsy one) would send it.
    fn draw(&mut self, shutdown_ok: bool) -> (Command, &'static str, Asked) {
        let targets = fixture::placed();
        let pick = |rng: &mut Rng, from: &[String]| {
            from[(rng.next_u64() % from.len() as u64) as usize].clone()
        };
        let confirm = self.rng.chance(0.5);
        let r = self.rng.uniform(0.0, 100.0);
        if r < 12.0 || self.localization.is_none() && r < 40.0 {
            (
                Command::Localize {
                    posture: Posture::Front,
                },
                "localize",
                Asked::Other,
            )
        } else if r < 30.0 {
            // Mostly the front and side targets this cell reaches (its
            // mirrors lie outside the workspace: refused by the plan).
            let target = if self.rng.chance(0.05) {
                "T9".into()
            } else if self.rng.chance(0.8) {
                ["T1", "T2", "T4"][(self.rng.next_u64() % 3) as usize].into()
            } else {
                pick(&mut self.rng, &targets)
            };
            let localization_id = self.id();
            (
                Command::Move {
                    target,
                    localization_id,
                    confirm_single_view: confirm,
                },
                "move",
                Asked::Motion,
            )
        } else if r < 38.0 {
            let list = self.rng.chance(0.5).then(|| {
                let mut t: Vec<String> = targets
                    .iter()
                    .filter(|_| self.rng.chance(0.5))
                    .cloned()
                    .collect();
                if t.is_empty() {
                    t.push(targets[0].clone());
                }
                t
            });
            let localization_id = self.id();
            (
                Command::Scan {
                    localization_id,
                    targets: list,
                    confirm_single_view: confirm,
                },
                "scan",
                Asked::Motion,
            )
        } else if r < 43.0 {
            (Command::Pause {}, "pause", Asked::Other)
        } else if r < 49.0 {
            (Command::Resume {}, "resume", Asked::Motion)
        } else if r < 53.0 {
            (Command::Skip {}, "skip", Asked::Other)
        } else if r < 60.0 {
            (Command::Retract {}, "retract", Asked::Other)
        } else if r < 76.0 {
            (Command::Stop {}, "stop", Asked::Stop)
        } else if r < 79.0 {
            (Command::Halt {}, "halt", Asked::Stop)
        } else if r < 87.0 {
            (Command::ClearFault {}, "clear_fault", Asked::Other)
        } else if r < 90.0 {
            (
                Command::Capture {
                    posture: Posture::Front,
                },
                "capture",
                Asked::Other,
            )
        } else if r < 90.4 && shutdown_ok {
            (Command::Shutdown {}, "shutdown", Asked::Shutdown)
        } else {
            (Command::Status {}, "status", Asked::Other)
        }
    }
}

thread_local! {
    /// A passing seed's trace, when it was asked for.
    static TRACE: std::cell::RefCell<Vec<String>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A seed's outcome and its whole trace.
fn run_traced(seed: u64, mode: Loop) -> (Result<Seen, String>, Vec<String>) {
    match run(seed, mode, true) {
        Ok(s) => (Ok(s), TRACE.with(|x| std::mem::take(&mut *x.borrow_mut()))),
        Err(f) => (Err(f.message), f.trace),
    }
}

/// What a run went through (to show the seeds exercise what they claim).
#[derive(Debug, Default, Clone, Copy)]
struct Seen {
    transits: usize,
    contacts: usize,
    outcomes: [usize; 6],
    stops_acked: usize,
    /// Requests refused `disk_low` (the journal's disk below its floor).
    disk_low_refused: usize,
    shutdowns: usize,
    cycles: u64,
}

impl Seen {
    fn add(&mut self, o: &Seen) {
        self.transits += o.transits;
        self.contacts += o.contacts;
        for i in 0..6 {
            self.outcomes[i] += o.outcomes[i];
        }
        self.stops_acked += o.stops_acked;
        self.disk_low_refused += o.disk_low_refused;
        self.shutdowns += o.shutdowns;
        self.cycles += o.cycles;
    }

    fn of(w: &World, o: &Oracle) -> Self {
        use pleura::motion::events::{Event, Outcome};
        let mut s = Seen {
            cycles: w.cycles,
            shutdowns: usize::from(w.motion_ended),
            stops_acked: o.stops_acked(),
            disk_low_refused: o.disk_low_refused,
            ..Seen::default()
        };
        for c in &w.arm.robot.sent {
            match &c.what {
                world::SentKind::Linear(m)
                    if m.kind() == pleura::motion::envelope::MoveKind::Transit =>
                {
                    s.transits += 1;
                }
                world::SentKind::Contact(_) => s.contacts += 1,
                _ => {}
            }
        }
        for m in &w.finished_seen {
            if let pleura::coord::motion::MotionMsg::Event {
                event: Event::Finished(out),
                ..
            } = m
            {
                let i = match out {
                    Outcome::Completed(_) => 0,
                    Outcome::Stopped { .. } => 1,
                    Outcome::Aborted { .. } => 2,
                    Outcome::NoContact { .. } => 3,
                    Outcome::Retracted => 4,
                    Outcome::Faulted(_) => 5,
                };
                s.outcomes[i] += 1;
            }
        }
        s
    }
}

/// One seed's run: `Ok` with what it went through, or the first
/// invariant broken.
fn run(seed: u64, mode: Loop, keep_trace: bool) -> Result<Seen, Failure> {
    let mut w = World::new(seed, mode);
    if keep_trace && std::env::var_os("PLEURA_SIM_TRACE").is_some() {
        w.log = Some(Vec::new());
    }
    let cfg = w.cfg.clone();
    let mut o = Oracle::default();
    o.skip_plans = mode == Loop::Main8c6cbe5;
    let mut op = Operator {
        rng: Rng::new(&[0x09e, seed]),
        localization: None,
        localize_requests: Vec::new(),
        seen: 0,
    };
    let mut rng = Rng::new(&[0x5c4e, seed]);
    let mut trace: Vec<String> = Vec::new();
    let fail = |trace: Vec<String>, message: String| Failure {
        seed,
        message,
        trace,
    };
    macro_rules! checked {
        ($w:expr, $o:expr) => {
            if let Err(m) = $o.check(&$w, &cfg) {
                let mut t = trace.clone();
                if let Some(l) = $w.log.take() {
                    t.extend(l);
                    t.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
                }
                return Err(fail(t, m));
            }
        };
    }
    // The operator's temper: frantic, busy or calm (a request every 0.16,
    // 0.6 or 3 s on average), and how long the inputs go on.
    let (rate, input_s) = match rng.next_u64() % 3 {
        0 => (1.0 / 80.0, rng.uniform(2.0, 8.0)),
        1 => (1.0 / 300.0, rng.uniform(4.0, 16.0)),
        _ => (1.0 / 1500.0, rng.uniform(8.0, 30.0)),
    };
    // The faults this seed injects, each at a drawn time (s).
    let mut faults: Vec<(f64, u8)> = Vec::new();
    // (The link, the safety stops and the full disk end a seed's motion
    // for good: rarer, so most seeds go on moving.)
    for (kind, p) in [
        (0, 0.04),
        (1, 0.03),
        (2, 0.2),
        (3, 0.04),
        (4, 0.15),
        (5, 0.15),
        (6, 0.2),
        (7, 0.25),
        (8, 0.1),
        (9, 0.02),
        (10, 0.08),
    ] {
        if rng.chance(p) {
            faults.push((rng.uniform(0.2, input_s), kind));
        }
    }
    // The journal's disk below its free-space floor for a while (drawn
    // from a stream of its own: the other draws, and so every seed's
    // schedule before this fault existed, stay as they were).
    let mut side = Rng::new(&[0xd15c, seed]);
    let disk_low = side.chance(0.15).then(|| {
        let from = side.uniform(0.2, input_s);
        (from, from + side.uniform(0.5, 5.0))
    });
    let shutdown_at_end = rng.chance(0.5);
    let mut asked_shutdown = false;
    let mut quiet_since: Option<u64> = None;
    let max_s = input_s + 60.0;
    loop {
        let now = w.now_s();
        // (Once the motion thread has ended the daemon exits: no input
        // reaches it.)
        let inputs = now < input_s && !w.motion_ended;
        if let Some((from, to)) = disk_low {
            let low = (from..to).contains(&now);
            if low != w.ports.disk_low {
                w.ports.disk_low = low;
                if keep_trace {
                    trace.push(format!(
                        "{now:8.3} s fault: the journal's disk {}",
                        if low {
                            "falls below its floor"
                        } else {
                            "has room again"
                        }
                    ));
                }
            }
        }
        // Faults whose time has come.
        faults.retain(|&(at, kind)| {
            if at > now {
                return true;
            }
            let sim = &mut w.arm.robot.sim;
            let t = sim.now_s();
            let what = match kind {
                0 => {
                    let mut f = sim.faults().clone();
                    f.disconnect_at_s = Some(t);
                    let _ = sim.set_faults(f);
                    "the robot link drops"
                }
                1 => {
                    let mut f = sim.faults().clone();
                    f.protective_stop_at_s = Some(t);
                    let _ = sim.set_faults(f);
                    "a protective stop"
                }
                2 => {
                    w.faults.camera_lost = 1 + (rng.next_u64() % 3) as u32;
                    "the cameras lose frames"
                }
                3 => {
                    w.ports.journal_broken = true;
                    "the journal's disk is full"
                }
                4 => {
                    w.faults.pose_timeout = true;
                    "the pose worker times out"
                }
                5 => {
                    w.arm.robot.sensor = Sensor::NanForce(1 + (rng.next_u64() % 3) as u32);
                    "the force reads NaN"
                }
                6 => {
                    w.arm.robot.sensor =
                        Sensor::Spike(rng.uniform(10.0, 45.0), 1 + (rng.next_u64() % 5) as u32);
                    "the force spikes"
                }
                7 => match w.finished_seen.last().cloned() {
                    Some(m) => {
                        w.motion_out.push_back(m);
                        "a finished comes again, late"
                    }
                    None => "(no finished yet to repeat)",
                },
                8 => {
                    w.faults.patient_moves = 1;
                    "the patient moves"
                }
                10 => {
                    // The skin lies deeper than localized (the patient
                    // breathed out): searches end without contact.
                    for (p, n) in &mut w.arm.robot.chest {
                        for i in 0..3 {
                            p[i] -= 0.025 * n[i];
                        }
                    }
                    "the skin is 25 mm deeper than localized"
                }
                _ => {
                    let sim = &mut w.arm.robot.sim;
                    let mut f = sim.faults().clone();
                    f.emergency_stop_at_s = Some(t);
                    let _ = sim.set_faults(f);
                    "someone presses the emergency stop"
                }
            };
            if keep_trace {
                trace.push(format!("{now:8.3} s fault: {what}"));
            }
            false
        });
        // The turns of this cycle, in a drawn order.
        let mut turns: Vec<u8> = vec![0]; // the motion thread's top
        turns.extend(std::iter::repeat_n(1, 1 + (rng.next_u64() % 6) as usize)); // the hub
        if rng.chance(0.5) {
            turns.push(2); // the journal's writer
        }
        turns.push(3); // the jobs
        if inputs && rng.chance(rate) {
            turns.push(4); // the operator
        }
        // The operator reacts to what the arm does: a halt on the skin, a
        // retract after a fault.
        if inputs && w.motion.phase() == pleura::motion::events::Phase::Hold && rng.chance(0.004) {
            turns.push(6);
        }
        if inputs
            && matches!(w.hub.session().state(), pleura::session::State::Faulted { reason } if reason.starts_with("halted"))
            && rng.chance(0.001)
        {
            turns.push(7);
        }
        // The person at the pendant releases a safety stop, after a while.
        if inputs && !w.arm.robot.sim.safety().allows_motion() && rng.chance(0.002) {
            turns.push(8);
        }
        turns.push(5); // the hub's tick
        for i in (1..turns.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            turns.swap(i, j);
        }
        for t in turns {
            let issued_before = w.ports.issued.len();
            match t {
                0 => w.motion_top(),
                1 => {
                    w.hub_turn();
                }
                2 => w.journal_turn(),
                3 => w.jobs_turn(),
                4 => {
                    let (cmd, name, asked) = op.draw(true);
                    send(
                        &mut w, &mut o, &mut op, cmd, name, asked, &mut trace, keep_trace,
                    );
                    asked_shutdown |= asked == Asked::Shutdown;
                }
                6 => send(
                    &mut w,
                    &mut o,
                    &mut op,
                    Command::Halt {},
                    "halt",
                    Asked::Stop,
                    &mut trace,
                    keep_trace,
                ),
                7 => send(
                    &mut w,
                    &mut o,
                    &mut op,
                    Command::Retract {},
                    "retract",
                    Asked::Other,
                    &mut trace,
                    keep_trace,
                ),
                8 => {
                    w.arm.robot.sim.release_safety_stop();
                    if keep_trace {
                        trace.push(format!(
                            "{:8.3} s the safety stop is released at the pendant",
                            w.now_s()
                        ));
                    }
                }
                _ => w.maybe_tick(),
            }
            // A STOP right after an approach is asked for: the race a
            // reviewer found by hand.
            if inputs && w.ports.issued.len() > issued_before && rng.chance(0.25) {
                send(
                    &mut w,
                    &mut o,
                    &mut op,
                    Command::Stop {},
                    "stop",
                    Asked::Stop,
                    &mut trace,
                    keep_trace,
                );
            }
            op.learn(&w);
            checked!(w, o);
        }
        // The hub usually empties its queues before the cycle ends.
        if rng.chance(0.7) {
            for _ in 0..64 {
                if !w.hub_turn() {
                    break;
                }
                op.learn(&w);
                checked!(w, o);
            }
        }
        w.motion_cycle();
        checked!(w, o);
        // The end: quiet for a while after the inputs (and the shutdown,
        // when this seed shuts down).
        if !inputs {
            if shutdown_at_end && !asked_shutdown && w.quiet() {
                asked_shutdown = true;
                send(
                    &mut w,
                    &mut o,
                    &mut op,
                    Command::Shutdown {},
                    "shutdown",
                    Asked::Shutdown,
                    &mut trace,
                    keep_trace,
                );
            }
            let settled = w.quiet() && (!asked_shutdown || w.motion_ended || !w.hub.exiting);
            match (settled, quiet_since) {
                (true, None) => quiet_since = Some(w.cycles),
                (true, Some(since)) if w.cycles - since > 100 => {
                    if let Some(l) = w.log.take() {
                        let mut t = trace;
                        t.extend(l);
                        t.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
                        TRACE.with(|x| *x.borrow_mut() = t);
                    }
                    if std::env::var_os("PLEURA_SIM_REPLIES").is_some() {
                        for d in &w.ports.delivered {
                            let r = &o.requests[d.request as usize];
                            let k = d.value["error"]["kind"].as_str().unwrap_or("ok");
                            if k == "plan_refused"
                                || k == "stop_unconfirmed"
                                || k == "robot_not_ready"
                            {
                                eprintln!("REPLY {} {} {}", r.name, k, d.value["error"]["message"]);
                            } else {
                                eprintln!("REPLY {} {}", r.name, k);
                            }
                        }
                    }
                    return Ok(Seen::of(&w, &o));
                }
                (false, _) => quiet_since = None,
                _ => {}
            }
        }
        if w.now_s() > max_s {
            return Err(fail(
                trace,
                format!(
                    "(f) not quiet {:.0} s after the last input: {}",
                    max_s - input_s,
                    w.busy()
                ),
            ));
        }
    }
}

#[allow(clippy::too_many_arguments)] // the run's parts, passed where they are used
fn send(
    w: &mut World,
    o: &mut Oracle,
    op: &mut Operator,
    cmd: Command,
    name: &'static str,
    asked: Asked,
    trace: &mut Vec<String>,
    keep: bool,
) {
    let id = o.sent(name, asked, w.step + 1);
    if name == "localize" {
        op.localize_requests.push(id);
    }
    if keep {
        trace.push(format!(
            "{:8.3} s step {} sent #{id} {}",
            w.now_s(),
            w.step + 1,
            serde_json::to_string(&cmd).unwrap_or_default()
        ));
    }
    if !w.submit(cmd, id) {
        // The queue was full: the client waits; here it gives up (and
        // the oracle forgets the request).
        o.requests.pop();
    }
}

/// Seeds to run: `PLEURA_SIM_SEEDS` (default `default`), from
/// `PLEURA_SIM_FROM` (default 0); `PLEURA_SIM_SEED` runs that one alone.
fn seeds(default: u64) -> Vec<u64> {
    let var = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
    if let Some(s) = var("PLEURA_SIM_SEED") {
        return vec![s];
    }
    let from = var("PLEURA_SIM_FROM").unwrap_or(0);
    (from..from + var("PLEURA_SIM_SEEDS").unwrap_or(default)).collect()
}

/// Run `seeds` on two threads (CI has two cores): what they went
/// through, or the first failure by seed order.
fn run_all(seeds: &[u64], mode: Loop) -> Result<Seen, Failure> {
    let keep = seeds.len() == 1;
    let threads = 2;
    let results: Vec<Result<Seen, Failure>> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|k| {
                let mine: Vec<u64> = seeds.iter().copied().skip(k).step_by(threads).collect();
                std::thread::Builder::new()
                    .name(format!("cell-sim-{k}"))
                    .spawn_scoped(s, move || {
                        let mut seen = Seen::default();
                        for seed in mine {
                            seen.add(&run(seed, mode, keep)?);
                        }
                        Ok(seen)
                    })
                    .expect("thread")
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("a simulation thread"))
            .collect()
    });
    let mut seen = Seen::default();
    let mut fails = Vec::new();
    for r in results {
        match r {
            Ok(s) => seen.add(&s),
            Err(f) => fails.push(f),
        }
    }
    fails.sort_by_key(|f| f.seed);
    fails.into_iter().next().map_or(Ok(seen), Err)
}

fn report(f: &Failure, mode: Loop) -> String {
    let trace = run(f.seed, mode, true)
        .err()
        .map(|g| g.trace)
        .unwrap_or_default();
    let keep = if std::env::var_os("PLEURA_SIM_TRACE").is_some() {
        400
    } else {
        40
    };
    let tail: Vec<&String> = trace
        .iter()
        .rev()
        .take(keep)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    format!(
        "seed {} broke an invariant: {}\nreplay: PLEURA_SIM_SEED={} cargo test --test cell_sim -- --nocapture\nthe last inputs:\n{}",
        f.seed,
        f.message,
        f.seed,
        tail.iter().map(|s| s.as_str()).collect::<Vec<_>>().join("\n")
    )
}

/// `PLEURA_SIM_SEED=n PLEURA_SIM_TRACE=1`: the seed's whole trace, pass or
/// fail (for reading what a seed does).
#[test]
fn a_seed_replayed_alone_shows_its_trace() {
    let Some(seed) = std::env::var("PLEURA_SIM_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
    else {
        return;
    };
    if std::env::var_os("PLEURA_SIM_TRACE").is_none() {
        return;
    }
    let r = run_traced(seed, Loop::Daemon);
    for l in &r.1 {
        eprintln!("{l}");
    }
    eprintln!("seed {seed}: {:?}", r.0);
}

#[test]
fn the_cell_keeps_its_invariants_under_thousands_of_seeded_interleavings() {
    let seeds = seeds(2000);
    let t = std::time::Instant::now();
    let seen =
        run_all(&seeds, Loop::Daemon).unwrap_or_else(|f| panic!("{}", report(&f, Loop::Daemon)));
    eprintln!(
        "cell simulation: {} seeds, every invariant held ({:.1} s): {seen:?}",
        seeds.len(),
        t.elapsed().as_secs_f64()
    );
    // The seeds go where the hazards are (unless one seed alone ran).
    if seeds.len() >= 500 {
        let [completed, stopped, aborted, _, _, faulted] = seen.outcomes;
        assert!(
            seen.transits > seeds.len() / 2
                && seen.contacts > seeds.len() / 8
                && completed > 20
                && stopped > 50
                && aborted > 10
                && faulted > 20
                && seen.stops_acked > seeds.len()
                && seen.disk_low_refused > 20
                && seen.shutdowns > seeds.len() / 4,
            "the seeds do not exercise the cell: {seen:?}"
        );
    }
}

/// With 8c6cbe5's motion thread put back, the simulation finds the STOP
/// lost to a queued approach (the review found it in 7 of 42 trials).
#[test]
fn the_simulation_finds_8c6cbe5s_lost_stop() {
    let found = (0..400u64).find_map(|s| run(s, Loop::Main8c6cbe5, false).err());
    // (Seeds past the first failure are not run.)
    let f = found
        .expect("400 seeds of 8c6cbe5's motion thread break no invariant: the oracle is blind");
    assert!(
        f.message.starts_with("(a)"),
        "found, but not the lost STOP: {}",
        f.message
    );
    eprintln!("8c6cbe5's motion thread: seed {} — {}", f.seed, f.message);
}

/// A plan begun before its record committed is found too.
#[test]
fn the_simulation_finds_motion_begun_before_its_record() {
    let found = (0..100u64).find_map(|s| run(s, Loop::NoCommitWait, false).err());
    let f = found.expect("100 seeds never began a plan before its record: the oracle is blind");
    assert!(f.message.starts_with("(c)"), "{}", f.message);
}
