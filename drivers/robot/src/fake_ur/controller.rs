//! The fake controller's state and its 2 ms tick: kinematics, registers,
//! the control-script command protocol and the fault plan.

use nalgebra::Vector3;

use super::wire::{register, DataType, Value};
use crate::motion::Kinematics;
use crate::sim::FaultPlan;
use crate::{ContactSearch, LinearMove, MotionStatus, Pose6};

/// `runtime_state` values.
pub const RUNTIME_STOPPED: u32 = 1;
pub const RUNTIME_PLAYING: u32 = 2;
pub const RUNTIME_PAUSED: u32 = 4;
/// `safety_mode` values.
pub const SAFETY_NORMAL: i32 = 1;
pub const SAFETY_PROTECTIVE_STOP: i32 = 3;
/// `robot_mode` RUNNING.
pub const ROBOT_MODE_RUNNING: i32 = 7;

/// ur_rtde control-script command ids the fake executes.
pub mod cmd {
    pub const MOVE_L: i32 = 3;
    pub const ZERO_FT_SENSOR: i32 = 8;
    pub const STOP_L: i32 = 33;
    pub const MOVE_UNTIL_CONTACT: i32 = 51;
    pub const STOP_SCRIPT: i32 = 255;
}

/// A command that finishes later.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pending {
    /// A synchronous move or stop: done when the tool is at rest.
    UntilRest,
    /// An asynchronous move: progress register until at rest.
    Async,
}

/// What tests and the CLI can read at once.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerSnapshot {
    pub time_s: f64,
    pub tcp_pose: Pose6,
    pub tcp_speed_mps: f64,
    pub force_n: f64,
    pub runtime_state: u32,
    pub safety_mode: i32,
    pub offline: bool,
    pub streaming: bool,
    pub commands: Vec<String>,
    /// Wall-clock instant each command was executed (same order).
    pub command_instants: Vec<std::time::Instant>,
    pub script_uploads: usize,
}

/// The controller.
pub struct Controller {
    pub(crate) kin: Kinematics,
    /// Joint angles of the current pose (UR3e inverse kinematics).
    pub(crate) q: [f64; 6],
    pub(crate) time_s: f64,
    pub(crate) faults: FaultPlan,
    pub(crate) reach_m: f64,
    pub(crate) contact_threshold_n: f64,
    pub(crate) safety_mode: i32,
    pub(crate) runtime_state: u32,
    pub(crate) in_int: [i32; 48],
    pub(crate) in_double: [f64; 48],
    pub(crate) out_int: [i32; 48],
    pub(crate) out_double: [f64; 48],
    executing: bool,
    pending: Option<Pending>,
    async_count: i32,
    async_op: i32,
    last_position: Vector3<f64>,
    velocity: Vector3<f64>,
    /// Connections are cut and new ones refused.
    pub(crate) offline: bool,
    /// RTDE output streaming has stopped (connections stay open).
    pub(crate) stream_stopped: bool,
    /// Text messages waiting for the RTDE connections ('M').
    pub(crate) messages: Vec<String>,
    /// Every command executed, in order.
    pub(crate) commands: Vec<String>,
    pub(crate) command_instants: Vec<std::time::Instant>,
    pub(crate) script_uploads: usize,
}

impl Controller {
    #[must_use]
    pub fn new(
        start_pose: Pose6,
        faults: FaultPlan,
        reach_m: f64,
        contact_threshold_n: f64,
    ) -> Self {
        let q = crate::ur3e::inverse_any(&start_pose).unwrap_or(crate::ur3e::HOME);
        Self {
            kin: Kinematics::new(start_pose),
            q,
            time_s: 0.0,
            faults,
            reach_m,
            contact_threshold_n,
            safety_mode: SAFETY_NORMAL,
            runtime_state: RUNTIME_STOPPED,
            in_int: [0; 48],
            in_double: [0.0; 48],
            out_int: [0; 48],
            out_double: [0.0; 48],
            executing: false,
            pending: None,
            async_count: 0,
            async_op: 0,
            last_position: Vector3::new(start_pose[0], start_pose[1], start_pose[2]),
            velocity: Vector3::zeros(),
            offline: false,
            stream_stopped: false,
            messages: Vec::new(),
            commands: Vec::new(),
            command_instants: Vec::new(),
            script_uploads: 0,
        }
    }

    #[must_use]
    pub fn snapshot(&self) -> ControllerSnapshot {
        let f = self.kin.force();
        ControllerSnapshot {
            time_s: self.time_s,
            tcp_pose: self.kin.pose(),
            tcp_speed_mps: self.kin.speed_mps(),
            force_n: (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt(),
            runtime_state: self.runtime_state,
            safety_mode: self.safety_mode,
            offline: self.offline,
            streaming: !self.stream_stopped,
            commands: self.commands.clone(),
            command_instants: self.command_instants.clone(),
            script_uploads: self.script_uploads,
        }
    }

    fn log(&mut self, s: String) {
        tracing::info!(target: "fake_ur", "{s}");
        self.commands.push(s);
        self.command_instants.push(std::time::Instant::now());
    }

    /// A control script arrived on the script port.
    pub(crate) fn script_uploaded(&mut self, bytes: usize) {
        self.script_uploads += 1;
        if self.faults.refuse_program {
            self.log(format!("script of {bytes} bytes refused (fault plan)"));
            self.messages
                .push("Program refused by the fault plan".into());
            return;
        }
        if self.safety_mode != SAFETY_NORMAL {
            self.log(format!("script of {bytes} bytes ignored: protective stop"));
            return;
        }
        self.log(format!("script of {bytes} bytes started"));
        self.runtime_state = RUNTIME_PLAYING;
        self.executing = false;
        self.pending = None;
        self.out_int[0] = 1;
    }

    /// A dashboard command; returns the reply line.
    pub(crate) fn dashboard(&mut self, line: &str, serial: &str, version: &str) -> String {
        let l = line.trim();
        self.log(format!("dashboard {l:?}"));
        match l {
            "PolyscopeVersion" => format!("URSoftware {version} (Mar 17 2022)"),
            "get serial number" => serial.to_string(),
            "is in remote control" => "true".into(),
            "robotmode" => "Robotmode: RUNNING".into(),
            "safetystatus" | "safetymode" => if self.safety_mode == SAFETY_NORMAL {
                "Safetystatus: NORMAL"
            } else {
                "Safetystatus: PROTECTIVE_STOP"
            }
            .into(),
            "programState" => if self.runtime_state == RUNTIME_PLAYING {
                "PLAYING rtde_control"
            } else {
                "STOPPED rtde_control"
            }
            .into(),
            "running" => format!("Program running: {}", self.runtime_state == RUNTIME_PLAYING),
            "stop" => {
                self.kin.stop(2.0, self.time_s);
                self.runtime_state = RUNTIME_STOPPED;
                self.out_int[0] = 0;
                "Stopped".into()
            }
            "unlock protective stop" => {
                if self.safety_mode == SAFETY_PROTECTIVE_STOP {
                    self.safety_mode = SAFETY_NORMAL;
                    self.faults.protective_stop_at_s = None;
                }
                "Protective stop releasing".into()
            }
            "power on" => "Powering on".into(),
            "power off" => "Powering off".into(),
            "brake release" => "Brake releasing".into(),
            "close safety popup" | "close popup" => "closing popup".into(),
            other => format!("could not understand: '{other}'"),
        }
    }

    /// Value of an output variable.
    pub(crate) fn output(&self, name: &str, t: DataType) -> Value {
        if let Some(i) = register(name, "output_int_register_") {
            return Value::Int32(self.out_int[i]);
        }
        if let Some(i) = register(name, "output_double_register_") {
            return Value::Double(self.out_double[i]);
        }
        if let Some(i) = register(name, "input_int_register_") {
            return Value::Int32(self.in_int[i]);
        }
        if let Some(i) = register(name, "input_double_register_") {
            return Value::Double(self.in_double[i]);
        }
        let p = self.kin.pose();
        let f = self.kin.force();
        let v = self.velocity;
        let playing = self.runtime_state == RUNTIME_PLAYING;
        let normal = self.safety_mode == SAFETY_NORMAL;
        match name {
            "timestamp" => Value::Double(self.time_s),
            "actual_TCP_pose" | "target_TCP_pose" => Value::Vector6d(p),
            "actual_TCP_speed" | "target_TCP_speed" => {
                Value::Vector6d([v.x, v.y, v.z, 0.0, 0.0, 0.0])
            }
            "actual_TCP_force" | "ft_raw_wrench" => {
                Value::Vector6d([f[0], f[1], f[2], 0.0, 0.0, 0.0])
            }
            "tcp_force_scalar" => Value::Double((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()),
            "robot_mode" => Value::Int32(ROBOT_MODE_RUNNING),
            "safety_mode" | "safety_status" => Value::Int32(self.safety_mode),
            "runtime_state" => Value::Uint32(self.runtime_state),
            // bit 0 power on, bit 1 program running.
            "robot_status_bits" => Value::Uint32(1 | if playing { 2 } else { 0 }),
            // bit 0 normal mode, bit 2 protective stopped.
            "safety_status_bits" => Value::Uint32(if normal { 1 } else { 4 }),
            "speed_scaling" | "target_speed_fraction" => Value::Double(1.0),
            "joint_mode" => Value::Vector6Int32([253; 6]),
            "actual_q" | "target_q" => Value::Vector6d(self.q),
            _ => match t {
                DataType::Bool => Value::Bool(false),
                DataType::Uint8 => Value::Uint8(0),
                DataType::Uint32 => Value::Uint32(0),
                DataType::Uint64 => Value::Uint64(0),
                DataType::Int32 => Value::Int32(0),
                DataType::Double => Value::Double(0.0),
                DataType::Vector3d => Value::Vector3d([0.0; 3]),
                DataType::Vector6d => Value::Vector6d([0.0; 6]),
                DataType::Vector6Int32 => Value::Vector6Int32([0; 6]),
                DataType::Vector6Uint32 => Value::Vector6Uint32([0; 6]),
            },
        }
    }

    /// An input variable written by a client.
    pub(crate) fn input(&mut self, name: &str, v: &Value) {
        match v {
            Value::Int32(x) => {
                if let Some(i) = register(name, "input_int_register_") {
                    self.in_int[i] = *x;
                }
            }
            Value::Double(x) => {
                if let Some(i) = register(name, "input_double_register_") {
                    self.in_double[i] = *x;
                }
            }
            _ => {}
        }
    }

    fn async_progress(&mut self, running: bool) {
        self.async_count = (self.async_count + 1) % 128;
        let mut reg = self.async_count * 65536 + self.async_op * 16_777_216;
        if running {
            reg += 32768;
        }
        self.out_int[2] = reg;
    }

    fn start_command(&mut self, c: i32) {
        // A new command ends a running asynchronous one's progress report.
        if self.pending == Some(Pending::Async) {
            self.pending = None;
            self.async_progress(false);
        }
        let d = self.in_double;
        let asynchronous = self.in_int[1] != 0;
        match c {
            cmd::MOVE_L => {
                let pose = [d[0], d[1], d[2], d[3], d[4], d[5]];
                let reach = (pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2]).sqrt();
                self.log(format!(
                    "moveL to {pose:?} v={} a={} async={asynchronous}",
                    d[6], d[7]
                ));
                let ik = if reach > self.reach_m || !pose.iter().all(|v| v.is_finite()) {
                    Err(format!(
                        "{reach:.3} m away, beyond the {:.3} m reach",
                        self.reach_m
                    ))
                } else {
                    crate::ur3e::inverse(&pose, &self.q)
                        .or_else(|_| crate::ur3e::inverse_any(&pose))
                        .map_err(|e| e.to_string())
                };
                if let Err(why) = ik {
                    // As the real controller: the program stops on an
                    // unreachable target.
                    self.log(format!("moveL target unreachable ({why}): program stopped"));
                    self.messages
                        .push(format!("Inverse kinematics failed: {why}"));
                    self.runtime_state = RUNTIME_STOPPED;
                    return;
                }
                self.kin.start_linear(
                    &LinearMove {
                        pose,
                        speed_mps: d[6],
                        accel_mps2: d[7],
                    },
                    self.time_s,
                );
                self.finish_or_wait(asynchronous);
            }
            cmd::STOP_L => {
                self.log(format!("stopL a={} async={asynchronous}", d[0]));
                self.kin.stop(d[0].max(0.01), self.time_s);
                self.finish_or_wait(asynchronous);
            }
            cmd::MOVE_UNTIL_CONTACT => {
                let xd = Vector3::new(d[0], d[1], d[2]);
                let speed = xd.norm();
                self.log(format!(
                    "moveUntilContact xd={:?} a={}",
                    [d[0], d[1], d[2]],
                    d[12]
                ));
                let Some(dir) = xd.try_normalize(1e-12) else {
                    self.out_int[0] = 2;
                    return;
                };
                self.kin.start_contact(
                    &ContactSearch {
                        direction: [dir.x, dir.y, dir.z],
                        speed_mps: speed,
                        accel_mps2: d[12].max(0.01),
                        max_travel_m: 0.3,
                        force_limit_n: self.contact_threshold_n,
                    },
                    self.time_s,
                );
                self.pending = Some(Pending::UntilRest);
            }
            cmd::ZERO_FT_SENSOR => {
                self.log("zeroFtSensor".into());
                self.out_int[0] = 2;
            }
            cmd::STOP_SCRIPT => {
                self.log("stop script".into());
                self.kin.stop(2.0, self.time_s);
                self.out_int[0] = 2;
                self.runtime_state = RUNTIME_STOPPED;
            }
            other => {
                self.log(format!("command {other} acknowledged, not simulated"));
                self.out_int[0] = 2;
            }
        }
    }

    fn finish_or_wait(&mut self, asynchronous: bool) {
        if asynchronous {
            self.async_op = (self.async_op + 1) % 128;
            self.async_progress(true);
            self.pending = Some(Pending::Async);
            self.out_int[0] = 2;
        } else {
            self.pending = Some(Pending::UntilRest);
        }
    }

    /// One tick of `dt` seconds.
    pub(crate) fn tick(&mut self, dt: f64) {
        self.time_s += dt;
        let t = self.time_s;
        if self.faults.disconnect_at_s.is_some_and(|d| t >= d) && !self.offline {
            self.offline = true;
            self.log(format!("connections dropped at {t:.3} s (fault plan)"));
        }
        if self.offline && self.faults.online_again_at_s.is_some_and(|d| t >= d) {
            self.offline = false;
            self.faults.disconnect_at_s = None;
            self.runtime_state = RUNTIME_STOPPED;
            self.log(format!(
                "accepting connections again at {t:.3} s (fault plan)"
            ));
        }
        if self.faults.stream_stops_at_s.is_some_and(|d| t >= d) && !self.stream_stopped {
            self.stream_stopped = true;
            self.log(format!("RTDE stream stopped at {t:.3} s (fault plan)"));
        }
        if self.faults.protective_stop_at_s.is_some_and(|d| t >= d)
            && self.safety_mode == SAFETY_NORMAL
        {
            self.safety_mode = SAFETY_PROTECTIVE_STOP;
            self.kin.stop(10.0, t);
            if self.runtime_state == RUNTIME_PLAYING {
                self.runtime_state = RUNTIME_PAUSED;
            }
            self.pending = None;
            self.log(format!("protective stop at {t:.3} s (fault plan)"));
        }
        self.kin.step(t, self.faults.contact.as_ref());
        let p = self.kin.pose();
        match crate::ur3e::inverse(&p, &self.q) {
            Ok(q) => self.q = q,
            Err(e) if self.safety_mode == SAFETY_NORMAL => {
                // A joint at its limit (or a singular path): the real
                // controller protective-stops.
                self.safety_mode = SAFETY_PROTECTIVE_STOP;
                self.kin.stop(10.0, t);
                if self.runtime_state == RUNTIME_PLAYING {
                    self.runtime_state = RUNTIME_PAUSED;
                }
                self.pending = None;
                self.log(format!("protective stop at {t:.3} s: {e}"));
            }
            Err(_) => {}
        }
        let pos = Vector3::new(p[0], p[1], p[2]);
        self.velocity = (pos - self.last_position) / dt;
        self.last_position = pos;
        let at_rest = self.kin.status() != MotionStatus::Moving;
        match self.pending {
            Some(Pending::UntilRest) if at_rest => {
                self.pending = None;
                self.out_int[0] = 2;
            }
            Some(Pending::Async) if at_rest => {
                self.pending = None;
                self.async_progress(false);
            }
            _ => {}
        }
        if self.runtime_state != RUNTIME_PLAYING {
            return;
        }
        let c = self.in_int[0];
        if c == 0 {
            if self.executing {
                self.executing = false;
            }
            if self.pending.is_none_or_async() {
                self.out_int[0] = 1;
            }
        } else if !self.executing {
            self.executing = true;
            self.start_command(c);
        }
    }
}

trait PendingExt {
    fn is_none_or_async(&self) -> bool;
}

impl PendingExt for Option<Pending> {
    fn is_none_or_async(&self) -> bool {
        matches!(self, None | Some(Pending::Async))
    }
}
