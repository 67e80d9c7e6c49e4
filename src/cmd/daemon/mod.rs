//! `pleura daemon`: the bedside service. The binary owns a tokio runtime;
//! the session task ([`hub`]) owns the scan session; the command server
//! ([`server`]) speaks the operator protocol; the motion thread
//! ([`motion`]) owns the arm; the cell's blocking work ([`cell`]: capture,
//! pose + targets, the patient check) runs on tokio's blocking pool. Every
//! channel between them is bounded (ARCHITECTURE.md, "Threads and
//! channels"). Shutdown is an input — SIGTERM, SIGINT or the `shutdown`
//! command: motion is refused from then on, the arm is stopped and brought
//! to rest, and the process exits within `[daemon] shutdown_grace_s`.

#[cfg(feature = "ur-rtde")]
pub(crate) mod arm_lock;
mod cameras;
mod cell;
mod components;
mod hub;
pub mod journal;
#[cfg(feature = "realsense")]
mod live_cameras;
pub(crate) mod motion;
mod notify;
#[cfg_attr(not(feature = "onnx"), allow(dead_code))]
mod pose;
mod retention;
mod server;
mod web;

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
    /// Serve the operator's page here instead of `[server] http_listen`
    /// (port 0: any free port, printed on stdout; empty: no page).
    #[arg(long)]
    pub http_listen: Option<String>,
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
/// Component lifecycle changes awaiting the session task (full: dropped
/// and counted; `status` always shows the current state).
const COMPONENT_QUEUE: usize = 256;
/// The health monitor's period (it also times out unconfirmed STOPs: a
/// tenth of [`pleura::coord::hub::STOP_ACK_TIMEOUT_S`]'s resolution is
/// enough).
const HEALTH_EVERY: Duration = Duration::from_millis(100);
/// Journal commits the session task waits for (a plan's record).
const COMMIT_QUEUE: usize = 64;

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let mut cfg = cfg.clone();
    if let Some(l) = &args.listen {
        cfg.server.listen.clone_from(l);
        cfg.server
            .validate()
            .map_err(|e| Failure::config(anyhow::anyhow!("--listen: {e}")))?;
    }
    if let Some(l) = &args.http_listen {
        cfg.server.http_listen.clone_from(l);
        cfg.server
            .validate()
            .map_err(|e| Failure::config(anyhow::anyhow!("--http-listen: {e}")))?;
    }
    real_arm_on_live_cameras(&cfg).map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let opts = super::options(&cfg, None, None)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(8)
        .thread_name("pleura-daemon")
        .enable_all()
        .build()
        .map_err(|e| Failure::other(anyhow::anyhow!("cannot start the runtime: {e}")))?;
    let r = rt.block_on(main(cfg, &opts));
    // A capture or localization still on the blocking pool (shutdown came
    // mid-way) is not waited for beyond this.
    rt.shutdown_timeout(Duration::from_secs(2));
    r
}

async fn main(cfg: PleuraConfig, opts: &pleura::method::LocalizeOptions) -> Result<u8, Failure> {
    let addr = cfg
        .server
        .listen_addr()
        .map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let notifier = notify::Notifier::from_env();
    // Loading a pose model, starting the cameras and the arm may take a while.
    notifier
        .send("EXTEND_TIMEOUT_USEC=60000000\nSTATUS=starting: cameras, pose worker, arm, journal");
    let (changes_tx, mut changes_rx) = mpsc::channel(COMPONENT_QUEUE);
    let lost_changes = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let registry = components::Registry::default();
    let backoff = components::Backoff::new(
        Duration::from_secs_f64(cfg.daemon.restart_backoff_s),
        Duration::from_secs_f64(cfg.daemon.restart_backoff_max_s),
    );
    let cameras = if cfg.cameras.is_empty() {
        replay_cameras(&cfg, &registry, &changes_tx, &lost_changes)?
    } else {
        live_cameras(&cfg, &registry, &changes_tx, &lost_changes)?
    };
    let pose = start_pose(&cfg, &registry, &changes_tx, &lost_changes, backoff)?;
    let driver =
        motion::driver(&cfg).map_err(|e| Failure::config(anyhow::anyhow!("robot: {e}")))?;
    let arm = driver.describe();
    let (motion_tx, mut motion_rx) = mpsc::channel(MOTION_QUEUE);
    // Where the last approach left the probe: judged against the arm's
    // first reading before anything is commanded (a crash mid-scan).
    let last = journal::last_approach(std::path::Path::new(&cfg.journal.path))
        .map_err(|e| Failure::config(anyhow::anyhow!("[journal] {e}")))?;
    let motion = motion::spawn(&cfg, driver, last, motion_tx)
        .map_err(|e| Failure::config(anyhow::anyhow!(e)))?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Failure::config(anyhow::anyhow!("cannot listen on {addr}: {e}")))?;
    let local = listener
        .local_addr()
        .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    let http =
        match cfg
            .server
            .http_addr()
            .map_err(|e| Failure::config(anyhow::anyhow!(e)))?
        {
            None => None,
            Some(a) => Some(tokio::net::TcpListener::bind(a).await.map_err(|e| {
                Failure::config(anyhow::anyhow!("cannot serve the page on {a}: {e}"))
            })?),
        };
    let (events, _) = broadcast::channel(EVENT_QUEUE);
    let (hub_tx, mut hub_rx) = mpsc::channel(HUB_QUEUE);
    let limits = SessionLimits {
        max_localization_age_s: cfg.motion.approach.max_localization_age_s,
        max_displacement_m: cfg.daemon.max_displacement_m,
    };
    let grace = Duration::from_secs_f64(cfg.daemon.shutdown_grace_s);
    let (commit_tx, mut commit_rx) = mpsc::channel(COMMIT_QUEUE);
    let journal = journal::Journal::open(
        std::path::Path::new(&cfg.journal.path),
        cell::now_s(),
        &cfg.journal,
        commit_tx,
    )
    .map_err(|e| Failure::config(anyhow::anyhow!("[journal] {e}")))?;
    if !journal.pruned_at_start.sessions.is_empty() || !journal.pruned_at_start.frames.is_empty() {
        tracing::info!(
            sessions = journal.pruned_at_start.sessions.len(),
            frames = journal.pruned_at_start.frames.len(),
            "journal retention at start pruned"
        );
    }
    journal.record(
        cell::now_s(),
        "retention",
        &serde_json::to_value(&journal.pruned_at_start).unwrap_or_default(),
    );
    // The free-space floor from the first request on.
    if let Some((_, v)) = journal.check_disk() {
        tracing::warn!("journal disk: {v}");
        journal.record(cell::now_s(), "disk", &v);
    }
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
            "cameras": cfg.cameras.iter().map(|c| serde_json::json!({
                "name": c.name, "serial": c.serial, "playback": c.playback,
            })).collect::<Vec<_>>(),
        }),
    );
    // Ready once the cameras stream (or, degraded, after the capture
    // timeout: they go on recovering).
    let wait = Duration::from_secs_f64(cfg.daemon.capture_timeout_s);
    let cameras = tokio::task::spawn_blocking(move || {
        if !cameras.wait_active(wait) {
            tracing::warn!("not every camera streams yet: starting degraded (STATUS= names them)");
        }
        cameras
    })
    .await
    .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
    let journal_captures = journal.captures.clone();
    let cell = Arc::new(cell::Cell {
        cfg: cfg.clone(),
        opts: *opts,
        pose: pose.clone().map(|p| p as Arc<dyn pleura_pose::PoseService>),
        cameras,
        captures: cfg.journal.write_captures.then(|| journal.captures.clone()),
    });
    // The server's STOP fast path: the epoch the motion loop acts on
    // before anything else, bumped directly and the loop woken (no queue,
    // no hop through the session); the session task is told too.
    let signal = motion.signal();
    let pages_open = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut hub = hub::Shell::new(hub::Parts {
        pages_open: pages_open.clone(),
        session: Session::new(limits),
        cell: cell.clone(),
        motion,
        events: events.clone(),
        tx: hub_tx.clone(),
        journal,
        registry: registry.clone(),
    });
    let shared = server::Shared {
        cfg: cfg.server.clone(),
        hub: hub_tx.clone(),
        events: events.clone(),
        signal: signal.clone(),
        clients: Arc::new(Semaphore::new(cfg.server.max_clients)),
        overflow: Arc::new(Semaphore::new(server::OVERFLOW_CONNECTIONS)),
        pages_open,
    };
    let page = match http {
        None => None,
        Some(l) => {
            let at = l
                .local_addr()
                .map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
            let info = serde_json::json!({
                "contact_force_n": cfg.motion.approach.contact_force_n,
                "max_contact_force_n": cfg.motion.envelope.max_contact_force_n,
            });
            let session = web::new_session_token().map_err(|e| {
                Failure::other(anyhow::anyhow!(
                    "the page's session token: /dev/urandom: {e}"
                ))
            })?;
            let web = web::Web::new(
                shared.clone(),
                std::path::PathBuf::from(&cfg.journal.path),
                cfg.journal.write_captures.then(|| journal_captures.clone()),
                info,
                at,
                session,
            );
            Some((at, tokio::spawn(web::serve(l, web))))
        }
    };
    let server = tokio::spawn(server::serve(listener, shared));
    println!("pleura daemon: listening on {local}");
    if let Some((at, _)) = &page {
        println!("pleura daemon: page on http://{at}/");
        tracing::info!(%at, "the operator's page is served");
    }
    tracing::info!(%local, "pleura daemon ready");
    let mut last_status = readiness(
        &cfg,
        &local,
        arm,
        &registry,
        hub.journal().disk_warning().as_deref(),
    );
    notifier.send(&format!("READY=1\nSTATUS={last_status}"));
    // WATCHDOG=1 at half the period, and only while every component's
    // heartbeat is fresh: the motion loop has cycled since the last ping,
    // the journal's writer runs, every camera task and the pose worker's
    // supervisor have run their loops (the session task is the one
    // pinging; the health monitor below keeps the pose beat honest).
    let ping_every = notifier
        .watchdog
        .map_or(Duration::from_secs(3600), |w| w / 2);
    let mut ping = tokio::time::interval(ping_every);
    let mut health = tokio::time::interval(HEALTH_EVERY);
    let mut last_cycles = hub.motion().cycles();
    let mut last_journal = hub.journal().progress();
    let mut sigterm = unix_signal(tokio::signal::unix::SignalKind::terminate())?;
    let mut sigint = unix_signal(tokio::signal::unix::SignalKind::interrupt())?;
    loop {
        tokio::select! {
            // A STOP first, whatever else waits.
            biased;
            () = signal.hub.notified() => hub.stop_signal(),
            Some(m) = motion_rx.recv() => hub.motion_msg(m),
            Some(c) = commit_rx.recv() => hub.committed(c),
            Some(m) = hub_rx.recv() => hub.message(m),
            _ = sigterm.recv() => shutdown_request(&mut hub, "SIGTERM"),
            _ = sigint.recv() => shutdown_request(&mut hub, "SIGINT"),
            Some(c) = changes_rx.recv() => hub.component(&c, lost_changes.load(std::sync::atomic::Ordering::Relaxed)),
            _ = health.tick() => {
                if let Some(p) = &pose {
                    p.check();
                }
                hub.tick();
                hub.housekeeping(cfg.journal.prune_every_s);
            }
            _ = ping.tick(), if notifier.watchdog.is_some() => {
                let cycles = hub.motion().cycles();
                let fresh = registry.heartbeats_fresh(ping_every.max(Duration::from_secs(2)));
                let journal = hub.journal().progress();
                let writing = journal_writing(hub.journal().alive(), journal, last_journal);
                if cycles > last_cycles && writing && fresh.is_ok() {
                    // What runs degraded, said as it changes.
                    let status =
                        readiness(
                        &cfg,
                        &local,
                        arm,
                        &registry,
                        hub.journal().disk_warning().as_deref(),
                    );
                    if status == last_status {
                        notifier.send("WATCHDOG=1");
                    } else {
                        notifier.send(&format!("WATCHDOG=1\nSTATUS={status}"));
                        last_status = status;
                    }
                } else {
                    tracing::error!(cycles, ?journal, writing, stale = ?fresh.err(), "a component's heartbeat is stale: the service watchdog is not fed");
                }
                last_cycles = cycles;
                last_journal = journal;
            }
        }
        if hub.exiting() {
            break;
        }
    }
    // The arm comes to rest (the session already told it to stop), backs
    // out and parks while its events still reach the clients; then the
    // motion thread ends and the server closes.
    notifier.send("STOPPING=1\nSTATUS=stopping: bringing the arm to rest");
    hub.motion().begin_shutdown();
    let deadline = tokio::time::Instant::now() + grace;
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    while !hub.motion().is_finished() && tokio::time::Instant::now() < deadline {
        tokio::select! {
            biased;
            () = signal.hub.notified() => hub.stop_signal(),
            Some(m) = motion_rx.recv() => hub.motion_msg(m),
            Some(c) = commit_rx.recv() => hub.committed(c),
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
    if let Some((_, p)) = page {
        p.abort();
    }
    let (motion, journal) = hub.into_parts();
    cell.cameras.shutdown();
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

/// The journal's writer makes progress: its thread runs, and nothing
/// waits for it or a transaction committed since the last ping
/// (`progress`: commits so far, records waiting). A writer that lives but
/// is stuck (a disk that blocks every write) is not fed to the watchdog.
fn journal_writing(alive: bool, now: (usize, usize), last: (usize, usize)) -> bool {
    alive && (now.1 == 0 || now.0 > last.0)
}

/// A real arm never moves on recorded data: `[robot] driver = "ur-rtde"`
/// with replay cameras (no `[[cameras]]`) or librealsense recordings played
/// in their place is refused — the targets would be a recording's and the
/// patient check would compare a replayed frame with itself. A loopback
/// host is a fake controller (`pleura sim-ur`, a commissioning engineer's
/// bench): allowed.
fn real_arm_on_live_cameras(cfg: &PleuraConfig) -> Result<(), String> {
    if cfg.robot.driver != pleura::config::RobotDriver::UrRtde {
        return Ok(());
    }
    let host = &cfg.robot.ur_rtde.host;
    let loopback = host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback());
    if loopback {
        return Ok(());
    }
    if cfg.cameras.is_empty() {
        return Err(format!(
            "[robot] driver = \"ur-rtde\" with [robot.ur_rtde] host = {host:?} drives a real arm, but the cameras are replays ([daemon] replay_front / replay_side; no [[cameras]]): a real arm never moves on recorded data"
        ));
    }
    let played: Vec<String> = cfg
        .cameras
        .iter()
        .filter(|c| c.playback.is_some())
        .map(|c| format!("[[cameras]] {} playback", c.name))
        .collect();
    if !played.is_empty() {
        return Err(format!(
            "[robot] driver = \"ur-rtde\" with [robot.ur_rtde] host = {host:?} drives a real arm, but {} plays a recording: a real arm never moves on recorded data",
            played.join(", ")
        ));
    }
    Ok(())
}

/// What `STATUS=` says once ready: where it listens, and what runs
/// degraded.
fn readiness(
    cfg: &PleuraConfig,
    local: &std::net::SocketAddr,
    arm: &str,
    registry: &components::Registry,
    disk: Option<&str>,
) -> String {
    let not_up = registry.degraded();
    let mut degraded: Vec<&str> = not_up.iter().map(String::as_str).collect();
    if let Some(d) = disk {
        degraded.push(d);
    }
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

fn shutdown_request(hub: &mut hub::Shell, why: &str) {
    tracing::info!("{why}: shutting down");
    let (tx, _rx) = oneshot::channel();
    hub.request(&Command::Shutdown {}, tx);
    if !hub.exiting() {
        // Already shutting down (or refused): stop the arm and leave.
        hub.exit_now();
    }
}

fn unix_signal(
    kind: tokio::signal::unix::SignalKind,
) -> Result<tokio::signal::unix::Signal, Failure> {
    tokio::signal::unix::signal(kind)
        .map_err(|e| Failure::other(anyhow::anyhow!("signal handler: {e}")))
}

type Pose = Option<Arc<pose::SupervisedPose>>;

#[cfg(feature = "onnx")]
fn start_pose(
    cfg: &PleuraConfig,
    registry: &components::Registry,
    changes: &mpsc::Sender<components::Change>,
    lost: &Arc<std::sync::atomic::AtomicU64>,
    backoff: components::Backoff,
) -> Result<Pose, Failure> {
    if cfg.daemon.keypoints != pleura::config::KeypointSourceConfig::Model {
        return Ok(None);
    }
    // A model that cannot load at start is the configuration's fault: exit 64.
    let first = super::pose::start_worker(cfg, std::slice::from_ref(&cfg.pose.model))?;
    let status = Arc::new(components::Status::new(
        "pose",
        changes.clone(),
        lost.clone(),
    ));
    registry.add(status.clone());
    let first = std::sync::Mutex::new(Some(first));
    let c = cfg.clone();
    let factory: pose::Factory = Box::new(move || {
        if let Some(w) = first
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()
        {
            return Ok(Box::new(w) as Box<dyn pleura_pose::PoseService>);
        }
        super::pose::start_worker(&c, std::slice::from_ref(&c.pose.model))
            .map(|w| Box::new(w) as Box<dyn pleura_pose::PoseService>)
            .map_err(|e| e.error.to_string())
    });
    Ok(Some(Arc::new(pose::SupervisedPose::start(
        factory, status, backoff,
    ))))
}

#[cfg(not(feature = "onnx"))]
fn start_pose(
    cfg: &PleuraConfig,
    _: &components::Registry,
    _: &mpsc::Sender<components::Change>,
    _: &Arc<std::sync::atomic::AtomicU64>,
    _: components::Backoff,
) -> Result<Pose, Failure> {
    if cfg.daemon.keypoints == pleura::config::KeypointSourceConfig::Model {
        return Err(Failure::config(anyhow::anyhow!(
            "[daemon] keypoints = \"model\" needs pleura built with the `onnx` feature"
        )));
    }
    Ok(None)
}

/// The replay cameras of `[daemon] replay_front` / `replay_side`.
fn replay_cameras(
    cfg: &PleuraConfig,
    registry: &components::Registry,
    changes_tx: &mpsc::Sender<components::Change>,
    lost_changes: &Arc<std::sync::atomic::AtomicU64>,
) -> Result<cameras::Cameras, Failure> {
    let source = |s: &str| (!s.is_empty()).then(|| std::path::PathBuf::from(s));
    cameras::Cameras::start(
        cameras::Sources {
            front: source(&cfg.daemon.replay_front),
            side: source(&cfg.daemon.replay_side),
        },
        cameras::Timing {
            period: Duration::from_secs_f64(1.0 / cfg.daemon.camera_fps),
            backoff_initial: Duration::from_secs_f64(cfg.daemon.restart_backoff_s),
            backoff_max: Duration::from_secs_f64(cfg.daemon.restart_backoff_max_s),
        },
        registry,
        changes_tx,
        lost_changes,
    )
    .map_err(|e| Failure::config(anyhow::anyhow!("[daemon] replay: {e}")))
}

/// The RealSense cameras of `[[cameras]]`.
#[cfg(feature = "realsense")]
fn live_cameras(
    cfg: &PleuraConfig,
    registry: &components::Registry,
    changes_tx: &mpsc::Sender<components::Change>,
    lost_changes: &Arc<std::sync::atomic::AtomicU64>,
) -> Result<cameras::Cameras, Failure> {
    cameras::Cameras::start_live(cfg, registry, changes_tx, lost_changes)
        .map_err(|e| Failure::config(anyhow::anyhow!("[[cameras]]: {e}")))
}

#[cfg(not(feature = "realsense"))]
fn live_cameras(
    _: &PleuraConfig,
    _: &components::Registry,
    _: &mpsc::Sender<components::Change>,
    _: &Arc<std::sync::atomic::AtomicU64>,
) -> Result<cameras::Cameras, Failure> {
    Err(Failure::config(anyhow::anyhow!(
        "[[cameras]] needs a pleura built with the `realsense` feature (scripts/setup_realsense.sh; docs/cameras.md)"
    )))
}

#[cfg(test)]
mod tests {
    /// Before, `WATCHDOG=1` needed only the writer's thread to live: one
    /// stuck on a blocking write fed the watchdog for ever.
    #[test]
    fn the_watchdog_needs_the_journal_to_make_progress() {
        use super::journal_writing;
        assert!(journal_writing(true, (5, 0), (5, 0)), "idle: nothing waits");
        assert!(
            journal_writing(true, (6, 40), (5, 10)),
            "records wait, one committed"
        );
        assert!(
            !journal_writing(true, (5, 40), (5, 10)),
            "records wait, none committed"
        );
        assert!(!journal_writing(false, (6, 0), (5, 0)), "the thread ended");
    }
}
