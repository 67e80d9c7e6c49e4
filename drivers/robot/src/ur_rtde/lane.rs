//! The request lane to the `ur-rtde` thread: a bounded queue of ordinary
//! calls and one priority slot that the thread always takes first, so a
//! STOP never waits behind queued reads or moves (it can wait only for the
//! one call already running). Callers never block on the queue: a full
//! queue is an immediate, typed timeout.

use std::collections::VecDeque;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use crate::RobotError;

/// Ordinary calls waiting at most (the thread serves about one per
/// control cycle).
pub(crate) const QUEUE: usize = 4;

pub(crate) struct Job<C, R> {
    pub call: C,
    pub reply: SyncSender<R>,
}

struct Slots<C, R> {
    priority: Option<Job<C, R>>,
    queue: VecDeque<Job<C, R>>,
    closed: bool,
}

pub(crate) struct Lane<C, R> {
    slots: Mutex<Slots<C, R>>,
    ready: Condvar,
}

/// Which slot a call goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Priority {
    Normal,
    /// Stops: ahead of everything queued. A newer one replaces an older
    /// one not yet taken (both would stop the arm).
    Stop,
}

impl<C, R> Lane<C, R> {
    pub(crate) fn new() -> Self {
        Self {
            slots: Mutex::new(Slots {
                priority: None,
                queue: VecDeque::with_capacity(QUEUE),
                closed: false,
            }),
            ready: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Slots<C, R>> {
        self.slots
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Queue a call; the receiver gets its reply.
    pub(crate) fn submit(
        &self,
        call: C,
        p: Priority,
        what: &str,
    ) -> Result<Receiver<R>, RobotError> {
        let (tx, rx) = sync_channel(1);
        let job = Job { call, reply: tx };
        let mut s = self.lock();
        if s.closed {
            return Err(RobotError::ConnectionLost(
                "the ur-rtde thread has exited".into(),
            ));
        }
        match p {
            Priority::Stop => s.priority = Some(job),
            Priority::Normal => {
                if s.queue.len() >= QUEUE {
                    return Err(RobotError::Timeout {
                        what: format!("{what} (the ur-rtde thread is still busy)"),
                        after_s: 0.0,
                    });
                }
                s.queue.push_back(job);
            }
        }
        drop(s);
        self.ready.notify_one();
        Ok(rx)
    }

    /// Queue a call and wait for its reply at most `timeout`.
    pub(crate) fn call(
        &self,
        call: C,
        p: Priority,
        timeout: Duration,
        what: &str,
    ) -> Result<R, RobotError> {
        let rx = self.submit(call, p, what)?;
        match rx.recv_timeout(timeout) {
            Ok(r) => Ok(r),
            Err(RecvTimeoutError::Timeout) => Err(RobotError::Timeout {
                what: what.into(),
                after_s: timeout.as_secs_f64(),
            }),
            Err(RecvTimeoutError::Disconnected) => Err(RobotError::ConnectionLost(
                "the ur-rtde thread has exited".into(),
            )),
        }
    }

    /// The thread's side: the next job, priority first; `None` once closed
    /// and drained of priority work.
    pub(crate) fn next(&self) -> Option<Job<C, R>> {
        let mut s = self.lock();
        loop {
            if let Some(j) = s.priority.take() {
                return Some(j);
            }
            if s.closed {
                return None;
            }
            if let Some(j) = s.queue.pop_front() {
                return Some(j);
            }
            s = self
                .ready
                .wait(s)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// No more calls; the thread ends after the one it runs.
    pub(crate) fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_overtakes_queued_calls_and_a_full_queue_does_not_block() {
        let lane: Lane<u32, u32> = Lane::new();
        let mut waiting = Vec::new();
        for i in 0..QUEUE as u32 {
            waiting.push(lane.submit(i, Priority::Normal, "read").expect("queued"));
        }
        let t = std::time::Instant::now();
        assert!(matches!(
            lane.submit(99, Priority::Normal, "read"),
            Err(RobotError::Timeout { .. })
        ));
        assert!(t.elapsed() < Duration::from_millis(50), "did not block");
        let _stop = lane
            .submit(1000, Priority::Stop, "stop")
            .expect("stop always fits");
        let order: Vec<u32> = (0..=QUEUE)
            .map(|_| lane.next().expect("job").call)
            .collect();
        assert_eq!(order, [1000, 0, 1, 2, 3]);
        lane.close();
        assert!(lane.next().is_none());
        assert!(lane.submit(1, Priority::Stop, "stop").is_err());
    }
}
