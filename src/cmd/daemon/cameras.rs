//! One capture task per camera: a named thread (`pleura-cam-<name>`) that
//! runs the camera's lifecycle (components.rs) and streams its frames into
//! a watch-style slot holding the latest frame (a frame replaced before
//! anyone took it is counted as dropped). A capture is the first frame of
//! every camera that begins after the request, so it is never older than
//! the request.
//!
//! With `[[cameras]]` (feature `realsense`) the RealSense driver's workers
//! take their place (`live_cameras.rs`). Without, the replay camera stands
//! in for a D415: it streams the recorded frame of its view at
//! `[daemon] camera_fps`, stamped when streamed, decoding the files again
//! only when they change on disk (a test shifting the body, a recording
//! swapped) and failing — then recovering with back-off — when they
//! vanish or do not decode.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use pleura::session::Posture;
use pleura_camera::{Capture, CaptureMeta, View};

use super::cell::now_s;
use super::components::{Backoff, Lifecycle, Registry, Status};

/// One frame of one camera.
pub struct Frame {
    pub posture: Posture,
    /// The recording it came from.
    pub dir: PathBuf,
    pub meta: Arc<CaptureMeta>,
    pub view: Arc<View>,
    /// When it was streamed (s since the Unix epoch).
    pub at_s: f64,
}

/// The latest frame of one camera.
#[derive(Default)]
struct Slot {
    latest: Mutex<(Option<Arc<Frame>>, bool)>,
    changed: Condvar,
}

impl Slot {
    /// Replace the frame; `true` when the one replaced was never taken.
    fn publish(&self, f: Arc<Frame>) -> bool {
        let mut g = self
            .latest
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let dropped = g.0.is_some() && !g.1;
        *g = (Some(f), false);
        self.changed.notify_all();
        dropped
    }

    /// The first frame of `posture` streamed at or after `after_s`, waiting
    /// until `deadline`.
    fn take(&self, posture: Posture, after_s: f64, deadline: Instant) -> Option<Arc<Frame>> {
        let mut g = self
            .latest
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        loop {
            if let Some(f) = &g.0 {
                if f.posture == posture && f.at_s >= after_s {
                    let f = f.clone();
                    g.1 = true;
                    return Some(f);
                }
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            g = self
                .changed
                .wait_timeout(g, left)
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .0;
        }
    }
}

/// Where each posture's recording is (`None`: that posture has no source).
#[derive(Clone)]
pub struct Sources {
    pub front: Option<PathBuf>,
    pub side: Option<PathBuf>,
}

impl Sources {
    pub fn get(&self, p: Posture) -> Option<&PathBuf> {
        match p {
            Posture::Front => self.front.as_ref(),
            Posture::Side => self.side.as_ref(),
        }
    }
}

/// What the camera tasks are told (shared, read every frame).
struct Shared {
    posture: Mutex<Posture>,
    quit: AtomicBool,
}

struct Camera {
    name: String,
    slot: Arc<Slot>,
    status: Arc<Status>,
    join: Mutex<Option<JoinHandle<()>>>,
}

/// The camera tasks.
pub struct Cameras {
    cams: Vec<Camera>,
    shared: Arc<Shared>,
    sources: Sources,
    /// `[[cameras]]`: the RealSense cameras instead of the replay tasks.
    #[cfg(feature = "realsense")]
    live: Option<super::live_cameras::Live>,
}

/// A modification stamp of a file (changes when it is rewritten).
type Stamp = (SystemTime, u64);

fn stamp(p: &Path) -> Result<Stamp, String> {
    let m = std::fs::metadata(p).map_err(|e| format!("{}: {e}", p.display()))?;
    let t = m.modified().map_err(|e| format!("{}: {e}", p.display()))?;
    Ok((t, m.len()))
}

/// The replay stand-in for one camera.
struct ReplayCamera {
    name: String,
    sources: Sources,
    /// The decoded frame, the posture and the stamps it was decoded at.
    cached: Option<Cached>,
}

/// A decoded frame: its posture, the file stamps it was decoded at, the
/// recording's metadata, the view, the recording.
type Cached = (Posture, [Stamp; 3], Arc<CaptureMeta>, Arc<View>, PathBuf);

impl ReplayCamera {
    /// Configure: the camera must be in every recording it may play.
    fn configure(name: &str, sources: &Sources) -> Result<Self, String> {
        for dir in [&sources.front, &sources.side].into_iter().flatten() {
            let meta = read_meta(dir)?;
            if !meta.cameras.iter().any(|c| c.name == name) {
                return Err(format!(
                    "{}: has no camera named {name}",
                    dir.join("capture.json").display()
                ));
            }
        }
        Ok(Self {
            name: name.to_owned(),
            sources: sources.clone(),
            cached: None,
        })
    }

    /// The frame now, in `posture`'s recording.
    fn grab(&mut self, posture: Posture) -> Result<Frame, String> {
        let at_s = now_s();
        let dir = self
            .sources
            .get(posture)
            .ok_or_else(|| format!("no recording for the {posture:?} posture"))?
            .clone();
        let meta_stamp = stamp(&dir.join("capture.json"))?;
        if let Some((p, stamps, meta, view, d)) = &self.cached {
            if *p == posture && *d == dir && stamps[0] == meta_stamp {
                let cam = camera(meta, &self.name, &dir)?;
                let now = [
                    meta_stamp,
                    stamp(&dir.join(&cam.color))?,
                    stamp(&dir.join(&cam.depth))?,
                ];
                if now == *stamps {
                    return Ok(Frame {
                        posture,
                        dir,
                        meta: meta.clone(),
                        view: view.clone(),
                        at_s,
                    });
                }
            }
        }
        let meta = Arc::new(read_meta(&dir)?);
        let cam = camera(&meta, &self.name, &dir)?.clone();
        let stamps = [
            meta_stamp,
            stamp(&dir.join(&cam.color))?,
            stamp(&dir.join(&cam.depth))?,
        ];
        let color = pleura_camera::replay::read_color(
            &dir.join(&cam.color),
            cam.color_intrinsics.width,
            cam.color_intrinsics.height,
        )
        .map_err(|e| e.to_string())?;
        let depth = pleura_camera::replay::read_depth(
            &dir.join(&cam.depth),
            cam.depth_intrinsics.width,
            cam.depth_intrinsics.height,
            cam.depth_scale_m,
        )
        .map_err(|e| e.to_string())?;
        let view = Arc::new(View {
            meta: cam,
            color: Some(color),
            depth,
        });
        self.cached = Some((posture, stamps, meta.clone(), view.clone(), dir.clone()));
        Ok(Frame {
            posture,
            dir,
            meta,
            view,
            at_s,
        })
    }
}

fn read_meta(dir: &Path) -> Result<CaptureMeta, String> {
    let p = dir.join("capture.json");
    let text = pleura_camera::read::read_text_bounded(&p).map_err(|e| e.to_string())?;
    pleura_camera::format::parse_capture_meta(&text, &p).map_err(|e| e.to_string())
}

fn camera<'a>(
    meta: &'a CaptureMeta,
    name: &str,
    dir: &Path,
) -> Result<&'a pleura_camera::CameraMeta, String> {
    meta.cameras.iter().find(|c| c.name == name).ok_or_else(|| {
        format!(
            "{}: has no camera named {name}",
            dir.join("capture.json").display()
        )
    })
}

/// How the camera tasks run.
#[derive(Clone, Copy)]
pub struct Timing {
    pub period: Duration,
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
}

impl Cameras {
    /// Start one task per camera of the recordings (the first one's
    /// cameras; every recording must have them).
    pub fn start(
        sources: Sources,
        timing: Timing,
        registry: &Registry,
        changes: &tokio::sync::mpsc::Sender<super::components::Change>,
        lost: &Arc<std::sync::atomic::AtomicU64>,
    ) -> Result<Self, String> {
        let first = sources.front.as_ref().or(sources.side.as_ref()).cloned();
        let names: Vec<String> = match &first {
            None => Vec::new(),
            Some(d) => read_meta(d)?.cameras.into_iter().map(|c| c.name).collect(),
        };
        let shared = Arc::new(Shared {
            posture: Mutex::new(if sources.front.is_some() {
                Posture::Front
            } else {
                Posture::Side
            }),
            quit: AtomicBool::new(false),
        });
        let mut cams = Vec::new();
        for name in names {
            let status = Arc::new(Status::new(
                &format!("camera {name}"),
                changes.clone(),
                lost.clone(),
            ));
            registry.add(status.clone());
            let slot = Arc::new(Slot::default());
            let (s, st, sh, src, n) = (
                slot.clone(),
                status.clone(),
                shared.clone(),
                sources.clone(),
                name.clone(),
            );
            let join = std::thread::Builder::new()
                .name(format!("pleura-cam-{name}"))
                .spawn(move || run(&n, &src, timing, &s, &st, &sh))
                .map_err(|e| format!("cannot start the camera task {name}: {e}"))?;
            cams.push(Camera {
                name,
                slot,
                status,
                join: Mutex::new(Some(join)),
            });
        }
        Ok(Self {
            cams,
            shared,
            sources,
            #[cfg(feature = "realsense")]
            live: None,
        })
    }

    /// The RealSense cameras of `[[cameras]]` (one driver worker each).
    #[cfg(feature = "realsense")]
    pub fn start_live(
        cfg: &pleura::config::PleuraConfig,
        registry: &Registry,
        changes: &tokio::sync::mpsc::Sender<super::components::Change>,
        lost: &Arc<std::sync::atomic::AtomicU64>,
    ) -> Result<Self, String> {
        let live = super::live_cameras::Live::start(cfg, registry, changes, lost)?;
        Ok(Self {
            cams: Vec::new(),
            shared: Arc::new(Shared {
                posture: Mutex::new(Posture::Front),
                quit: AtomicBool::new(false),
            }),
            sources: Sources {
                front: None,
                side: None,
            },
            live: Some(live),
        })
    }

    /// One capture of every camera: each camera's first frame of
    /// `posture` streamed after now, within `timeout`.
    /// The capture, the earliest frame's stream time (s since the Unix
    /// epoch) and the spread of the frames' times (ms).
    pub fn capture(
        &self,
        posture: Posture,
        timeout: Duration,
    ) -> Result<(Capture, f64, f64), String> {
        #[cfg(feature = "realsense")]
        if let Some(live) = &self.live {
            return live.capture(posture, timeout);
        }
        if self.sources.get(posture).is_none() {
            return Err(format!(
                "no camera source for the {posture:?} posture ([daemon] replay_{} is empty)",
                match posture {
                    Posture::Front => "front",
                    Posture::Side => "side",
                }
            ));
        }
        if self.cams.is_empty() {
            return Err("no camera task runs".into());
        }
        *self
            .shared
            .posture
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = posture;
        let after_s = now_s();
        let deadline = Instant::now() + timeout;
        let mut frames = Vec::with_capacity(self.cams.len());
        for c in &self.cams {
            let f = c.slot.take(posture, after_s, deadline).ok_or_else(|| {
                let s = c.status.snapshot();
                format!(
                    "camera {}: no frame within {:.1} s ({}{})",
                    c.name,
                    timeout.as_secs_f64(),
                    format!("{:?}", s.state).to_lowercase(),
                    s.last_error.map(|e| format!(": {e}")).unwrap_or_default()
                )
            })?;
            frames.push(f);
        }
        assemble(&frames)
    }

    /// End the tasks (each marks itself finalized).
    pub fn shutdown(&self) {
        #[cfg(feature = "realsense")]
        if let Some(live) = &self.live {
            live.shutdown();
        }
        self.shared.quit.store(true, Ordering::SeqCst);
        for c in &self.cams {
            let j = c
                .join
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .take();
            if let Some(j) = j {
                let _ = j.join();
            }
        }
    }

    /// Every camera is streaming (or `timeout` passed): `false` then.
    pub fn wait_active(&self, timeout: Duration) -> bool {
        #[cfg(feature = "realsense")]
        if let Some(live) = &self.live {
            return live.wait_active(timeout);
        }
        let end = Instant::now() + timeout;
        loop {
            if self
                .cams
                .iter()
                .all(|c| c.status.state() == Lifecycle::Active)
            {
                return true;
            }
            if Instant::now() >= end {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Cameras {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The frames as one capture, in the recording's camera order, with the
/// spread of their stream times (ms).
fn assemble(frames: &[Arc<Frame>]) -> Result<(Capture, f64, f64), String> {
    let first = &frames[0];
    if frames.iter().any(|f| f.dir != first.dir) {
        return Err("the cameras' frames come from different recordings".into());
    }
    let meta = (*first.meta).clone();
    let mut views = Vec::with_capacity(meta.cameras.len());
    for cam in &meta.cameras {
        let f = frames
            .iter()
            .find(|f| f.view.meta.name == cam.name)
            .ok_or_else(|| {
                format!(
                    "camera {} of {} has no capture task",
                    cam.name,
                    first.dir.display()
                )
            })?;
        views.push((*f.view).clone());
    }
    let names: Vec<String> = meta.cameras.iter().map(|c| c.name.clone()).collect();
    let kp = first.dir.join("keypoints.json");
    let keypoints = pleura_camera::read::read_optional_text_bounded(&kp)
        .map_err(|e| e.to_string())?
        .map(|t| pleura_camera::format::parse_keypoints(&t, &kp, &names))
        .transpose()
        .map_err(|e| e.to_string())?;
    let (lo, hi) = frames
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), f| {
            (lo.min(f.at_s), hi.max(f.at_s))
        });
    Ok((
        Capture {
            dir: first.dir.clone(),
            meta,
            views,
            keypoints,
            truth: None,
        },
        lo,
        (hi - lo) * 1e3,
    ))
}

/// Sleep `d`, beating, unless told to quit.
fn wait(d: Duration, status: &Status, shared: &Shared) -> bool {
    let end = Instant::now() + d;
    while Instant::now() < end {
        status.beat();
        if shared.quit.load(Ordering::SeqCst) {
            return false;
        }
        std::thread::sleep((end - Instant::now()).min(Duration::from_millis(50)));
    }
    !shared.quit.load(Ordering::SeqCst)
}

/// One camera task: configure, stream, recover with back-off, until told
/// to quit.
fn run(name: &str, sources: &Sources, t: Timing, slot: &Slot, status: &Status, shared: &Shared) {
    let mut backoff = Backoff::new(t.backoff_initial, t.backoff_max);
    let recover = |backoff: &mut Backoff, e: String| {
        let w = backoff.failed();
        status.set(Lifecycle::Recovering, Some(e), Some(w.as_secs_f64()));
        w
    };
    'life: while !shared.quit.load(Ordering::SeqCst) {
        status.beat();
        status.set(Lifecycle::Unconfigured, None, None);
        let mut cam = match ReplayCamera::configure(name, sources) {
            Ok(c) => c,
            Err(e) => {
                let w = recover(&mut backoff, e);
                if !wait(w, status, shared) {
                    break;
                }
                continue;
            }
        };
        status.set(Lifecycle::Inactive, None, None);
        let started = Instant::now();
        let mut next = Instant::now();
        loop {
            status.beat();
            if shared.quit.load(Ordering::SeqCst) {
                break 'life;
            }
            let posture = *shared
                .posture
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            match cam.grab(posture) {
                Ok(f) => {
                    if status.state() != Lifecycle::Active {
                        status.set(Lifecycle::Active, None, None);
                    }
                    if slot.publish(Arc::new(f)) {
                        status.dropped();
                    }
                    status.delivered();
                }
                Err(e) => {
                    backoff.ran(started.elapsed());
                    let w = recover(&mut backoff, e);
                    if !wait(w, status, shared) {
                        break 'life;
                    }
                    continue 'life;
                }
            }
            next += t.period;
            let now = Instant::now();
            match next.checked_duration_since(now) {
                Some(w) => std::thread::sleep(w),
                None => next = now,
            }
        }
    }
    status.set(Lifecycle::Finalized, None, None);
}
