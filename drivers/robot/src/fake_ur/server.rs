//! The fake controller's sockets and threads: one listener per port, one
//! thread per connection (plus one streaming thread per RTDE connection),
//! and the physics thread ticking the controller every 2 ms. All named.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{IpAddr, Ipv4Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::controller::{Controller, ControllerSnapshot};
use super::wire::{
    self, input_type, names, output_type, read_package, write_package, DataType, Value,
};
use crate::sim::FaultPlan;
use crate::Pose6;

/// How the fake is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeUrConfig {
    /// Loopback address to bind (ur_rtde's ports are fixed, so parallel
    /// fakes use 127.0.0.N).
    pub host: IpAddr,
    /// 0 = an ephemeral port (tests of the fake itself).
    pub dashboard_port: u16,
    pub script_port: u16,
    pub rtde_port: u16,
    pub start_pose: Pose6,
    pub faults: FaultPlan,
    /// UR3e reach (m).
    pub reach_m: f64,
    /// The force at which the controller's `tool_contact` reports a
    /// contact (N): ends `moveUntilContact` and fires contact detection.
    /// A real UR3e's is fixed and low (first touch); tests set it above the
    /// host's contact force to exercise both.
    pub tool_contact_n: f64,
    /// Reported `major.minor.bugfix.build` (≥ 5.4 or ur_rtde drops registers).
    pub version: [u32; 4],
    pub serial: String,
    pub tick_s: f64,
    /// Listen on an address other than loopback (a fake controller on a
    /// network is a hazard: off unless asked for).
    pub allow_non_loopback: bool,
}

impl Default for FakeUrConfig {
    fn default() -> Self {
        Self {
            host: IpAddr::V4(Ipv4Addr::LOCALHOST),
            dashboard_port: 29999,
            script_port: 30003,
            rtde_port: 30004,
            start_pose: [0.3, 0.0, 0.3, std::f64::consts::PI, 0.0, 0.0],
            faults: FaultPlan::default(),
            reach_m: 0.5,
            tool_contact_n: 10.0,
            version: [5, 11, 1, 108_318],
            serial: "20235500001".into(),
            tick_s: 0.002,
            allow_non_loopback: false,
        }
    }
}

/// Connections open at once, all ports together; more are closed on accept.
pub const MAX_CONNECTIONS: usize = 32;
/// Longest dashboard line (bytes); a longer one closes the connection.
pub const MAX_DASHBOARD_LINE: u64 = 4096;
/// Largest script upload (bytes; ur_rtde's is 42 KiB).
pub const MAX_SCRIPT_BYTES: usize = 1 << 20;
/// Recipes one RTDE connection may set up (ur_rtde sets up about 20).
pub const MAX_RECIPES: usize = 64;

struct Shared {
    ctrl: Mutex<Controller>,
    changed: Condvar,
    quit: AtomicBool,
    /// The open connections, so a fault or a shutdown can cut them.
    streams: Mutex<HashMap<u64, TcpStream>>,
    next_id: AtomicU64,
}

/// A tracked connection: closing it (the handler's end, an error
/// included) removes it and shuts the socket, so the peer sees EOF and
/// the descriptor is released.
struct Tracked<'a> {
    sh: &'a Shared,
    id: u64,
}

impl Drop for Tracked<'_> {
    fn drop(&mut self) {
        let s = self
            .sh
            .streams
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .remove(&self.id);
        if let Some(s) = s {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Controller> {
        self.ctrl
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Track a connection; `None` when too many are open.
    fn track(&self, s: &TcpStream) -> Option<u64> {
        let mut m = self
            .streams
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if m.len() >= MAX_CONNECTIONS {
            return None;
        }
        let c = s.try_clone().ok()?;
        let id = self.next_id.fetch_add(1, Ordering::SeqCst);
        m.insert(id, c);
        Some(id)
    }

    fn open_connections(&self) -> usize {
        self.streams
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .len()
    }

    fn cut_all(&self) {
        for s in self
            .streams
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .values()
        {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

/// A running fake controller; dropping it stops every thread.
pub struct FakeUr {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    /// Where each server listens.
    pub dashboard_addr: SocketAddr,
    pub script_addr: SocketAddr,
    pub rtde_addr: SocketAddr,
}

fn spawn(name: &str, f: impl FnOnce() + Send + 'static) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new().name(name.into()).spawn(f)
}

impl FakeUr {
    /// Bind the three ports and start.
    pub fn start(cfg: &FakeUrConfig) -> std::io::Result<Self> {
        if !cfg.host.is_loopback() && !cfg.allow_non_loopback {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "{} is not a loopback address (the fake controller listens on loopback only unless allowed)",
                    cfg.host
                ),
            ));
        }
        if !(cfg.tick_s.is_finite() && cfg.tick_s > 0.0 && cfg.tick_s <= 0.1) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("tick_s = {} not in (0, 0.1]", cfg.tick_s),
            ));
        }
        if let Err(e) = cfg.faults.validate() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("fault plan: {e}"),
            ));
        }
        let shared = Arc::new(Shared {
            ctrl: Mutex::new(Controller::new(
                cfg.start_pose,
                cfg.faults.clone(),
                cfg.reach_m,
                cfg.tool_contact_n,
            )),
            changed: Condvar::new(),
            quit: AtomicBool::new(false),
            streams: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
        });
        let bind = |port| TcpListener::bind(SocketAddr::new(cfg.host, port));
        let (dash, script, rtde) = (
            bind(cfg.dashboard_port)?,
            bind(cfg.script_port)?,
            bind(cfg.rtde_port)?,
        );
        let (dashboard_addr, script_addr, rtde_addr) =
            (dash.local_addr()?, script.local_addr()?, rtde.local_addr()?);
        let mut threads = Vec::new();
        {
            let sh = shared.clone();
            let tick = cfg.tick_s;
            threads.push(spawn("fake-ur-physics", move || physics(&sh, tick))?);
        }
        let version = format!(
            "{}.{}.{}.{}",
            cfg.version[0], cfg.version[1], cfg.version[2], cfg.version[3]
        );
        for (listener, kind) in [(dash, "dashboard"), (script, "script"), (rtde, "rtde")] {
            // Blocking accepts (a polling loop with sleeps let the backlog
            // overflow under a burst of connects: 1 s SYN retries); `Drop`
            // wakes each acceptor with a connection of its own.
            let sh = shared.clone();
            let (version, serial, ver) = (version.clone(), cfg.serial.clone(), cfg.version);
            threads.push(spawn(&format!("fake-ur-{kind}"), move || {
                accept_loop(&listener, &sh, kind, &version, &serial, ver);
            })?);
        }
        Ok(Self {
            shared,
            threads,
            dashboard_addr,
            script_addr,
            rtde_addr,
        })
    }

    /// The controller's state now.
    #[must_use]
    pub fn snapshot(&self) -> ControllerSnapshot {
        self.shared.lock().snapshot()
    }

    /// Wait until `pred` holds (checked on every tick); `false` on timeout.
    pub fn wait_for(
        &self,
        timeout: Duration,
        mut pred: impl FnMut(&ControllerSnapshot) -> bool,
    ) -> bool {
        let deadline = Instant::now() + timeout;
        let mut g = self.shared.lock();
        loop {
            if pred(&g.snapshot()) {
                return true;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            g = self
                .shared
                .changed
                .wait_timeout(g, deadline - now)
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .0;
        }
    }

    /// Change the fault plan while running (times are controller time).
    pub fn set_faults(&self, f: FaultPlan) {
        self.shared.lock().faults = f;
    }

    /// Connections open now (all ports).
    #[must_use]
    pub fn open_connections(&self) -> usize {
        self.shared.open_connections()
    }
}

impl Drop for FakeUr {
    fn drop(&mut self) {
        self.shared.quit.store(true, Ordering::SeqCst);
        for a in [self.dashboard_addr, self.script_addr, self.rtde_addr] {
            let _ = TcpStream::connect_timeout(&a, Duration::from_millis(200));
        }
        self.shared.cut_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Ticks the simulation may fall behind its schedule before the missed
/// time is dropped (see [`physics`]).
const MAX_BACKLOG_TICKS: f64 = 10.0;

/// The simulation's clock: a tick every `tick` seconds of wall time. A real
/// controller is a real-time system; this one is a thread that a loaded
/// host can deschedule. Catching up on a long stall in a burst of ticks
/// would let the watchdog (and every timeout) see a silence the client
/// never made — its packets wait in the socket while the burst runs — so
/// past [`MAX_BACKLOG_TICKS`] behind, the schedule restarts from now: a
/// starved controller does not simulate the time it was not given.
fn physics(sh: &Shared, tick: f64) {
    let mut start = Instant::now();
    let mut n: u64 = 0;
    while !sh.quit.load(Ordering::SeqCst) {
        n += 1;
        let due = start + Duration::from_secs_f64(tick * n as f64);
        let now = Instant::now();
        if let Some(wait) = due.checked_duration_since(now) {
            std::thread::sleep(wait);
        } else if now.duration_since(due).as_secs_f64() > MAX_BACKLOG_TICKS * tick {
            (start, n) = (now, 0);
        }
        let offline = {
            let mut c = sh.lock();
            c.tick(tick);
            c.offline
        };
        if offline {
            sh.cut_all();
        }
        sh.changed.notify_all();
    }
}

fn accept_loop(
    l: &TcpListener,
    sh: &Arc<Shared>,
    kind: &'static str,
    version: &str,
    serial: &str,
    ver: [u32; 4],
) {
    while !sh.quit.load(Ordering::SeqCst) {
        match l.accept() {
            Ok((s, _)) => {
                if sh.quit.load(Ordering::SeqCst) {
                    break;
                }
                if sh.lock().offline {
                    let _ = s.shutdown(Shutdown::Both);
                    continue;
                }
                let _ = s.set_nonblocking(false);
                let _ = s.set_nodelay(true);
                let Some(id) = sh.track(&s) else {
                    tracing::warn!(target: "fake_ur", "{kind}: {MAX_CONNECTIONS} connections open; refused");
                    let _ = s.shutdown(Shutdown::Both);
                    continue;
                };
                let conn = sh.clone();
                let (version, serial) = (version.to_string(), serial.to_string());
                let spawned = spawn(&format!("fake-ur-{kind}-conn"), move || {
                    let _tracked = Tracked { sh: &conn, id };
                    let r = match kind {
                        "dashboard" => dashboard(s, &conn, &version, &serial),
                        "script" => script(s, &conn),
                        _ => rtde(s, &conn, ver),
                    };
                    if let Err(e) = r {
                        tracing::debug!(target: "fake_ur", "{kind} connection closed: {e}");
                    }
                });
                if spawned.is_err() {
                    drop(Tracked { sh, id });
                }
            }
            // Out of descriptors or a transient error: back off a little.
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}

fn dashboard(s: TcpStream, sh: &Shared, version: &str, serial: &str) -> std::io::Result<()> {
    let mut w = s.try_clone()?;
    w.write_all(b"Connected: Universal Robots Dashboard Server\n")?;
    let mut r = BufReader::new(s);
    let mut line = Vec::new();
    loop {
        line.clear();
        let n = r
            .by_ref()
            .take(MAX_DASHBOARD_LINE)
            .read_until(b'\n', &mut line)?;
        if n == 0 {
            return Ok(());
        }
        if line.last() != Some(&b'\n') {
            if n as u64 >= MAX_DASHBOARD_LINE {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("dashboard line longer than {MAX_DASHBOARD_LINE} bytes"),
                ));
            }
            // The peer closed mid-line.
            return Ok(());
        }
        let text = String::from_utf8_lossy(&line);
        let reply = sh.lock().dashboard(&text, serial, version);
        w.write_all(reply.as_bytes())?;
        w.write_all(b"\n")?;
    }
}

fn script(mut s: TcpStream, sh: &Shared) -> std::io::Result<()> {
    // A script is complete when the client pauses (50 ms) or closes.
    s.set_read_timeout(Some(Duration::from_millis(50)))?;
    let mut buf = Vec::new();
    let mut chunk = vec![0u8; 65536];
    loop {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => {
                if buf.len() + n > MAX_SCRIPT_BYTES {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!("script larger than {MAX_SCRIPT_BYTES} bytes"),
                    ));
                }
                buf.extend_from_slice(&chunk[..n]);
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                if !buf.is_empty() {
                    sh.lock().script_uploaded(buf.len());
                    buf.clear();
                }
                if sh.quit.load(Ordering::SeqCst) {
                    break;
                }
            }
            Err(e) => return Err(e),
        }
    }
    if !buf.is_empty() {
        sh.lock().script_uploaded(buf.len());
    }
    Ok(())
}

type Recipe = Vec<(String, DataType)>;

fn rtde(s: TcpStream, sh: &Arc<Shared>, ver: [u32; 4]) -> std::io::Result<()> {
    let writer = Arc::new(Mutex::new(s.try_clone()?));
    let send = |kind: u8, payload: &[u8]| -> std::io::Result<()> {
        let mut w = writer
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        write_package(&mut *w, kind, payload)
    };
    let mut reader = BufReader::new(s);
    // Output and input recipes are numbered separately, each from 1.
    let (mut next_output_id, mut next_input_id): (u8, u8) = (1, 1);
    let mut inputs: Vec<(u8, Recipe)> = Vec::new();
    let mut output: Option<(u8, Recipe, f64)> = None;
    // However the session ends (the peer's EOF, a read or protocol error,
    // a failed reply), the guard closes the stream and joins its thread.
    let mut streamer = Streamer {
        state: Arc::new(AtomicU8::new(PAUSED)),
        writer: writer.clone(),
        thread: None,
    };
    while let Some((kind, p)) = read_package(&mut reader)? {
        match kind {
            wire::REQUEST_PROTOCOL_VERSION => {
                let v = p.get(..2).map_or(0, |b| u16::from_be_bytes([b[0], b[1]]));
                send(kind, &[u8::from(v == 2)])?;
            }
            wire::GET_URCONTROL_VERSION => {
                let mut b = Vec::new();
                for x in ver {
                    b.extend_from_slice(&x.to_be_bytes());
                }
                send(kind, &b)?;
            }
            wire::SETUP_OUTPUTS => {
                let freq = p.get(..8).map_or(f64::NAN, |b| {
                    f64::from_be_bytes(b.try_into().unwrap_or_default())
                });
                // A frequency the controller cannot stream at is refused
                // (recipe 0), as is NaN.
                let ok_freq = (1.0..=500.0).contains(&freq);
                let (mut reply, recipe) = negotiate(
                    p.get(8..).unwrap_or_default(),
                    output_type,
                    &mut next_output_id,
                );
                if !ok_freq {
                    reply[0] = 0;
                    tracing::warn!(target: "fake_ur", "output recipe refused: frequency {freq} Hz not in [1, 500]");
                }
                send(kind, &reply)?;
                if let (Some(recipe), true) = (recipe, ok_freq) {
                    output = Some((reply[0], recipe, freq));
                }
            }
            wire::SETUP_INPUTS => {
                let (mut reply, mut recipe) = negotiate(&p, input_type, &mut next_input_id);
                if inputs.len() >= MAX_RECIPES {
                    reply[0] = 0;
                    recipe = None;
                }
                send(kind, &reply)?;
                if let Some(recipe) = recipe {
                    tracing::debug!(target: "fake_ur", id = reply[0], ?recipe, "input recipe");
                    inputs.push((reply[0], recipe));
                }
            }
            wire::START => {
                let ok = output.is_some();
                send(kind, &[u8::from(ok)])?;
                if let (true, Some((id, recipe, freq))) = (ok, output.clone()) {
                    streamer.state.store(STREAMING, Ordering::SeqCst);
                    if streamer.thread.is_none() {
                        let (sh, w, on) = (sh.clone(), writer.clone(), streamer.state.clone());
                        streamer.thread = Some(spawn("fake-ur-rtde-stream", move || {
                            stream(&sh, &w, &on, id, &recipe, freq);
                        })?);
                    }
                }
            }
            wire::PAUSE => {
                streamer.state.store(PAUSED, Ordering::SeqCst);
                send(kind, &[1])?;
            }
            wire::DATA_PACKAGE => {
                let Some((&id, data)) = p.split_first() else {
                    continue;
                };
                let Some((_, recipe)) = inputs.iter().find(|(i, _)| *i == id) else {
                    send(
                        wire::TEXT_MESSAGE,
                        &text_message(&format!("unknown input recipe {id}")),
                    )?;
                    continue;
                };
                let mut at = 0usize;
                let mut c = sh.lock();
                tracing::debug!(target: "fake_ur", recipe = id, bytes = data.len(), "input package");
                for (name, t) in recipe {
                    let Some(v) = data.get(at..).and_then(|b| Value::decode(*t, b)) else {
                        break;
                    };
                    c.input(name, &v);
                    at += t.size();
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// The streaming thread's state.
const PAUSED: u8 = 0;
const STREAMING: u8 = 1;
const CLOSED: u8 = 2;

/// An RTDE connection's streaming thread, stopped and joined on drop.
/// (Regression, found by the fuzz harness: a client that paused, or whose
/// stream was paused as it left, left the thread looping for ever and the
/// connection open.)
struct Streamer {
    state: Arc<AtomicU8>,
    writer: Arc<Mutex<TcpStream>>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for Streamer {
    fn drop(&mut self) {
        self.state.store(CLOSED, Ordering::SeqCst);
        let _ = self
            .writer
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .shutdown(Shutdown::Both);
        if let Some(h) = self.thread.take() {
            let _ = h.join();
        }
    }
}

/// A recipe request: the reply (recipe id, 0 when any name is unknown, and
/// the types or `NOT_FOUND`) and the recipe when accepted; ids count up
/// from `next_id`.
fn negotiate(
    payload: &[u8],
    type_of: fn(&str) -> Option<DataType>,
    next_id: &mut u8,
) -> (Vec<u8>, Option<Recipe>) {
    let vars = names(payload);
    let types: Vec<Option<DataType>> = vars.iter().map(|n| type_of(n)).collect();
    let text: Vec<&str> = types
        .iter()
        .map(|t| t.map_or("NOT_FOUND", DataType::name))
        .collect();
    let ok = types.iter().all(Option::is_some) && !vars.is_empty();
    let id = if ok { *next_id } else { 0 };
    let mut reply = vec![id];
    reply.extend_from_slice(text.join(",").as_bytes());
    if !ok {
        return (reply, None);
    }
    *next_id = next_id.wrapping_add(1);
    (
        reply,
        Some(vars.into_iter().zip(types.into_iter().flatten()).collect()),
    )
}

fn text_message(msg: &str) -> Vec<u8> {
    let (m, src) = (msg.as_bytes(), b"fake-ur");
    let mut b = vec![u8::try_from(m.len().min(255)).unwrap_or(255)];
    b.extend_from_slice(&m[..m.len().min(255)]);
    b.push(u8::try_from(src.len()).unwrap_or(0));
    b.extend_from_slice(src);
    b.push(1); // warning level: info
    b
}

fn stream(sh: &Shared, w: &Mutex<TcpStream>, on: &AtomicU8, id: u8, recipe: &Recipe, freq: f64) {
    let period = Duration::from_secs_f64(1.0 / freq);
    let start = Instant::now();
    let mut n: u32 = 0;
    while !sh.quit.load(Ordering::SeqCst) {
        n += 1;
        if let Some(wait) = (start + period * n).checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        match on.load(Ordering::SeqCst) {
            CLOSED => return,
            PAUSED => continue,
            _ => {}
        }
        let (payload, messages, stopped) = {
            let mut c = sh.lock();
            let mut b = vec![id];
            for (name, t) in recipe {
                c.output(name, *t).encode(&mut b);
            }
            (b, std::mem::take(&mut c.messages), c.stream_stopped)
        };
        let mut g = w.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        for m in messages {
            if write_package(&mut *g, wire::TEXT_MESSAGE, &text_message(&m)).is_err() {
                return;
            }
        }
        if stopped {
            continue;
        }
        if write_package(&mut *g, wire::DATA_PACKAGE, &payload).is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::controller::RUNTIME_PLAYING;
    use super::super::script::WATCHDOG_VARIABLE;
    use super::*;

    /// A controller starved of the CPU (no thread of it runs for 250 ms,
    /// as on a loaded host) while its client kicks the watchdog at 100 Hz
    /// does not trip the 10 Hz watchdog: before, the physics caught up in
    /// a burst of 125 ticks before the kicks waiting for it were read.
    #[test]
    fn a_starved_controller_does_not_trip_its_watchdog() {
        let cfg = FakeUrConfig {
            host: IpAddr::V4(Ipv4Addr::new(127, 0, 0, 250)),
            ..FakeUrConfig::default()
        };
        let fake = FakeUr::start(&cfg).expect("starts");
        let kick = |sh: &Shared| {
            let mut c = sh.lock();
            let t = c.time_s;
            c.input_updated_s.insert(WATCHDOG_VARIABLE.into(), t);
        };
        {
            let mut c = fake.shared.lock();
            c.runtime_state = RUNTIME_PLAYING;
            c.script.set_watchdog_for_test(10.0);
        }
        kick(&fake.shared);
        let stop = Arc::new(AtomicBool::new(false));
        let kicker = {
            let (sh, stop) = (fake.shared.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    kick(&sh);
                    std::thread::sleep(Duration::from_millis(10));
                }
            })
        };
        std::thread::sleep(Duration::from_millis(50));
        {
            let _starved = fake.shared.lock();
            std::thread::sleep(Duration::from_millis(250));
        }
        std::thread::sleep(Duration::from_millis(100));
        stop.store(true, Ordering::SeqCst);
        kicker.join().expect("kicker");
        let c = fake.shared.lock();
        assert!(
            c.runtime_state == RUNTIME_PLAYING
                && !c.commands.iter().any(|m| m.contains("RTDE watchdog:")),
            "{:?}",
            c.commands
        );
    }
}
