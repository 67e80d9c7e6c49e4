//! `pleura daemon`: the bedside service. The binary owns a tokio runtime;
//! the session task ([`hub`]) owns the scan session; the command server
//! ([`server`]) speaks the operator protocol; the motion thread
//! ([`motion`]) owns the arm; the cell's blocking work ([`cell`]: capture,
//! pose + targets, the patient check) runs on tokio's blocking pool. Every
//! channel between them is bounded (ARCHITECTURE.md, "Threads and
//! channels"). Shutdown is an input — SIGTERM, SIGINT or the `shutdown`
//! command: motion is refused from then on, the arm is stopped and brought
//! to rest, and the process exits within `[daemon] shutdown_grace_s`.

mod cell;
mod hub;
pub mod journal;
mod motion;
mod notify;
mod server;

use std::sync::Arc;
use std::time::Duration;

use pleura::config::PleuraConfig;
use pleura::protocol::Command;
use pleura::session::{Session, SessionLimits};
use tokio::sync::{broadcast, mpsc, oneshot, Semaphore};

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Listen here instead of `[server] listen` (port 0: any free port; the
    /// address is printed on stdout).
    #[arg(long)]
    pub listen: Option<String>,
}

/// Session-task queue: requests and job results (a full queue makes the
/// senders wait: back-pressure; STOP never waits, it goes to the motion
/// thread first).
const HUB_QUEUE: usize = 64;
/// Motion-thread messages awaiting the session task (a full queue stops
/// the arm: see motion.rs).
const MOTION_QUEUE: usize = 1024;
/// Events awaiting each client's writer.
const EVENT_QUEUE: usize = 1024;

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let mut cfg = cfg.clone();
    if let Some(l) = &args.listen {
        cfg.server.listen.clone_from(l);
        cfg.server
            .validate()
            .map_err(|e| Failure::config(anyhow::anyhow!("--listen: {e}")))?;
    }
    let opts = super::options(&cfg, None, None)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(8)
        .thread_name("pleura-daemon")
        .enable_all()
        .build()
        .map_err(|e| Failure::other(anyhow::anyhow!("cannot start the runtime: {e}")))?;
    let r = rt.block_on(main(cfg, opts));
    // A capture or localization still on the blocking pool (shutdown came
    // mid-way) is not waited for beyond this.
    rt.shutdown_timeout(Duration::from_secs(2));
    r
}

async fn main(cfg: PleuraConfig, opts: pleura::method::LocalizeOptions) -> Result<u8, Failure> {
    let addr = cfg
        .server
        .listen_addr()
        .map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let notifier = notify::Notifier::from_env();
    // Loading a pose model (and, next, the cameras) may take a while.
    notifier.send("EXTEND_TIMEOUT_USEC=60000000\nSTATUS=starting: pose worker, arm, journal");
    let pose = start_pose(&cfg)?;
    let driver =
        motion::driver(&cfg).map_err(|e| Failure::config(anyhow::anyhow!("robot: {e}")))?;
    let arm = driver.describe();
    let (motion_tx, mut motion_rx) = mpsc::channel(MOTION_QUEUE);
    let motion =
        motion::spawn(&cfg, driver, motion_tx).map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Failure::config(anyhow::anyhow!("cannot listen on {addr}: {e}")))?;
    let local = listener
        .local_addr()
        .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    let (events, _) = broadcast::channel(EVENT_QUEUE);
    let (hub_tx, mut hub_rx) = mpsc::channel(HUB_QUEUE);
    let limits = SessionLimits {
        max_localization_age_s: cfg.motion.approach.max_localization_age_s,
        max_displacement_m: cfg.daemon.max_displacement_m,
    };
    let grace = Duration::from_secs_f64(cfg.daemon.shutdown_grace_s);
    let journal = journal::Journal::open(std::path::Path::new(&cfg.journal.path), cell::now_s())
        .map_err(|e| Failure::config(anyhow::anyhow!("[journal] {e}")))?;
    for s in &journal.interrupted {
        tracing::warn!(
            session = s,
            "the journal's session {s} was left open by a crash: marked interrupted"
        );
    }
    journal.record(
        cell::now_s(),
        "start",
        &serde_json::json!({
            "session": journal.session,
            "interrupted": journal.interrupted,
            "listen": local.to_string(),
            "robot": arm,
            "replay_front": cfg.daemon.replay_front,
            "replay_side": cfg.daemon.replay_side,
        }),
    );
    let cell = Arc::new(cell::Cell {
        cfg: cfg.clone(),
        opts,
        pose,
        captures: cfg.journal.write_captures.then(|| journal.captures.clone()),
    });
    let mut hub = hub::Hub::new(
        Session::new(limits),
        cell,
        motion,
        events.clone(),
        hub_tx.clone(),
        journal,
    );
    // The server's STOP fast path: the flag the motion loop reads first
    // every cycle, set directly (no queue, no hop through the session).
    let stop_flag = hub.motion().stopper();
    let shared = server::Shared {
        cfg: cfg.server.clone(),
        hub: hub_tx.clone(),
        events: events.clone(),
        stop: Arc::new(move || stop_flag.store(true, std::sync::atomic::Ordering::SeqCst)),
        clients: Arc::new(Semaphore::new(cfg.server.max_clients)),
    };
    let server = tokio::spawn(server::serve(listener, shared));
    println!("pleura daemon: listening on {local}");
    tracing::info!(%local, "pleura daemon ready");
    notifier.send(&format!("READY=1\nSTATUS={}", readiness(&cfg, &local, arm)));
    // WATCHDOG=1 at half the period, and only while every component's
    // heartbeat is fresh: the motion loop has cycled since the last ping,
    // the journal's writer runs (the session task is the one pinging).
    let ping_every = notifier
        .watchdog
        .map_or(Duration::from_secs(3600), |w| w / 2);
    let mut ping = tokio::time::interval(ping_every);
    let mut last_cycles = hub.motion().cycles();
    let mut sigterm = signal(tokio::signal::unix::SignalKind::terminate())?;
    let mut sigint = signal(tokio::signal::unix::SignalKind::interrupt())?;
    loop {
        tokio::select! {
            Some(m) = motion_rx.recv() => hub.motion_msg(m),
            Some(m) = hub_rx.recv() => hub.result(m),
            _ = sigterm.recv() => shutdown_request(&mut hub, "SIGTERM"),
            _ = sigint.recv() => shutdown_request(&mut hub, "SIGINT"),
            _ = ping.tick(), if notifier.watchdog.is_some() => {
                let cycles = hub.motion().cycles();
                if cycles > last_cycles && hub.journal().alive() {
                    notifier.send("WATCHDOG=1");
                } else {
                    tracing::error!(cycles, "a component's heartbeat is stale: the service watchdog is not fed");
                }
                last_cycles = cycles;
            }
        }
        if hub.exiting {
            break;
        }
    }
    // The arm comes to rest (the session already told it to stop) while
    // its events still reach the clients; then the motion thread ends and
    // the server closes.
    notifier.send("STOPPING=1\nSTATUS=stopping: bringing the arm to rest");
    hub.motion().begin_shutdown();
    let deadline = tokio::time::Instant::now() + grace;
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    while !hub.motion().is_finished() && tokio::time::Instant::now() < deadline {
        tokio::select! {
            Some(m) = motion_rx.recv() => hub.motion_msg(m),
            _ = tick.tick() => {}
        }
    }
    while let Ok(m) = motion_rx.try_recv() {
        hub.motion_msg(m);
    }
    let rested = hub.motion().is_finished();
    // Let the writers send the last events.
    tokio::time::sleep(Duration::from_millis(50)).await;
    server.abort();
    let (motion, journal) = hub.into_parts();
    journal.close(cell::now_s());
    if rested {
        motion.join();
        tracing::info!("pleura daemon: stopped");
        Ok(0)
    } else {
        Err(Failure::other(anyhow::anyhow!(
            "the arm did not come to rest within {} s of the shutdown",
            grace.as_secs_f64()
        )))
    }
}

/// What `STATUS=` says once ready: where it listens, and what runs
/// degraded.
fn readiness(cfg: &PleuraConfig, local: &std::net::SocketAddr, arm: &str) -> String {
    let mut degraded = Vec::new();
    if cfg.daemon.replay_front.is_empty() {
        degraded.push("no camera source for the front posture");
    }
    if cfg.daemon.replay_side.is_empty() {
        degraded.push("no camera source for the side posture");
    }
    let simulated;
    if cfg.robot.driver != pleura::config::RobotDriver::UrRtde {
        simulated = format!("arm: {arm}");
        degraded.push(&simulated);
    }
    format!(
        "ready on {local}; cameras: replay; degraded: {}",
        if degraded.is_empty() {
            "none".to_owned()
        } else {
            degraded.join(", ")
        }
    )
}

fn shutdown_request(hub: &mut hub::Hub, why: &str) {
    tracing::info!("{why}: shutting down");
    let (tx, _rx) = oneshot::channel();
    hub.request(&Command::Shutdown {}, tx);
    if !hub.exiting {
        // Already shutting down (or refused): stop the arm and leave.
        hub.stop_now();
        hub.exiting = true;
    }
}

fn signal(kind: tokio::signal::unix::SignalKind) -> Result<tokio::signal::unix::Signal, Failure> {
    tokio::signal::unix::signal(kind)
        .map_err(|e| Failure::other(anyhow::anyhow!("signal handler: {e}")))
}

#[cfg(feature = "onnx")]
fn start_pose(cfg: &PleuraConfig) -> Result<Option<Arc<dyn pleura_pose::PoseService>>, Failure> {
    if cfg.daemon.keypoints != pleura::config::KeypointSourceConfig::Model {
        return Ok(None);
    }
    let w = super::pose::start_worker(cfg, std::slice::from_ref(&cfg.pose.model))?;
    Ok(Some(Arc::new(w)))
}

#[cfg(not(feature = "onnx"))]
fn start_pose(cfg: &PleuraConfig) -> Result<Option<Arc<dyn pleura_pose::PoseService>>, Failure> {
    if cfg.daemon.keypoints == pleura::config::KeypointSourceConfig::Model {
        return Err(Failure::config(anyhow::anyhow!(
            "[daemon] keypoints = \"model\" needs pleura built with the `onnx` feature"
        )));
    }
    Ok(None)
}
