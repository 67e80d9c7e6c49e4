//! The configuration of one RealSense camera (`[[cameras]]` in pleura's
//! TOML): which device (by serial) or which recording plays in its place,
//! its streams, preset, timeouts and the calibration that places it in
//! the cell. Pure data and validation: it builds without librealsense.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Problem};
use crate::format::validate_rigid;

/// The D400 visual presets (librealsense `rs2_rs400_visual_preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VisualPreset {
    Custom,
    Default,
    Hand,
    HighAccuracy,
    HighDensity,
    MediumDensity,
}

impl VisualPreset {
    /// The value of librealsense's `RS2_OPTION_VISUAL_PRESET` for a D400.
    #[must_use]
    pub fn option_value(self) -> f32 {
        match self {
            Self::Custom => 0.0,
            Self::Default => 1.0,
            Self::Hand => 2.0,
            Self::HighAccuracy => 3.0,
            Self::HighDensity => 4.0,
            Self::MediumDensity => 5.0,
        }
    }

    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Custom => "custom",
            Self::Default => "default",
            Self::Hand => "hand",
            Self::HighAccuracy => "high_accuracy",
            Self::HighDensity => "high_density",
            Self::MediumDensity => "medium_density",
        }
    }
}

/// One stream's mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamMode {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

/// `[[cameras]]`: one RealSense camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
// A configuration: each bool is one documented switch of the site's file.
#[allow(clippy::struct_excessive_bools)]
pub struct RealSenseConfig {
    /// The view's name in captures (`cam0`, `cam1`, ...).
    pub name: String,
    /// The device's serial number (the label on the camera; `pleura
    /// cameras` lists them). With `playback`, the recording's serial must
    /// be this one when given.
    #[serde(default)]
    pub serial: Option<String>,
    /// A librealsense recording (.bag) played in place of the device.
    #[serde(default)]
    pub playback: Option<PathBuf>,
    /// Play the recording again from the start when it ends (otherwise its
    /// end is a frame timeout: a camera fault).
    #[serde(default)]
    pub loop_playback: bool,
    /// The colour sensor frame in the robot base frame (4×4, row-major),
    /// from eye-to-hand calibration. One of this or `calibration`.
    #[serde(default)]
    pub base_from_color: Option<[[f64; 4]; 4]>,
    /// A JSON file holding `"base_from_color"` (4×4, row-major), as
    /// `pleura calibrate` writes it.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    #[serde(default = "default_depth")]
    pub depth: StreamMode,
    #[serde(default = "default_color")]
    pub color: StreamMode,
    /// Set before streaming (a live device; a recording keeps what it was
    /// recorded with).
    #[serde(default = "default_preset")]
    pub preset: VisualPreset,
    /// Deliver depth resampled onto the colour image (librealsense's align
    /// block) instead of the raw depth image with its own intrinsics.
    #[serde(default)]
    pub align_depth_to_color: bool,
    /// Frames discarded after the stream starts while auto-exposure
    /// settles (librealsense's samples drop 30).
    #[serde(default = "default_settle")]
    pub settle_frames: u32,
    /// No frame for this long is a camera fault (librealsense's own default
    /// wait is 5000 ms).
    #[serde(default = "default_frame_timeout")]
    pub frame_timeout_ms: u64,
    /// Reset the device before opening it (clears a wedged USB state), then
    /// wait up to `reset_timeout_ms` for it to enumerate again.
    #[serde(default)]
    pub hardware_reset: bool,
    #[serde(default = "default_reset_timeout")]
    pub reset_timeout_ms: u64,
    /// `RS2_OPTION_INTER_CAM_SYNC_MODE`: 0 none, 1 master, 2 slave (D415
    /// with the sync cable; docs/cameras.md).
    #[serde(default)]
    pub inter_cam_sync_mode: u8,
    /// Depth frames combined by the per-pixel temporal median (1 = off).
    #[serde(default = "default_median")]
    pub median_frames: u32,
    /// The bound on one blocking librealsense call (open, start, a frame
    /// wait, stop): past it the camera is reported faulted at once (its
    /// heartbeat comes from a ticker of its own, so the daemon's watchdog
    /// never waits on librealsense) and reopened when the call returns.
    #[serde(default = "default_call_timeout")]
    pub call_timeout_ms: u64,
    /// Fault injection for tests: every open waits this long inside the
    /// bounded call first, as an open after a USB reset can (0: none).
    #[serde(default)]
    pub fault_open_delay_ms: u64,
    /// The depth module's IR projector (`RS2_OPTION_EMITTER_ENABLED`): on,
    /// the D415's pattern gives texture to skin and drapes.
    #[serde(default = "default_true")]
    pub emitter_enabled: bool,
    /// Its power, mW (`RS2_OPTION_LASER_POWER`, 0–360; the D415's default
    /// 150).
    #[serde(default = "default_laser_power")]
    pub laser_power_mw: f32,
    /// The colour sensor lowers its frame rate to expose longer in dim
    /// light when on (`RS2_OPTION_AUTO_EXPOSURE_PRIORITY`): off keeps the
    /// colour and depth rates equal, as pairing needs.
    #[serde(default)]
    pub auto_exposure_priority: bool,
    /// Anti-flicker for the room's lights (`RS2_OPTION_POWER_LINE_FREQUENCY`,
    /// librealsense's values): 0 off, 1 50 Hz, 2 60 Hz, 3 auto.
    #[serde(default = "default_power_line")]
    pub power_line_frequency: u8,
}

/// A D415 streams depth best at 1280 × 720 (its full depth resolution);
/// the colour stream at the same mode keeps one grid for both.
fn default_depth() -> StreamMode {
    StreamMode {
        width: 1280,
        height: 720,
        fps: 30,
    }
}
fn default_true() -> bool {
    true
}
fn default_laser_power() -> f32 {
    150.0
}
fn default_power_line() -> u8 {
    3
}
fn default_color() -> StreamMode {
    default_depth()
}
fn default_preset() -> VisualPreset {
    VisualPreset::HighAccuracy
}
fn default_settle() -> u32 {
    30
}
fn default_frame_timeout() -> u64 {
    5000
}
fn default_reset_timeout() -> u64 {
    10_000
}
fn default_call_timeout() -> u64 {
    10_000
}
fn default_median() -> u32 {
    1
}

impl RealSenseConfig {
    /// A camera of `name` playing `file`, every other setting at its default.
    #[must_use]
    pub fn playback(name: &str, file: impl Into<PathBuf>) -> Self {
        Self {
            name: name.into(),
            serial: None,
            playback: Some(file.into()),
            loop_playback: false,
            base_from_color: None,
            calibration: None,
            depth: default_depth(),
            color: default_color(),
            preset: default_preset(),
            align_depth_to_color: false,
            settle_frames: default_settle(),
            frame_timeout_ms: default_frame_timeout(),
            hardware_reset: false,
            reset_timeout_ms: default_reset_timeout(),
            inter_cam_sync_mode: 0,
            median_frames: default_median(),
            call_timeout_ms: default_call_timeout(),
            fault_open_delay_ms: 0,
            emitter_enabled: true,
            laser_power_mw: default_laser_power(),
            auto_exposure_priority: false,
            power_line_frequency: default_power_line(),
        }
    }

    /// Where errors about this camera point: its recording or its serial.
    #[must_use]
    pub fn origin(&self) -> PathBuf {
        match (&self.playback, &self.serial) {
            (Some(p), _) => p.clone(),
            (None, Some(s)) => PathBuf::from(format!("realsense:{s}")),
            (None, None) => PathBuf::from("realsense:?"),
        }
    }

    /// Check every field (no I/O beyond reading `calibration`).
    pub fn validate(&self) -> Result<(), String> {
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(format!(
                "camera name {:?}: letters, digits, '_' and '-' only",
                self.name
            ));
        }
        if self.serial.is_none() && self.playback.is_none() {
            return Err(format!(
                "camera {}: give its serial, or a playback recording",
                self.name
            ));
        }
        if let Some(s) = &self.serial {
            if s.is_empty() || !s.chars().all(|c| c.is_ascii_alphanumeric()) {
                return Err(format!(
                    "camera {}: serial {s:?} is not a serial number",
                    self.name
                ));
            }
        }
        match (&self.base_from_color, &self.calibration) {
            (Some(_), Some(_)) => {
                return Err(format!(
                    "camera {}: give base_from_color or calibration, not both",
                    self.name
                ))
            }
            (None, None) => {
                return Err(format!(
                    "camera {}: no calibration (base_from_color or calibration)",
                    self.name
                ))
            }
            (Some(m), None) => validate_rigid(
                m,
                Path::new("config"),
                &format!("cameras.{}.base_from_color", self.name),
            )
            .map_err(|e| e.to_string())?,
            (None, Some(_)) => {}
        }
        for (what, m) in [("depth", self.depth), ("color", self.color)] {
            if !(16..=4096).contains(&m.width) || !(16..=4096).contains(&m.height) {
                return Err(format!(
                    "camera {}: {what} size {}x{} not in 16..4096",
                    self.name, m.width, m.height
                ));
            }
            if !(1..=90).contains(&m.fps) {
                return Err(format!(
                    "camera {}: {what} fps {} not in 1..=90",
                    self.name, m.fps
                ));
            }
        }
        // Hardware sync pairs frames one for one: both streams at one rate.
        if self.depth.fps != self.color.fps {
            return Err(format!(
                "camera {}: depth at {} fps and colour at {} fps: give both streams the same rate (views pair frame by frame)",
                self.name, self.depth.fps, self.color.fps
            ));
        }
        if !(500..=120_000).contains(&self.call_timeout_ms) {
            return Err(format!(
                "camera {}: call_timeout_ms {} not in 500..=120000",
                self.name, self.call_timeout_ms
            ));
        }
        if self.fault_open_delay_ms > 600_000 {
            return Err(format!(
                "camera {}: fault_open_delay_ms {} > 600000",
                self.name, self.fault_open_delay_ms
            ));
        }
        if self.settle_frames > 300 {
            return Err(format!(
                "camera {}: settle_frames {} > 300",
                self.name, self.settle_frames
            ));
        }
        if !(100..=60_000).contains(&self.frame_timeout_ms) {
            return Err(format!(
                "camera {}: frame_timeout_ms {} not in 100..=60000",
                self.name, self.frame_timeout_ms
            ));
        }
        if !(1000..=120_000).contains(&self.reset_timeout_ms) {
            return Err(format!(
                "camera {}: reset_timeout_ms {} not in 1000..=120000",
                self.name, self.reset_timeout_ms
            ));
        }
        if !(0.0..=360.0).contains(&self.laser_power_mw) {
            return Err(format!(
                "camera {}: laser_power_mw {} not in 0..=360",
                self.name, self.laser_power_mw
            ));
        }
        if self.power_line_frequency > 3 {
            return Err(format!(
                "camera {}: power_line_frequency {} (0 off, 1 50 Hz, 2 60 Hz, 3 auto)",
                self.name, self.power_line_frequency
            ));
        }
        if self.inter_cam_sync_mode > 2 {
            return Err(format!(
                "camera {}: inter_cam_sync_mode {} (0 none, 1 master, 2 slave)",
                self.name, self.inter_cam_sync_mode
            ));
        }
        if !(1..=15).contains(&self.median_frames) {
            return Err(format!(
                "camera {}: median_frames {} not in 1..=15",
                self.name, self.median_frames
            ));
        }
        Ok(())
    }

    /// The calibrated `base_from_color`: the inline matrix or the file's,
    /// checked rigid. `base` resolves a relative `calibration` path.
    pub fn base_from_color(&self, base: &Path) -> Result<[[f64; 4]; 4], CaptureError> {
        #[derive(Deserialize)]
        struct Calibration {
            base_from_color: [[f64; 4]; 4],
            /// The camera it was solved for (`calibrate solve`'s files).
            #[serde(default)]
            camera_serial: Option<String>,
            /// Its colour stream, `[width, height]`.
            #[serde(default)]
            stream: Option<[u32; 2]>,
        }
        if let Some(m) = self.base_from_color {
            return Ok(m);
        }
        let Some(file) = &self.calibration else {
            return Err(CaptureError::new(
                self.origin(),
                "base_from_color",
                Problem::Invalid("no calibration".into()),
            ));
        };
        let file = base.join(file);
        let text = crate::read::read_text_bounded(&file)?;
        let c: Calibration = serde_json::from_str(&text)
            .map_err(|e| CaptureError::new(&file, "", Problem::Json(e.to_string())))?;
        validate_rigid(&c.base_from_color, &file, "base_from_color")?;
        // Swapped files, a replaced camera, another mode: refused, never
        // used for the wrong camera.
        if let (Some(want), Some(solved)) = (&self.serial, &c.camera_serial) {
            if want != solved {
                return Err(CaptureError::new(
                    &file,
                    "camera_serial",
                    Problem::Invalid(format!(
                        "solved for camera {solved}, but camera {} is {want}: a swapped file or a replaced camera — calibrate it again",
                        self.name
                    )),
                ));
            }
        }
        // (A recording streams the mode it was recorded in, whatever the
        // entry says: the mode is a live device's.)
        if let Some([w, h]) = c.stream.filter(|s| *s != [0, 0] && self.playback.is_none()) {
            if (w, h) != (self.color.width, self.color.height) {
                return Err(CaptureError::new(
                    &file,
                    "stream",
                    Problem::Invalid(format!(
                        "solved at {w}x{h}, but camera {} streams colour at {}x{}: calibrate it again in this mode",
                        self.name, self.color.width, self.color.height
                    )),
                ));
            }
        }
        Ok(c.base_from_color)
    }
}

/// Check a set of cameras: each valid, names and serials distinct.
pub fn validate_cameras(cams: &[RealSenseConfig]) -> Result<(), String> {
    for (i, c) in cams.iter().enumerate() {
        c.validate()?;
        for d in &cams[..i] {
            if d.name == c.name {
                return Err(format!("two cameras are named {}", c.name));
            }
            if c.serial.is_some() && d.serial == c.serial {
                return Err(format!(
                    "cameras {} and {} have the same serial",
                    d.name, c.name
                ));
            }
            if c.playback.is_some() && d.playback == c.playback {
                return Err(format!(
                    "cameras {} and {} play the same recording",
                    d.name, c.name
                ));
            }
        }
    }
    // Hardware sync: one master drives every slave's trigger. Slaves with
    // no master wait for a trigger that never comes; two masters fight.
    let masters: Vec<&str> = cams
        .iter()
        .filter(|c| c.inter_cam_sync_mode == 1)
        .map(|c| c.name.as_str())
        .collect();
    let slaves = cams.iter().filter(|c| c.inter_cam_sync_mode == 2).count();
    if masters.len() > 1 {
        return Err(format!(
            "cameras {} are all sync masters (inter_cam_sync_mode = 1): exactly one may be",
            masters.join(", ")
        ));
    }
    if slaves > 0 && masters.is_empty() {
        return Err(
            "a camera is a sync slave (inter_cam_sync_mode = 2) but none is the master (1)".into(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const EYE: [[f64; 4]; 4] = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];

    fn cam(name: &str, serial: &str) -> RealSenseConfig {
        let mut c = RealSenseConfig::playback(name, "x.bag");
        c.playback = None;
        c.serial = Some(serial.into());
        c.base_from_color = Some(EYE);
        c
    }

    #[test]
    fn defaults_and_refusals() {
        let c: RealSenseConfig = toml_like(
            r#"{"name":"cam0","serial":"821622000000","base_from_color":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
        );
        assert_eq!(c.preset, VisualPreset::HighAccuracy);
        assert_eq!(c.settle_frames, 30);
        assert_eq!(c.frame_timeout_ms, 5000);
        assert_eq!(
            c.depth,
            StreamMode {
                width: 1280,
                height: 720,
                fps: 30
            }
        );
        assert_eq!(c.color, c.depth);
        assert!(c.emitter_enabled && !c.auto_exposure_priority);
        c.validate().expect("valid");
        let bad = |f: &dyn Fn(&mut RealSenseConfig), want: &str| {
            let mut c = cam("cam0", "821622000000");
            f(&mut c);
            let e = c.validate().expect_err(want);
            assert!(e.contains(want), "{e} lacks {want}");
        };
        bad(&|c| c.serial = None, "give its serial");
        bad(&|c| c.serial = Some("82 16".into()), "not a serial");
        bad(&|c| c.base_from_color = None, "no calibration");
        bad(&|c| c.calibration = Some("c.json".into()), "not both");
        bad(
            &|c| {
                c.base_from_color = Some([
                    [2.0, 0.0, 0.0, 0.0],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ]);
            },
            "rigid",
        );
        bad(&|c| c.inter_cam_sync_mode = 3, "inter_cam_sync_mode");
        bad(&|c| c.median_frames = 0, "median_frames");
        bad(&|c| c.frame_timeout_ms = 10, "frame_timeout_ms");
        bad(&|c| c.depth.fps = 0, "fps");
        bad(&|c| c.name = "cam 0".into(), "camera name");
        bad(&|c| c.color.fps = 15, "the same rate");
        bad(&|c| c.call_timeout_ms = 100, "call_timeout_ms");
        bad(&|c| c.laser_power_mw = 400.0, "laser_power_mw");
        bad(&|c| c.power_line_frequency = 4, "power_line_frequency");
        let sync = |modes: &[u8]| {
            let cams: Vec<RealSenseConfig> = modes
                .iter()
                .enumerate()
                .map(|(i, &m)| {
                    let mut c = cam(&format!("cam{i}"), &format!("{}", 100 + i));
                    c.inter_cam_sync_mode = m;
                    c
                })
                .collect();
            validate_cameras(&cams)
        };
        assert!(sync(&[1, 2]).is_ok());
        assert!(sync(&[0, 0]).is_ok());
        assert!(sync(&[1, 1])
            .expect_err("two masters")
            .contains("exactly one"));
        assert!(sync(&[2, 2])
            .expect_err("no master")
            .contains("none is the master"));
        assert!(validate_cameras(&[cam("a", "1"), cam("a", "2")]).is_err());
        assert!(validate_cameras(&[cam("a", "1"), cam("b", "1")]).is_err());
        assert!(validate_cameras(&[cam("a", "1"), cam("b", "2")]).is_ok());
        assert!(serde_json::from_str::<RealSenseConfig>(
            r#"{"name":"a","serial":"1","sereal":"2"}"#
        )
        .is_err());
    }

    fn toml_like(s: &str) -> RealSenseConfig {
        serde_json::from_str(s).expect("parses")
    }

    #[test]
    fn the_calibration_file_is_read_and_checked() {
        let dir = std::env::temp_dir().join(format!("pleura-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(
            dir.join("ok.json"),
            r#"{"base_from_color": [[1,0,0,0.5],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
        )
        .expect("write");
        std::fs::write(
            dir.join("bad.json"),
            r#"{"base_from_color": [[1,0,0,0.5],[0,1,0,0],[0,0,3,0],[0,0,0,1]]}"#,
        )
        .expect("write");
        let mut c = cam("cam0", "1");
        c.base_from_color = None;
        c.calibration = Some("ok.json".into());
        assert!((c.base_from_color(&dir).expect("reads")[0][3] - 0.5).abs() < 1e-12);
        c.calibration = Some("bad.json".into());
        assert!(c.base_from_color(&dir).is_err());
        c.calibration = Some("missing.json".into());
        assert!(c.base_from_color(&dir).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[cfg(test)]
mod calibration_file_tests {
    use super::*;

    /// A calibration file names the camera and the mode it was solved for:
    /// another camera's (swapped files, a replaced D415) or another mode's
    /// is refused, never used.
    #[test]
    fn a_calibration_for_another_camera_or_mode_is_refused() {
        let dir = std::env::temp_dir().join(format!("pleura-calfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let m = "[[1,0,0,0.1],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]";
        let write = |name: &str, extra: &str| {
            std::fs::write(
                dir.join(name),
                format!(r#"{{"base_from_color": {m}{extra}}}"#),
            )
            .expect("write");
        };
        // A live device (a recording streams its own mode).
        let mut cam = RealSenseConfig::playback("cam0", "x.bag");
        cam.playback = None;
        cam.serial = Some("821622000001".into());
        let (w, h) = (cam.color.width, cam.color.height);
        write(
            "ok.json",
            &format!(r#", "camera_serial": "821622000001", "stream": [{w}, {h}]"#),
        );
        write(
            "other.json",
            &format!(r#", "camera_serial": "821622000002", "stream": [{w}, {h}]"#),
        );
        write(
            "mode.json",
            &format!(
                r#", "camera_serial": "821622000001", "stream": [{}, {h}]"#,
                w + 1
            ),
        );
        write("old.json", "");
        for (file, refused) in [
            ("ok.json", None),
            ("old.json", None),
            ("other.json", Some("solved for camera 821622000002")),
            ("mode.json", Some("calibrate it again in this mode")),
        ] {
            cam.calibration = Some(file.into());
            let r = cam.base_from_color(&dir);
            match refused {
                None => assert!((r.expect(file)[0][3] - 0.1).abs() < 1e-12),
                Some(why) => {
                    let e = r.expect_err(file).to_string();
                    assert!(e.contains(why), "{file}: {e}");
                }
            }
        }
        // A recording plays its own mode: the file's mode is not checked.
        cam.playback = Some("x.bag".into());
        cam.calibration = Some("mode.json".into());
        assert!(cam.base_from_color(&dir).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
