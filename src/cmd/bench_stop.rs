#![allow(clippy::doc_markdown)] // ur_rtde is prose here
//! `pleura bench-stop`: STOP latency on the real driver stack against the
//! fake UR controller over loopback. Each trial validates a transit move
//! through the envelope, starts it through the ur_rtde driver, runs the
//! control loop (paced at the control cycle) for a random time, then calls
//! `stop`; the latency is from that call to the moment the fake controller
//! executes the stopL (its 2 ms tick included), reported in ms and in
//! control cycles against the goal of one cycle. Every wait is bounded.

use std::net::{IpAddr, Ipv4Addr};
use std::time::{Duration, Instant};

use nalgebra::Point3;
use pleura::config::PleuraConfig;
use pleura::motion::envelope::{Envelope, MoveKind, MoveRequest, ToolPose};
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::sim::FaultPlan;
use pleura_robot::ur_rtde::{UrRtdeConfig, UrRtdeRobot};
use pleura_robot::Robot;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Trials, 1 to 1 000.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub runs: u32,
    /// Loopback address for the fake (its ports are fixed).
    #[arg(long, default_value = "127.0.0.41")]
    pub host: Ipv4Addr,
    /// The venv holding ur_rtde (default: the set-up's).
    #[arg(long)]
    pub ur_venv: Option<std::path::PathBuf>,
    /// Through the whole daemon (`pleura daemon` on the replay capture, its
    /// arm ur_rtde → this fake): STOP over TCP and the page's `/api/stop`,
    /// with 0 and `--pages` operator's pages streaming, in the same run.
    /// `--runs` trials per page count.
    #[arg(long)]
    pub daemon: bool,
    /// Pages streaming `/api/events` in the daemon run's loaded blocks.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=200))]
    pub pages: u32,
    /// The capture the daemon replays (default: `[daemon] replay_front`).
    #[arg(long)]
    pub capture: Option<std::path::PathBuf>,
}

/// Sleeps to the next cycle boundary (the loop owner's pacing).
struct Pacer {
    next: Instant,
    period: Duration,
}

impl Pacer {
    fn new(cycle_s: f64) -> Self {
        let period = Duration::try_from_secs_f64(cycle_s).unwrap_or(Duration::from_millis(2));
        Self {
            next: Instant::now() + period,
            period,
        }
    }
    fn pace(&mut self) {
        let now = Instant::now();
        if let Some(w) = self.next.checked_duration_since(now) {
            std::thread::sleep(w);
            self.next += self.period;
        } else {
            self.next = now + self.period;
        }
    }
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    if args.daemon {
        return super::bench_stop_daemon::run(args, cfg);
    }
    let fake = FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(args.host),
        faults: FaultPlan::default(),
        ..FakeUrConfig::default()
    })
    .map_err(|e| Failure::other(anyhow::anyhow!("fake controller on {}: {e}", args.host)))?;
    let mut robot = UrRtdeRobot::new(
        UrRtdeConfig {
            host: args.host.to_string(),
            venv: args.ur_venv.clone().unwrap_or_default(),
            ..cfg.robot.ur_rtde.clone()
        },
        cfg.robot.checks,
    )
    .map_err(Failure::config)?;
    let env = Envelope::new(cfg.motion.envelope).map_err(Failure::config)?;
    robot.connect().map_err(Failure::other)?;
    robot.activate().map_err(Failure::other)?;
    let cycle_ms = robot.cycle_s() * 1e3;
    let mut pacer = Pacer::new(robot.cycle_s());
    let rest_cycles = (5.0 / robot.cycle_s()) as usize;
    let mut lat = Vec::new();
    let mut call = Vec::new();
    let mut seed = 0x9e37_79b9_u64;
    for i in 0..args.runs {
        let s = robot.read_state().map_err(Failure::other)?;
        let from = ToolPose::from_pose6(&s.tcp_pose);
        let y = if i.is_multiple_of(2) { 0.15 } else { -0.15 };
        let m = env
            .validate_move(MoveRequest {
                kind: MoveKind::Transit,
                from,
                target: ToolPose {
                    position_in_base: Point3::new(0.3, y, 0.3),
                    ..from
                },
                speed_mps: env.speed_limit(MoveKind::Transit),
                accel_mps2: env.config().max_accel_mps2,
                normal_in_base: None,
            })
            .map_err(Failure::other)?;
        robot.start_linear(&m).map_err(Failure::other)?;
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let cycles = 50 + (seed % 100) as usize;
        for _ in 0..cycles {
            pacer.pace();
            robot.read_state().map_err(Failure::other)?;
        }
        let before = fake.snapshot().commands.len();
        let t0 = Instant::now();
        robot.stop().map_err(Failure::other)?;
        call.push(t0.elapsed().as_secs_f64() * 1e3);
        if !fake.wait_for(Duration::from_secs(2), |s| {
            s.commands[before..].iter().any(|c| c.starts_with("stopL"))
        }) {
            return Err(Failure::other(anyhow::anyhow!(
                "the fake never executed the stopL"
            )));
        }
        let s = fake.snapshot();
        let k = (before..s.commands.len())
            .find(|&k| s.commands[k].starts_with("stopL"))
            .unwrap_or(before);
        lat.push(
            s.command_instants[k]
                .saturating_duration_since(t0)
                .as_secs_f64()
                * 1e3,
        );
        let mut at_rest = false;
        for _ in 0..rest_cycles {
            pacer.pace();
            if robot.read_state().map_err(Failure::other)?.tcp_speed_mps == 0.0 {
                at_rest = true;
                break;
            }
        }
        if !at_rest {
            return Err(Failure::other(anyhow::anyhow!(
                "the arm did not come to rest within 5 s of the stop"
            )));
        }
    }
    robot.shutdown();
    lat.sort_by(f64::total_cmp);
    call.sort_by(f64::total_cmp);
    let q = |v: &[f64], p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    println!(
        "STOP latency, ur_rtde driver → fake UR controller (loopback), {} trials:",
        lat.len()
    );
    println!(
        "  stop() call → controller executes stopL: median {:.2} ms, p90 {:.2} ms, max {:.2} ms = {:.2} / {:.2} / {:.2} control cycles ({cycle_ms:.0} ms)",
        q(&lat, 0.5),
        q(&lat, 0.9),
        q(&lat, 1.0),
        q(&lat, 0.5) / cycle_ms,
        q(&lat, 0.9) / cycle_ms,
        q(&lat, 1.0) / cycle_ms
    );
    println!(
        "  stop() call itself (priority lane + ur_rtde send): median {:.2} ms, max {:.2} ms",
        q(&call, 0.5),
        q(&call, 1.0)
    );
    println!(
        "  goal: ≤ 1 control cycle from the STOP to the arm (ratio = median / cycle: {:.2})",
        q(&lat, 0.5) / cycle_ms
    );
    Ok(0)
}
