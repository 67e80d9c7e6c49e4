//! A bound on a camera worker's blocking calls, watched from outside them.
//!
//! librealsense's calls block: opening a device after a USB reset or on a
//! flaky link, a `set_option` round trip, a pipeline start or stop take
//! seconds, and none can be cancelled. The worker runs each such call
//! inside [`CallWatch::during`]; a ticker thread of its own (not the
//! worker's) beats the camera's heartbeat and asks [`CallWatch::overdue`]
//! every tick, so the daemon's liveness never waits on librealsense, and a
//! call past its bound is reported at once as a camera fault. When the call
//! returns at last, [`CallWatch::during`] says it overran and the worker
//! closes the camera and opens it again. (A second thread cannot take the
//! camera over meanwhile: the blocked call holds the device.)

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The call a worker is in, and whether it has been reported overdue.
#[derive(Debug)]
pub struct CallWatch {
    bound: Duration,
    current: Mutex<Option<(&'static str, Instant)>>,
    reported: AtomicBool,
}

/// A call that ran past its bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Overran {
    pub call: &'static str,
    pub bound: Duration,
}

impl CallWatch {
    #[must_use]
    pub fn new(bound: Duration) -> Self {
        Self {
            bound,
            current: Mutex::new(None),
            reported: AtomicBool::new(false),
        }
    }

    #[must_use]
    pub fn bound(&self) -> Duration {
        self.bound
    }

    fn slot(&self) -> std::sync::MutexGuard<'_, Option<(&'static str, Instant)>> {
        self.current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Run the blocking call `what`: its result, and `Some(Overran)` beside
    /// it when it ran past the bound (reported or not).
    pub fn during<T>(&self, what: &'static str, f: impl FnOnce() -> T) -> (T, Option<Overran>) {
        self.reported.store(false, Ordering::SeqCst);
        let start = Instant::now();
        *self.slot() = Some((what, start));
        let r = f();
        *self.slot() = None;
        let late = start.elapsed() > self.bound || self.reported.swap(false, Ordering::SeqCst);
        (
            r,
            late.then_some(Overran {
                call: what,
                bound: self.bound,
            }),
        )
    }

    /// The call running past the bound, how long it has run — once per
    /// call (the ticker reports it once).
    pub fn overdue(&self) -> Option<(&'static str, Duration)> {
        let g = self.slot();
        let (what, since) = (*g)?;
        let ran = since.elapsed();
        if ran > self.bound && !self.reported.swap(true, Ordering::SeqCst) {
            return Some((what, ran));
        }
        None
    }

    /// The call running now, if any, and for how long.
    pub fn in_call(&self) -> Option<(&'static str, Duration)> {
        (*self.slot()).map(|(w, s)| (w, s.elapsed()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_call_past_its_bound_is_seen_from_outside_once_and_told_to_the_caller() {
        let w = Arc::new(CallWatch::new(Duration::from_millis(50)));
        let seen = {
            let w = w.clone();
            std::thread::spawn(move || {
                let mut seen = Vec::new();
                for _ in 0..40 {
                    if let Some(o) = w.overdue() {
                        seen.push(o);
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                seen
            })
        };
        let (v, late) = w.during("open", || {
            std::thread::sleep(Duration::from_millis(120));
            7
        });
        let seen = seen.join().expect("watcher");
        assert_eq!(v, 7);
        assert_eq!(
            late,
            Some(Overran {
                call: "open",
                bound: Duration::from_millis(50)
            })
        );
        assert_eq!(seen.len(), 1, "{seen:?}");
        assert_eq!(seen[0].0, "open");
        assert!(seen[0].1 > Duration::from_millis(50));
        // A call within its bound is not late, and nothing is overdue
        // between calls.
        let ((), late) = w.during("grab", || ());
        assert_eq!(late, None);
        assert_eq!(w.overdue(), None);
        assert_eq!(w.in_call(), None);
    }
}
