//! The pose worker under supervision: a [`PoseService`] that owns the
//! worker (its own thread, `pleura-pose`) through the component lifecycle
//! (components.rs). A worker that has gone (its thread ended) or stopped
//! answering (two estimates in a row past their timeout) is dropped — on a
//! thread of its own, since a hung one cannot be joined — and a new one is
//! started by the first estimate after the back-off; meanwhile estimates
//! fail at once, typed and retryable, naming the wait.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pleura_pose::{OwnedImage, PersonHint, PoseError, PoseResult, PoseService};

use super::components::{Backoff, Lifecycle, Status};

/// Makes a worker (loading its models).
pub type Factory = Box<dyn Fn() -> Result<Box<dyn PoseService>, String> + Send + Sync>;

/// Timeouts in a row that make a worker hung.
const HUNG_AFTER: u32 = 2;

struct Inner {
    worker: Option<Arc<dyn PoseService>>,
    backoff: Backoff,
    retry_at: Option<Instant>,
    started: Instant,
    timeouts: u32,
    /// When the estimate now running began and its timeout.
    in_flight: Option<(Instant, Duration)>,
}

pub struct SupervisedPose {
    factory: Factory,
    status: Arc<Status>,
    inner: Mutex<Inner>,
}

impl SupervisedPose {
    /// Start the first worker now (a failure is recovered like any other).
    pub fn start(factory: Factory, status: Arc<Status>, backoff: Backoff) -> Self {
        let s = Self {
            factory,
            status,
            inner: Mutex::new(Inner {
                worker: None,
                backoff,
                retry_at: Some(Instant::now()),
                started: Instant::now(),
                timeouts: 0,
                in_flight: None,
            }),
        };
        let _ = s.worker();
        s
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The worker, started anew when due.
    fn worker(&self) -> Result<Arc<dyn PoseService>, PoseError> {
        let mut g = self.lock();
        if let Some(w) = &g.worker {
            return Ok(w.clone());
        }
        let due = g.retry_at.unwrap_or_else(Instant::now);
        if let Some(left) = due.checked_duration_since(Instant::now()) {
            // Retryable: the next localization may find it back.
            return Err(PoseError::Inference {
                model: "pose worker".into(),
                reason: format!(
                    "the pose worker is recovering: restart in {:.1} s ({})",
                    left.as_secs_f64(),
                    self.status.snapshot().last_error.unwrap_or_default()
                ),
            });
        }
        self.status.set(Lifecycle::Unconfigured, None, None);
        match (self.factory)() {
            Ok(w) => {
                let w: Arc<dyn PoseService> = Arc::from(w);
                self.status.set(Lifecycle::Active, None, None);
                g.worker = Some(w.clone());
                g.started = Instant::now();
                g.timeouts = 0;
                g.retry_at = None;
                Ok(w)
            }
            Err(e) => {
                let wait = g.backoff.failed();
                g.retry_at = Some(Instant::now() + wait);
                self.status.set(
                    Lifecycle::Recovering,
                    Some(e.clone()),
                    Some(wait.as_secs_f64()),
                );
                Err(PoseError::WorkerGone(e))
            }
        }
    }

    /// The worker failed: drop it (on its own thread: a hung one cannot be
    /// joined) and restart after the back-off.
    fn failed(&self, why: &str) {
        let mut g = self.lock();
        let Some(old) = g.worker.take() else {
            return;
        };
        let ran = g.started.elapsed();
        g.backoff.ran(ran);
        let wait = g.backoff.failed();
        g.retry_at = Some(Instant::now() + wait);
        drop(g);
        self.status.set(
            Lifecycle::Recovering,
            Some(why.to_owned()),
            Some(wait.as_secs_f64()),
        );
        let _ = std::thread::Builder::new()
            .name("pleura-pose-reap".into())
            .spawn(move || drop(old));
    }

    /// The health monitor's beat: fresh unless an estimate has run past
    /// its timeout.
    pub fn check(&self) {
        let g = self.lock();
        let overdue = g
            .in_flight
            .is_some_and(|(since, timeout)| since.elapsed() > timeout + Duration::from_secs(1));
        drop(g);
        if !overdue {
            self.status.beat();
        }
    }
}

impl PoseService for SupervisedPose {
    fn estimate(
        &self,
        model: Option<&str>,
        image: OwnedImage,
        hint: PersonHint,
        timeout: Duration,
    ) -> Result<PoseResult, PoseError> {
        let w = self.worker()?;
        self.lock().in_flight = Some((Instant::now(), timeout));
        let r = w.estimate(model, image, hint, timeout);
        self.lock().in_flight = None;
        self.status.beat();
        match &r {
            Err(PoseError::WorkerGone(why)) => self.failed(why),
            Err(PoseError::Timeout { .. }) => {
                let mut g = self.lock();
                g.timeouts += 1;
                let hung = g.timeouts >= HUNG_AFTER;
                drop(g);
                if hung {
                    self.failed(&format!(
                        "{HUNG_AFTER} estimates in a row past their timeout"
                    ));
                }
            }
            _ => {
                self.lock().timeouts = 0;
                self.status.delivered();
            }
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

    /// A stand-in worker: gone after `lives` estimates.
    struct Flaky {
        lives: AtomicU32,
    }

    impl PoseService for Flaky {
        fn estimate(
            &self,
            _: Option<&str>,
            _: OwnedImage,
            _: PersonHint,
            _: Duration,
        ) -> Result<PoseResult, PoseError> {
            if self.lives.fetch_sub(1, Ordering::SeqCst) == 0 {
                return Err(PoseError::WorkerGone("the thread ended".into()));
            }
            Err(PoseError::NoPerson("stand-in".into()))
        }
    }

    /// A stand-in worker that never answers in time.
    struct Hung;

    impl PoseService for Hung {
        fn estimate(
            &self,
            _: Option<&str>,
            _: OwnedImage,
            _: PersonHint,
            t: Duration,
        ) -> Result<PoseResult, PoseError> {
            Err(PoseError::Timeout {
                after_s: t.as_secs_f64(),
            })
        }
    }

    #[test]
    fn a_worker_past_its_timeout_twice_in_a_row_is_replaced() {
        let starts = Arc::new(AtomicU32::new(0));
        let s2 = starts.clone();
        let factory: Factory = Box::new(move || {
            s2.fetch_add(1, Ordering::SeqCst);
            Ok(Box::new(Hung))
        });
        let (tx, _rx) = tokio::sync::mpsc::channel(64);
        let status = Arc::new(Status::new("pose", tx, Arc::new(AtomicU64::new(0))));
        let p = SupervisedPose::start(
            factory,
            status.clone(),
            Backoff::new(Duration::from_millis(20), Duration::from_millis(100)),
        );
        let t = Duration::from_millis(10);
        // One timeout may be a slow frame: kept.
        assert!(matches!(
            p.estimate(None, image(), PersonHint::default(), t),
            Err(PoseError::Timeout { .. })
        ));
        assert_eq!(status.state(), Lifecycle::Active);
        // Two in a row: hung, dropped, recovering; a new one after the back-off.
        let _ = p.estimate(None, image(), PersonHint::default(), t);
        assert_eq!(status.state(), Lifecycle::Recovering);
        let snap = status.snapshot();
        assert!(snap.last_error.expect("why").contains("past their timeout"));
        std::thread::sleep(Duration::from_millis(30));
        let _ = p.estimate(None, image(), PersonHint::default(), t);
        assert_eq!(starts.load(Ordering::SeqCst), 2);
    }

    fn image() -> OwnedImage {
        OwnedImage {
            width: 1,
            height: 1,
            rgb: vec![0; 3],
        }
    }

    #[test]
    fn a_gone_worker_is_restarted_after_its_backoff_and_reported() {
        let starts = Arc::new(AtomicU32::new(0));
        let s2 = starts.clone();
        let factory: Factory = Box::new(move || {
            // The second start fails (the model would not load), the others work.
            let n = s2.fetch_add(1, Ordering::SeqCst);
            if n == 1 {
                return Err("model file unreadable".into());
            }
            Ok(Box::new(Flaky {
                lives: AtomicU32::new(1),
            }))
        });
        let (tx, mut rx) = tokio::sync::mpsc::channel(64);
        let status = Arc::new(Status::new("pose", tx, Arc::new(AtomicU64::new(0))));
        let p = SupervisedPose::start(
            factory,
            status.clone(),
            Backoff::new(Duration::from_millis(40), Duration::from_millis(200)),
        );
        let t = Duration::from_secs(1);
        // Alive: its own answer.
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("no person");
        assert!(matches!(e, PoseError::NoPerson(_)), "{e}");
        // Gone: reported, then recovering (refused at once, retryable).
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("gone");
        assert!(matches!(e, PoseError::WorkerGone(_)), "{e}");
        assert_eq!(status.state(), Lifecycle::Recovering);
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("waiting");
        assert!(
            e.is_retryable() && e.to_string().contains("recovering"),
            "{e}"
        );
        // After the back-off the restart fails (the second start), longer back-off.
        std::thread::sleep(Duration::from_millis(50));
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("start fails");
        assert!(e.to_string().contains("model file unreadable"), "{e}");
        std::thread::sleep(Duration::from_millis(100));
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("no person");
        assert!(matches!(e, PoseError::NoPerson(_)), "{e}");
        assert_eq!(status.state(), Lifecycle::Active);
        assert_eq!(starts.load(Ordering::SeqCst), 3);
        let snap = status.snapshot();
        assert_eq!(snap.restarts, 2);
        let mut states = Vec::new();
        while let Ok(c) = rx.try_recv() {
            states.push(c.state);
        }
        assert_eq!(
            states,
            [
                Lifecycle::Active,
                Lifecycle::Recovering,
                Lifecycle::Unconfigured,
                Lifecycle::Recovering,
                Lifecycle::Unconfigured,
                Lifecycle::Active
            ]
        );
    }
}
