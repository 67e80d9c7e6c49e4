//! The daemon's supervised components (the cameras, the pose worker) and
//! their lifecycles, in the spirit of `ros2_control`'s: `Unconfigured` →
//! `Inactive` (configured, not delivering) → `Active`; an error goes to
//! `Recovering` (waiting out a back-off) and from there back to
//! `Unconfigured` to be configured again; `Finalized` at shutdown. Each
//! component publishes its status into a shared [`Status`] (read by the
//! health monitor and `status`) and its changes as [`Change`]s on a
//! bounded channel to the session task (full: the change is dropped and
//! counted; the status itself is always current). The arm is not one of
//! these: it is never re-armed automatically (motion.rs).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::mpsc;

/// Where a component is in its lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Lifecycle {
    Unconfigured,
    Inactive,
    Active,
    /// Failed; restarts (from `Unconfigured`) once its back-off has passed.
    Recovering,
    Finalized,
}

/// A component's state as the health monitor and `status` see it.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    pub name: String,
    pub state: Lifecycle,
    /// Times it was restarted after an error.
    pub restarts: u64,
    /// The last error (kept after recovery, for the operator).
    pub last_error: Option<String>,
    /// Items delivered (frames, estimates).
    pub delivered: u64,
    /// Frames replaced in their slot before anyone took them.
    pub dropped: u64,
    /// Since its loop last ran (ms): its heartbeat.
    pub heartbeat_age_ms: u64,
}

/// A lifecycle change, for the session task (an event and a journal record).
#[derive(Debug, Clone)]
pub struct Change {
    pub name: String,
    pub state: Lifecycle,
    pub error: Option<String>,
    pub restarts: u64,
    /// Seconds until the next try (`Recovering`).
    pub retry_in_s: Option<f64>,
}

struct Inner {
    state: Lifecycle,
    restarts: u64,
    last_error: Option<String>,
}

/// One component's shared status.
pub struct Status {
    name: String,
    inner: Mutex<Inner>,
    delivered: AtomicU64,
    dropped: AtomicU64,
    /// Milliseconds since `epoch` at the last heartbeat.
    beat_ms: AtomicU64,
    epoch: Instant,
    changes: mpsc::Sender<Change>,
    lost_changes: Arc<AtomicU64>,
}

impl Status {
    pub fn new(name: &str, changes: mpsc::Sender<Change>, lost_changes: Arc<AtomicU64>) -> Self {
        Self {
            name: name.to_owned(),
            inner: Mutex::new(Inner {
                state: Lifecycle::Unconfigured,
                restarts: 0,
                last_error: None,
            }),
            delivered: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            beat_ms: AtomicU64::new(0),
            epoch: Instant::now(),
            changes,
            lost_changes,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The loop is alive.
    pub fn beat(&self) {
        let ms = self.epoch.elapsed().as_millis() as u64;
        self.beat_ms.store(ms, Ordering::SeqCst);
    }

    pub fn state(&self) -> Lifecycle {
        self.lock().state
    }

    pub fn delivered(&self) {
        self.delivered.fetch_add(1, Ordering::Relaxed);
    }

    pub fn dropped(&self) {
        self.dropped.fetch_add(1, Ordering::Relaxed);
    }

    /// Move to `state`; an error is kept and counted as a restart to come
    /// when the state is `Recovering`.
    pub fn set(&self, state: Lifecycle, error: Option<String>, retry_in_s: Option<f64>) {
        let restarts = {
            let mut g = self.lock();
            if g.state == state && error.is_none() {
                return;
            }
            if state == Lifecycle::Recovering {
                g.restarts += 1;
            }
            if error.is_some() {
                g.last_error.clone_from(&error);
            }
            g.state = state;
            g.restarts
        };
        if let Some(e) = &error {
            tracing::warn!(component = %self.name, ?state, "{}: {e}", self.name);
        } else {
            tracing::info!(component = %self.name, ?state, "{} is {state:?}", self.name);
        }
        let c = Change {
            name: self.name.clone(),
            state,
            error,
            restarts,
            retry_in_s,
        };
        if self.changes.try_send(c).is_err() {
            self.lost_changes.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub fn snapshot(&self) -> Snapshot {
        let g = self.lock();
        let now = self.epoch.elapsed().as_millis() as u64;
        Snapshot {
            name: self.name.clone(),
            state: g.state,
            restarts: g.restarts,
            last_error: g.last_error.clone(),
            delivered: self.delivered.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            heartbeat_age_ms: now.saturating_sub(self.beat_ms.load(Ordering::SeqCst)),
        }
    }
}

/// Exponential back-off between restarts: `initial`, doubled after each
/// failure up to `max`; back to `initial` once a start has held for
/// `max` (a component that works for a while is not punished for an old
/// failure).
#[derive(Debug, Clone)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Self {
        Self {
            initial,
            max: max.max(initial),
            next: initial,
        }
    }

    /// The wait before the next restart; the one after is longer.
    pub fn failed(&mut self) -> Duration {
        let w = self.next;
        self.next = (self.next * 2).min(self.max);
        w
    }

    /// The component ran for `ran`: a long enough run resets the back-off.
    pub fn ran(&mut self, ran: Duration) {
        if ran >= self.max {
            self.next = self.initial;
        }
    }
}

/// Every supervised component, for the health monitor.
#[derive(Clone, Default)]
pub struct Registry {
    all: Arc<Mutex<Vec<Arc<Status>>>>,
}

impl Registry {
    pub fn add(&self, s: Arc<Status>) {
        self.all
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .push(s);
    }

    pub fn snapshots(&self) -> Vec<Snapshot> {
        self.all
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .map(|s| s.snapshot())
            .collect()
    }

    /// Every running component's loop ran within `within`. A finalized
    /// one is excepted, and so is one starting (`Unconfigured`) or
    /// recovering: those are degraded — reported in `STATUS=`, `status` and
    /// the page — not hung, and a camera opening for seconds after a USB
    /// reset must not get the daemon killed with the probe on the patient.
    pub fn heartbeats_fresh(&self, within: Duration) -> Result<(), String> {
        let stale: Vec<String> = self
            .snapshots()
            .into_iter()
            .filter(|s| {
                matches!(s.state, Lifecycle::Active | Lifecycle::Inactive)
                    && Duration::from_millis(s.heartbeat_age_ms) > within
            })
            .map(|s| format!("{} ({} ms)", s.name, s.heartbeat_age_ms))
            .collect();
        if stale.is_empty() {
            Ok(())
        } else {
            Err(stale.join(", "))
        }
    }

    /// The components not `Active`, for `STATUS=` and `status`.
    pub fn degraded(&self) -> Vec<String> {
        self.snapshots()
            .into_iter()
            .filter(|s| s.state != Lifecycle::Active)
            .map(|s| format!("{} {:?}", s.name, s.state).to_lowercase())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_its_ceiling_and_resets_after_a_long_run() {
        let mut b = Backoff::new(Duration::from_millis(500), Duration::from_secs(4));
        let waits: Vec<u128> = (0..6).map(|_| b.failed().as_millis()).collect();
        assert_eq!(waits, [500, 1000, 2000, 4000, 4000, 4000]);
        b.ran(Duration::from_secs(1));
        assert_eq!(b.failed().as_millis(), 4000, "a short run keeps it");
        b.ran(Duration::from_secs(4));
        assert_eq!(b.failed().as_millis(), 500, "a long run resets it");
    }

    #[test]
    fn status_counts_restarts_keeps_the_error_and_reports_each_change() {
        let (tx, mut rx) = mpsc::channel(2);
        let lost = Arc::new(AtomicU64::new(0));
        let s = Status::new("camera cam0", tx, lost.clone());
        s.set(Lifecycle::Inactive, None, None);
        s.set(Lifecycle::Active, None, None);
        // The same state again is no change.
        s.set(Lifecycle::Active, None, None);
        assert_eq!(rx.try_recv().expect("inactive").state, Lifecycle::Inactive);
        assert_eq!(rx.try_recv().expect("active").state, Lifecycle::Active);
        assert!(rx.try_recv().is_err());
        s.set(
            Lifecycle::Recovering,
            Some("cam0_depth.png: gone".into()),
            Some(0.5),
        );
        s.set(Lifecycle::Unconfigured, None, None);
        // The queue holds two: the third change is dropped and counted.
        s.set(Lifecycle::Inactive, None, None);
        assert_eq!(lost.load(Ordering::Relaxed), 1);
        let c = rx.try_recv().expect("recovering");
        assert_eq!((c.state, c.restarts), (Lifecycle::Recovering, 1));
        assert_eq!(c.error.as_deref(), Some("cam0_depth.png: gone"));
        let snap = s.snapshot();
        assert_eq!(snap.state, Lifecycle::Inactive);
        assert_eq!(snap.restarts, 1);
        assert_eq!(snap.last_error.as_deref(), Some("cam0_depth.png: gone"));
    }

    #[test]
    fn a_component_whose_loop_stops_is_a_stale_heartbeat() {
        let (tx, _rx) = mpsc::channel(8);
        let r = Registry::default();
        let s = Arc::new(Status::new("pose", tx, Arc::new(AtomicU64::new(0))));
        r.add(s.clone());
        s.set(Lifecycle::Active, None, None);
        s.beat();
        assert!(r.heartbeats_fresh(Duration::from_secs(5)).is_ok());
        std::thread::sleep(Duration::from_millis(30));
        let e = r
            .heartbeats_fresh(Duration::from_millis(10))
            .expect_err("stale");
        assert!(e.starts_with("pose ("), "{e}");
        // Starting or recovering: degraded, not hung.
        for state in [Lifecycle::Unconfigured, Lifecycle::Recovering] {
            s.set(state, None, None);
            assert!(r.heartbeats_fresh(Duration::from_millis(10)).is_ok());
        }
        s.set(Lifecycle::Active, None, None);
        assert!(r.heartbeats_fresh(Duration::from_millis(10)).is_err());
        s.set(Lifecycle::Finalized, None, None);
        assert!(r.heartbeats_fresh(Duration::from_millis(10)).is_ok());
        assert_eq!(r.degraded(), ["pose finalized"]);
    }
}
