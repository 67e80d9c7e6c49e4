//! systemd's notify protocol (`sd_notify(3)`), by hand: one datagram per
//! message to `$NOTIFY_SOCKET` (a path, or `@name` in the abstract
//! namespace). Without the variable (not under systemd) every call is a
//! no-op. `$WATCHDOG_USEC` gives the watchdog period; the daemon pings at
//! half of it, and only while every component's heartbeat is fresh.

#![allow(clippy::doc_markdown)] // systemd's names are prose here

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// The notify socket, when the service manager gave one.
pub struct Notifier {
    sock: Option<(UnixDatagram, String)>,
    /// `$WATCHDOG_USEC`, when the unit has `WatchdogSec=`.
    pub watchdog: Option<Duration>,
}

impl Notifier {
    /// From the environment (`NOTIFY_SOCKET`, `WATCHDOG_USEC`,
    /// `WATCHDOG_PID`).
    #[must_use]
    pub fn from_env() -> Self {
        let sock = std::env::var("NOTIFY_SOCKET")
            .ok()
            .filter(|p| !p.is_empty())
            .and_then(|p| UnixDatagram::unbound().ok().map(|s| (s, p)));
        let pid_ok = std::env::var("WATCHDOG_PID")
            .ok()
            .is_none_or(|p| p.trim() == std::process::id().to_string());
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|u| u.trim().parse::<u64>().ok())
            .filter(|u| *u > 0 && pid_ok)
            .map(Duration::from_micros);
        Self { sock, watchdog }
    }

    /// Send `state` (`KEY=value` lines); errors are logged, not fatal.
    pub fn send(&self, state: &str) {
        let Some((s, path)) = &self.sock else {
            return;
        };
        let r = if let Some(name) = path.strip_prefix('@') {
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())
                .and_then(|a| s.send_to_addr(state.as_bytes(), &a))
        } else {
            s.send_to(state.as_bytes(), path)
        };
        if let Err(e) = r {
            tracing::warn!("sd_notify {state:?} to {path}: {e}");
        }
    }
}
