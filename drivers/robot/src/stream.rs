//! The streaming state channel: [`Streaming`] wraps any [`Robot`] and
//! publishes every state it reads to subscribers. Each subscriber has a
//! bounded queue; when it is full the oldest sample is dropped and counted
//! (a slow reader — a UI, a logger — must never slow the control loop).

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::Duration;

use crate::{Lifecycle, Robot, RobotError, RobotState, ValidatedContact, ValidatedMove};

struct Queue {
    samples: VecDeque<RobotState>,
    capacity: usize,
    dropped: u64,
    closed: bool,
}

struct Shared {
    q: Mutex<Queue>,
    ready: Condvar,
}

/// One subscriber's end.
pub struct StateReceiver {
    shared: Arc<Shared>,
}

impl StateReceiver {
    /// The next sample, waiting at most `timeout`; `None` on timeout or
    /// when the robot is gone.
    #[must_use]
    pub fn recv_timeout(&self, timeout: Duration) -> Option<RobotState> {
        let g = self
            .shared
            .q
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let (mut g, _) = self
            .shared
            .ready
            .wait_timeout_while(g, timeout, |q| q.samples.is_empty() && !q.closed)
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        g.samples.pop_front()
    }

    /// Samples dropped because this subscriber fell behind.
    #[must_use]
    pub fn dropped(&self) -> u64 {
        self.shared
            .q
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .dropped
    }
}

/// A robot whose states are streamed to subscribers.
pub struct Streaming<R: Robot> {
    inner: R,
    subscribers: Vec<Weak<Shared>>,
}

impl<R: Robot> Streaming<R> {
    #[must_use]
    pub fn new(inner: R) -> Self {
        Self {
            inner,
            subscribers: Vec::new(),
        }
    }

    /// Subscribe with a queue of `capacity` samples (drop-oldest when full).
    pub fn subscribe(&mut self, capacity: usize) -> StateReceiver {
        let shared = Arc::new(Shared {
            q: Mutex::new(Queue {
                samples: VecDeque::with_capacity(capacity.max(1)),
                capacity: capacity.max(1),
                dropped: 0,
                closed: false,
            }),
            ready: Condvar::new(),
        });
        self.subscribers.push(Arc::downgrade(&shared));
        StateReceiver { shared }
    }

    /// The wrapped driver.
    pub fn inner(&mut self) -> &mut R {
        &mut self.inner
    }

    fn publish(&mut self, s: &RobotState) {
        self.subscribers.retain(|w| {
            let Some(sh) = w.upgrade() else { return false };
            let mut q =
                sh.q.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
            if q.samples.len() == q.capacity {
                q.samples.pop_front();
                q.dropped += 1;
            }
            q.samples.push_back(*s);
            drop(q);
            sh.ready.notify_all();
            true
        });
    }
}

impl<R: Robot> Drop for Streaming<R> {
    fn drop(&mut self) {
        for w in &self.subscribers {
            if let Some(sh) = w.upgrade() {
                sh.q.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .closed = true;
                sh.ready.notify_all();
            }
        }
    }
}

impl<R: Robot> Robot for Streaming<R> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn lifecycle(&self) -> Lifecycle {
        self.inner.lifecycle()
    }
    fn connect(&mut self) -> Result<(), RobotError> {
        self.inner.connect()
    }
    fn activate(&mut self) -> Result<(), RobotError> {
        self.inner.activate()
    }
    fn deactivate(&mut self) -> Result<(), RobotError> {
        self.inner.deactivate()
    }
    fn shutdown(&mut self) {
        self.inner.shutdown();
    }
    fn cycle_s(&self) -> f64 {
        self.inner.cycle_s()
    }
    fn read_state(&mut self) -> Result<RobotState, RobotError> {
        let s = self.inner.read_state()?;
        self.publish(&s);
        Ok(s)
    }
    fn start_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.inner.start_linear(m)
    }
    fn start_guarded_linear(&mut self, m: &ValidatedMove) -> Result<(), RobotError> {
        self.inner.start_guarded_linear(m)
    }
    fn start_contact(&mut self, c: &ValidatedContact) -> Result<(), RobotError> {
        self.inner.start_contact(c)
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        self.inner.stop()
    }
    fn halt(&mut self) -> Result<(), RobotError> {
        self.inner.halt()
    }
    fn zero_ft_sensor(&mut self) -> Result<(), RobotError> {
        self.inner.zero_ft_sensor()
    }
    fn set_payload(&mut self, payload: &crate::Payload) -> Result<(), RobotError> {
        self.inner.set_payload(payload)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checks::MotionChecks;
    use crate::sim::{SimConfig, SimRobot};

    #[test]
    fn subscribers_get_every_state_or_count_what_they_missed() {
        let mut r = Streaming::new(
            SimRobot::new(SimConfig::default(), MotionChecks::default()).expect("sim"),
        );
        r.connect().expect("connect");
        let fast = r.subscribe(1000);
        let slow = r.subscribe(4);
        for _ in 0..10 {
            r.read_state().expect("state");
        }
        let mut got = Vec::new();
        while let Some(s) = fast.recv_timeout(Duration::from_millis(1)) {
            got.push(s.timestamp_s);
        }
        assert_eq!(got.len(), 10);
        assert!(got.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(slow.dropped(), 6);
        // The slow one keeps the newest four.
        let first = slow.recv_timeout(Duration::from_millis(1)).expect("sample");
        assert!((first.timestamp_s - got[6]).abs() < 1e-12);
        drop(r);
        let mut rest = 0;
        while slow.recv_timeout(Duration::from_millis(1)).is_some() {
            rest += 1;
        }
        assert_eq!(rest, 3);
        assert!(
            slow.recv_timeout(Duration::from_secs(5)).is_none(),
            "closed, not waiting"
        );
    }
}
