#![allow(clippy::doc_markdown)] // ur_rtde and fault-plan key names are prose here
//! `pleura sim-ur`: the fake UR controller on its own (dashboard 29999,
//! script 30003, RTDE 30004), for ur_rtde, the daemon or anyone's scripts
//! without a robot. Logs every command it executes; runs until killed.

use std::net::IpAddr;
use std::path::PathBuf;

use anyhow::Context;
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use pleura_robot::sim::FaultPlan;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Loopback address to listen on (parallel fakes: 127.0.0.N).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// A fault plan (TOML): refuse_connect, refuse_program, disconnect_at_s,
    /// stream_stops_at_s, protective_stop_at_s, [contact] surface_point,
    /// normal, stiffness_n_per_m.
    #[arg(long)]
    pub fault_plan: Option<PathBuf>,
    /// Stop after this many seconds (default: run until killed).
    #[arg(long, value_parser = super::args::seconds)]
    pub seconds: Option<f64>,
    /// Listen on a non-loopback address (off by default: a fake controller
    /// reachable from a network is a hazard).
    #[arg(long)]
    pub allow_non_loopback: bool,
}

/// Parse a fault plan file.
pub fn read_fault_plan(path: &std::path::Path) -> anyhow::Result<FaultPlan> {
    let text = super::read_text_file(path, "fault plan")?;
    let plan: FaultPlan = pleura::config::parse_toml(&text)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("fault plan {}", path.display()))?;
    plan.validate()
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("fault plan {}", path.display()))?;
    Ok(plan)
}

pub fn run(args: &Args) -> Result<u8, Failure> {
    let faults = match &args.fault_plan {
        Some(p) => read_fault_plan(p).map_err(Failure::config)?,
        None => FaultPlan::default(),
    };
    if !args.host.is_loopback() && !args.allow_non_loopback {
        return Err(Failure::config(anyhow::anyhow!(
            "--host {} is not a loopback address (add --allow-non-loopback to mean it)",
            args.host
        )));
    }
    let fake = FakeUr::start(&FakeUrConfig {
        host: args.host,
        faults,
        allow_non_loopback: args.allow_non_loopback,
        ..FakeUrConfig::default()
    })
    .with_context(|| format!("binding the fake controller's ports on {}", args.host))
    .map_err(Failure::other)?;
    eprintln!(
        "sim-ur: fake UR controller on {} (dashboard), {} (script), {} (RTDE)",
        fake.dashboard_addr, fake.script_addr, fake.rtde_addr
    );
    let mut printed = 0usize;
    let start = std::time::Instant::now();
    loop {
        fake.wait_for(std::time::Duration::from_millis(200), |s| {
            s.commands.len() > printed
        });
        let s = fake.snapshot();
        for c in &s.commands[printed..] {
            println!("{:10.3} {c}", s.time_s);
        }
        printed = s.commands.len();
        if args
            .seconds
            .is_some_and(|t| start.elapsed().as_secs_f64() >= t)
        {
            return Ok(0);
        }
    }
}
