//! The daemon's RealSense cameras (`[[cameras]]`, feature `realsense`): one
//! driver worker per camera (`pleura-rs-<name>`, pleura-camera's
//! `CameraWorker`, which owns the device on its own OS thread, keeps its
//! stream drained and reopens it with back-off after a fault), its health
//! mirrored into the camera's component status (lifecycle, last error,
//! retry, heartbeat, delivered). A capture asks every camera at once for a
//! view from frames arriving after the request; views further apart than
//! `[daemon] max_camera_skew_ms` are taken again, three tries; under
//! hardware sync (a camera with `inter_cam_sync_mode` 1) the views must
//! also be one exposure by their frame counters (pleura-camera's
//! `pairing`), or they are taken again.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pleura::config::{KeypointSourceConfig, PleuraConfig};
use pleura::session::Posture;
use pleura_camera::pairing::{Candidate, CounterPairing};
use pleura_camera::realsense::{Backoff, CameraWorker, Health, HealthHook, Report};
use pleura_camera::{Capture, CaptureMeta, FORMAT_V1};

use super::components::{Lifecycle, Registry, Status};

/// The live (or playback) cameras.
pub struct Live {
    workers: Mutex<Vec<CameraWorker>>,
    statuses: Vec<Arc<Status>>,
    /// Per camera: how many times its stream started (its frame counter
    /// begins again each time).
    epochs: Vec<Arc<AtomicU64>>,
    /// Hardware sync configured: views paired by frame counter too.
    pairing: Option<Mutex<CounterPairing>>,
    max_skew_ms: f64,
    /// `keypoints = "file"` with playback cameras: the recordings' folder,
    /// whose keypoints.json belongs to their images.
    keypoints_dir: Option<PathBuf>,
}

fn hook(status: Arc<Status>, epoch: Arc<AtomicU64>) -> HealthHook {
    Arc::new(move |name, r| match r {
        Report::Beat => status.beat(),
        Report::Delivered => status.delivered(),
        Report::Health(Health::Starting) => status.set(Lifecycle::Unconfigured, None, None),
        Report::Health(Health::Streaming { device, warnings }) => {
            epoch.fetch_add(1, Ordering::SeqCst);
            tracing::info!(
                camera = name,
                serial = %device.serial,
                firmware = %device.firmware,
                usb = %device.usb,
                playback = ?device.playback,
                "camera streaming"
            );
            for w in warnings {
                tracing::warn!(camera = name, "{w}");
            }
            status.set(Lifecycle::Active, None, None);
        }
        Report::Health(Health::Fault { error, retry_in }) => {
            tracing::warn!(
                camera = name,
                retry_in_s = retry_in.as_secs_f64(),
                "camera fault: {error}"
            );
            status.set(
                Lifecycle::Recovering,
                Some(error.to_string()),
                Some(retry_in.as_secs_f64()),
            );
        }
        Report::Health(Health::Stopped) => status.set(Lifecycle::Finalized, None, None),
    })
}

impl Live {
    /// Check the configuration: live cameras give no keypoints file.
    pub fn check(cfg: &PleuraConfig) -> Result<(), String> {
        if cfg.daemon.keypoints == KeypointSourceConfig::File
            && cfg.cameras.iter().any(|c| c.playback.is_none())
        {
            return Err(
                "[daemon] keypoints = \"file\" with a live camera: a device has no keypoints file; use keypoints = \"model\""
                    .into(),
            );
        }
        Ok(())
    }

    /// Start one worker per `[[cameras]]` entry.
    pub fn start(
        cfg: &PleuraConfig,
        registry: &Registry,
        changes: &tokio::sync::mpsc::Sender<super::components::Change>,
        lost: &Arc<std::sync::atomic::AtomicU64>,
    ) -> Result<Self, String> {
        Self::check(cfg)?;
        let backoff = Backoff {
            initial: Duration::from_secs_f64(cfg.daemon.restart_backoff_s),
            max: Duration::from_secs_f64(cfg.daemon.restart_backoff_max_s),
        };
        let mut workers = Vec::with_capacity(cfg.cameras.len());
        let mut statuses = Vec::with_capacity(cfg.cameras.len());
        let mut epochs = Vec::with_capacity(cfg.cameras.len());
        for c in &cfg.cameras {
            let bfc = c
                .base_from_color(Path::new("."))
                .map_err(|e| format!("camera {}: {e}", c.name))?;
            let status = Arc::new(Status::new(
                &format!("camera {}", c.name),
                changes.clone(),
                lost.clone(),
            ));
            registry.add(status.clone());
            let epoch = Arc::new(AtomicU64::new(0));
            let w = CameraWorker::spawn(
                c.clone(),
                bfc,
                backoff,
                Some(hook(status.clone(), epoch.clone())),
            )
            .map_err(|e| e.to_string())?;
            workers.push(w);
            statuses.push(status);
            epochs.push(epoch);
        }
        let keypoints_dir = (cfg.daemon.keypoints == KeypointSourceConfig::File)
            .then(|| {
                cfg.cameras
                    .first()
                    .and_then(|c| c.playback.as_ref())
                    .and_then(|p| p.parent())
                    .map(Path::to_path_buf)
            })
            .flatten();
        Ok(Self {
            workers: Mutex::new(workers),
            statuses,
            epochs,
            pairing: cfg
                .cameras
                .iter()
                .find(|c| c.inter_cam_sync_mode == 1)
                .map(|c| Mutex::new(CounterPairing::new(f64::from(c.depth.fps)))),
            max_skew_ms: cfg.daemon.max_camera_skew_ms,
            keypoints_dir,
        })
    }

    /// Every camera's view from frames after now: the capture, the
    /// earliest view's arrival (s since the Unix epoch), their spread (ms).
    pub fn capture(
        &self,
        posture: Posture,
        timeout: Duration,
    ) -> Result<(Capture, f64, f64), String> {
        let deadline = Instant::now() + timeout;
        let workers = self
            .workers
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if workers.is_empty() {
            return Err("no camera task runs".into());
        }
        let mut spread = 0.0;
        let mut unpaired = None;
        for _ in 0..3 {
            let mut pending = Vec::with_capacity(workers.len());
            for w in workers.iter() {
                pending.push((w.name().to_owned(), w.request().map_err(|e| e.to_string())?));
            }
            let mut views = Vec::with_capacity(pending.len());
            let mut stamps = Vec::with_capacity(pending.len());
            let mut set = Vec::with_capacity(pending.len());
            for (i, (name, rx)) in pending.into_iter().enumerate() {
                let left = deadline.saturating_duration_since(Instant::now());
                let f = rx
                    .recv_timeout(left)
                    .map_err(|_| {
                        format!(
                            "camera {name}: no frame within {:.1} s",
                            timeout.as_secs_f64()
                        )
                    })?
                    .map_err(|e| e.to_string())?;
                stamps.push(f.host_s);
                set.push(Candidate {
                    epoch: self.epochs[i].load(Ordering::SeqCst),
                    counter: f.view.meta.device.as_ref().map_or(0, |d| d.depth.number),
                    host_s: f.host_s,
                });
                views.push(f.view);
            }
            let lo = stamps.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = stamps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            spread = (hi - lo) * 1e3;
            if spread > self.max_skew_ms {
                continue;
            }
            if let Some(p) = &self.pairing {
                let judged = p
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .judge(&set);
                if let Err(e) = judged {
                    tracing::debug!("views not one exposure: {e}");
                    unpaired = Some(e);
                    continue;
                }
            }
            let names: Vec<String> = views.iter().map(|v| v.meta.name.clone()).collect();
            let keypoints = match &self.keypoints_dir {
                None => None,
                Some(d) => {
                    let p = d.join("keypoints.json");
                    pleura_camera::read::read_optional_text_bounded(&p)
                        .map_err(|e| e.to_string())?
                        .map(|t| pleura_camera::format::parse_keypoints(&t, &p, &names))
                        .transpose()
                        .map_err(|e| e.to_string())?
                }
            };
            let capture = Capture {
                dir: self.keypoints_dir.clone().unwrap_or_default(),
                meta: CaptureMeta {
                    format: FORMAT_V1.into(),
                    posture: match posture {
                        Posture::Front => pleura_camera::Posture::Front,
                        Posture::Side => pleura_camera::Posture::Side,
                    },
                    source: format!("pleura daemon: [[cameras]] {}", names.join(", ")),
                    cameras: views.iter().map(|v| v.meta.clone()).collect(),
                    head_direction_in_base: None,
                },
                views,
                keypoints,
                truth: None,
            };
            return Ok((capture, lo, spread));
        }
        if let Some(e) = unpaired.filter(|_| spread <= self.max_skew_ms) {
            return Err(format!(
                "the cameras' views are not one exposure under hardware sync (3 tries): {e}"
            ));
        }
        Err(format!(
            "the cameras' views arrived {spread:.1} ms apart (3 tries), more than [daemon] max_camera_skew_ms = {}",
            self.max_skew_ms
        ))
    }

    /// Every camera streams (or `timeout` passed: `false`).
    pub fn wait_active(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        loop {
            if self.statuses.iter().all(|s| s.state() == Lifecycle::Active) {
                return true;
            }
            if Instant::now() >= end {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stop every worker (each closes its camera and marks itself finalized).
    pub fn shutdown(&self) {
        let mut w = self
            .workers
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        for x in w.iter_mut() {
            x.stop();
        }
        w.clear();
    }
}
