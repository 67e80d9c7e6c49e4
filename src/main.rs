//! The `pleura` command line. The binary owns I/O, logging and exit codes;
//! the method lives in the library.

mod cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Exit code for bad configuration or usage (sysexits `EX_USAGE`).
pub const EXIT_CONFIG: u8 = 64;
/// Exit code for a malformed capture (sysexits `EX_DATAERR`).
pub const EXIT_DATA: u8 = 65;
/// Exit code when localization ran but refused at least one target.
pub const EXIT_REFUSED: u8 = 3;
/// Exit code when an output could not be written, or on an internal
/// failure (a worker thread gone).
pub const EXIT_INTERNAL: u8 = 1;

/// The exit codes, as `--help` prints them (README.md lists the same).
const EXIT_CODES_HELP: &str = "\
Exit codes:
  0   done: every requested target placed (fit, eval: at least one capture used)
  1   an output could not be written, or an internal failure (the pose worker stopped or timed out)
  3   ran, and refused at least one target (pose: no person found)
  64  bad configuration (a pose model that does not run as configured included), ratios file or command line
  65  malformed or unusable input data (fit, eval: no capture could be used)
  69  ctl: the daemon cannot be reached or did not answer in time; cameras, capture: a camera is missing or failed";

#[derive(Parser)]
#[command(
    name = "pleura",
    version,
    about = "Robotic lung-ultrasound cell: scan-target localization",
    after_help = EXIT_CODES_HELP
)]
struct Cli {
    /// Configuration file (TOML); defaults apply where it is silent.
    #[arg(long, global = true)]
    config: Option<std::path::PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Localize the scan targets in one capture folder.
    Localize(cmd::localize::Args),
    /// Time fusion + targets on a capture; prints the median and peak memory.
    Bench(cmd::bench::Args),
    /// Write the project's own synthetic torso capture (exact truth).
    MakeFixture(cmd::fixture::Args),
    /// Write synthetic subjects (both postures) as capture folders.
    Synth(cmd::synth::Args),
    /// Fit the ratio models on captures with truth.json.
    Fit(cmd::fit::Args),
    /// Leave-one-out evaluation with the paper's metrics and plots.
    Eval(cmd::eval::Args),
    /// Time synth + fit + leave-one-out evaluation of N subjects in memory.
    BenchEval(cmd::bench_eval::Args),
    /// Time trigger -> targets through the daemon over TCP (p50, p99).
    BenchDaemon(cmd::bench_daemon::Args),
    /// Time the configured [[cameras]] → capture model: raw, aligned, median.
    #[cfg(feature = "realsense")]
    BenchCameras(cmd::bench_cameras::Args),
    /// STOP latency: `ur_rtde` driver → fake UR controller, in control cycles.
    #[cfg(feature = "ur-rtde")]
    BenchStop(cmd::bench_stop::Args),
    /// Eye-to-hand calibration with an AprilTag: plan, synth, solve, check, bench.
    Calibrate(cmd::calibrate::Args),
    /// List the RealSense devices connected (serial, firmware, USB link).
    Cameras(cmd::cameras::ListArgs),
    /// One capture of the configured [[cameras]] (live or playback),
    /// written as a pleura-capture/1 folder.
    Capture(cmd::cameras::CaptureArgs),
    /// Run the fake UR controller (dashboard, script and RTDE servers).
    SimUr(cmd::sim_ur::Args),
    /// Run the bedside service: the operator protocol over TCP, the scan
    /// session, the cameras (replay), the arm.
    Daemon(cmd::daemon::Args),
    /// Send one request to the daemon and follow what it starts.
    Ctl(cmd::ctl::Args),
    /// Read the daemon's journal: list, show, export.
    Journal(cmd::daemon::journal::Args),
    /// Run a pose model on an image or a capture's views.
    #[cfg(feature = "onnx")]
    Pose(cmd::pose::Args),
    /// Time each configured pose model per image and for both views.
    #[cfg(feature = "onnx")]
    BenchPose(cmd::bench_pose::Args),
}

fn main() -> ExitCode {
    cmd::logging::init();
    // A usage error (an unknown flag, a number out of range, NaN) is exit
    // 64 like a bad configuration; help and version are not errors.
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_CONFIG } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let cfg = match cmd::load_config(cli.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("pleura: bad configuration: {e:#}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    let r = match cli.command {
        Command::Localize(a) => cmd::localize::run(&a, &cfg),
        Command::Bench(a) => cmd::bench::run(&a, &cfg),
        Command::MakeFixture(a) => cmd::fixture::run(&a),
        Command::Synth(a) => cmd::synth::run(&a, &cfg),
        Command::Fit(a) => cmd::fit::run(&a, &cfg),
        Command::Eval(a) => cmd::eval::run(&a, &cfg),
        Command::BenchEval(a) => cmd::bench_eval::run(&a, &cfg),
        Command::BenchDaemon(a) => cmd::bench_daemon::run(&a, &cfg),
        #[cfg(feature = "realsense")]
        Command::BenchCameras(a) => cmd::bench_cameras::run(&a, &cfg),
        Command::Calibrate(a) => cmd::calibrate::run(&a, &cfg),
        Command::Cameras(a) => cmd::cameras::list(&a),
        Command::Capture(a) => cmd::cameras::capture(&a, &cfg),
        Command::SimUr(a) => cmd::sim_ur::run(&a),
        Command::Daemon(a) => cmd::daemon::run(&a, &cfg),
        Command::Ctl(a) => cmd::ctl::run(&a),
        Command::Journal(a) => cmd::daemon::journal::run(&a, &cfg),
        #[cfg(feature = "ur-rtde")]
        Command::BenchStop(a) => cmd::bench_stop::run(&a, &cfg),
        #[cfg(feature = "onnx")]
        Command::Pose(a) => cmd::pose::run(&a, &cfg),
        #[cfg(feature = "onnx")]
        Command::BenchPose(a) => cmd::bench_pose::run(&a, &cfg),
    };
    match r {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("pleura: {:#}", e.error);
            ExitCode::from(e.code)
        }
    }
}
