//! The RealSense D415 driver (cargo feature `realsense`): librealsense 2.56
//! through realsense-rust 1.3's safe API.
//!
//! - [`RealSenseCamera`]: one device (selected by serial) or one recording
//!   played in its place; lifecycle `new` (no I/O) → `connect` (find it,
//!   optionally reset it and wait for it to enumerate again, check the USB
//!   link, set the visual preset and the inter-camera sync mode) →
//!   `activate` (start the pipeline, read the intrinsics, the
//!   depth-to-colour extrinsic and the device's identity, discard the
//!   settle frames) → `grab`… → `shutdown`. Not `Send`: it lives on the
//!   thread that made it.
//! - [`CameraWorker`]: one named OS thread per camera (`pleura-rs-<name>`)
//!   that owns a `RealSenseCamera` — realsense-rust's pipeline `wait`
//!   blocks and the pipeline is `Send` but not `Sync` — keeps its queue
//!   drained, answers capture requests over a bounded channel, and on a
//!   fault (a frame timeout above all) closes the camera, waits with
//!   exponential back-off and opens it again (resetting it first when
//!   configured), reporting each change of health.
//! - [`RealSenseSource`]: the [`RgbdSource`] of N cameras: requests go to
//!   every worker at once, the views come back within a bounded, measured
//!   skew.
//!
//! Every failure is a [`CaptureError`] with a typed [`CameraFault`].

use std::collections::HashSet;
use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::task::Poll;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use realsense_rust::config::Config;
use realsense_rust::context::Context;
use realsense_rust::device::Device;
use realsense_rust::frame::{ColorFrame, CompositeFrame, DepthFrame, FrameEx, PixelKind};
use realsense_rust::kind::{
    Rs2CameraInfo, Rs2DistortionModel, Rs2Format, Rs2Option, Rs2StreamKind, Rs2TimestampDomain,
};
use realsense_rust::pipeline::{ActivePipeline, InactivePipeline};
use realsense_rust::processing_blocks::align::Align;
use realsense_rust::stream_profile::StreamProfile;

use crate::call_watch::CallWatch;
use crate::config::RealSenseConfig;
use crate::error::{CameraFault, CaptureError, Problem};
use crate::format::{
    CameraMeta, CaptureMeta, DeviceRecord, DistortionModel, FrameStamp, IntrinsicsMeta, Posture,
    FORMAT_V1,
};
use crate::frame::{ColorImage, DepthImage};
use crate::median::DepthMedian;
use crate::replay::{Capture, View};
use crate::source::{RgbdSource, SourceState};

/// The librealsense API version this build was generated against
/// (realsense-sys 2.56.5): `major * 10000 + minor * 100 + patch`.
pub const API_VERSION: i32 = 25605;

/// What a device (or a recording) says about itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceSummary {
    pub serial: String,
    pub product: String,
    pub firmware: String,
    /// USB type descriptor (`3.2`, `2.1`, empty when not reported).
    pub usb: String,
    pub product_line: String,
    /// The recording played in place of the device.
    pub playback: Option<PathBuf>,
}

impl DeviceSummary {
    /// `Some(warning)` when the link is USB 2, which cannot carry a D415's
    /// depth and colour streams at the rates pleura uses.
    #[must_use]
    pub fn usb_warning(&self) -> Option<String> {
        self.usb.starts_with('2').then(|| {
            format!(
                "camera {} is on a USB {} link: a D415 needs USB 3 for depth and colour at 640x480@30 \
                 (plug it into a USB 3 port with a USB 3 cable; docs/cameras.md)",
                self.serial, self.usb
            )
        })
    }
}

fn info(dev: &Device, what: Rs2CameraInfo) -> String {
    dev.info(what)
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn summary(dev: &Device, playback: Option<&Path>) -> DeviceSummary {
    DeviceSummary {
        serial: info(dev, Rs2CameraInfo::SerialNumber),
        product: info(dev, Rs2CameraInfo::Name),
        firmware: info(dev, Rs2CameraInfo::FirmwareVersion),
        usb: info(dev, Rs2CameraInfo::UsbTypeDescriptor),
        product_line: info(dev, Rs2CameraInfo::ProductLine),
        playback: playback.map(Path::to_path_buf),
    }
}

fn context(origin: &Path, name: &str) -> Result<Context, CaptureError> {
    Context::new().map_err(|e| {
        CaptureError::camera(
            origin,
            name,
            CameraFault::Library,
            format!("librealsense refused a context (this build binds API {API_VERSION}): {e}"),
        )
    })
}

/// The devices connected now (serial, product, firmware, USB link).
pub fn list_devices() -> Result<Vec<DeviceSummary>, CaptureError> {
    let ctx = context(Path::new("realsense"), "")?;
    Ok(ctx
        .query_devices(HashSet::new())
        .iter()
        .map(|d| summary(d, None))
        .collect())
}

/// Seconds since the Unix epoch, now.
fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn domain_name(d: Rs2TimestampDomain) -> String {
    match d {
        Rs2TimestampDomain::HardwareClock => "hardware_clock",
        Rs2TimestampDomain::SystemTime => "system_time",
        Rs2TimestampDomain::GlobalTime => "global_time",
    }
    .into()
}

fn intrinsics_meta(p: &StreamProfile) -> Result<IntrinsicsMeta, String> {
    let i = p.intrinsics().map_err(|e| e.to_string())?;
    let d = i.distortion();
    let model = match d.model {
        Rs2DistortionModel::None => DistortionModel::None,
        Rs2DistortionModel::BrownConrady => DistortionModel::BrownConrady,
        Rs2DistortionModel::BrownConradyInverse => DistortionModel::InverseBrownConrady,
        other => {
            return Err(format!(
                "distortion model {other:?} is not one pleura-capture/1 carries"
            ))
        }
    };
    Ok(IntrinsicsMeta {
        width: i.width() as u32,
        height: i.height() as u32,
        fx: f64::from(i.fx()),
        fy: f64::from(i.fy()),
        cx: f64::from(i.ppx()),
        cy: f64::from(i.ppy()),
        model,
        coeffs: d.coeffs.map(f64::from),
    })
}

/// librealsense's extrinsic (column-major rotation, translation in metres)
/// as a row-major 4×4.
fn extrinsic_rows(rotation: [f32; 9], translation: [f32; 3]) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (r, row) in m.iter_mut().enumerate().take(3) {
        for (c, v) in row.iter_mut().enumerate().take(3) {
            *v = f64::from(rotation[c * 3 + r]);
        }
        row[3] = f64::from(translation[r]);
    }
    m[3][3] = 1.0;
    m
}

const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// The streams of an active camera.
#[derive(Debug, Clone)]
struct Streams {
    color: IntrinsicsMeta,
    depth: IntrinsicsMeta,
    color_from_depth: Option<[[f64; 4]; 4]>,
}

/// One camera's view with its device stamps.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    pub view: View,
    /// When the host received the newest frame of the view (s since the
    /// Unix epoch).
    pub host_s: f64,
    /// What making the view cost on the host.
    pub cost: FrameCost,
}

/// Host time spent making one view (ms), summed over its frames.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameCost {
    /// Framesets that went into it (the median's window).
    pub frames: u32,
    /// librealsense's align block (depth onto colour).
    pub align_ms: f64,
    /// Depth frames copied out of librealsense.
    pub depth_ms: f64,
    /// The temporal median.
    pub median_ms: f64,
    /// The colour frame copied out.
    pub color_ms: f64,
}

impl FrameCost {
    /// All of it.
    #[must_use]
    pub fn total_ms(&self) -> f64 {
        self.align_ms + self.depth_ms + self.median_ms + self.color_ms
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// One D415 or one recording of one.
pub struct RealSenseCamera {
    cfg: RealSenseConfig,
    base_from_color: [[f64; 4]; 4],
    state: SourceState,
    ctx: Option<Context>,
    /// Held from connect to activate so the context's weak reference stays
    /// valid (librealsense drops a device nobody holds).
    device: Option<Device>,
    pipe: Option<ActivePipeline>,
    align: Option<Align>,
    summary: Option<DeviceSummary>,
    streams: Option<Streams>,
    median: DepthMedian,
    last_depth: Option<u64>,
    /// Metres per depth unit, read once from the streaming device's depth
    /// sensor when it starts (not per frame: a frame's sensor handle from
    /// realsense-rust 1.3 is never released and holds the device alive).
    depth_scale_m: Option<f64>,
    warnings: Vec<String>,
    preset: String,
    /// Called whenever the camera waits (a heartbeat for its owner).
    beat: Option<Box<dyn Fn()>>,
    /// The view being made.
    cost: FrameCost,
}

impl RealSenseCamera {
    /// Construct (no I/O). `base_from_color` is the camera's calibration.
    #[must_use]
    pub fn new(cfg: RealSenseConfig, base_from_color: [[f64; 4]; 4]) -> Self {
        let median = DepthMedian::new(cfg.median_frames as usize);
        Self {
            cfg,
            base_from_color,
            state: SourceState::Constructed,
            ctx: None,
            device: None,
            pipe: None,
            align: None,
            summary: None,
            streams: None,
            median,
            last_depth: None,
            depth_scale_m: None,
            warnings: Vec::new(),
            preset: String::new(),
            beat: None,
            cost: FrameCost::default(),
        }
    }

    fn beat(&self) {
        if let Some(b) = &self.beat {
            b();
        }
    }

    fn fault(&self, kind: CameraFault, detail: impl Into<String>) -> CaptureError {
        CaptureError::camera(self.cfg.origin(), &self.cfg.name, kind, detail)
    }

    #[must_use]
    pub fn name(&self) -> &str {
        &self.cfg.name
    }

    #[must_use]
    pub fn state(&self) -> SourceState {
        self.state
    }

    /// What the device said about itself (after `activate`).
    #[must_use]
    pub fn summary(&self) -> Option<&DeviceSummary> {
        self.summary.as_ref()
    }

    /// Things worth telling the operator that do not stop the camera (a
    /// USB 2 link, a preset the device lacks).
    #[must_use]
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    fn find(ctx: &Context, serial: &str) -> Result<Device, Vec<String>> {
        let mut seen = Vec::new();
        for d in ctx.query_devices(HashSet::new()) {
            let s = info(&d, Rs2CameraInfo::SerialNumber);
            if s == serial {
                return Ok(d);
            }
            seen.push(s);
        }
        Err(seen)
    }

    fn not_found(&self, serial: &str, seen: &[String]) -> CaptureError {
        self.fault(
            CameraFault::NotFound,
            if seen.is_empty() {
                format!("no RealSense device with serial {serial}: none is connected")
            } else {
                format!(
                    "no RealSense device with serial {serial}; connected: {}",
                    seen.join(", ")
                )
            },
        )
    }

    /// Find the device (or check the recording), reset it if configured,
    /// check its link, set the preset and the sync mode.
    pub fn connect(&mut self) -> Result<(), CaptureError> {
        if self.state != SourceState::Constructed {
            return Err(self.fault(
                CameraFault::Unavailable,
                format!("connect needs a new camera, this one is {:?}", self.state),
            ));
        }
        let ctx = context(&self.cfg.origin(), &self.cfg.name)?;
        if let Some(file) = &self.cfg.playback {
            let m = std::fs::metadata(file)
                .map_err(|_| CaptureError::new(file, &self.cfg.name, Problem::MissingFile))?;
            if !m.is_file() {
                return Err(CaptureError::new(
                    file,
                    &self.cfg.name,
                    Problem::NotARegularFile,
                ));
            }
            self.preset = "recorded".into();
            self.ctx = Some(ctx);
            self.state = SourceState::Connected;
            return Ok(());
        }
        let serial = self.cfg.serial.clone().unwrap_or_default();
        let mut dev = Self::find(&ctx, &serial).map_err(|seen| self.not_found(&serial, &seen))?;
        if self.cfg.hardware_reset {
            dev.hardware_reset();
            dev = self.wait_reenumerated(&ctx, &serial)?;
        }
        let s = summary(&dev, None);
        if let Some(w) = s.usb_warning() {
            self.warnings.push(w);
        }
        let mut preset_set = false;
        let mut sync_set = self.cfg.inter_cam_sync_mode == 0;
        for mut sensor in dev.sensors() {
            if sensor.supports_option(Rs2Option::VisualPreset)
                && !sensor.is_option_read_only(Rs2Option::VisualPreset)
            {
                sensor
                    .set_option(Rs2Option::VisualPreset, self.cfg.preset.option_value())
                    .map_err(|e| {
                        self.fault(
                            CameraFault::Mismatch,
                            format!("cannot set the {} preset: {e}", self.cfg.preset.name()),
                        )
                    })?;
                preset_set = true;
            }
            if self.cfg.inter_cam_sync_mode != 0
                && sensor.supports_option(Rs2Option::InterCamSyncMode)
            {
                sensor
                    .set_option(
                        Rs2Option::InterCamSyncMode,
                        f32::from(self.cfg.inter_cam_sync_mode),
                    )
                    .map_err(|e| {
                        self.fault(
                            CameraFault::Mismatch,
                            format!(
                                "cannot set inter_cam_sync_mode {}: {e}",
                                self.cfg.inter_cam_sync_mode
                            ),
                        )
                    })?;
                sync_set = true;
            }
            // The site's settings, where the sensor has them (the depth
            // module: emitter, laser; the colour sensor: exposure priority,
            // anti-flicker). Each refused by the device is a warning.
            let emitter = f32::from(u8::from(self.cfg.emitter_enabled));
            let power_line = f32::from(self.cfg.power_line_frequency);
            let exposure_priority = f32::from(u8::from(self.cfg.auto_exposure_priority));
            for (opt, value, what) in [
                (Rs2Option::EmitterEnabled, emitter, "emitter_enabled"),
                (
                    Rs2Option::LaserPower,
                    self.cfg.laser_power_mw,
                    "laser_power_mw",
                ),
                (
                    Rs2Option::AutoExposurePriority,
                    exposure_priority,
                    "auto_exposure_priority",
                ),
                (
                    Rs2Option::PowerLineFrequency,
                    power_line,
                    "power_line_frequency",
                ),
            ] {
                // The laser's power means nothing with the emitter off.
                if opt == Rs2Option::LaserPower && !self.cfg.emitter_enabled {
                    continue;
                }
                if sensor.supports_option(opt) && !sensor.is_option_read_only(opt) {
                    if let Err(e) = sensor.set_option(opt, value) {
                        self.warnings.push(format!(
                            "camera {}: {what} = {value} refused by the device: {e}",
                            self.cfg.name
                        ));
                    }
                }
            }
        }
        if !sync_set {
            return Err(self.fault(
                CameraFault::Mismatch,
                format!(
                    "inter_cam_sync_mode {} is configured but {} has no sync option",
                    self.cfg.inter_cam_sync_mode, s.product
                ),
            ));
        }
        if preset_set {
            self.preset = self.cfg.preset.name().into();
        } else {
            self.preset = "unsupported".into();
            self.warnings.push(format!(
                "camera {}: {} has no visual preset option; streaming with its defaults",
                self.cfg.name, s.product
            ));
        }
        self.summary = Some(s);
        self.device = Some(dev);
        self.ctx = Some(ctx);
        self.state = SourceState::Connected;
        Ok(())
    }

    /// After a hardware reset: the device leaves the bus, then comes back.
    fn wait_reenumerated(&self, ctx: &Context, serial: &str) -> Result<Device, CaptureError> {
        let start = Instant::now();
        let limit = Duration::from_millis(self.cfg.reset_timeout_ms);
        // It takes a moment to leave; do not mistake the old handle's
        // enumeration for the new one.
        while start.elapsed() < limit.min(Duration::from_secs(3)) && Self::find(ctx, serial).is_ok()
        {
            std::thread::sleep(Duration::from_millis(100));
        }
        loop {
            self.beat();
            if let Ok(d) = Self::find(ctx, serial) {
                return Ok(d);
            }
            if start.elapsed() >= limit {
                return Err(self.fault(
                    CameraFault::ResetTimeout,
                    format!(
                        "device {serial} did not enumerate again within {} ms of its hardware reset",
                        self.cfg.reset_timeout_ms
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Start streaming; read the streams and the device; discard the
    /// settle frames. `quit` ends the settle wait early.
    pub fn activate(&mut self, quit: &AtomicBool) -> Result<(), CaptureError> {
        if self.state != SourceState::Connected {
            return Err(self.fault(
                CameraFault::Unavailable,
                format!(
                    "activate needs a connected camera, this one is {:?}",
                    self.state
                ),
            ));
        }
        let Some(ctx) = self.ctx.as_ref() else {
            return Err(self.fault(CameraFault::Unavailable, "no context"));
        };
        let mut config = Config::new();
        let playback = self.cfg.playback.clone();
        if let Some(file) = &playback {
            config
                .enable_device_from_file(file, self.cfg.loop_playback)
                .map_err(|e| self.fault(CameraFault::Recording, format!("cannot play it: {e}")))?;
        } else {
            let serial = CString::new(self.cfg.serial.clone().unwrap_or_default())
                .map_err(|e| self.fault(CameraFault::Mismatch, e.to_string()))?;
            let (d, c) = (self.cfg.depth, self.cfg.color);
            config
                .enable_device_from_serial(&serial)
                .and_then(|c2| {
                    c2.enable_stream(
                        Rs2StreamKind::Depth,
                        None,
                        d.width as usize,
                        d.height as usize,
                        Rs2Format::Z16,
                        d.fps as usize,
                    )
                })
                .and_then(|c2| {
                    c2.enable_stream(
                        Rs2StreamKind::Color,
                        None,
                        c.width as usize,
                        c.height as usize,
                        Rs2Format::Rgb8,
                        c.fps as usize,
                    )
                })
                .map_err(|e| self.fault(CameraFault::Mismatch, e.to_string()))?;
        }
        let inactive = InactivePipeline::try_from(ctx)
            .map_err(|e| self.fault(CameraFault::Library, format!("no pipeline: {e}")))?;
        let pipe = inactive.start(Some(config)).map_err(|e| {
            if playback.is_some() {
                self.fault(CameraFault::Recording, format!("cannot play it: {e}"))
            } else {
                self.fault(
                    CameraFault::Mismatch,
                    format!(
                        "cannot stream depth {}x{}@{} Z16 and colour {}x{}@{} RGB8: {e}",
                        self.cfg.depth.width,
                        self.cfg.depth.height,
                        self.cfg.depth.fps,
                        self.cfg.color.width,
                        self.cfg.color.height,
                        self.cfg.color.fps
                    ),
                )
            }
        })?;
        let streams = self.read_streams(&pipe)?;
        let dev_summary = summary(pipe.profile().device(), playback.as_deref());
        if let Some(want) = &self.cfg.serial {
            if &dev_summary.serial != want {
                return Err(self.fault(
                    CameraFault::Mismatch,
                    format!(
                        "the {} is serial {}, the configuration says {want}",
                        if playback.is_some() {
                            "recording"
                        } else {
                            "device"
                        },
                        dev_summary.serial
                    ),
                ));
            }
        }
        if playback.is_some() {
            if let Some(w) = dev_summary.usb_warning() {
                self.warnings.push(format!("recorded on USB 2: {w}"));
            }
        }
        let scale = depth_scale_m(pipe.profile().device())
            .map_err(|e| self.fault(CameraFault::Mismatch, format!("no depth units: {e}")))?;
        self.depth_scale_m = Some(scale);
        self.summary = Some(dev_summary);
        self.streams = Some(streams);
        self.pipe = Some(pipe);
        if self.cfg.align_depth_to_color {
            self.align =
                Some(Align::new(Rs2StreamKind::Color, 1).map_err(|e| {
                    self.fault(CameraFault::Library, format!("no align block: {e}"))
                })?);
        }
        self.state = SourceState::Active;
        let timeout = Duration::from_millis(self.cfg.frame_timeout_ms);
        let mut settled = 0;
        let mut last = Instant::now();
        while settled < self.cfg.settle_frames {
            if quit.load(Ordering::SeqCst) {
                break;
            }
            match self.wait_frames(Duration::from_millis(100))? {
                Some(_) => {
                    settled += 1;
                    last = Instant::now();
                }
                None if last.elapsed() >= timeout => {
                    return Err(self.timeout_fault(settled));
                }
                None => {}
            }
        }
        Ok(())
    }

    fn timeout_fault(&self, got: u32) -> CaptureError {
        self.fault(
            CameraFault::FrameTimeout,
            format!(
                "Frame didn't arrive within {} ms{}{}",
                self.cfg.frame_timeout_ms,
                if got > 0 {
                    format!(" (after {got} settle frames)")
                } else {
                    String::new()
                },
                if self.cfg.playback.is_some() && !self.cfg.loop_playback {
                    " — the recording may have ended"
                } else {
                    ""
                }
            ),
        )
    }

    fn read_streams(&self, pipe: &ActivePipeline) -> Result<Streams, CaptureError> {
        let profiles = pipe.profile().streams();
        let find = |kind: Rs2StreamKind, fmt: Rs2Format| {
            profiles
                .iter()
                .find(|p| p.kind() == kind && p.format() == fmt)
        };
        let depth = find(Rs2StreamKind::Depth, Rs2Format::Z16)
            .ok_or_else(|| self.fault(CameraFault::Mismatch, "no Z16 depth stream"))?;
        let color = find(Rs2StreamKind::Color, Rs2Format::Rgb8)
            .ok_or_else(|| self.fault(CameraFault::Mismatch, "no RGB8 colour stream"))?;
        let di = intrinsics_meta(depth)
            .map_err(|e| self.fault(CameraFault::Mismatch, format!("depth intrinsics: {e}")))?;
        let ci = intrinsics_meta(color)
            .map_err(|e| self.fault(CameraFault::Mismatch, format!("colour intrinsics: {e}")))?;
        // Without the extrinsic, fusion would take the sensors as
        // co-located (about 15 mm off on a D415): a fault, unless the
        // align block puts depth on the colour grid itself.
        let color_from_depth = match depth.extrinsics(color) {
            Ok(e) => Some(extrinsic_rows(e.rotation(), e.translation())),
            Err(_) if self.cfg.align_depth_to_color => None,
            Err(e) => {
                return Err(self.fault(
                    CameraFault::Mismatch,
                    format!("the depth → colour extrinsic cannot be read: {e}"),
                ))
            }
        };
        Ok(Streams {
            color: ci,
            depth: di,
            color_from_depth,
        })
    }

    /// The next frameset within `wait` (`None`: none came).
    fn wait_frames(&mut self, wait: Duration) -> Result<Option<CompositeFrame>, CaptureError> {
        self.beat();
        let Some(pipe) = self.pipe.as_mut() else {
            return Err(self.fault(CameraFault::Unavailable, "not streaming"));
        };
        match pipe.wait(Some(wait)) {
            Ok(f) => Ok(Some(f)),
            Err(realsense_rust::pipeline::FrameWaitError::DidTimeoutBeforeFrameArrival) => Ok(None),
            Err(e) => Err(self.fault(CameraFault::FrameTimeout, e.to_string())),
        }
    }

    /// Discard the framesets queued now (they predate a request).
    fn drain(&mut self) -> Result<usize, CaptureError> {
        let mut n = 0;
        let Some(pipe) = self.pipe.as_mut() else {
            return Ok(0);
        };
        loop {
            match pipe.poll() {
                Ok(Poll::Ready(_)) => n += 1,
                Ok(Poll::Pending) => return Ok(n),
                Err(e) => {
                    return Err(CaptureError::camera(
                        self.cfg.origin(),
                        &self.cfg.name,
                        CameraFault::FrameTimeout,
                        e.to_string(),
                    ))
                }
            }
        }
    }

    /// Keep the stream drained while nobody asks for a view: waits up to
    /// `wait` for one frameset. `Ok(true)` when one came.
    pub fn idle(&mut self, wait: Duration) -> Result<bool, CaptureError> {
        Ok(self.wait_frames(wait)?.is_some())
    }

    /// One view from frames that arrive after this call: `median_frames`
    /// distinct depth frames combined (the newest frame's colour and
    /// stamps), within the frame timeout between frames.
    pub fn grab(&mut self, quit: &AtomicBool) -> Result<CameraFrame, CaptureError> {
        if self.state != SourceState::Active {
            return Err(self.fault(
                CameraFault::Unavailable,
                format!("grab needs an active camera, this one is {:?}", self.state),
            ));
        }
        self.drain()?;
        self.median.clear();
        self.cost = FrameCost::default();
        let timeout = Duration::from_millis(self.cfg.frame_timeout_ms);
        let mut last = Instant::now();
        loop {
            if quit.load(Ordering::SeqCst) {
                return Err(self.fault(CameraFault::Unavailable, "stopping"));
            }
            let Some(fs) = self.wait_frames(Duration::from_millis(100))? else {
                if last.elapsed() >= timeout {
                    return Err(self.timeout_fault(0));
                }
                continue;
            };
            let host_s = now_s();
            last = Instant::now();
            if let Some(f) = self.take(fs, host_s)? {
                return Ok(f);
            }
        }
    }

    /// Use one frameset: `Some(view)` once the median has its frames.
    fn take(
        &mut self,
        fs: CompositeFrame,
        host_s: f64,
    ) -> Result<Option<CameraFrame>, CaptureError> {
        let t_align = Instant::now();
        let fs = match self.align.as_mut() {
            None => fs,
            Some(a) => {
                let r = a.queue(fs).and_then(|()| a.wait(Duration::from_secs(1)));
                r.map_err(|e| {
                    CaptureError::camera(
                        self.cfg.origin(),
                        &self.cfg.name,
                        CameraFault::BadFrame,
                        format!("align: {e}"),
                    )
                })?
            }
        };
        let (Some(depth), Some(color)) = (
            fs.frames_of_type::<DepthFrame>().pop(),
            fs.frames_of_type::<ColorFrame>().pop(),
        ) else {
            // A partial set (streams starting up): wait for a whole one.
            return Ok(None);
        };
        if self.align.is_some() {
            self.cost.align_ms += ms(t_align);
        }
        if self.last_depth == Some(depth.frame_number()) && self.median.window() > 1 {
            return Ok(None);
        }
        self.last_depth = Some(depth.frame_number());
        let Some(streams) = self.streams.clone() else {
            return Err(self.fault(CameraFault::Unavailable, "not streaming"));
        };
        let aligned = self.align.is_some();
        let want_depth = if aligned {
            &streams.color
        } else {
            &streams.depth
        };
        let Some(scale) = self.depth_scale_m else {
            return Err(self.fault(CameraFault::Unavailable, "not streaming"));
        };
        let t = Instant::now();
        let d = depth_image(&depth, scale).map_err(|e| self.fault(CameraFault::BadFrame, e))?;
        self.cost.depth_ms += ms(t);
        self.cost.frames += 1;
        if (d.width, d.height) != (want_depth.width, want_depth.height) {
            return Err(self.fault(
                CameraFault::BadFrame,
                format!(
                    "the depth frame is {}x{}, the stream says {}x{}",
                    d.width, d.height, want_depth.width, want_depth.height
                ),
            ));
        }
        let depth_stamp = FrameStamp {
            number: depth.frame_number(),
            timestamp_ms: depth.timestamp(),
            domain: domain_name(depth.timestamp_domain()),
            host_s,
        };
        let t = Instant::now();
        self.median.push(d);
        if !self.median.ready() {
            return Ok(None);
        }
        let Some(d) = self.median.median() else {
            return Ok(None);
        };
        if self.median.window() > 1 {
            self.cost.median_ms += ms(t);
        }
        // Colour only for the frame that makes the view.
        let t = Instant::now();
        let c = color_image(&color).map_err(|e| self.fault(CameraFault::BadFrame, e))?;
        self.cost.color_ms += ms(t);
        if (c.width, c.height) != (streams.color.width, streams.color.height) {
            return Err(self.fault(
                CameraFault::BadFrame,
                format!(
                    "the colour frame is {}x{}, the stream says {}x{}",
                    c.width, c.height, streams.color.width, streams.color.height
                ),
            ));
        }
        let s = self.summary.clone().unwrap_or_else(|| DeviceSummary {
            serial: String::new(),
            product: String::new(),
            firmware: String::new(),
            usb: String::new(),
            product_line: String::new(),
            playback: None,
        });
        let name = self.cfg.name.clone();
        let meta = CameraMeta {
            name: name.clone(),
            serial: (!s.serial.is_empty()).then(|| s.serial.clone()),
            color: format!("{name}_color.png"),
            depth: format!("{name}_depth.png"),
            depth_scale_m: scale,
            depth_registered_to_color: aligned,
            color_intrinsics: streams.color.clone(),
            depth_intrinsics: want_depth.clone(),
            color_from_depth: if aligned {
                Some(IDENTITY)
            } else {
                streams.color_from_depth
            },
            base_from_color: self.base_from_color,
            device: Some(DeviceRecord {
                product: s.product.clone(),
                firmware: s.firmware.clone(),
                usb: s.usb.clone(),
                playback: s.playback.as_ref().map(|p| p.display().to_string()),
                preset: self.preset.clone(),
                color: FrameStamp {
                    number: color.frame_number(),
                    timestamp_ms: color.timestamp(),
                    domain: domain_name(color.timestamp_domain()),
                    host_s,
                },
                depth: depth_stamp,
                depth_frames: self.median.len() as u32,
            }),
        };
        Ok(Some(CameraFrame {
            view: View {
                meta,
                color: Some(c),
                depth: d,
            },
            host_s,
            cost: std::mem::take(&mut self.cost),
        }))
    }

    /// Stop streaming and release the device.
    pub fn shutdown(&mut self) {
        if let Some(p) = self.pipe.take() {
            // Dropped, not `stop()`ped: realsense-rust 1.3's `stop` forgets
            // the pipeline's profile, and with it a device handle, so the
            // (playback) device and its threads lived on until exit, where
            // a recording reaching its end logged through a logger already
            // torn down (the exit-time SIGSEGV; the frame's sensor handle,
            // see `depth_scale_m`, was the other leak). Deleting the
            // pipeline stops it (librealsense's destructor), then the
            // profile's device and streams go.
            drop(p);
        }
        self.align = None;
        self.device = None;
        self.ctx = None;
        self.state = SourceState::Shutdown;
    }
}

impl Drop for RealSenseCamera {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Metres per depth unit: the `DepthUnits` option of the device's depth
/// sensor (the sensor list's handles are released when dropped), finite and
/// positive.
fn depth_scale_m(dev: &Device) -> Result<f64, String> {
    let units = dev
        .sensors()
        .iter()
        .filter(|s| s.supports_option(Rs2Option::DepthUnits))
        .find_map(|s| s.get_option(Rs2Option::DepthUnits))
        .ok_or("no sensor of the device reports DepthUnits")?;
    let scale = f64::from(units);
    if scale.is_finite() && scale > 0.0 {
        Ok(scale)
    } else {
        Err(format!("depth units {scale}"))
    }
}

fn depth_image(f: &DepthFrame, scale_m: f64) -> Result<DepthImage, String> {
    let (w, h) = (f.width(), f.height());
    let mut raw = Vec::with_capacity(w * h);
    for p in f {
        match p {
            PixelKind::Z16 { depth } => raw.push(*depth),
            other => return Err(format!("depth pixel is {other:?}, not Z16")),
        }
    }
    if raw.len() != w * h {
        return Err(format!("depth frame has {} pixels, not {w}x{h}", raw.len()));
    }
    Ok(DepthImage {
        width: w as u32,
        height: h as u32,
        raw,
        scale_m,
    })
}

fn color_image(f: &ColorFrame) -> Result<ColorImage, String> {
    let (w, h) = (f.width(), f.height());
    let mut rgb = Vec::with_capacity(w * h * 3);
    // realsense-rust 1.3 hands RGB8 pixels out as its `Bgr8` variant with
    // the fields named by their colour (r read at offset 0): take the
    // fields by name, whichever variant carries them.
    if f.stream_profile().format() != Rs2Format::Rgb8 {
        return Err(format!(
            "colour frame is {:?}, not RGB8",
            f.stream_profile().format()
        ));
    }
    for p in f {
        match p {
            PixelKind::Rgb8 { r, g, b } | PixelKind::Bgr8 { r, g, b } => {
                rgb.extend_from_slice(&[*r, *g, *b]);
            }
            other => return Err(format!("colour pixel is {other:?}, not RGB8")),
        }
    }
    if rgb.len() != w * h * 3 {
        return Err(format!(
            "colour frame has {} bytes, not {w}x{h}x3",
            rgb.len()
        ));
    }
    Ok(ColorImage {
        width: w as u32,
        height: h as u32,
        rgb,
    })
}

/// How a camera worker is doing.
#[derive(Debug, Clone, PartialEq)]
pub enum Health {
    /// Opening the camera (first time or after a fault).
    Starting,
    /// Streaming; what the device said, and warnings that do not stop it.
    Streaming {
        device: DeviceSummary,
        warnings: Vec<String>,
    },
    /// Failed; it is closed and opened again after `retry_in`.
    Fault {
        error: CaptureError,
        retry_in: Duration,
    },
    /// Told to stop.
    Stopped,
}

/// What a worker reports, from its thread.
#[derive(Debug)]
pub enum Report<'a> {
    /// Its health changed.
    Health(&'a Health),
    /// Its loop ran (at least every 100 ms while it lives): a heartbeat.
    Beat,
    /// It answered a request with a view.
    Delivered,
}

/// Called with everything a worker reports (camera name, report).
pub type HealthHook = Arc<dyn Fn(&str, Report<'_>) + Send + Sync>;

/// The back-off of a worker's reopen attempts.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(500),
            max: Duration::from_secs(10),
        }
    }
}

type Reply = SyncSender<Result<CameraFrame, CaptureError>>;

/// One camera on its own thread.
pub struct CameraWorker {
    name: String,
    requests: SyncSender<Reply>,
    quit: Arc<AtomicBool>,
    health: Arc<Mutex<Health>>,
    join: Option<JoinHandle<()>>,
    /// The ticker: the camera's heartbeat and the watch on its calls.
    ticker: Option<JoinHandle<()>>,
    frame_timeout: Duration,
    median_frames: u32,
    fps: u32,
}

impl CameraWorker {
    /// Start the thread `pleura-rs-<name>`; it opens the camera and keeps
    /// it open (reopening after faults) until [`CameraWorker::stop`].
    pub fn spawn(
        cfg: RealSenseConfig,
        base_from_color: [[f64; 4]; 4],
        backoff: Backoff,
        hook: Option<HealthHook>,
    ) -> Result<Self, CaptureError> {
        let name = cfg.name.clone();
        let (tx, rx) = mpsc::sync_channel::<Reply>(2);
        let quit = Arc::new(AtomicBool::new(false));
        let health = Arc::new(Mutex::new(Health::Starting));
        let (q, h) = (quit.clone(), health.clone());
        let tick_hook = hook.clone();
        let frame_timeout = Duration::from_millis(cfg.frame_timeout_ms);
        let median_frames = cfg.median_frames;
        let fps = cfg.depth.fps.min(cfg.color.fps);
        let origin = cfg.origin();
        let watch = Arc::new(CallWatch::new(Duration::from_millis(cfg.call_timeout_ms)));
        let w = watch.clone();
        let alive = Arc::new(AtomicBool::new(true));
        let guard = Alive(alive.clone());
        let join = std::thread::Builder::new()
            .name(format!("pleura-rs-{name}"))
            .spawn(move || {
                let _alive = guard;
                worker(
                    &cfg,
                    base_from_color,
                    backoff,
                    &rx,
                    &q,
                    &h,
                    hook.as_ref(),
                    &w,
                );
            })
            .map_err(|e| {
                CaptureError::camera(
                    origin.clone(),
                    &name,
                    CameraFault::Unavailable,
                    format!("no thread: {e}"),
                )
            })?;
        let ticker = {
            let (h, n, o) = (health.clone(), name.clone(), origin.clone());
            std::thread::Builder::new()
                .name(format!("pleura-rs-{name}-tick"))
                .spawn(move || ticker(&n, &o, &alive, &h, tick_hook.as_ref(), &watch))
                .map_err(|e| {
                    CaptureError::camera(
                        origin,
                        &name,
                        CameraFault::Unavailable,
                        format!("no thread: {e}"),
                    )
                })?
        };
        Ok(Self {
            name,
            requests: tx,
            quit,
            health,
            join: Some(join),
            ticker: Some(ticker),
            frame_timeout,
            median_frames,
            fps,
        })
    }

    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    #[must_use]
    pub fn health(&self) -> Health {
        self.health
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// How long a view can take: the settle-free median at the stream's
    /// rate plus the frame timeout.
    #[must_use]
    pub fn grab_budget(&self) -> Duration {
        self.frame_timeout
            + Duration::from_secs_f64(
                f64::from(self.median_frames + 1) / f64::from(self.fps.max(1)),
            )
    }

    /// Ask for one view from frames that arrive after now; the answer
    /// comes on the returned channel (bounded, one answer).
    pub fn request(&self) -> Result<Receiver<Result<CameraFrame, CaptureError>>, CaptureError> {
        let (tx, rx) = mpsc::sync_channel(1);
        match self.requests.try_send(tx) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(self.unavailable("busy with earlier requests")),
            Err(TrySendError::Disconnected(_)) => Err(self.unavailable("its task has ended")),
        }
    }

    fn unavailable(&self, why: &str) -> CaptureError {
        CaptureError::camera(
            PathBuf::from(format!("camera:{}", self.name)),
            &self.name,
            CameraFault::Unavailable,
            format!("camera {}: {why}", self.name),
        )
    }

    /// One view (request, then wait up to `timeout`).
    pub fn grab(&self, timeout: Duration) -> Result<CameraFrame, CaptureError> {
        let rx = self.request()?;
        match rx.recv_timeout(timeout) {
            Ok(r) => r,
            Err(_) => Err(self.unavailable(&format!(
                "no view within {:.1} s ({:?})",
                timeout.as_secs_f64(),
                self.health()
            ))),
        }
    }

    /// Wait until the worker streams or faults (`timeout` passed: its
    /// health then).
    #[must_use]
    pub fn wait_started(&self, timeout: Duration) -> Health {
        let end = Instant::now() + timeout;
        loop {
            let h = self.health();
            if !matches!(h, Health::Starting) || Instant::now() >= end {
                return h;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stop the thread and close the camera.
    pub fn stop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
        if let Some(t) = self.ticker.take() {
            let _ = t.join();
        }
    }
}

impl Drop for CameraWorker {
    fn drop(&mut self) {
        self.stop();
    }
}

fn set_health(h: &Mutex<Health>, hook: Option<&HealthHook>, name: &str, v: Health) {
    if let Some(f) = hook {
        f(name, Report::Health(&v));
    }
    *h.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = v;
}

/// Wait `d`, answering requests with `err` meanwhile; `false` when told
/// to quit (or nobody can ask any more).
fn wait_answering(
    d: Duration,
    rx: &Receiver<Reply>,
    quit: &AtomicBool,
    err: &CaptureError,
    beat: &dyn Fn(),
) -> bool {
    let end = Instant::now() + d;
    loop {
        beat();
        if quit.load(Ordering::SeqCst) {
            return false;
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return true;
        }
        match rx.recv_timeout(left.min(Duration::from_millis(50))) {
            Ok(reply) => {
                let _ = reply.try_send(Err(err.clone()));
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return false,
        }
    }
}

/// Cleared when the worker's thread ends, however it ends (a panic
/// included): the ticker beats only for a live worker.
struct Alive(Arc<AtomicBool>);

impl Drop for Alive {
    fn drop(&mut self) {
        self.0.store(false, Ordering::SeqCst);
    }
}

/// The camera's heartbeat every 100 ms from a thread that never calls
/// librealsense, and the watch on the worker's blocking calls: one past
/// its bound is a camera fault reported now (the daemon sees the camera
/// recovering, degraded; its watchdog is not held up), the worker reopening
/// the camera once the call returns. Ends with the worker.
fn ticker(
    name: &str,
    origin: &Path,
    alive: &AtomicBool,
    health: &Mutex<Health>,
    hook: Option<&HealthHook>,
    watch: &CallWatch,
) {
    loop {
        if !alive.load(Ordering::SeqCst) {
            return;
        }
        if let Some(h) = hook {
            h(name, Report::Beat);
        }
        if let Some((call, ran)) = watch.overdue() {
            set_health(
                health,
                hook,
                name,
                Health::Fault {
                    error: CaptureError::camera(
                        origin.to_path_buf(),
                        name,
                        CameraFault::CallTimeout,
                        format!(
                            "camera {name}: librealsense's {call} has blocked for {:.1} s, past call_timeout_ms = {} ms; the camera is reopened when it returns",
                            ran.as_secs_f64(),
                            watch.bound().as_millis()
                        ),
                    ),
                    retry_in: Duration::ZERO,
                },
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn worker(
    cfg: &RealSenseConfig,
    base_from_color: [[f64; 4]; 4],
    backoff: Backoff,
    rx: &Receiver<Reply>,
    quit: &AtomicBool,
    health: &Mutex<Health>,
    hook: Option<&HealthHook>,
    watch: &CallWatch,
) {
    let name = cfg.name.as_str();
    let frame_timeout = Duration::from_millis(cfg.frame_timeout_ms);
    let overran = |o: crate::call_watch::Overran| {
        CaptureError::camera(
            cfg.origin(),
            name,
            CameraFault::CallTimeout,
            format!(
                "camera {name}: librealsense's {} ran past call_timeout_ms = {} ms; reopening the camera",
                o.call,
                o.bound.as_millis()
            ),
        )
    };
    let mut wait = backoff.initial;
    'life: while !quit.load(Ordering::SeqCst) {
        set_health(health, hook, name, Health::Starting);
        let started = Instant::now();
        let mut cam = RealSenseCamera::new(cfg.clone(), base_from_color);
        if let Some(h) = hook {
            let (h, n) = (h.clone(), cfg.name.clone());
            cam.beat = Some(Box::new(move || h(&n, Report::Beat)));
        }
        let (opened, late) = watch.during("open", || {
            // Fault injection (tests): an open as slow as one after a reset.
            let end = Instant::now() + Duration::from_millis(cfg.fault_open_delay_ms);
            while Instant::now() < end && !quit.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(20));
            }
            cam.connect().and_then(|()| cam.activate(quit))
        });
        let opened = match late {
            Some(o) if opened.is_ok() => Err(overran(o)),
            _ => opened,
        };
        let fault = if let Err(e) = opened {
            e
        } else {
            set_health(
                health,
                hook,
                name,
                Health::Streaming {
                    device: cam.summary().cloned().unwrap_or_else(|| DeviceSummary {
                        serial: String::new(),
                        product: String::new(),
                        firmware: String::new(),
                        usb: String::new(),
                        product_line: String::new(),
                        playback: None,
                    }),
                    warnings: cam.warnings().to_vec(),
                },
            );
            let mut last_frame = Instant::now();
            loop {
                if quit.load(Ordering::SeqCst) {
                    break 'life;
                }
                match rx.try_recv() {
                    Ok(reply) => match watch.during("frame wait", || cam.grab(quit)) {
                        (_, Some(o)) => {
                            let e = overran(o);
                            let _ = reply.try_send(Err(e.clone()));
                            break e;
                        }
                        (Ok(f), None) => {
                            last_frame = Instant::now();
                            let _ = reply.try_send(Ok(f));
                            if let Some(h) = hook {
                                h(name, Report::Delivered);
                            }
                        }
                        (Err(e), None) => {
                            let _ = reply.try_send(Err(e.clone()));
                            if quit.load(Ordering::SeqCst) {
                                break 'life;
                            }
                            break e;
                        }
                    },
                    Err(TryRecvError::Disconnected) => break 'life,
                    Err(TryRecvError::Empty) => {
                        match watch.during("frame wait", || cam.idle(Duration::from_millis(50))) {
                            (_, Some(o)) => break overran(o),
                            (Ok(true), None) => last_frame = Instant::now(),
                            (Ok(false), None) if last_frame.elapsed() >= frame_timeout => {
                                break cam.timeout_fault(0);
                            }
                            (Ok(false), None) => {}
                            (Err(e), None) => break e,
                        }
                    }
                }
            }
        };
        let ((), _) = watch.during("stop", || {
            cam.shutdown();
            drop(cam);
        });
        if quit.load(Ordering::SeqCst) {
            break;
        }
        if started.elapsed() > backoff.max * 2 {
            wait = backoff.initial;
        }
        set_health(
            health,
            hook,
            name,
            Health::Fault {
                error: fault.clone(),
                retry_in: wait,
            },
        );
        let beat = || {
            if let Some(h) = hook {
                h(name, Report::Beat);
            }
        };
        if !wait_answering(wait, rx, quit, &fault, &beat) {
            break;
        }
        wait = (wait * 2).min(backoff.max);
    }
    set_health(health, hook, name, Health::Stopped);
}

/// The views of several cameras at one instant.
pub struct RealSenseSource {
    cams: Vec<(RealSenseConfig, [[f64; 4]; 4])>,
    workers: Vec<CameraWorker>,
    backoff: Backoff,
    max_skew: Duration,
    attempts: u32,
    state: SourceState,
    last_skew_ms: Option<f64>,
    hook: Option<HealthHook>,
}

impl RealSenseSource {
    /// Construct (no I/O): each camera with its `base_from_color`; views
    /// further apart than `max_skew` are taken again, up to `attempts`
    /// times.
    #[must_use]
    pub fn new(
        cams: Vec<(RealSenseConfig, [[f64; 4]; 4])>,
        backoff: Backoff,
        max_skew: Duration,
        attempts: u32,
    ) -> Self {
        Self {
            cams,
            workers: Vec::new(),
            backoff,
            max_skew,
            attempts: attempts.max(1),
            state: SourceState::Constructed,
            last_skew_ms: None,
            hook: None,
        }
    }

    /// Be told of every change of a camera's health.
    #[must_use]
    pub fn with_hook(mut self, hook: HealthHook) -> Self {
        self.hook = Some(hook);
        self
    }

    /// The spread of the last capture's views' arrival times (ms).
    #[must_use]
    pub fn last_skew_ms(&self) -> Option<f64> {
        self.last_skew_ms
    }

    /// Each camera's health.
    #[must_use]
    pub fn health(&self) -> Vec<(String, Health)> {
        self.workers
            .iter()
            .map(|w| (w.name().to_owned(), w.health()))
            .collect()
    }

    fn invalid(op: &str, state: SourceState) -> CaptureError {
        CaptureError::new(
            "",
            "",
            Problem::Invalid(format!("{op} is not allowed in state {state:?}")),
        )
    }

    /// One capture's views with their stamps and costs (within the skew
    /// bound, as [`RgbdSource::capture`] takes them).
    pub fn capture_views(&mut self) -> Result<Vec<CameraFrame>, CaptureError> {
        if self.state != SourceState::Active {
            return Err(Self::invalid("capture", self.state));
        }
        let mut last = 0.0;
        for _ in 0..self.attempts {
            let (frames, skew_ms) = self.once()?;
            last = skew_ms;
            if skew_ms <= self.max_skew.as_secs_f64() * 1e3 {
                self.last_skew_ms = Some(skew_ms);
                return Ok(frames);
            }
        }
        Err(CaptureError::camera(
            "",
            "",
            CameraFault::Skew,
            format!(
                "the views arrived {last:.1} ms apart ({} attempts), more than the {:.1} ms allowed",
                self.attempts,
                self.max_skew.as_secs_f64() * 1e3
            ),
        ))
    }

    fn once(&mut self) -> Result<(Vec<CameraFrame>, f64), CaptureError> {
        let mut pending = Vec::with_capacity(self.workers.len());
        for w in &self.workers {
            pending.push((w, w.request()?));
        }
        let mut frames = Vec::with_capacity(pending.len());
        for (w, rx) in pending {
            let f = match rx.recv_timeout(w.grab_budget() + Duration::from_secs(1)) {
                Ok(r) => r?,
                Err(_) => return Err(w.unavailable("no answer within its frame budget")),
            };
            frames.push(f);
        }
        let (lo, hi) = frames
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), f| {
                (lo.min(f.host_s), hi.max(f.host_s))
            });
        Ok((frames, (hi - lo) * 1e3))
    }
}

impl RgbdSource for RealSenseSource {
    /// Start every camera's worker and wait until each streams; the first
    /// fault ends it (the workers are stopped).
    fn connect(&mut self) -> Result<(), CaptureError> {
        if self.state != SourceState::Constructed {
            return Err(Self::invalid("connect", self.state));
        }
        if self.cams.is_empty() {
            return Err(CaptureError::new(
                "",
                "",
                Problem::Invalid("no cameras configured".into()),
            ));
        }
        for (cfg, bfc) in &self.cams {
            let w = CameraWorker::spawn(cfg.clone(), *bfc, self.backoff, self.hook.clone())?;
            self.workers.push(w);
        }
        for w in &self.workers {
            let budget = w.frame_timeout * 2 + Duration::from_secs(5);
            match w.wait_started(budget) {
                Health::Streaming { .. } => {}
                Health::Fault { error, .. } => {
                    self.shutdown()?;
                    return Err(error);
                }
                other => {
                    let e = w.unavailable(&format!(
                        "did not start within {:.1} s: {other:?}",
                        budget.as_secs_f64()
                    ));
                    self.shutdown()?;
                    return Err(e);
                }
            }
        }
        self.state = SourceState::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), CaptureError> {
        match self.state {
            SourceState::Connected | SourceState::Inactive => {
                self.state = SourceState::Active;
                Ok(())
            }
            s => Err(Self::invalid("activate", s)),
        }
    }

    fn capture(&mut self) -> Result<Capture, CaptureError> {
        let frames = self.capture_views()?;
        let skew_ms = self.last_skew_ms.unwrap_or(0.0);
        let serials: Vec<String> = frames
            .iter()
            .map(|f| f.view.meta.serial.clone().unwrap_or_else(|| "?".into()))
            .collect();
        let views: Vec<View> = frames.into_iter().map(|f| f.view).collect();
        Ok(Capture {
            dir: PathBuf::new(),
            meta: CaptureMeta {
                format: FORMAT_V1.into(),
                posture: Posture::Unknown,
                source: format!(
                    "pleura realsense: {} (views {skew_ms:.1} ms apart)",
                    serials.join(", ")
                ),
                cameras: views.iter().map(|v| v.meta.clone()).collect(),
                head_direction_in_base: None,
            },
            views,
            keypoints: None,
            truth: None,
        })
    }

    fn deactivate(&mut self) -> Result<(), CaptureError> {
        if self.state != SourceState::Active {
            return Err(Self::invalid("deactivate", self.state));
        }
        self.state = SourceState::Inactive;
        Ok(())
    }

    fn shutdown(&mut self) -> Result<(), CaptureError> {
        for w in &mut self.workers {
            w.stop();
        }
        self.workers.clear();
        self.state = SourceState::Shutdown;
        Ok(())
    }

    fn state(&self) -> SourceState {
        self.state
    }
}

impl Drop for RealSenseSource {
    fn drop(&mut self) {
        let _ = RgbdSource::shutdown(self);
    }
}
