//! The real UR3e driver: the ur_rtde library (PyPI `ur_rtde` 1.6.5) called
//! through pyo3. Every Python call runs on one dedicated thread
//! (`ur-rtde`), which owns the `RTDEReceiveInterface`, `RTDEControlInterface`
//! and `DashboardClient` objects; the [`Robot`] methods send it a request
//! and wait with a timeout, so a wedged Python call (ur_rtde's constructor
//! blocks for tens of seconds, holding the GIL, on a peer that accepts and
//! never answers) never blocks the caller past that timeout. Connects are
//! guarded by our own probe of the RTDE port (TCP connect + protocol
//! version handshake, bounded) before ur_rtde is asked.
//!
//! Motion is asynchronous (`moveL(..., asynchronous=True)`), so STOP
//! (`stopL(a, True)`) is never queued behind a running move. The contact
//! search is a slow asynchronous moveL whose force is watched here every
//! cycle (ur_rtde's `moveUntilContact` blocks the thread until contact).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::{
    ContactSearch, Lifecycle, LinearMove, MotionStatus, Robot, RobotError, RobotState, SafetyMode,
};

/// `[robot.ur_rtde]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UrRtdeConfig {
    pub host: String,
    /// The venv holding ur_rtde (its site-packages go on `sys.path`).
    pub venv: PathBuf,
    /// RTDE output frequency (Hz).
    pub frequency_hz: f64,
    /// Bound on the RTDE port probe (s).
    pub probe_timeout_s: f64,
    /// Bound on ur_rtde's constructors (s).
    pub connect_timeout_s: f64,
    /// Bound on any other call (s).
    pub call_timeout_s: f64,
    /// A controller timestamp that stops advancing this long is a lost stream (s).
    pub stream_timeout_s: f64,
}

impl Default for UrRtdeConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            venv: PathBuf::new(),
            frequency_hz: 500.0,
            probe_timeout_s: 1.0,
            connect_timeout_s: 10.0,
            call_timeout_s: 1.0,
            stream_timeout_s: 0.1,
        }
    }
}

/// One cycle's raw readings.
#[derive(Debug, Clone, Copy, Default)]
struct Raw {
    timestamp_s: f64,
    pose: [f64; 6],
    speed: [f64; 6],
    q: [f64; 6],
    force: [f64; 6],
    safety_mode: i32,
    protective: bool,
    connected: bool,
    program_running: bool,
    async_progress: i32,
}

#[derive(Clone, Copy)]
enum Call {
    Connect,
    Activate,
    Deactivate,
    Read,
    /// Set the interfaces of a lost connection aside without calling them.
    Forget,
    MoveL(LinearMove),
    StopL(f64),
    Shutdown,
}

type Reply = Result<Option<Raw>, RobotError>;

struct Py3 {
    receive: Option<Py<PyAny>>,
    control: Option<Py<PyAny>>,
    /// Interfaces of a lost connection: kept, not destroyed (ur_rtde's
    /// destructors talk to the dead peer and can block), until shutdown.
    graveyard: Vec<Py<PyAny>>,
}

fn py_err(e: &PyErr) -> String {
    e.to_string()
}

fn serve(cfg: &UrRtdeConfig, rx: &Receiver<(Call, SyncSender<Reply>)>) {
    let mut st = Py3 {
        receive: None,
        control: None,
        graveyard: Vec::new(),
    };
    while let Ok((call, reply)) = rx.recv() {
        let r = Python::attach(|py| handle(py, cfg, &mut st, call));
        let _ = reply.send(r);
    }
}

fn vec6(v: &Bound<'_, PyAny>) -> PyResult<[f64; 6]> {
    let v: Vec<f64> = v.extract()?;
    let mut out = [0.0; 6];
    for (o, x) in out.iter_mut().zip(v) {
        *o = x;
    }
    Ok(out)
}

#[allow(clippy::needless_pass_by_value)] // a request is consumed by its handler
fn handle(py: Python<'_>, cfg: &UrRtdeConfig, st: &mut Py3, call: Call) -> Reply {
    let lost = |e: &PyErr| RobotError::ConnectionLost(py_err(e));
    match call {
        Call::Connect => {
            let sys = py.import("sys").map_err(|e| RobotError::Connect {
                address: cfg.host.clone(),
                reason: py_err(&e),
            })?;
            let site = site_packages(&cfg.venv);
            if let Ok(path) = sys
                .getattr("path")
                .and_then(|p| p.cast_into::<PyList>().map_err(Into::into))
            {
                let _ = path.insert(0, site.display().to_string());
            }
            let connect = |e: PyErr| RobotError::Connect {
                address: cfg.host.clone(),
                reason: py_err(&e),
            };
            let m = py.import("rtde_receive").map_err(connect)?;
            let r = m
                .getattr("RTDEReceiveInterface")
                .and_then(|c| c.call1((cfg.host.as_str(), cfg.frequency_hz)))
                .map_err(connect)?;
            if let Some(old) = st.receive.replace(r.unbind()) {
                st.graveyard.push(old);
            }
            Ok(None)
        }
        Call::Forget => {
            st.graveyard.extend(st.control.take());
            st.graveyard.extend(st.receive.take());
            Ok(None)
        }
        Call::Activate => {
            let m = py
                .import("rtde_control")
                .map_err(|e| RobotError::ProgramRefused(py_err(&e)))?;
            let c = m
                .getattr("RTDEControlInterface")
                .and_then(|c| c.call1((cfg.host.as_str(), cfg.frequency_hz)))
                .map_err(|e| RobotError::ProgramRefused(py_err(&e)))?;
            let running: bool = c
                .call_method0("isProgramRunning")
                .and_then(|v| v.extract())
                .map_err(|e| RobotError::ProgramRefused(py_err(&e)))?;
            if !running {
                return Err(RobotError::ProgramNotRunning);
            }
            st.control = Some(c.unbind());
            Ok(None)
        }
        Call::Deactivate => {
            release_control(py, st);
            Ok(None)
        }
        Call::Read => {
            let r = st
                .receive
                .as_ref()
                .ok_or(RobotError::WrongLifecycle(Lifecycle::Unconfigured))?;
            let r = r.bind(py);
            let get = |name: &str| r.call_method0(name);
            let connected: bool = get("isConnected")
                .and_then(|v| v.extract())
                .map_err(|e| lost(&e))?;
            let mut raw = Raw {
                connected,
                ..Raw::default()
            };
            if !connected {
                return Ok(Some(raw));
            }
            raw.timestamp_s = get("getTimestamp")
                .and_then(|v| v.extract())
                .map_err(|e| lost(&e))?;
            raw.pose = get("getActualTCPPose")
                .and_then(|v| vec6(&v))
                .map_err(|e| lost(&e))?;
            raw.speed = get("getActualTCPSpeed")
                .and_then(|v| vec6(&v))
                .map_err(|e| lost(&e))?;
            raw.q = get("getActualQ")
                .and_then(|v| vec6(&v))
                .map_err(|e| lost(&e))?;
            raw.force = get("getActualTCPForce")
                .and_then(|v| vec6(&v))
                .map_err(|e| lost(&e))?;
            raw.safety_mode = get("getSafetyMode")
                .and_then(|v| v.extract())
                .map_err(|e| lost(&e))?;
            raw.protective = get("isProtectiveStopped")
                .and_then(|v| v.extract())
                .map_err(|e| lost(&e))?;
            if let Some(c) = &st.control {
                let c = c.bind(py);
                raw.program_running = c
                    .call_method0("isProgramRunning")
                    .and_then(|v| v.extract())
                    .unwrap_or(false);
                raw.async_progress = c
                    .call_method0("getAsyncOperationProgress")
                    .and_then(|v| v.extract())
                    .unwrap_or(-1);
            }
            Ok(Some(raw))
        }
        Call::MoveL(m) => {
            let c = st
                .control
                .as_ref()
                .ok_or(RobotError::WrongLifecycle(Lifecycle::Connected))?;
            let ok: bool = c
                .bind(py)
                .call_method1("moveL", (m.pose.to_vec(), m.speed_mps, m.accel_mps2, true))
                .and_then(|v| v.extract())
                .map_err(|e| RobotError::Rejected(py_err(&e)))?;
            if ok {
                Ok(None)
            } else {
                Err(RobotError::Rejected("moveL returned false".into()))
            }
        }
        Call::StopL(a) => {
            let c = st
                .control
                .as_ref()
                .ok_or(RobotError::WrongLifecycle(Lifecycle::Connected))?;
            c.bind(py)
                .call_method1("stopL", (a, true))
                .map_err(|e| RobotError::Rejected(py_err(&e)))?;
            Ok(None)
        }
        Call::Shutdown => {
            release_control(py, st);
            if let Some(r) = st.receive.take() {
                let _ = r.bind(py).call_method0("disconnect");
            }
            Ok(None)
        }
    }
}

/// Stop, end the control script and disconnect (best effort: this runs on
/// the way out).
fn release_control(py: Python<'_>, st: &mut Py3) {
    if let Some(c) = st.control.take() {
        let c = c.bind(py);
        let _ = c.call_method1("stopL", (2.0, false));
        let _ = c.call_method0("stopScript");
        let _ = c.call_method0("disconnect");
    }
}

/// `<venv>/lib/python3.*/site-packages`.
fn site_packages(venv: &std::path::Path) -> PathBuf {
    std::fs::read_dir(venv.join("lib"))
        .ok()
        .and_then(|d| {
            d.flatten().map(|e| e.path()).find(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
            })
        })
        .unwrap_or_else(|| venv.join("lib/python3.11"))
        .join("site-packages")
}

/// Probe the RTDE port: TCP connect and a protocol-version handshake, both
/// bounded, so that ur_rtde is only asked when a controller answers.
pub fn probe_rtde(host: &str, timeout: Duration) -> Result<(), String> {
    let addr: SocketAddr = (host, 30004)
        .to_socket_addrs()
        .map_err(|e| e.to_string())?
        .next()
        .ok_or("no address")?;
    let mut s =
        TcpStream::connect_timeout(&addr, timeout).map_err(|e| format!("RTDE port: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    s.write_all(&[0, 5, b'V', 0, 2])
        .map_err(|e| e.to_string())?;
    let mut b = [0u8; 4];
    s.read_exact(&mut b)
        .map_err(|e| format!("no RTDE answer within {:.1} s: {e}", timeout.as_secs_f64()))?;
    if b[2] == b'V' && b[3] == 1 {
        Ok(())
    } else {
        Err(format!("unexpected RTDE reply {b:?}"))
    }
}

#[derive(Debug, Clone, Copy)]
struct ContactRun {
    from: [f64; 3],
    search: ContactSearch,
}

/// The UR3e through ur_rtde.
pub struct UrRtdeRobot {
    cfg: UrRtdeConfig,
    lifecycle: Lifecycle,
    tx: Option<SyncSender<(Call, SyncSender<Reply>)>>,
    thread: Option<JoinHandle<()>>,
    status: MotionStatus,
    contact: Option<ContactRun>,
    stop_requested: bool,
    last_timestamp: f64,
    last_change: Instant,
    /// Since when the connection is lost, and when a reconnect was last tried.
    lost: Option<(Instant, Instant)>,
}

/// How often a lost connection is retried (s).
pub const RECONNECT_EVERY_S: f64 = 0.5;

impl UrRtdeRobot {
    /// Construct (no I/O).
    #[must_use]
    pub fn new(cfg: UrRtdeConfig) -> Self {
        Self {
            cfg,
            lifecycle: Lifecycle::Unconfigured,
            tx: None,
            thread: None,
            status: MotionStatus::Idle,
            contact: None,
            stop_requested: false,
            last_timestamp: f64::NAN,
            last_change: Instant::now(),
            lost: None,
        }
    }

    /// The connection is gone: motion is no longer allowed (a new
    /// `activate`, i.e. an operator command, is needed); reconnecting is
    /// tried from `read_state`.
    fn mark_lost(&mut self, why: &str) -> RobotError {
        if self.lost.is_none() {
            tracing::warn!(host = %self.cfg.host, "robot connection lost: {why}; reconnecting, motion stays off");
            self.lost = Some((Instant::now(), Instant::now()));
        }
        if self.lifecycle == Lifecycle::Active {
            self.lifecycle = Lifecycle::Connected;
        }
        self.status = MotionStatus::Idle;
        self.contact = None;
        RobotError::ConnectionLost(why.into())
    }

    /// Try to reconnect (bounded by the probe); `Ok` once connected again.
    fn try_reconnect(&mut self) -> Result<(), RobotError> {
        let Some((since, last_try)) = self.lost else {
            return Ok(());
        };
        if last_try.elapsed().as_secs_f64() < RECONNECT_EVERY_S && last_try != since {
            return Err(RobotError::ConnectionLost(format!(
                "lost {:.1} s ago; reconnecting",
                since.elapsed().as_secs_f64()
            )));
        }
        self.lost = Some((since, Instant::now()));
        probe_rtde(
            &self.cfg.host,
            Duration::from_secs_f64(self.cfg.probe_timeout_s),
        )
        .map_err(RobotError::ConnectionLost)?;
        self.call(
            Call::Forget,
            self.cfg.call_timeout_s,
            "setting the lost interfaces aside",
        )?;
        self.call(
            Call::Connect,
            self.cfg.connect_timeout_s,
            "RTDEReceiveInterface",
        )?;
        tracing::info!(host = %self.cfg.host, "robot reconnected after {:.1} s; motion needs a new activation", since.elapsed().as_secs_f64());
        self.lost = None;
        self.last_change = Instant::now();
        Ok(())
    }

    fn call(&mut self, c: Call, timeout_s: f64, what: &str) -> Reply {
        let tx = self
            .tx
            .as_ref()
            .ok_or(RobotError::WrongLifecycle(self.lifecycle))?;
        let (rtx, rrx) = sync_channel(1);
        // Never block on a busy thread: a full queue is a timeout.
        tx.try_send((c, rtx)).map_err(|e| match e {
            std::sync::mpsc::TrySendError::Full(_) => RobotError::Timeout {
                what: format!("{what} (the ur-rtde thread is still busy)"),
                after_s: 0.0,
            },
            std::sync::mpsc::TrySendError::Disconnected(_) => {
                RobotError::ConnectionLost("the ur-rtde thread has exited".into())
            }
        })?;
        match rrx.recv_timeout(Duration::from_secs_f64(timeout_s)) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => Err(RobotError::Timeout {
                what: what.into(),
                after_s: timeout_s,
            }),
            Err(RecvTimeoutError::Disconnected) => Err(RobotError::ConnectionLost(
                "the ur-rtde thread has exited".into(),
            )),
        }
    }
}

impl Robot for UrRtdeRobot {
    fn name(&self) -> &'static str {
        "ur_rtde"
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn connect(&mut self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Finalized {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        probe_rtde(
            &self.cfg.host,
            Duration::from_secs_f64(self.cfg.probe_timeout_s),
        )
        .map_err(|reason| RobotError::Connect {
            address: self.cfg.host.clone(),
            reason,
        })?;
        if self.tx.is_none() {
            let (tx, rx) = sync_channel::<(Call, SyncSender<Reply>)>(4);
            let cfg = self.cfg.clone();
            let h = std::thread::Builder::new()
                .name("ur-rtde".into())
                .spawn(move || serve(&cfg, &rx))
                .map_err(|e| RobotError::Connect {
                    address: self.cfg.host.clone(),
                    reason: e.to_string(),
                })?;
            self.tx = Some(tx);
            self.thread = Some(h);
        }
        self.call(
            Call::Connect,
            self.cfg.connect_timeout_s,
            "RTDEReceiveInterface",
        )?;
        self.lifecycle = Lifecycle::Connected;
        self.last_change = Instant::now();
        Ok(())
    }

    fn activate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Connected {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.call(
            Call::Activate,
            self.cfg.connect_timeout_s,
            "RTDEControlInterface",
        )?;
        self.lifecycle = Lifecycle::Active;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Active {
            self.call(Call::Deactivate, self.cfg.connect_timeout_s, "stop script")?;
            self.lifecycle = Lifecycle::Connected;
        }
        Ok(())
    }

    fn shutdown(&mut self) {
        if self.tx.is_some() {
            let _ = self.call(Call::Shutdown, self.cfg.connect_timeout_s, "disconnect");
        }
        self.tx = None;
        // Not joined: the thread ends once its queue closes, but a lost
        // connection's ur_rtde objects may take long to die with it, and
        // shutdown must not wait on a dead peer.
        drop(self.thread.take());
        self.lifecycle = Lifecycle::Finalized;
    }

    fn cycle_s(&self) -> f64 {
        1.0 / self.cfg.frequency_hz
    }

    fn read_state(&mut self) -> Result<RobotState, RobotError> {
        if matches!(
            self.lifecycle,
            Lifecycle::Unconfigured | Lifecycle::Finalized
        ) {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        // Pace the loop at the control cycle.
        std::thread::sleep(Duration::from_secs_f64(self.cycle_s()));
        self.try_reconnect()?;
        let raw = match self.call(Call::Read, self.cfg.call_timeout_s, "reading the state") {
            Ok(Some(raw)) => raw,
            Ok(None) => return Err(self.mark_lost("no state")),
            Err(RobotError::ConnectionLost(why)) => return Err(self.mark_lost(&why)),
            Err(e) => return Err(e),
        };
        if !raw.connected {
            return Err(self.mark_lost("ur_rtde reports the RTDE connection lost"));
        }
        // The controller's clock advances every cycle; equal means no new sample.
        if (raw.timestamp_s - self.last_timestamp).abs() > 0.0 || self.last_timestamp.is_nan() {
            self.last_timestamp = raw.timestamp_s;
            self.last_change = Instant::now();
        } else if self.last_change.elapsed().as_secs_f64() > self.cfg.stream_timeout_s {
            return Err(RobotError::StreamLost {
                silent_s: self.last_change.elapsed().as_secs_f64(),
            });
        }
        let safety = match (raw.protective, raw.safety_mode) {
            (true, _) | (_, 3) => SafetyMode::ProtectiveStop,
            (_, 7) => SafetyMode::EmergencyStop,
            (_, 1) => SafetyMode::Normal,
            _ => SafetyMode::Fault,
        };
        let speed = (raw.speed[0].powi(2) + raw.speed[1].powi(2) + raw.speed[2].powi(2)).sqrt();
        // Contact search: watched here every cycle.
        if let (MotionStatus::Moving, Some(run)) = (self.status, self.contact) {
            let d = run.search.direction;
            let opposing = -(raw.force[0] * d[0] + raw.force[1] * d[1] + raw.force[2] * d[2]);
            let travel = ((raw.pose[0] - run.from[0]) * d[0]
                + (raw.pose[1] - run.from[1]) * d[1]
                + (raw.pose[2] - run.from[2]) * d[2])
                .max(0.0);
            if opposing >= run.search.force_limit_n {
                self.call(
                    Call::StopL(run.search.accel_mps2.max(1.0) * 10.0),
                    self.cfg.call_timeout_s,
                    "stopL",
                )?;
                self.contact = None;
                self.status = MotionStatus::Contact {
                    travel_m: travel,
                    force_n: opposing,
                };
            }
        }
        if self.status == MotionStatus::Moving && raw.async_progress < 0 && speed < 1e-6 {
            self.status = if self.stop_requested {
                MotionStatus::Stopped
            } else if let Some(run) = self.contact.take() {
                let d = run.search.direction;
                MotionStatus::NoContact {
                    travel_m: (raw.pose[0] - run.from[0]) * d[0]
                        + (raw.pose[1] - run.from[1]) * d[1]
                        + (raw.pose[2] - run.from[2]) * d[2],
                }
            } else {
                MotionStatus::Reached
            };
        }
        Ok(RobotState {
            timestamp_s: raw.timestamp_s,
            tcp_pose: raw.pose,
            tcp_speed_mps: speed,
            joint_positions_rad: raw.q,
            tcp_force: raw.force,
            safety,
            program_running: raw.program_running,
            motion: self.status,
        })
    }

    fn start_linear(&mut self, m: &LinearMove) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.call(Call::MoveL(*m), self.cfg.call_timeout_s, "moveL")?;
        self.contact = None;
        self.stop_requested = false;
        self.status = MotionStatus::Moving;
        Ok(())
    }

    fn start_contact(&mut self, c: &ContactSearch) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        let s = self.read_state()?;
        let p = s.tcp_pose;
        let d = c.direction;
        let target = [
            p[0] + d[0] * c.max_travel_m,
            p[1] + d[1] * c.max_travel_m,
            p[2] + d[2] * c.max_travel_m,
            p[3],
            p[4],
            p[5],
        ];
        self.call(
            Call::MoveL(LinearMove {
                pose: target,
                speed_mps: c.speed_mps,
                accel_mps2: c.accel_mps2,
            }),
            self.cfg.call_timeout_s,
            "moveL (contact search)",
        )?;
        self.contact = Some(ContactRun {
            from: [p[0], p[1], p[2]],
            search: *c,
        });
        self.stop_requested = false;
        self.status = MotionStatus::Moving;
        Ok(())
    }

    fn stop(&mut self, decel_mps2: f64) -> Result<(), RobotError> {
        self.stop_requested = true;
        self.contact = None;
        self.call(Call::StopL(decel_mps2), self.cfg.call_timeout_s, "stopL")?;
        Ok(())
    }
}

impl Drop for UrRtdeRobot {
    fn drop(&mut self) {
        if self.lifecycle != Lifecycle::Finalized {
            self.shutdown();
        }
    }
}
