//! The fake controller's state and its 2 ms tick: kinematics, registers,
//! the fault plan and the joint model. The control script's command
//! protocol that runs on top of it is `script.rs`.

use std::collections::HashMap;

use nalgebra::Vector3;

use super::script::Script;
use super::wire::{register, DataType, Value};
use crate::motion::Kinematics;
use crate::sim::FaultPlan;
use crate::Pose6;

/// `runtime_state` values.
pub const RUNTIME_STOPPED: u32 = 1;
pub const RUNTIME_PLAYING: u32 = 2;
pub const RUNTIME_PAUSED: u32 = 4;
/// `safety_mode` values.
pub const SAFETY_NORMAL: i32 = 1;
pub const SAFETY_PROTECTIVE_STOP: i32 = 3;
pub const SAFETY_ROBOT_EMERGENCY_STOP: i32 = 7;
/// `robot_mode` RUNNING.
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// Commands kept in the log.
const MAX_LOG: usize = 100_000;
/// Text messages waiting for a streaming client.
const MAX_MESSAGES: usize = 64;

/// What tests and the CLI can read at once.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerSnapshot {
    pub time_s: f64,
    pub tcp_pose: Pose6,
    pub tcp_speed_mps: f64,
    pub force_n: f64,
    /// The largest force the tool has felt since the controller started (N).
    pub peak_force_n: f64,
    pub runtime_state: u32,
    pub safety_mode: i32,
    pub offline: bool,
    pub streaming: bool,
    /// The RTDE watchdog's minimum frequency while one is armed (Hz).
    pub watchdog_hz: Option<f64>,
    /// The control script's contact detection is running.
    pub contact_detection: bool,
    pub commands: Vec<String>,
    /// Every path the arm was set on, as it executed it.
    pub executed: crate::motion::ExecutedLog,
    /// The payload the control script was last given (`setPayload`: kg,
    /// centre of gravity in the flange frame, m).
    pub payload: Option<(f64, [f64; 3])>,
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
    /// The force `tool_contact` reports a contact at (N).
    pub(crate) tool_contact_n: f64,
    pub(crate) safety_mode: i32,
    pub(crate) runtime_state: u32,
    pub(crate) in_int: [i32; 48],
    pub(crate) in_double: [f64; 48],
    pub(crate) out_int: [i32; 48],
    pub(crate) out_double: [f64; 48],
    /// Controller time each input variable was last written by a client
    /// (what `rtde_set_watchdog` watches).
    pub(crate) input_updated_s: HashMap<String, f64>,
    pub(crate) script: Script,
    last_position: Vector3<f64>,
    pub(crate) velocity: Vector3<f64>,
    peak_force_n: f64,
    /// Connections are cut and new ones refused.
    pub(crate) offline: bool,
    /// RTDE output streaming has stopped (connections stay open).
    pub(crate) stream_stopped: bool,
    /// Text messages waiting for the RTDE connections ('M').
    pub(crate) messages: Vec<String>,
    /// Every command executed, in order.
    pub(crate) commands: Vec<String>,
    pub(crate) executed: crate::motion::ExecutedLog,
    pub(crate) command_instants: Vec<std::time::Instant>,
    pub(crate) script_uploads: usize,
    /// What the force/torque sensor read when `zero_ftsensor()` last ran:
    /// subtracted from every reading since (N, base frame).
    pub(crate) ft_zero: [f64; 3],
    pub(crate) payload: Option<(f64, [f64; 3])>,
}

impl Controller {
    #[must_use]
    pub fn new(start_pose: Pose6, faults: FaultPlan, reach_m: f64, tool_contact_n: f64) -> Self {
        let q = crate::ur3e::inverse_any(&start_pose).unwrap_or(crate::ur3e::HOME);
        Self {
            kin: Kinematics::new(start_pose),
            q,
            time_s: 0.0,
            faults,
            reach_m,
            tool_contact_n,
            safety_mode: SAFETY_NORMAL,
            runtime_state: RUNTIME_STOPPED,
            in_int: [0; 48],
            in_double: [0.0; 48],
            out_int: [0; 48],
            out_double: [0.0; 48],
            input_updated_s: HashMap::new(),
            script: Script::default(),
            last_position: Vector3::new(start_pose[0], start_pose[1], start_pose[2]),
            velocity: Vector3::zeros(),
            peak_force_n: 0.0,
            offline: false,
            stream_stopped: false,
            messages: Vec::new(),
            commands: Vec::new(),
            executed: crate::motion::ExecutedLog::default(),
            command_instants: Vec::new(),
            script_uploads: 0,
            ft_zero: [0.0; 3],
            payload: None,
        }
    }

    /// The force/torque sensor's reading, as `actual_TCP_force` streams it:
    /// the force felt, plus the fault plan's bias, less the last zero (N).
    pub(crate) fn ft_reading(&self) -> [f64; 3] {
        let f = self.kin.force();
        let b = self.faults.ft_bias_n;
        std::array::from_fn(|i| f[i] + b[i] - self.ft_zero[i])
    }

    /// `zero_ftsensor()`: the reading here becomes zero.
    pub(crate) fn zero_ft(&mut self) {
        let f = self.kin.force();
        let b = self.faults.ft_bias_n;
        self.ft_zero = std::array::from_fn(|i| f[i] + b[i]);
    }

    #[must_use]
    pub fn snapshot(&self) -> ControllerSnapshot {
        ControllerSnapshot {
            time_s: self.time_s,
            tcp_pose: self.kin.pose(),
            tcp_speed_mps: self.kin.speed_mps(),
            force_n: self.force_n(),
            peak_force_n: self.peak_force_n,
            runtime_state: self.runtime_state,
            safety_mode: self.safety_mode,
            offline: self.offline,
            streaming: !self.stream_stopped,
            watchdog_hz: self.script.watchdog_hz(),
            contact_detection: self.script.contact_detection(),
            commands: self.commands.clone(),
            executed: self.executed.clone(),
            payload: self.payload,
            command_instants: self.command_instants.clone(),
            script_uploads: self.script_uploads,
        }
    }

    pub(crate) fn force_n(&self) -> f64 {
        let f = self.kin.force();
        (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
    }

    pub(crate) fn log(&mut self, s: String) {
        tracing::info!(target: "fake_ur", "{s}");
        // Bounded: a client that floods the dashboard cannot grow it
        // without end (the first entries are what tests read).
        if self.commands.len() < MAX_LOG {
            self.commands.push(s);
            self.command_instants.push(std::time::Instant::now());
        }
    }

    /// Queue a text message for the RTDE clients (the oldest dropped when
    /// nobody reads them).
    pub(crate) fn message(&mut self, m: String) {
        if self.messages.len() >= MAX_MESSAGES {
            self.messages.remove(0);
        }
        self.messages.push(m);
    }

    /// The program stops (the control script ends): the arm decelerates.
    pub(crate) fn stop_program(&mut self, why: &str) {
        self.log(format!("program stopped: {why}"));
        self.kin.stop(3.0, self.time_s);
        self.runtime_state = RUNTIME_STOPPED;
        self.out_int[0] = 0;
        self.script = Script::default();
    }

    /// A stop by the safety system: the arm stops hard, the program pauses.
    pub(crate) fn safety_stop(&mut self, mode: i32, why: &str) {
        self.safety_mode = mode;
        self.kin.stop(10.0, self.time_s);
        if self.runtime_state == RUNTIME_PLAYING {
            self.runtime_state = RUNTIME_PAUSED;
        }
        self.script.interrupted();
        self.log(format!(
            "{} at {:.3} s: {why}",
            safety_name(mode),
            self.time_s
        ));
    }

    /// A control script arrived on the script port.
    pub(crate) fn script_uploaded(&mut self, bytes: usize) {
        self.script_uploads += 1;
        if self.faults.refuse_program {
            self.log(format!("script of {bytes} bytes refused (fault plan)"));
            self.message("Program refused by the fault plan".into());
            return;
        }
        if self.safety_mode != SAFETY_NORMAL {
            self.log(format!(
                "script of {bytes} bytes ignored: {}",
                safety_name(self.safety_mode)
            ));
            return;
        }
        self.log(format!("script of {bytes} bytes started"));
        self.runtime_state = RUNTIME_PLAYING;
        self.script = Script::default();
        self.out_int[0] = 1;
    }

    /// A dashboard command; returns the reply line.
    pub(crate) fn dashboard(&mut self, line: &str, serial: &str, version: &str) -> String {
        let l = line.trim();
        let shown: String = l.chars().take(80).collect();
        self.log(format!("dashboard {shown:?}"));
        match l {
            "PolyscopeVersion" => format!("URSoftware {version} (Mar 17 2022)"),
            "get serial number" => serial.to_string(),
            "is in remote control" => "true".into(),
            "robotmode" => "Robotmode: RUNNING".into(),
            "safetystatus" | "safetymode" => {
                format!("Safetystatus: {}", safety_name(self.safety_mode))
            }
            "programState" => if self.runtime_state == RUNTIME_PLAYING {
                "PLAYING rtde_control"
            } else {
                "STOPPED rtde_control"
            }
            .into(),
            "running" => format!("Program running: {}", self.runtime_state == RUNTIME_PLAYING),
            "stop" => {
                if self.runtime_state == RUNTIME_PLAYING {
                    self.stop_program("dashboard stop");
                } else {
                    self.kin.stop(3.0, self.time_s);
                }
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
        let f = self.ft_reading();
        let v = self.velocity;
        let playing = self.runtime_state == RUNTIME_PLAYING;
        let normal = self.safety_mode == SAFETY_NORMAL;
        let protective = self.safety_mode == SAFETY_PROTECTIVE_STOP;
        let estop = self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP;
        match name {
            "timestamp" => Value::Double(self.time_s),
            "actual_TCP_pose" | "target_TCP_pose" => Value::Vector6d(p),
            "actual_TCP_speed" | "target_TCP_speed" => {
                Value::Vector6d([v.x, v.y, v.z, 0.0, 0.0, 0.0])
            }
            "actual_TCP_force" => Value::Vector6d([f[0], f[1], f[2], 0.0, 0.0, 0.0]),
            "ft_raw_wrench" => {
                // Raw: the bias in, the zero not taken off.
                let r = self.kin.force();
                let b = self.faults.ft_bias_n;
                Value::Vector6d([r[0] + b[0], r[1] + b[1], r[2] + b[2], 0.0, 0.0, 0.0])
            }
            "tcp_force_scalar" => Value::Double((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()),
            "robot_mode" => Value::Int32(ROBOT_MODE_RUNNING),
            "safety_mode" | "safety_status" => Value::Int32(self.safety_mode),
            "runtime_state" => Value::Uint32(self.runtime_state),
            // bit 0 power on, bit 1 program running.
            "robot_status_bits" => Value::Uint32(1 | if playing { 2 } else { 0 }),
            // bit 0 normal mode, bit 2 protective stopped, bit 6 robot
            // emergency stopped, bit 7 emergency stopped (UR's RTDE guide).
            "safety_status_bits" => Value::Uint32(
                u32::from(normal)
                    | if protective { 4 } else { 0 }
                    | if estop { 64 | 128 } else { 0 },
            ),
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
        self.input_updated_s.insert(name.to_string(), self.time_s);
        match v {
            Value::Int32(x) => {
                if let Some(i) = register(name, "input_int_register_") {
                    if i == 0 && self.in_int[0] != *x {
                        tracing::trace!(target: "fake_ur", "command register {} -> {x}", self.in_int[0]);
                    }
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

    /// One tick of `dt` seconds.
    pub(crate) fn tick(&mut self, dt: f64) {
        self.time_s += dt;
        let t = self.time_s;
        self.fault_plan_tick(t);
        self.kin.step(t, self.faults.contact.as_ref());
        self.peak_force_n = self.peak_force_n.max(self.force_n());
        let p = self.kin.pose();
        match crate::ur3e::inverse(&p, &self.q) {
            Ok(q) => self.q = q,
            Err(e) if self.safety_mode == SAFETY_NORMAL => {
                // A joint at its limit (or a singular path): the real
                // controller protective-stops.
                self.safety_stop(SAFETY_PROTECTIVE_STOP, &e.to_string());
            }
            Err(_) => {}
        }
        let pos = Vector3::new(p[0], p[1], p[2]);
        self.velocity = (pos - self.last_position) / dt;
        self.last_position = pos;
        self.script_tick();
    }

    fn fault_plan_tick(&mut self, t: f64) {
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
        if self.safety_mode == SAFETY_NORMAL {
            if self.faults.protective_stop_at_s.is_some_and(|d| t >= d) {
                self.safety_stop(SAFETY_PROTECTIVE_STOP, "fault plan");
            } else if self.faults.emergency_stop_at_s.is_some_and(|d| t >= d) {
                self.safety_stop(SAFETY_ROBOT_EMERGENCY_STOP, "fault plan");
            }
        }
    }
}

/// UR's name of a safety mode (the dashboard's words).
fn safety_name(mode: i32) -> &'static str {
    match mode {
        SAFETY_NORMAL => "NORMAL",
        SAFETY_PROTECTIVE_STOP => "PROTECTIVE_STOP",
        SAFETY_ROBOT_EMERGENCY_STOP => "ROBOT_EMERGENCY_STOP",
        _ => "FAULT",
    }
}
