//! The real UR3e driver: the ur_rtde library (PyPI `ur_rtde` 1.6.5) called
//! through pyo3. Every Python call runs on one dedicated thread
//! (`ur-rtde`, [`python`]), fed by a [`lane`] with a priority slot for
//! stops; each `Robot` method waits for its call with a bound, so a wedged
//! Python call (ur_rtde's constructor blocks for tens of seconds on a peer
//! that accepts and never answers; a command the controller never
//! acknowledges blocks for 300 s) never blocks the loop owner past it.
//!
//! Nets on the controller, so that a frozen host still leaves the arm
//! safe: the control script's RTDE watchdog is armed at activation
//! (`setWatchdog`) and kicked by every `read_state` — a loop that stops
//! reading stops the program within `1 / watchdog_hz`; during a contact
//! search the script's contact detection (`startContactDetection`) stops
//! the arm on contact by itself. Moves are asynchronous `moveL`s to exactly
//! the validated pose; "reached" is confirmed (the controller's operation
//! id has moved on and finished, the arm rests within tolerance of the
//! target). A failed STOP is the executor's to escalate to [`Robot::halt`]:
//! a protective stop through the script, else the dashboard's `stop` over
//! a native socket that needs neither Python nor RTDE, and no more
//! watchdog kicks.

mod lane;
mod python;
mod status;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use lane::{Lane, Priority};
use python::{Answer, Call, Raw, Reply};
use status::{ContactRun, Pending};

use crate::checks::MotionChecks;
use crate::ur_config::secs;
pub use crate::ur_config::UrRtdeConfig;
use crate::{
    Lifecycle, MotionStatus, Robot, RobotError, RobotMode, RobotState, SafetyMode,
    ValidatedContact, ValidatedMove,
};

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

/// A lost link and its reconnection, which runs on the `ur-rtde` thread
/// beside the loop (never inside `read_state`).
struct Lost {
    since: Instant,
    next_try: Instant,
    attempt: Option<Receiver<Reply>>,
}

/// The UR3e through ur_rtde.
pub struct UrRtdeRobot {
    cfg: UrRtdeConfig,
    checks: MotionChecks,
    lifecycle: Lifecycle,
    lane: Option<Arc<Lane<Call, Reply>>>,
    thread: Option<JoinHandle<()>>,
    status: MotionStatus,
    pending: Pending,
    /// The controller's contact detection runs (since a contact search).
    contact_detection: bool,
    /// After a halt: no more watchdog kicks, so the controller's watchdog
    /// stops the program even if the halt's own paths failed.
    starved: bool,
    /// Reads since the last kick.
    since_kick: u32,
    last_timestamp: f64,
    last_change: Instant,
    lost: Option<Lost>,
}

impl UrRtdeRobot {
    /// Construct (no I/O); the configuration is checked.
    pub fn new(cfg: UrRtdeConfig, checks: MotionChecks) -> Result<Self, RobotError> {
        cfg.validate()
            .map_err(|e| RobotError::Config(format!("robot.ur_rtde.{e}")))?;
        checks
            .validate()
            .map_err(|e| RobotError::Config(format!("robot.{e}")))?;
        Ok(Self {
            cfg,
            checks,
            lifecycle: Lifecycle::Unconfigured,
            lane: None,
            thread: None,
            status: MotionStatus::Idle,
            pending: Pending::None,
            contact_detection: false,
            starved: false,
            since_kick: 0,
            last_timestamp: f64::NAN,
            last_change: Instant::now(),
            lost: None,
        })
    }

    fn lane(&self) -> Result<&Arc<Lane<Call, Reply>>, RobotError> {
        self.lane
            .as_ref()
            .ok_or(RobotError::WrongLifecycle(self.lifecycle))
    }

    fn call(&self, c: Call, p: Priority, timeout_s: f64, what: &str) -> Result<Answer, RobotError> {
        self.lane()?.call(c, p, secs(timeout_s), what)?
    }

    /// The connection is gone: motion is no longer allowed (a new
    /// `activate`, i.e. an operator command, is needed); reconnecting runs
    /// beside the loop.
    fn mark_lost(&mut self, why: &str) -> RobotError {
        if self.lost.is_none() {
            tracing::warn!(host = %self.cfg.host, "robot connection lost: {why}; reconnecting, motion stays off");
            let now = Instant::now();
            self.lost = Some(Lost {
                since: now,
                next_try: now,
                attempt: None,
            });
        }
        if self.lifecycle == Lifecycle::Active {
            self.lifecycle = Lifecycle::Connected;
        }
        self.status = MotionStatus::Idle;
        self.pending = Pending::None;
        self.contact_detection = false;
        RobotError::ConnectionLost(why.into())
    }

    /// Advance the reconnection without waiting: `Ok` once connected again.
    fn poll_reconnect(&mut self) -> Result<(), RobotError> {
        let every = secs(self.cfg.reconnect_every_s);
        let lane = self.lane()?.clone();
        let Some(lost) = self.lost.as_mut() else {
            return Ok(());
        };
        let ago = lost.since.elapsed().as_secs_f64();
        if let Some(rx) = &lost.attempt {
            match rx.try_recv() {
                Ok(Ok(_)) => {
                    tracing::info!(host = %self.cfg.host, "robot reconnected after {ago:.1} s; motion needs a new activation");
                    self.lost = None;
                    self.last_change = Instant::now();
                    self.last_timestamp = f64::NAN;
                    return Ok(());
                }
                Ok(Err(e)) => {
                    lost.attempt = None;
                    lost.next_try = Instant::now() + every;
                    return Err(RobotError::ConnectionLost(format!(
                        "lost {ago:.1} s ago; reconnecting failed: {e}"
                    )));
                }
                Err(TryRecvError::Empty) => {
                    return Err(RobotError::ConnectionLost(format!(
                        "lost {ago:.1} s ago; reconnecting"
                    )))
                }
                Err(TryRecvError::Disconnected) => {
                    return Err(RobotError::ConnectionLost(
                        "the ur-rtde thread has exited".into(),
                    ))
                }
            }
        }
        if Instant::now() >= lost.next_try {
            lost.attempt = Some(lane.submit(Call::Reconnect, Priority::Normal, "reconnect")?);
        }
        Err(RobotError::ConnectionLost(format!(
            "lost {ago:.1} s ago; reconnecting"
        )))
    }

    /// One state read (and watchdog kick while active).
    fn read_raw(&mut self) -> Result<Raw, RobotError> {
        // The watchdog is kicked every few reads, at four times its minimum
        // rate: a kick on every read left a packet in flight on the control
        // socket that ur_rtde's Nagle-buffered next send (a STOP) had to
        // wait behind (measured: +1 ms median STOP latency,
        // docs/benchmarks.md).
        self.since_kick += 1;
        let kick = self.lifecycle == Lifecycle::Active
            && !self.starved
            && self.since_kick >= self.kick_every();
        if kick {
            self.since_kick = 0;
        }
        let r = self.call(
            Call::Read { kick },
            Priority::Normal,
            self.cfg.read_timeout_s,
            "reading the state",
        );
        let raw = match r {
            Ok(Answer::State(raw)) => raw,
            Ok(_) => return Err(RobotError::ReadFailed("no state in the reply".into())),
            Err(RobotError::ConnectionLost(why)) => return Err(self.mark_lost(&why)),
            Err(e) => return Err(e),
        };
        if !raw.connected {
            return Err(self.mark_lost("ur_rtde reports the RTDE connection lost"));
        }
        Ok(raw)
    }

    /// Reads per watchdog kick: four kicks per watchdog period.
    fn kick_every(&self) -> u32 {
        ((self.cfg.frequency_hz / (4.0 * self.cfg.watchdog_hz)).floor() as u32).max(1)
    }

    fn stop_call(&mut self, decel: f64) -> Result<(), RobotError> {
        self.pending = Pending::Stopping;
        self.call(
            Call::StopL(decel),
            Priority::Stop,
            self.cfg.stop_timeout_s,
            "stopL",
        )
        .map(|_| ())
    }

    fn ensure_contact_detection_off(&mut self) -> Result<(), RobotError> {
        if self.contact_detection {
            self.call(
                Call::StopContactDetection,
                Priority::Normal,
                self.cfg.call_timeout_s,
                "stopContactDetection",
            )?;
            self.contact_detection = false;
        }
        Ok(())
    }

    /// A fresh read for a command's start-pose check.
    fn read_for_command(&mut self) -> Result<Raw, RobotError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        let raw = self.read_raw()?;
        let safety = SafetyMode::from_ur(raw.safety_mode);
        if !safety.allows_motion() {
            return Err(RobotError::Safety(safety));
        }
        let mode = RobotMode::from_ur(raw.robot_mode);
        if !mode.allows_motion() {
            return Err(RobotError::NotRunning(mode));
        }
        if !raw.program_running {
            return Err(RobotError::ProgramNotRunning);
        }
        Ok(raw)
    }
}

impl UrRtdeRobot {
    /// A validated `moveL`; `guarded`: the control script's contact
    /// detection on in every direction first (it stops the arm where the
    /// tool meets something, whatever this host does).
    fn linear(&mut self, m: &ValidatedMove, guarded: bool) -> Result<(), RobotError> {
        let raw = self.read_for_command()?;
        self.checks.check_start(&raw.pose, &m.from_pose6())?;
        self.ensure_contact_detection_off()?;
        if guarded {
            self.call(
                Call::StartContactDetection([0.0; 3]),
                Priority::Normal,
                self.cfg.call_timeout_s,
                "startContactDetection",
            )?;
            self.contact_detection = true;
        }
        let target = m.target_pose6();
        self.call(
            Call::MoveL {
                pose: target,
                speed: m.speed_mps(),
                accel: m.accel_mps2(),
            },
            Priority::Normal,
            self.cfg.call_timeout_s,
            "moveL",
        )?;
        self.pending = Pending::Linear {
            target,
            guard: guarded.then_some(status::Guard {
                from: raw.pose,
                peak_n: 0.0,
            }),
            op_before: raw.op.map_or(-1, |o| o.id),
            sent_s: raw.timestamp_s,
        };
        self.status = MotionStatus::Moving;
        Ok(())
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
        probe_rtde(&self.cfg.host, self.cfg.probe_timeout()).map_err(|reason| {
            RobotError::Connect {
                address: self.cfg.host.clone(),
                reason,
            }
        })?;
        if self.lane.is_none() {
            let lane = Arc::new(Lane::new());
            let (cfg, l) = (self.cfg.clone(), lane.clone());
            let h = std::thread::Builder::new()
                .name("ur-rtde".into())
                .spawn(move || python::serve(&cfg, &l))
                .map_err(|e| RobotError::Connect {
                    address: self.cfg.host.clone(),
                    reason: e.to_string(),
                })?;
            self.lane = Some(lane);
            self.thread = Some(h);
        }
        self.call(
            Call::Connect,
            Priority::Normal,
            self.cfg.connect_timeout_s,
            "RTDEReceiveInterface",
        )?;
        self.lifecycle = Lifecycle::Connected;
        self.last_change = Instant::now();
        Ok(())
    }

    fn activate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Connected || self.lost.is_some() {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.call(
            Call::Activate {
                watchdog_hz: self.cfg.watchdog_hz,
            },
            Priority::Normal,
            self.cfg.connect_timeout_s,
            "RTDEControlInterface",
        )?;
        self.lifecycle = Lifecycle::Active;
        self.starved = false;
        self.pending = Pending::None;
        self.status = MotionStatus::Idle;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), RobotError> {
        if self.lifecycle == Lifecycle::Active {
            self.call(
                Call::Deactivate,
                Priority::Normal,
                self.cfg.connect_timeout_s,
                "stop script",
            )?;
            self.lifecycle = Lifecycle::Connected;
            self.contact_detection = false;
        }
        Ok(())
    }

    fn shutdown(&mut self) {
        if let Some(lane) = self.lane.take() {
            let _ = lane.call(
                Call::Shutdown,
                Priority::Normal,
                secs(self.cfg.connect_timeout_s),
                "disconnect",
            );
            lane.close();
        }
        // Not joined: the thread ends once the lane closes, but a lost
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
        if self.lost.is_some() {
            self.poll_reconnect()?;
        }
        let raw = self.read_raw()?;
        // The controller's clock advances every cycle; equal means no new sample.
        // (NaN before the first sample: never equal.)
        if (raw.timestamp_s - self.last_timestamp).abs() > 0.0 || self.last_timestamp.is_nan() {
            self.last_timestamp = raw.timestamp_s;
            self.last_change = Instant::now();
        } else if self.last_change.elapsed().as_secs_f64() > self.cfg.stream_timeout_s {
            return Err(RobotError::StreamLost {
                silent_s: self.last_change.elapsed().as_secs_f64(),
            });
        }
        let speed = (raw.speed[0].powi(2) + raw.speed[1].powi(2) + raw.speed[2].powi(2)).sqrt();
        self.update_status(&raw, speed)?;
        Ok(RobotState {
            timestamp_s: raw.timestamp_s,
            tcp_pose: raw.pose,
            tcp_speed_mps: speed,
            joint_positions_rad: raw.q,
            tcp_force: raw.force,
            safety: SafetyMode::from_ur(raw.safety_mode),
            robot_mode: RobotMode::from_ur(raw.robot_mode),
            program_running: raw.program_running,
            motion: self.status,
        })
    }

    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.linear(m, false)
    }

    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.linear(m, true)
    }

    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError> {
        let raw = self.read_for_command()?;
        self.checks.check_start(&raw.pose, &c.from_pose6())?;
        let d = c.direction_in_base();
        // The controller's own net first: it stops the arm on contact even
        // if this host freezes mid-search.
        self.ensure_contact_detection_off()?;
        self.call(
            Call::StartContactDetection([d.x, d.y, d.z]),
            Priority::Normal,
            self.cfg.call_timeout_s,
            "startContactDetection",
        )?;
        self.contact_detection = true;
        let deepest = c.deepest_pose6();
        self.call(
            Call::MoveL {
                pose: deepest,
                speed: c.speed_mps(),
                accel: c.accel_mps2(),
            },
            Priority::Normal,
            self.cfg.call_timeout_s,
            "moveL (contact search)",
        )?;
        self.pending = Pending::Contact(ContactRun {
            from: raw.pose,
            deepest,
            dir: [d.x, d.y, d.z],
            force_limit_n: c.force_limit_n(),
            op_before: raw.op.map_or(-1, |o| o.id),
            sent_s: raw.timestamp_s,
        });
        self.status = MotionStatus::Moving;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), RobotError> {
        self.stop_call(self.checks.stop_decel_mps2)
    }

    fn halt(&mut self) -> Result<(), RobotError> {
        self.starved = true;
        self.pending = Pending::Stopping;
        if self.lifecycle == Lifecycle::Active {
            self.lifecycle = Lifecycle::Connected;
        }
        let mut failures = Vec::new();
        match self.call(
            Call::ProtectiveStop,
            Priority::Stop,
            self.cfg.stop_timeout_s,
            "triggerProtectiveStop",
        ) {
            Ok(_) => {
                // Confirmed by the safety mode, not by the call's answer.
                match self.call(
                    Call::Read { kick: false },
                    Priority::Stop,
                    self.cfg.stop_timeout_s,
                    "reading the state after the protective stop",
                ) {
                    Ok(Answer::State(raw))
                        if !SafetyMode::from_ur(raw.safety_mode).allows_motion()
                            || !raw.program_running =>
                    {
                        tracing::error!(host = %self.cfg.host, "halt: protective stop confirmed");
                        return Ok(());
                    }
                    Ok(_) => failures.push("the protective stop did not take".to_string()),
                    Err(e) => failures.push(e.to_string()),
                }
            }
            Err(e) => failures.push(format!("triggerProtectiveStop: {e}")),
        }
        match crate::dashboard::command(
            &self.cfg.host,
            crate::dashboard::PORT,
            "stop",
            secs(self.cfg.stop_timeout_s.max(0.5)),
        ) {
            Ok(reply) if reply.starts_with("Stopped") => {
                tracing::error!(host = %self.cfg.host, "halt: program stopped through the dashboard ({})", failures.join("; "));
                Ok(())
            }
            Ok(reply) => {
                failures.push(format!("dashboard stop answered {reply:?}"));
                Err(RobotError::StopFailed(failures.join("; ")))
            }
            Err(e) => {
                failures.push(format!("dashboard stop: {e}"));
                Err(RobotError::StopFailed(failures.join("; ")))
            }
        }
    }

    fn zero_ft_sensor(&mut self) -> Result<(), RobotError> {
        self.zero_ft()
    }

    fn set_payload(&mut self, payload: &crate::Payload) -> Result<(), RobotError> {
        self.payload(payload)
    }
}

impl UrRtdeRobot {
    fn zero_ft(&mut self) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        self.call(
            Call::ZeroFtSensor,
            Priority::Normal,
            self.cfg.call_timeout_s,
            "zeroFtSensor",
        )
        .map(|_| ())
    }

    fn payload(&mut self, p: &crate::Payload) -> Result<(), RobotError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(RobotError::WrongLifecycle(self.lifecycle));
        }
        p.validate()
            .map_err(|e| RobotError::Rejected(format!("setPayload: {e}")))?;
        self.call(
            Call::SetPayload {
                mass_kg: p.mass_kg,
                cog_m: p.cog_m,
            },
            Priority::Normal,
            self.cfg.call_timeout_s,
            "setPayload",
        )
        .map(|_| ())
    }
}

impl Drop for UrRtdeRobot {
    fn drop(&mut self) {
        if self.lifecycle != Lifecycle::Finalized {
            self.shutdown();
        }
    }
}
