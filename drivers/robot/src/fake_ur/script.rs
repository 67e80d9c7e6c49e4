//! ur_rtde's control script as the fake plays it behind the registers
//! (read from the script in ur_rtde 1.6.5's librtde.so): ready (1) / done
//! (2) in `output_int_register_0`, the command in `input_int_register_0`,
//! parameters in the input registers; asynchronous moves report through
//! the progress register `output_int_register_2` (operation id, change
//! count, running bit); the RTDE watchdog (`rtde_set_watchdog` on
//! `input_int_register_0`, action "stop"); the contact-detection thread
//! (`tool_contact` each cycle, then the main loop's internal command 254:
//! kill the move, `stopl(3)`, `movel` back to where the contact began);
//! `protective_stop()`.

use nalgebra::Vector3;

use super::controller::{Controller, RUNTIME_PLAYING, RUNTIME_STOPPED, SAFETY_PROTECTIVE_STOP};
use crate::motion::LinearPath;
use crate::sim::StopFault;
use crate::{MotionStatus, Pose6};

/// ur_rtde control-script command ids the fake executes.
pub mod cmd {
    pub const MOVE_L: i32 = 3;
    pub const ZERO_FT_SENSOR: i32 = 8;
    pub const SET_PAYLOAD: i32 = 17;
    pub const PROTECTIVE_STOP: i32 = 31;
    pub const STOP_L: i32 = 33;
    pub const SET_WATCHDOG: i32 = 35;
    pub const MOVE_UNTIL_CONTACT: i32 = 51;
    pub const START_CONTACT_DETECTION: i32 = 62;
    pub const STOP_CONTACT_DETECTION: i32 = 63;
    pub const READ_CONTACT_DETECTION: i32 = 64;
    pub const STOP_SCRIPT: i32 = 255;
}

/// The variable the script's watchdog watches.
pub(crate) const WATCHDOG_VARIABLE: &str = "input_int_register_0";

/// A command that finishes later.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pending {
    /// A synchronous move or stop: done when the tool is at rest.
    UntilRest,
    /// An asynchronous move: progress register until at rest.
    Async,
    /// moveUntilContact: done once the contact sequence has finished.
    UntilContact,
}

/// The contact thread: first waits for no contact, then for a contact.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ContactWatch {
    dir: Option<Vector3<f64>>,
    clear_seen: bool,
    /// The last contact-free pose and its time.
    onset: (Pose6, f64),
}

/// Command 254: stop, then back to where the contact began.
#[derive(Debug, Clone, Copy, PartialEq)]
enum BackOff {
    Requested { to: Pose6 },
    Stopping { to: Pose6 },
    Returning,
}

/// The script's state.
#[derive(Debug, Clone, Default)]
pub(crate) struct Script {
    executing: bool,
    pending: Option<Pending>,
    /// A stop the fault plan hangs: nothing is signalled again.
    hung: bool,
    async_count: i32,
    async_op: i32,
    /// An accepted asynchronous move whose thread has not begun (the fault
    /// plan's progress delay).
    delayed: Option<(f64, LinearPath)>,
    watchdog_hz: Option<f64>,
    contact: Option<ContactWatch>,
    contact_step_back: i32,
    back_off: Option<BackOff>,
}

impl Script {
    /// Arm the watchdog as `rtde_set_watchdog` does (for the server's
    /// tests, which run no script).
    #[cfg(test)]
    pub(crate) fn set_watchdog_for_test(&mut self, hz: f64) {
        self.watchdog_hz = Some(hz);
    }

    pub(crate) fn watchdog_hz(&self) -> Option<f64> {
        self.watchdog_hz
    }
    pub(crate) fn contact_detection(&self) -> bool {
        self.contact.is_some()
    }
    /// The program was paused by the safety system: running commands end.
    pub(crate) fn interrupted(&mut self) {
        self.pending = None;
        self.delayed = None;
        self.back_off = None;
    }
}

impl Controller {
    fn async_progress(&mut self, running: bool) {
        let s = &mut self.script;
        s.async_count = (s.async_count + 1) % 128;
        let mut reg = s.async_count * 65536 + s.async_op * 16_777_216;
        if running {
            reg += 32768;
        }
        self.out_int[2] = reg;
    }

    fn async_started(&mut self) {
        self.script.async_op = (self.script.async_op + 1) % 128;
        self.async_progress(true);
        self.script.pending = Some(Pending::Async);
    }

    fn finish_or_wait(&mut self, asynchronous: bool) {
        if asynchronous {
            self.async_started();
            self.out_int[0] = 2;
        } else {
            self.script.pending = Some(Pending::UntilRest);
        }
    }

    /// Kill a running or not yet begun asynchronous move.
    fn stop_async_move(&mut self) {
        self.script.delayed = None;
        if self.script.pending == Some(Pending::Async) {
            self.script.pending = None;
            self.async_progress(false);
        }
    }

    fn start_command(&mut self, c: i32) {
        // A new command ends a running asynchronous one's progress report.
        if self.script.pending == Some(Pending::Async) {
            self.script.pending = None;
            self.async_progress(false);
        }
        let d = self.in_double;
        let asynchronous = self.in_int[1] != 0;
        match c {
            cmd::MOVE_L => self.move_l(
                [d[0], d[1], d[2], d[3], d[4], d[5]],
                d[6],
                d[7],
                asynchronous,
            ),
            cmd::STOP_L => self.stop_l(d[0], asynchronous),
            cmd::MOVE_UNTIL_CONTACT => {
                let xd = Vector3::new(d[0], d[1], d[2]);
                let dir = Vector3::new(d[6], d[7], d[8]);
                self.log(format!(
                    "moveUntilContact xd={:?} a={}",
                    [d[0], d[1], d[2]],
                    d[12]
                ));
                let Some(along) = xd.try_normalize(1e-12) else {
                    self.out_int[0] = 2;
                    return;
                };
                let p = self.kin.pose();
                let to = [
                    p[0] + along.x * 0.3,
                    p[1] + along.y * 0.3,
                    p[2] + along.z * 0.3,
                    p[3],
                    p[4],
                    p[5],
                ];
                self.start_contact_watch(dir.try_normalize(1e-12).or(Some(along)));
                self.start_path(
                    &LinearPath {
                        pose: to,
                        speed_mps: xd.norm(),
                        accel_mps2: d[12].max(0.01),
                    },
                    false,
                );
                self.script.pending = Some(Pending::UntilContact);
            }
            cmd::ZERO_FT_SENSOR => {
                self.zero_ft();
                self.log(format!(
                    "zeroFtSensor: the reading {:?} N is zero now",
                    self.ft_zero
                ));
                self.out_int[0] = 2;
            }
            cmd::SET_PAYLOAD => {
                // The script: mass in float register 0, the centre of
                // gravity in 1..3 (all zero: the controller keeps its own).
                let cog = [d[1], d[2], d[3]];
                self.log(format!("setPayload {} kg at {cog:?} m", d[0]));
                self.payload = Some((d[0], cog));
                self.out_int[0] = 2;
            }
            cmd::PROTECTIVE_STOP => {
                // The script calls protective_stop(): the program pauses and
                // nothing is signalled (ur_rtde sees the protective stop).
                self.safety_stop(SAFETY_PROTECTIVE_STOP, "triggerProtectiveStop");
            }
            cmd::SET_WATCHDOG => {
                let hz = d[0];
                if hz.is_finite() && hz > 0.0 {
                    self.log(format!(
                        "RTDE watchdog armed: {WATCHDOG_VARIABLE} at ≥ {hz} Hz"
                    ));
                    self.script.watchdog_hz = Some(hz);
                    self.input_updated_s
                        .insert(WATCHDOG_VARIABLE.into(), self.time_s);
                } else {
                    self.log(format!("set_watchdog with {hz} Hz ignored"));
                }
                self.out_int[0] = 2;
            }
            cmd::START_CONTACT_DETECTION => {
                let dir = Vector3::new(d[0], d[1], d[2]);
                self.log(format!(
                    "start contact detection along {:?}",
                    [d[0], d[1], d[2]]
                ));
                self.start_contact_watch(dir.try_normalize(1e-12));
                self.out_int[0] = 2;
            }
            cmd::STOP_CONTACT_DETECTION => {
                self.log("stop contact detection".into());
                self.script.contact = None;
                self.out_int[1] = self.script.contact_step_back;
                self.out_int[0] = 2;
            }
            cmd::READ_CONTACT_DETECTION => {
                self.out_int[1] = self.script.contact_step_back;
                self.out_int[0] = 2;
            }
            cmd::STOP_SCRIPT => {
                self.log("stop script".into());
                self.kin.stop(2.0, self.time_s);
                self.out_int[0] = 2;
                self.runtime_state = RUNTIME_STOPPED;
                self.script.watchdog_hz = None;
                self.script.contact = None;
            }
            other => {
                self.log(format!("command {other} acknowledged, not simulated"));
                self.out_int[0] = 2;
            }
        }
    }

    fn move_l(&mut self, pose: Pose6, v: f64, a: f64, asynchronous: bool) {
        // The reach sphere is centred on the shoulder joint (as the UR3e's
        // 500 mm is stated), not the base frame's origin.
        let dz = pose[2] - crate::ur3e::SHOULDER_HEIGHT_M;
        let reach = (pose[0] * pose[0] + pose[1] * pose[1] + dz * dz).sqrt();
        self.log(format!(
            "moveL to {pose:?} v={v} a={a} async={asynchronous}"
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
            // As the real controller: the program stops on an unreachable target.
            self.message(format!("Inverse kinematics failed: {why}"));
            self.stop_program(&format!("moveL target unreachable ({why})"));
            return;
        }
        let path = LinearPath {
            pose,
            speed_mps: v,
            accel_mps2: a,
        };
        let delay = self.faults.progress_delay_s;
        if asynchronous && delay > 0.0 {
            // Accepted now; the move thread begins (and reports) later.
            self.script.delayed = Some((self.time_s + delay, path));
            self.out_int[0] = 2;
            return;
        }
        self.start_path(&path, false);
        self.finish_or_wait(asynchronous);
    }

    /// Set the arm on a path, recorded as executed (with the contact
    /// watch running, if one is).
    fn start_path(&mut self, path: &LinearPath, by_controller: bool) {
        let contact = self.script.contact.map(|w| crate::motion::ContactWatch {
            force_limit_n: self.tool_contact_n,
            along: w.dir.map(|d| [d.x, d.y, d.z]),
        });
        self.executed.push(crate::motion::Executed {
            at_s: self.time_s,
            from: self.kin.pose(),
            to: path.pose,
            speed_mps: path.speed_mps,
            accel_mps2: path.accel_mps2,
            contact,
            by_controller,
        });
        self.kin.start_linear(path, self.time_s);
    }

    fn stop_l(&mut self, decel: f64, asynchronous: bool) {
        match self.faults.stop_fault {
            Some(StopFault::Ignore) => {
                self.log(format!("stopL a={decel} ignored (fault plan)"));
                self.out_int[0] = 2;
                return;
            }
            Some(StopFault::Hang | StopFault::Refuse) => {
                self.log(format!("stopL a={decel} hangs (fault plan)"));
                self.script.hung = true;
                return;
            }
            None => {}
        }
        self.log(format!("stopL a={decel} async={asynchronous}"));
        self.script.delayed = None;
        self.kin.stop(decel.max(0.01), self.time_s);
        self.finish_or_wait(asynchronous);
    }

    fn start_contact_watch(&mut self, dir: Option<Vector3<f64>>) {
        self.script.contact_step_back = 0;
        self.script.contact = Some(ContactWatch {
            dir,
            clear_seen: false,
            onset: (self.kin.pose(), self.time_s),
        });
    }

    /// The contact thread's cycle: `tool_contact` along the direction.
    fn contact_tick(&mut self) {
        let Some(mut w) = self.script.contact else {
            return;
        };
        let f = Vector3::from(self.kin.force());
        let dir = w.dir.or_else(|| self.velocity_dir());
        let opposing = dir.map_or(0.0, |d| -f.dot(&d));
        let contact = opposing >= self.tool_contact_n;
        if !w.clear_seen {
            w.clear_seen = !contact;
        } else if contact {
            let dt = (self.time_s - w.onset.1).max(0.002);
            self.script.contact_step_back = ((dt / 0.002).round() as i32).max(1);
            self.log(format!(
                "contact detected at {opposing:.1} N: stopping, back to where it began"
            ));
            self.script.contact = None;
            self.script.back_off = Some(BackOff::Requested { to: w.onset.0 });
            return;
        }
        if opposing <= 0.0 {
            w.onset = (self.kin.pose(), self.time_s);
        }
        self.script.contact = Some(w);
    }

    /// `tool_contact` with a null direction uses the tool's speed.
    fn velocity_dir(&self) -> Option<Vector3<f64>> {
        self.velocity.try_normalize(1e-9)
    }

    /// The main loop's internal command 254.
    fn back_off_tick(&mut self, at_rest: bool) {
        match self.script.back_off {
            // Handed to the main loop, which takes it when idle (or done
            // inline by moveUntilContact).
            Some(BackOff::Requested { to })
                if self.in_int[0] == 0 || self.script.pending == Some(Pending::UntilContact) =>
            {
                self.stop_async_move();
                self.kin.stop(3.0, self.time_s);
                self.script.back_off = Some(BackOff::Stopping { to });
            }
            Some(BackOff::Stopping { to }) if at_rest => {
                self.start_path(
                    &LinearPath {
                        pose: to,
                        speed_mps: 0.25,
                        accel_mps2: 1.2,
                    },
                    true,
                );
                self.script.back_off = Some(BackOff::Returning);
            }
            Some(BackOff::Returning) if at_rest => {
                self.script.back_off = None;
                self.log("contact sequence done".into());
                self.script.pending = None;
                self.out_int[0] = 2;
            }
            _ => {}
        }
    }

    fn watchdog_tick(&mut self) {
        let Some(hz) = self.script.watchdog_hz else {
            return;
        };
        let last = self
            .input_updated_s
            .get(WATCHDOG_VARIABLE)
            .copied()
            .unwrap_or(0.0);
        let silent = self.time_s - last;
        if silent > 1.0 / hz {
            self.stop_program(&format!(
                "RTDE watchdog: {WATCHDOG_VARIABLE} not updated for {:.0} ms (minimum {hz} Hz)",
                silent * 1e3
            ));
        }
    }

    /// The script's share of a tick, after the physics.
    pub(crate) fn script_tick(&mut self) {
        if let Some((at, path)) = self.script.delayed {
            if self.time_s >= at {
                self.script.delayed = None;
                self.start_path(&path, false);
                self.async_started();
            }
        }
        let at_rest = self.kin.status() != MotionStatus::Moving;
        match self.script.pending {
            Some(Pending::UntilRest) if at_rest => {
                self.script.pending = None;
                self.out_int[0] = 2;
            }
            Some(Pending::Async) if at_rest => {
                self.script.pending = None;
                self.async_progress(false);
            }
            // moveUntilContact ran out of path without a contact.
            Some(Pending::UntilContact)
                if at_rest && self.script.back_off.is_none() && self.script.contact.is_some() =>
            {
                self.script.pending = None;
                self.script.contact = None;
                self.out_int[0] = 2;
            }
            _ => {}
        }
        if self.runtime_state != RUNTIME_PLAYING {
            return;
        }
        self.watchdog_tick();
        if self.runtime_state != RUNTIME_PLAYING {
            return;
        }
        self.contact_tick();
        self.back_off_tick(self.kin.status() != MotionStatus::Moving);
        if self.script.hung {
            return;
        }
        let c = self.in_int[0];
        if c == 0 {
            self.script.executing = false;
            let busy = matches!(
                self.script.pending,
                Some(Pending::UntilRest | Pending::UntilContact)
            ) || self.script.back_off.is_some();
            if !busy {
                self.out_int[0] = 1;
            }
        } else if !self.script.executing {
            self.script.executing = true;
            self.start_command(c);
        }
    }
}
