//! `pleura cameras` (the RealSense devices connected) and `pleura capture`
//! (one capture of the configured `[[cameras]]`, live or playback, written
//! as a `pleura-capture/1` folder: a real session becomes a replay
//! fixture). Both need a build with the `realsense` feature; without it
//! they say so (exit 64).

use std::path::PathBuf;

use pleura::config::PleuraConfig;

use super::Failure;

#[derive(clap::Args)]
pub struct ListArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct CaptureArgs {
    /// The capture folder to write (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// The posture to record in capture.json.
    #[arg(long, value_enum, default_value = "unknown")]
    pub posture: PostureArg,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum PostureArg {
    Front,
    Side,
    Unknown,
}

impl From<PostureArg> for pleura_camera::Posture {
    fn from(p: PostureArg) -> Self {
        match p {
            PostureArg::Front => Self::Front,
            PostureArg::Side => Self::Side,
            PostureArg::Unknown => Self::Unknown,
        }
    }
}

#[cfg(not(feature = "realsense"))]
fn unbuilt() -> Failure {
    Failure::config(anyhow::anyhow!(
        "this pleura was built without the `realsense` feature (scripts/setup_realsense.sh, then cargo build --features realsense)"
    ))
}

#[cfg(not(feature = "realsense"))]
pub fn list(_: &ListArgs) -> Result<u8, Failure> {
    Err(unbuilt())
}

#[cfg(not(feature = "realsense"))]
pub fn capture(_: &CaptureArgs, _: &PleuraConfig) -> Result<u8, Failure> {
    Err(unbuilt())
}

#[cfg(feature = "realsense")]
fn unavailable(e: impl Into<anyhow::Error>) -> Failure {
    Failure {
        error: e.into(),
        code: super::ctl::EXIT_UNAVAILABLE,
    }
}

#[cfg(feature = "realsense")]
pub fn list(args: &ListArgs) -> Result<u8, Failure> {
    let devs = pleura_camera::realsense::list_devices().map_err(unavailable)?;
    if args.json {
        let v: Vec<serde_json::Value> = devs
            .iter()
            .map(|d| {
                serde_json::json!({
                    "serial": d.serial, "product": d.product, "firmware": d.firmware,
                    "usb": d.usb, "product_line": d.product_line,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(Failure::other)?
        );
    } else if devs.is_empty() {
        println!("no RealSense device connected");
    } else {
        println!("{:<14} {:<24} {:<12} usb", "serial", "product", "firmware");
        for d in &devs {
            println!(
                "{:<14} {:<24} {:<12} {}",
                d.serial, d.product, d.firmware, d.usb
            );
            if let Some(w) = d.usb_warning() {
                println!("  warning: {w}");
            }
        }
    }
    Ok(0)
}

/// The configured cameras as a source (each with its calibration read).
#[cfg(feature = "realsense")]
pub fn source(cfg: &PleuraConfig) -> Result<pleura_camera::realsense::RealSenseSource, Failure> {
    use std::time::Duration;
    if cfg.cameras.is_empty() {
        return Err(Failure::config(anyhow::anyhow!(
            "no [[cameras]] in the configuration (docs/cameras.md)"
        )));
    }
    let mut cams = Vec::with_capacity(cfg.cameras.len());
    for c in &cfg.cameras {
        let bfc = c
            .base_from_color(std::path::Path::new("."))
            .map_err(|e| Failure::config(anyhow::anyhow!("camera {}: {e}", c.name)))?;
        cams.push((c.clone(), bfc));
    }
    let backoff = pleura_camera::realsense::Backoff {
        initial: Duration::from_secs_f64(cfg.daemon.restart_backoff_s),
        max: Duration::from_secs_f64(cfg.daemon.restart_backoff_max_s),
    };
    Ok(pleura_camera::realsense::RealSenseSource::new(
        cams,
        backoff,
        Duration::from_secs_f64(cfg.daemon.max_camera_skew_ms / 1e3),
        3,
    ))
}

#[cfg(feature = "realsense")]
pub fn capture(args: &CaptureArgs, cfg: &PleuraConfig) -> Result<u8, Failure> {
    use anyhow::Context as _;
    use pleura_camera::RgbdSource;
    if args.out.exists() && std::fs::read_dir(&args.out).map_or(true, |mut d| d.next().is_some()) {
        return Err(Failure::config(anyhow::anyhow!(
            "{} exists and is not empty: a capture never overwrites one",
            args.out.display()
        )));
    }
    let mut src = source(cfg)?;
    let hook: pleura_camera::realsense::HealthHook = std::sync::Arc::new(|name, r| match r {
        pleura_camera::realsense::Report::Health(pleura_camera::realsense::Health::Streaming {
            device,
            warnings,
        }) => {
            tracing::info!(camera = name, serial = %device.serial, firmware = %device.firmware, usb = %device.usb, "streaming");
            for w in warnings {
                tracing::warn!(camera = name, "{w}");
            }
        }
        pleura_camera::realsense::Report::Health(pleura_camera::realsense::Health::Fault {
            error,
            ..
        }) => {
            tracing::warn!(camera = name, "{error}");
        }
        _ => {}
    });
    src = src.with_hook(hook);
    src.connect().map_err(unavailable)?;
    src.activate().map_err(unavailable)?;
    let mut capture = src.capture().map_err(unavailable)?;
    let skew = src.last_skew_ms().unwrap_or(0.0);
    let _ = src.shutdown();
    capture.meta.posture = args.posture.into();
    pleura_camera::write_capture(&args.out, &capture)
        .with_context(|| format!("writing {}", args.out.display()))
        .map_err(Failure::other)?;
    // What was written must read back as a valid capture.
    pleura_camera::read_capture(&args.out)
        .with_context(|| format!("{} does not read back", args.out.display()))
        .map_err(Failure::other)?;
    for v in &capture.views {
        let d = v.meta.device.as_ref();
        println!(
            "{}: serial {} firmware {} depth #{} colour #{} ({} depth frame{})",
            v.meta.name,
            v.meta.serial.as_deref().unwrap_or("?"),
            d.map_or("?", |d| d.firmware.as_str()),
            d.map_or(0, |d| d.depth.number),
            d.map_or(0, |d| d.color.number),
            d.map_or(1, |d| d.depth_frames),
            if d.map_or(1, |d| d.depth_frames) == 1 {
                ""
            } else {
                "s, median"
            },
        );
    }
    println!(
        "wrote {} ({} views, {skew:.1} ms apart)",
        args.out.display(),
        capture.views.len()
    );
    Ok(0)
}
