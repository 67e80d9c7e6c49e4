//! The pose worker under supervision: a [`PoseService`] that owns the
//! worker (its own thread, `pleura-pose`) through the component lifecycle
//! (components.rs). A worker that has gone (its thread ended) or stopped
//! answering (two estimates in a row past their timeout) is dropped — on a
//! thread of its own, since a hung one cannot be joined — and a new one is
//! started by the first estimate after the back-off; meanwhile estimates
//! fail at once, typed and retryable, naming the wait. No lock is held
//! across a model load (the session task's health check takes the same
//! lock: it must never wait for one), and each hung worker's reaper is
//! kept and joined once its worker ends; while too many have not, no new
//! worker is started (each holds a thread and a model's memory).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pleura_pose::{OwnedImage, PersonHint, PoseError, PoseResult, PoseService};

use super::components::{Backoff, Lifecycle, Status};

/// Makes a worker (loading its models).
pub type Factory = Box<dyn Fn() -> Result<Box<dyn PoseService>, String> + Send + Sync>;

/// Timeouts in a row that make a worker hung.
const HUNG_AFTER: u32 = 2;
/// Dropped workers whose threads have not ended yet past which no new one
/// is started.
const MAX_REAPING: usize = 3;

struct Inner {
    worker: Option<Arc<dyn PoseService>>,
    backoff: Backoff,
    retry_at: Option<Instant>,
    started: Instant,
    timeouts: u32,
    /// When the estimate now running began and its timeout.
    in_flight: Option<(Instant, Duration)>,
    /// A worker is being started (its model loads, outside the lock).
    loading: bool,
    /// The threads dropping failed workers, until they have ended.
    reapers: Vec<std::thread::JoinHandle<()>>,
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
                loading: false,
                reapers: Vec::new(),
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

    /// The worker, started anew when due (the model loads with the lock
    /// released).
    fn worker(&self) -> Result<Arc<dyn PoseService>, PoseError> {
        let recovering = |why: String| PoseError::Inference {
            model: "pose worker".into(),
            reason: format!("the pose worker is recovering: {why}"),
        };
        {
            let mut g = self.lock();
            if let Some(w) = &g.worker {
                return Ok(w.clone());
            }
            if g.loading {
                return Err(recovering("a new worker is loading its model".into()));
            }
            g.reapers.retain(|r| !r.is_finished());
            if g.reapers.len() >= MAX_REAPING {
                return Err(recovering(format!(
                    "{} hung workers have not ended: no new one is started (restart the daemon)",
                    g.reapers.len()
                )));
            }
            let due = g.retry_at.unwrap_or_else(Instant::now);
            if let Some(left) = due.checked_duration_since(Instant::now()) {
                // Retryable: the next localization may find it back.
                return Err(recovering(format!(
                    "restart in {:.1} s ({})",
                    left.as_secs_f64(),
                    self.status.snapshot().last_error.unwrap_or_default()
                )));
            }
            g.loading = true;
        }
        self.status.set(Lifecycle::Unconfigured, None, None);
        let made = (self.factory)();
        let mut g = self.lock();
        g.loading = false;
        match made {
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

    /// Dropped workers whose threads have not ended yet.
    #[cfg(test)]
    pub fn reaping(&self) -> usize {
        let mut g = self.lock();
        g.reapers.retain(|r| !r.is_finished());
        g.reapers.len()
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
        // Dropped on a thread of its own (a hung one cannot be joined
        // here); the reaper is kept and joined once it has ended.
        match std::thread::Builder::new()
            .name("pleura-pose-reap".into())
            .spawn(move || drop(old))
        {
            Ok(h) => g.reapers.push(h),
            Err(e) => tracing::error!("cannot start a pose reaper: {e}"),
        }
        drop(g);
        self.status.set(
            Lifecycle::Recovering,
            Some(why.to_owned()),
            Some(wait.as_secs_f64()),
        );
    }

    /// The health monitor's beat: fresh unless an estimate has run past
    /// its timeout. Never waits long: no lock is held across a load or an
    /// estimate. Ended reapers are joined here.
    pub fn check(&self) {
        let mut g = self.lock();
        let overdue = g
            .in_flight
            .is_some_and(|(since, timeout)| since.elapsed() > timeout + Duration::from_secs(1));
        let (ended, going): (Vec<_>, Vec<_>) = std::mem::take(&mut g.reapers)
            .into_iter()
            .partition(std::thread::JoinHandle::is_finished);
        g.reapers = going;
        drop(g);
        for r in ended {
            let _ = r.join();
        }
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

    /// The health check never waits for a model load (before, the
    /// supervisor held its lock across the factory, and the session task's
    /// 1 Hz check blocked on it for as long as the model took to load).
    #[test]
    fn the_health_check_does_not_wait_for_a_model_load() {
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let wait = Mutex::new(wait);
        let first = AtomicU32::new(0);
        let factory: Factory = Box::new(move || {
            // The first start is quick; the second loads "slowly" until
            // the test lets it go.
            if first.fetch_add(1, Ordering::SeqCst) > 0 {
                let _ = wait
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .recv_timeout(Duration::from_secs(20));
            }
            Ok(Box::new(Flaky {
                lives: AtomicU32::new(0),
            }))
        });
        let (tx, _rx) = tokio::sync::mpsc::channel(64);
        let status = Arc::new(Status::new("pose", tx, Arc::new(AtomicU64::new(0))));
        let p = Arc::new(SupervisedPose::start(
            factory,
            status,
            Backoff::new(Duration::from_millis(1), Duration::from_millis(2)),
        ));
        // The worker goes; after the back-off an estimate starts loading.
        let _ = p.estimate(None, image(), PersonHint::default(), Duration::from_secs(1));
        std::thread::sleep(Duration::from_millis(10));
        let p2 = p.clone();
        let loader = std::thread::spawn(move || {
            let _ = p2.estimate(None, image(), PersonHint::default(), Duration::from_secs(1));
        });
        std::thread::sleep(Duration::from_millis(100));
        let t = Instant::now();
        p.check();
        let e = p
            .estimate(None, image(), PersonHint::default(), Duration::from_secs(1))
            .expect_err("loading");
        assert!(e.to_string().contains("loading"), "{e}");
        assert!(
            t.elapsed() < Duration::from_millis(500),
            "the check waited {:?} for the load",
            t.elapsed()
        );
        go.send(()).expect("let it load");
        loader.join().expect("loader");
    }

    /// A hung worker's reaper is kept until it ends, then reclaimed; while
    /// too many have not ended, no new worker is started.
    #[test]
    fn hung_workers_reapers_are_reclaimed_and_bound_new_starts() {
        /// `Hung`, whose thread also outlives its drop until released.
        struct Stuck(Arc<std::sync::atomic::AtomicBool>);
        impl PoseService for Stuck {
            fn estimate(
                &self,
                model: Option<&str>,
                image: OwnedImage,
                hint: PersonHint,
                t: Duration,
            ) -> Result<PoseResult, PoseError> {
                Hung.estimate(model, image, hint, t)
            }
        }
        impl Drop for Stuck {
            fn drop(&mut self) {
                // A hung thread: ends only when the test lets it.
                let t = Instant::now();
                while !self.0.load(Ordering::SeqCst) && t.elapsed() < Duration::from_secs(30) {
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
        let release = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let r2 = release.clone();
        let factory: Factory = Box::new(move || Ok(Box::new(Stuck(r2.clone()))));
        let (tx, _rx) = tokio::sync::mpsc::channel(256);
        let status = Arc::new(Status::new("pose", tx, Arc::new(AtomicU64::new(0))));
        let p = SupervisedPose::start(
            factory,
            status,
            Backoff::new(Duration::from_millis(1), Duration::from_millis(2)),
        );
        let t = Duration::from_millis(1);
        for _ in 0..MAX_REAPING {
            let _ = p.estimate(None, image(), PersonHint::default(), t);
            let _ = p.estimate(None, image(), PersonHint::default(), t);
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(p.reaping(), MAX_REAPING);
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("bounded");
        assert!(e.to_string().contains("hung workers have not ended"), "{e}");
        release.store(true, Ordering::SeqCst);
        let t0 = Instant::now();
        while p.reaping() > 0 && t0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(5));
        }
        p.check();
        assert_eq!(p.reaping(), 0, "reclaimed");
        // A new worker starts again.
        let e = p
            .estimate(None, image(), PersonHint::default(), t)
            .expect_err("a timeout");
        assert!(matches!(e, PoseError::Timeout { .. }), "{e}");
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
