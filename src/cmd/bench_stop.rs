#![allow(clippy::doc_markdown)] // ur_rtde is prose here
//! `pleura bench-stop`: STOP latency on the real driver stack against the
//! fake UR controller over loopback. Each trial starts a transit move
//! through the ur_rtde driver, runs the control loop for a random time, then
//! calls `stop`; the latency is from that call to the moment the fake
//! controller executes the stopL (its 2 ms tick included), reported in ms
//! and in control cycles against the goal of one cycle.

use std::net::{IpAddr, Ipv4Addr};
use std::time::{Duration, Instant};

use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::sim::FaultPlan;
use pleura_robot::ur_rtde::{UrRtdeConfig, UrRtdeRobot};
use pleura_robot::{LinearMove, Robot};

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Trials.
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Loopback address for the fake (its ports are fixed).
    #[arg(long, default_value = "127.0.0.41")]
    pub host: Ipv4Addr,
    /// The venv holding ur_rtde (default: the set-up's).
    #[arg(long)]
    pub ur_venv: Option<std::path::PathBuf>,
}

pub fn run(args: &Args) -> Result<u8, Failure> {
    let fake = FakeUr::start(&FakeUrConfig {
        host: IpAddr::V4(args.host),
        faults: FaultPlan::default(),
        ..FakeUrConfig::default()
    })
    .map_err(|e| Failure::other(anyhow::anyhow!("fake controller on {}: {e}", args.host)))?;
    let mut robot = UrRtdeRobot::new(UrRtdeConfig {
        host: args.host.to_string(),
        venv: args
            .ur_venv
            .clone()
            .unwrap_or_else(pleura_robot::default_ur_venv),
        ..UrRtdeConfig::default()
    });
    robot.connect().map_err(Failure::other)?;
    robot.activate().map_err(Failure::other)?;
    let cycle_ms = robot.cycle_s() * 1e3;
    let mut lat = Vec::new();
    let mut call = Vec::new();
    let mut seed = 0x9e37_79b9_u64;
    for i in 0..args.runs.max(1) {
        let y = if i % 2 == 0 { 0.15 } else { -0.15 };
        robot
            .start_linear(&LinearMove {
                pose: [0.3, y, 0.3, std::f64::consts::PI, 0.0, 0.0],
                speed_mps: 0.1,
                accel_mps2: 0.5,
            })
            .map_err(Failure::other)?;
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let cycles = 50 + (seed % 100) as usize;
        for _ in 0..cycles {
            robot.read_state().map_err(Failure::other)?;
        }
        let before = fake.snapshot().commands.len();
        let t0 = Instant::now();
        robot.stop(2.0).map_err(Failure::other)?;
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
        while robot.read_state().map_err(Failure::other)?.tcp_speed_mps > 0.0 {}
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
        "  stop() call itself (driver thread + ur_rtde send): median {:.2} ms, max {:.2} ms",
        q(&call, 0.5),
        q(&call, 1.0)
    );
    println!(
        "  goal: ≤ 1 control cycle from the STOP to the arm (ratio = median / cycle: {:.2})",
        q(&lat, 0.5) / cycle_ms
    );
    Ok(0)
}
