//! `[robot.ur_rtde]`: the ur_rtde driver's configuration, compiled with or
//! without the driver itself so a configuration file reads the same
//! either way; validated before anything connects.

use std::path::PathBuf;
#[cfg(feature = "ur-rtde")]
use std::time::Duration;

/// `[robot.ur_rtde]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UrRtdeConfig {
    pub host: String,
    /// The venv holding ur_rtde (its site-packages go on `sys.path`);
    /// empty = the set-up's (`pleura_robot::default_ur_venv`).
    pub venv: PathBuf,
    /// RTDE output frequency (Hz); the control cycle is its inverse.
    pub frequency_hz: f64,
    /// The controller's watchdog stops the program when the host kicks it
    /// less often than this (Hz); kicked by every state read.
    pub watchdog_hz: f64,
    /// Bound on the RTDE port probe (s).
    pub probe_timeout_s: f64,
    /// Bound on ur_rtde's constructors (s).
    pub connect_timeout_s: f64,
    /// Bound on a command (s).
    pub call_timeout_s: f64,
    /// Bound on a state read (s).
    pub read_timeout_s: f64,
    /// Bound on a stop or a protective stop (s).
    pub stop_timeout_s: f64,
    /// A controller timestamp that stops advancing this long is a lost stream (s).
    pub stream_timeout_s: f64,
    /// How often a lost connection is retried (s).
    pub reconnect_every_s: f64,
}

impl Default for UrRtdeConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            venv: PathBuf::new(),
            frequency_hz: 500.0,
            watchdog_hz: 10.0,
            probe_timeout_s: 1.0,
            connect_timeout_s: 10.0,
            call_timeout_s: 1.0,
            read_timeout_s: 0.05,
            stop_timeout_s: 0.1,
            stream_timeout_s: 0.1,
            reconnect_every_s: 0.5,
        }
    }
}

fn in_range(name: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(format!("{name} = {v} must be in [{lo}, {hi}] {unit}"))
    }
}

impl UrRtdeConfig {
    /// Check every number; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.host.trim().is_empty() {
            return Err("host must name the controller".into());
        }
        in_range("frequency_hz", self.frequency_hz, 1.0, 500.0, "Hz")?;
        in_range("watchdog_hz", self.watchdog_hz, 2.0, 250.0, "Hz")?;
        if self.watchdog_hz > self.frequency_hz {
            return Err(format!(
                "watchdog_hz = {} exceeds frequency_hz = {}: the loop could not kick it often enough",
                self.watchdog_hz, self.frequency_hz
            ));
        }
        in_range("probe_timeout_s", self.probe_timeout_s, 0.01, 10.0, "s")?;
        in_range("connect_timeout_s", self.connect_timeout_s, 0.1, 60.0, "s")?;
        in_range("call_timeout_s", self.call_timeout_s, 0.01, 10.0, "s")?;
        in_range("read_timeout_s", self.read_timeout_s, 0.001, 1.0, "s")?;
        in_range("stop_timeout_s", self.stop_timeout_s, 0.005, 1.0, "s")?;
        in_range(
            "stream_timeout_s",
            self.stream_timeout_s,
            2.0 / self.frequency_hz,
            1.0,
            "s",
        )?;
        in_range("reconnect_every_s", self.reconnect_every_s, 0.05, 60.0, "s")?;
        Ok(())
    }

    #[cfg(feature = "ur-rtde")]
    pub(crate) fn venv_or_default(&self) -> PathBuf {
        if self.venv.as_os_str().is_empty() {
            crate::default_ur_venv()
        } else {
            self.venv.clone()
        }
    }

    #[cfg(feature = "ur-rtde")]
    pub(crate) fn probe_timeout(&self) -> Duration {
        secs(self.probe_timeout_s)
    }
}

/// A validated number of seconds as a `Duration` (never panics).
#[cfg(feature = "ur-rtde")]
pub(crate) fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::from_secs(1))
}
