//! Typed configuration (`config/pleura.toml`), validated before anything
//! else runs. Every field has a documented default; invalid values are
//! rejected, never clamped.

use serde::{Deserialize, Serialize};

use crate::method::{Gates, LocalizeOptions, Mode, RatioSet, SurfaceOptions};

/// Parse TOML into `T` strictly: no coercion (a string is not a bool, a
/// float is not an integer), unknown keys refused where `T` says so; the
/// message names the line, the column and the key.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    toml::from_str(text).map_err(|e| e.to_string())
}

/// `[localize]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizeConfig {
    /// `default` (pleura's method) or `paper` (the published method).
    pub mode: Mode,
    /// Ratios file (JSON or TOML: `T1 = [r1, r2]` …); empty = the reference's defaults.
    pub ratios_file: String,
    /// Default mode: a target-model file (`pleura fit --model-kind linear`);
    /// empty = the ratios. Paper mode does not read it.
    pub target_model_file: String,
    /// Worker threads; 0 = one per core.
    pub threads: usize,
    pub gates: Gates,
    pub surface: SurfaceOptions,
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Default,
            ratios_file: String::new(),
            target_model_file: String::new(),
            threads: 0,
            gates: Gates::default(),
            surface: SurfaceOptions::default(),
        }
    }
}

/// `[pose]`: the pose models and how they run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseConfig {
    /// The model `localize --keypoints model` and `pleura pose` use.
    pub model: String,
    /// A single-stage (`decoder = "yolo"`) model whose person box replaces
    /// the depth box for the pose model; empty = the box from depth.
    pub detector: String,
    /// Where model files are; empty = `$PLEURA_MODEL_DIR`, else
    /// `$XDG_CACHE_HOME/pleura/models`, else `~/.cache/pleura/models`.
    pub model_dir: String,
    /// `libonnxruntime.so.1.*`; empty = the one `<model_dir>/manifest.json` names.
    pub onnxruntime: String,
    /// `cpu` or `cuda` (falls back to CPU, loudly, when CUDA is not there).
    pub provider: pleura_pose::spec::Provider,
    pub cuda_device: i32,
    /// Intra-op threads per model.
    pub threads: usize,
    /// Both shoulders must be seen with this confidence.
    pub min_shoulder_confidence: f64,
    /// The most one estimate may take, a full queue included (s); then it
    /// fails with a timeout instead of waiting for ever.
    pub timeout_s: f64,
    pub models: Vec<pleura_pose::spec::ModelSpec>,
}

impl Default for PoseConfig {
    fn default() -> Self {
        Self {
            model: "blazepose-heavy".into(),
            detector: String::new(),
            model_dir: String::new(),
            onnxruntime: String::new(),
            provider: pleura_pose::spec::Provider::Cpu,
            cuda_device: 0,
            threads: 2,
            min_shoulder_confidence: 0.3,
            timeout_s: 10.0,
            models: vec![
                pleura_pose::spec::ModelSpec::blazepose("blazepose-heavy", "blazepose_heavy.onnx"),
                pleura_pose::spec::ModelSpec::blazepose("blazepose-full", "blazepose_full.onnx"),
            ],
        }
    }
}

impl PoseConfig {
    /// [`PoseConfig::timeout_s`] as a duration.
    #[must_use]
    pub fn timeout(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(self.timeout_s)
    }

    /// Check names, models and numbers.
    pub fn validate(&self) -> Result<(), String> {
        let mut names = std::collections::BTreeSet::new();
        for m in &self.models {
            m.validate().map_err(|e| e.to_string())?;
            if !names.insert(m.name.as_str()) {
                return Err(format!("model name {:?} appears twice", m.name));
            }
        }
        if !names.contains(self.model.as_str()) {
            return Err(format!(
                "pose.model = {:?} is not among [[pose.models]]",
                self.model
            ));
        }
        if !self.detector.is_empty()
            && !self
                .models
                .iter()
                .any(|m| m.name == self.detector && m.decoder == pleura_pose::spec::Decoder::Yolo)
        {
            return Err(format!(
                "pose.detector = {:?} must name a [[pose.models]] entry with decoder = \"yolo\"",
                self.detector
            ));
        }
        if !(1..=64).contains(&self.threads) {
            return Err(format!("pose.threads = {} not in [1, 64]", self.threads));
        }
        if !(0.0..=1.0).contains(&self.min_shoulder_confidence) {
            return Err("pose.min_shoulder_confidence must be in [0, 1]".into());
        }
        if !(0.1..=600.0).contains(&self.timeout_s) {
            return Err(format!(
                "pose.timeout_s = {} not in [0.1, 600] s",
                self.timeout_s
            ));
        }
        Ok(())
    }
}

/// `[cell]`: how the cell is set up around the patient.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CellConfig {
    /// Where the patient's head lies on the bed, robot base frame (feet →
    /// head); empty = unknown. The strongest evidence of laterality, and
    /// the pose model's crop orientation.
    pub head_direction_in_base: Vec<f64>,
}

impl CellConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.head_direction_in_base.is_empty()
            || (self.head_direction_in_base.len() == 3
                && self.head_direction_in_base.iter().any(|v| *v != 0.0)
                && self.head_direction_in_base.iter().all(|v| v.is_finite())))
        {
            return Err("cell.head_direction_in_base must be empty or a non-zero [x, y, z]".into());
        }
        Ok(())
    }

    /// The configured head direction, if any.
    #[must_use]
    pub fn head_direction(&self) -> Option<nalgebra::Vector3<f64>> {
        (self.head_direction_in_base.len() == 3).then(|| {
            nalgebra::Vector3::new(
                self.head_direction_in_base[0],
                self.head_direction_in_base[1],
                self.head_direction_in_base[2],
            )
        })
    }

    /// Give a scene the cell's head direction when its capture has none; a
    /// warning when both are known and disagree (by more than 30°): the
    /// capture's own record is kept.
    pub fn apply(&self, scene: &mut crate::scene::Scene) -> Option<String> {
        let cfg = self.head_direction()?;
        match scene.head_direction_in_base {
            None => {
                scene.head_direction_in_base = Some(cfg);
                None
            }
            Some(h) => {
                let c = h.normalize().dot(&cfg.normalize());
                (c < 30f64.to_radians().cos()).then(|| {
                    format!(
                        "the capture records the head towards {:?}, [cell] says {:?}: the capture's is used",
                        [h.x, h.y, h.z],
                        self.head_direction_in_base
                    )
                })
            }
        }
    }
}

/// `[motion]`: the safety envelope and the approach to a target.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    pub envelope: crate::motion::envelope::EnvelopeConfig,
    pub approach: crate::motion::plan::ApproachConfig,
    pub park: crate::motion::plan::ParkConfig,
}

/// Which arm driver the daemon runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RobotDriver {
    /// The in-process simulator.
    Sim,
    /// The `UR3e` through `ur_rtde` (a build with the `ur-rtde` feature).
    UrRtde,
    /// A replay cell's arm: the fake UR controller started in-process on
    /// `[robot.ur_rtde] host` (loopback only), driven through the real
    /// `ur_rtde` in a build with the `ur-rtde` feature; the in-process
    /// simulator otherwise. `[robot.sim]` gives both the start pose and the
    /// fault plan.
    FakeUr,
}

/// `[robot]`: the arm driver and the checks every driver applies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    pub driver: RobotDriver,
    /// Start-pose and arrival tolerances, rest speed, start timeout, STOP
    /// deceleration.
    pub checks: pleura_robot::checks::MotionChecks,
    pub sim: pleura_robot::sim::SimConfig,
    pub ur_rtde: pleura_robot::UrRtdeConfig,
    /// What the tool carries: given to the controller at every activation
    /// (`ur_rtde`'s `setPayload`), so its force readings are the contact's.
    pub payload: pleura_robot::Payload,
    /// Where the arm's lock lives (one file per controller address: the
    /// daemon and `calibrate run` each hold it while they drive the arm).
    /// Empty: systemd's `$RUNTIME_DIRECTORY`, else `/run/pleura` (made if
    /// it can be), else `pleura` in the temporary directory.
    pub lock_dir: String,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            driver: RobotDriver::Sim,
            checks: pleura_robot::checks::MotionChecks::default(),
            sim: pleura_robot::sim::SimConfig::default(),
            ur_rtde: pleura_robot::UrRtdeConfig::default(),
            payload: pleura_robot::Payload::default(),
            lock_dir: String::new(),
        }
    }
}

impl RobotConfig {
    /// Check every section; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        self.checks
            .validate()
            .map_err(|e| format!("[robot.checks] {e}"))?;
        self.sim
            .validate()
            .map_err(|e| format!("[robot.sim] {e}"))?;
        self.ur_rtde
            .validate()
            .map_err(|e| format!("[robot.ur_rtde] {e}"))?;
        self.payload
            .validate()
            .map_err(|e| format!("[robot.payload] {e}"))
    }
}

/// `[server]`: the operator protocol's TCP listener (docs/protocol.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Where the daemon listens; a non-loopback address needs `token`.
    pub listen: String,
    /// Every request must carry `"token": "<this>"` when not empty
    /// (required when `listen` is not a loopback address).
    pub token: String,
    /// Clients connected at once; more are told so and closed.
    pub max_clients: usize,
    /// Longest request line (bytes); a longer one is an error, the
    /// connection stays.
    pub max_line_bytes: usize,
    /// Requests per second per client (STOP is never limited).
    pub max_requests_per_s: f64,
    /// The operator's page (HTTP, docs/page.md); empty: no page. The same
    /// token rule as `listen`: a non-loopback address needs `token`.
    pub http_listen: String,
    /// Pages streaming events at once; more are refused (503).
    pub max_pages: usize,
    /// A TCP client that sends no request for this long, with none
    /// awaiting its reply, is closed (s): idle connections cannot hold
    /// every client slot.
    pub idle_timeout_s: f64,
    /// HTTP connections to the page at once; more wait in the listen
    /// backlog (each request's headers must come within 10 s).
    pub max_http_connections: usize,
    /// Other `Host` names the page answers to (`name:port`), besides its
    /// own listen address and `localhost` at its port: a request naming
    /// any other host is refused (DNS rebinding).
    pub http_hosts: Vec<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:7878".into(),
            token: String::new(),
            max_clients: 8,
            max_line_bytes: 65_536,
            max_requests_per_s: 20.0,
            http_listen: "127.0.0.1:7879".into(),
            max_pages: 32,
            idle_timeout_s: 300.0,
            max_http_connections: 64,
            http_hosts: Vec::new(),
        }
    }
}

impl ServerConfig {
    /// The listen address, checked.
    pub fn listen_addr(&self) -> Result<std::net::SocketAddr, String> {
        self.listen
            .parse()
            .map_err(|e| format!("listen = {:?}: {e} (an IP address and a port)", self.listen))
    }

    /// The page's address, checked; `None` when the page is off.
    pub fn http_addr(&self) -> Result<Option<std::net::SocketAddr>, String> {
        if self.http_listen.is_empty() {
            return Ok(None);
        }
        self.http_listen.parse().map(Some).map_err(|e| {
            format!(
                "http_listen = {:?}: {e} (an IP address and a port, or empty)",
                self.http_listen
            )
        })
    }

    pub fn validate(&self) -> Result<(), String> {
        let addr = self.listen_addr()?;
        if !addr.ip().is_loopback() && self.token.len() < 16 {
            return Err(format!(
                "listen = {:?} is not a loopback address: token must be set (16 characters or more)",
                self.listen
            ));
        }
        if let Some(h) = self.http_addr()? {
            if !h.ip().is_loopback() && self.token.len() < 16 {
                return Err(format!(
                    "http_listen = {:?} is not a loopback address: token must be set (16 characters or more)",
                    self.http_listen
                ));
            }
        }
        if !(1..=256).contains(&self.max_pages) {
            return Err(format!("max_pages = {} not in [1, 256]", self.max_pages));
        }
        if !self.token.is_empty() && self.token.len() < 16 {
            return Err("token must be 16 characters or more".into());
        }
        if !(1..=64).contains(&self.max_clients) {
            return Err(format!("max_clients = {} not in [1, 64]", self.max_clients));
        }
        if !(256..=1 << 20).contains(&self.max_line_bytes) {
            return Err(format!(
                "max_line_bytes = {} not in [256, 1048576]",
                self.max_line_bytes
            ));
        }
        if !(1.0..=1000.0).contains(&self.max_requests_per_s) {
            return Err(format!(
                "max_requests_per_s = {} not in [1, 1000]",
                self.max_requests_per_s
            ));
        }
        if !(1.0..=86_400.0).contains(&self.idle_timeout_s) {
            return Err(format!(
                "idle_timeout_s = {} not in [1, 86400]",
                self.idle_timeout_s
            ));
        }
        if !(4..=1024).contains(&self.max_http_connections) {
            return Err(format!(
                "max_http_connections = {} not in [4, 1024]",
                self.max_http_connections
            ));
        }
        if self.max_http_connections <= self.max_pages {
            return Err(format!(
                "max_http_connections = {} must exceed max_pages = {}: streaming pages would leave no connection for their commands",
                self.max_http_connections, self.max_pages
            ));
        }
        for h in &self.http_hosts {
            let ok = h.rsplit_once(':').is_some_and(|(name, port)| {
                !name.is_empty()
                    && port.parse::<u16>().is_ok_and(|p| p > 0)
                    && name
                        .bytes()
                        .all(|b| b.is_ascii_alphanumeric() || b"-.[]:".contains(&b))
            });
            if !ok {
                return Err(format!(
                    "http_hosts: {h:?} is not name:port (the Host a browser sends)"
                ));
            }
        }
        if let Some(h) = self.http_addr()? {
            if h.ip().is_unspecified() && self.http_hosts.is_empty() {
                return Err(format!(
                    "http_listen = {:?} listens on every address: http_hosts must name the ones the page is reached by",
                    self.http_listen
                ));
            }
        }
        Ok(())
    }
}

/// Where the daemon's 2D keypoints come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeypointSourceConfig {
    /// The capture's `keypoints.json` (replay).
    File,
    /// `pose.model` on each view.
    Model,
}

/// `[daemon]`: the bedside service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// Replay: the capture folder that stands in for the cameras, per
    /// posture (relative to the working directory); empty = that posture
    /// cannot be captured.
    pub replay_front: String,
    pub replay_side: String,
    pub keypoints: KeypointSourceConfig,
    /// The patient may have moved this much around a target since the
    /// localization before an approach is refused (m).
    pub max_displacement_m: f64,
    /// A capture that takes longer is a camera fault (s).
    pub capture_timeout_s: f64,
    /// A localization (pose + targets) that takes longer fails (s).
    pub localize_timeout_s: f64,
    /// On shutdown, the arm has this long to come to rest (s).
    pub shutdown_grace_s: f64,
    /// The replay cameras stream their recorded frame at this rate (Hz).
    pub camera_fps: f64,
    /// `[[cameras]]`: views further apart in time than this are taken
    /// again (three tries), then the capture fails (ms). Free-running
    /// cameras are up to one frame period apart; hardware sync makes it
    /// well under a millisecond (docs/cameras.md).
    pub max_camera_skew_ms: f64,
    /// A failed camera or pose task is restarted after this wait, doubled
    /// after each failure up to `restart_backoff_max_s` (s).
    pub restart_backoff_s: f64,
    pub restart_backoff_max_s: f64,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            replay_front: "sim-fixtures/torso-01".into(),
            replay_side: String::new(),
            keypoints: KeypointSourceConfig::File,
            max_displacement_m: 0.010,
            capture_timeout_s: 5.0,
            localize_timeout_s: 30.0,
            shutdown_grace_s: 10.0,
            camera_fps: 30.0,
            max_camera_skew_ms: 50.0,
            restart_backoff_s: 0.5,
            restart_backoff_max_s: 10.0,
        }
    }
}

impl DaemonConfig {
    pub fn validate(&self) -> Result<(), String> {
        let ranges = [
            ("max_displacement_m", self.max_displacement_m, 0.001, 0.05),
            ("capture_timeout_s", self.capture_timeout_s, 0.1, 60.0),
            ("localize_timeout_s", self.localize_timeout_s, 1.0, 600.0),
            ("shutdown_grace_s", self.shutdown_grace_s, 1.0, 120.0),
            ("camera_fps", self.camera_fps, 1.0, 90.0),
            ("max_camera_skew_ms", self.max_camera_skew_ms, 0.1, 1000.0),
            ("restart_backoff_s", self.restart_backoff_s, 0.05, 60.0),
            (
                "restart_backoff_max_s",
                self.restart_backoff_max_s,
                0.05,
                600.0,
            ),
        ];
        for (key, v, lo, hi) in ranges {
            if !(lo..=hi).contains(&v) {
                return Err(format!("{key} = {v} not in [{lo}, {hi}]"));
            }
        }
        if self.restart_backoff_max_s < self.restart_backoff_s {
            return Err(format!(
                "restart_backoff_max_s = {} is below restart_backoff_s = {}",
                self.restart_backoff_max_s, self.restart_backoff_s
            ));
        }
        Ok(())
    }
}

/// `[journal]`: the daemon's record of every session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JournalConfig {
    /// The `SQLite` database (relative to the working directory; the unit
    /// runs in /var/lib/pleura). Localizations' frames go beside it, in
    /// `<path>.captures/<localization id>/` (`pleura-capture/1`).
    pub path: String,
    /// Write each localization's frames (a recorded session then replays
    /// through `pleura localize` unchanged).
    pub write_captures: bool,
    /// The database may grow to this size (MiB); past it every write fails
    /// and the daemon stops the arm and refuses requests (frames, written
    /// beside it, are not counted). Retention keeps it well below.
    pub max_size_mb: f64,
    /// Retention (docs/session.md "Retention"): whole sessions, records and
    /// frames, older than this (days since they ended) are pruned.
    pub keep_sessions_days: f64,
    /// Localizations' frames older than this (days) are deleted, their
    /// records kept.
    pub keep_frames_days: f64,
    /// The frames beside the database are kept under this (MiB): the
    /// oldest go first.
    pub max_frames_mb: f64,
    /// The database's used pages are kept under this (MiB) by pruning the
    /// oldest whole sessions; below `max_size_mb`.
    pub keep_db_mb: f64,
    /// Prune only sessions that `pleura journal export` has exported.
    pub export_before_prune: bool,
    /// Pruning runs at start and then this often (s).
    pub prune_every_s: f64,
    /// Free space on the journal's file system below this (MiB): a warning
    /// in `STATUS=`, `status` and the page.
    pub warn_free_mb: f64,
    /// ... below this (MiB): every request but STOP, HALT and retract refused
    /// (`disk_low`) until pruning or the site frees space — long before
    /// a full disk would fail a write and stop the arm.
    pub min_free_mb: f64,
}

impl Default for JournalConfig {
    fn default() -> Self {
        Self {
            path: "pleura-journal.sqlite3".into(),
            write_captures: true,
            max_size_mb: 4096.0,
            keep_sessions_days: 365.0,
            keep_frames_days: 90.0,
            max_frames_mb: 20480.0,
            keep_db_mb: 2048.0,
            export_before_prune: false,
            prune_every_s: 3600.0,
            warn_free_mb: 4096.0,
            min_free_mb: 1024.0,
        }
    }
}

impl JournalConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.path.trim().is_empty() {
            return Err("path must not be empty".into());
        }
        if !(0.01..=1_048_576.0).contains(&self.max_size_mb) {
            return Err(format!(
                "max_size_mb = {} not in [0.01, 1048576]",
                self.max_size_mb
            ));
        }
        let ranges = [
            ("keep_sessions_days", self.keep_sessions_days, 0.0, 36_500.0),
            ("keep_frames_days", self.keep_frames_days, 0.0, 36_500.0),
            ("max_frames_mb", self.max_frames_mb, 0.0, 16_777_216.0),
            ("keep_db_mb", self.keep_db_mb, 0.0, 1_048_576.0),
            ("prune_every_s", self.prune_every_s, 1.0, 604_800.0),
            ("warn_free_mb", self.warn_free_mb, 0.0, 16_777_216.0),
            ("min_free_mb", self.min_free_mb, 0.0, 16_777_216.0),
        ];
        for (key, v, lo, hi) in ranges {
            if !(lo..=hi).contains(&v) {
                return Err(format!("{key} = {v} not in [{lo}, {hi}]"));
            }
        }
        if self.keep_db_mb >= self.max_size_mb {
            return Err(format!(
                "keep_db_mb = {} must be below max_size_mb = {} (pruning keeps the database under the hard limit)",
                self.keep_db_mb, self.max_size_mb
            ));
        }
        if self.min_free_mb > self.warn_free_mb {
            return Err(format!(
                "min_free_mb = {} above warn_free_mb = {}: the warning comes first",
                self.min_free_mb, self.warn_free_mb
            ));
        }
        Ok(())
    }
}

/// `[calibration]`: the tag on the gripper and how to plan its poses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    pub family: crate::calib::tag::Family,
    pub id: u32,
    /// The side of the tag's border square (m).
    pub size_m: f64,
    /// The tag's nominal mounting on the flange (4×4, row-major): used to
    /// plan poses only; the calibration solves for it.
    pub gripper_from_tag: [[f64; 4]; 4],
    pub samples: u32,
    pub tilt_deg: f64,
    pub min_distance_m: f64,
    pub max_distance_m: f64,
    /// The floor the tag and its bracket stay above, base frame z (m): the
    /// stretcher's top plus a margin. Every planned pose keeps the lowest
    /// point the tag assembly can reach (the gripper's height less the
    /// farthest tag corner's distance from the flange, whatever the
    /// orientation) above it; the legs between poses never go lower than
    /// their ends, so every swept path stays above it too.
    pub floor_z_m: f64,
    /// A solved calibration is refused past these (written only as
    /// `calibration.rejected.json`, exit 3). Measured on rendered data:
    /// 0.07 px / 0.15 mm without noise, 1.3 px / 3.7 mm with 1 px of corner
    /// noise; a tag size off by 1.2× gives 8.8 px, by 1.8× 25 px.
    pub max_reprojection_px: f64,
    pub max_loo_translation_mm: f64,
    /// A detection below this AprilTag decision margin is refused (glare,
    /// blur, a tag at the edge of view): skipped, named. Rendered tags
    /// score 195–210.
    pub min_decision_margin: f64,
    /// A detection whose code needed more corrected bits than this is
    /// refused (0: only exact codes).
    pub max_bits_corrected: u32,
    /// The tag's size checked against depth: the median over the samples
    /// of (the tag's distance by its pose from the corners) / (its
    /// distance in the depth image at its centre) must be within this of
    /// 1 — a size off by 1.8× (a tagStandard41h12's printed edge measured
    /// for its border square) cannot pass.
    pub max_tag_depth_error: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            family: crate::calib::tag::Family::TagStandard41h12,
            id: 0,
            size_m: 0.072,
            gripper_from_tag: [
                [1.0, 0.0, 0.0, 0.06],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
            samples: 30,
            tilt_deg: 35.0,
            min_distance_m: 0.30,
            max_distance_m: 0.70,
            floor_z_m: -0.10,
            max_reprojection_px: 1.5,
            max_loo_translation_mm: 5.0,
            min_decision_margin: 50.0,
            max_bits_corrected: 0,
            max_tag_depth_error: 0.10,
        }
    }
}

impl CalibrationConfig {
    /// The tag as the detector and the renderer take it.
    #[must_use]
    pub fn tag(&self) -> crate::calib::tag::TagSpec {
        crate::calib::tag::TagSpec {
            family: self.family,
            id: self.id,
            size_m: self.size_m,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.tag().validate()?;
        pleura_camera::format::validate_rigid(
            &self.gripper_from_tag,
            std::path::Path::new("config"),
            "calibration.gripper_from_tag",
        )
        .map_err(|e| e.to_string())?;
        if !(3..=200).contains(&self.samples) {
            return Err(format!("samples = {} not in 3..=200", self.samples));
        }
        let ranges = [
            ("tilt_deg", self.tilt_deg, 0.0, 80.0),
            ("min_distance_m", self.min_distance_m, 0.1, 3.0),
            ("max_distance_m", self.max_distance_m, 0.1, 3.0),
            ("max_reprojection_px", self.max_reprojection_px, 0.05, 20.0),
            (
                "max_loo_translation_mm",
                self.max_loo_translation_mm,
                0.05,
                100.0,
            ),
            ("min_decision_margin", self.min_decision_margin, 0.0, 1000.0),
            ("max_tag_depth_error", self.max_tag_depth_error, 0.01, 0.5),
        ];
        for (key, v, lo, hi) in ranges {
            if !(lo..=hi).contains(&v) {
                return Err(format!("{key} = {v} not in [{lo}, {hi}]"));
            }
        }
        if self.max_bits_corrected > 1 {
            return Err(format!(
                "max_bits_corrected = {} not in 0..=1 (the detector corrects at most 1)",
                self.max_bits_corrected
            ));
        }
        if self.max_distance_m <= self.min_distance_m {
            return Err("max_distance_m must exceed min_distance_m".into());
        }
        if !(-1.0..=1.0).contains(&self.floor_z_m) {
            return Err(format!("floor_z_m = {} not in [-1, 1]", self.floor_z_m));
        }
        Ok(())
    }

    /// How far below the flange the tag assembly can reach, in any
    /// orientation (m): the farthest tag corner's distance from the flange.
    #[must_use]
    pub fn tag_reach_m(&self) -> f64 {
        let t = &self.gripper_from_tag;
        let offset = (t[0][3] * t[0][3] + t[1][3] * t[1][3] + t[2][3] * t[2][3]).sqrt();
        offset + self.size_m * std::f64::consts::FRAC_1_SQRT_2
    }
}

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PleuraConfig {
    pub localize: LocalizeConfig,
    /// `pleura synth`: synthetic subjects, cell and sensor models.
    pub synth: crate::synth::SynthConfig,
    /// Pose inference.
    pub pose: PoseConfig,
    /// The cell around the patient.
    pub cell: CellConfig,
    /// Motion safety.
    pub motion: MotionConfig,
    /// The arm.
    pub robot: RobotConfig,
    /// The operator protocol's listener.
    pub server: ServerConfig,
    /// The bedside service.
    pub daemon: DaemonConfig,
    /// The daemon's journal.
    pub journal: JournalConfig,
    /// Eye-to-hand calibration (`pleura calibrate`).
    pub calibration: CalibrationConfig,
    /// `[[cameras]]`: the RealSense cameras (by serial, or recordings
    /// played in their place; docs/cameras.md). Empty: the daemon's
    /// cameras are the replay captures of `[daemon]`.
    pub cameras: Vec<pleura_camera::RealSenseConfig>,
}

/// The prefix of an environment override: `PLEURA__SECTION__KEY=value`
/// (double underscores; `PLEURA_LOG` and the like are not overrides).
pub const ENV_PREFIX: &str = "PLEURA__";

/// Apply environment overrides to a parsed site file. `PLEURA__A__B__KEY`
/// sets `[a.b] key`; the value is read as a TOML value (`4`, `0.5`, `true`,
/// `[1.0, 2.0]`, `"text"`), or as a string when it is not one — so `yes`
/// reaches a boolean key as a string and is refused there, never coerced.
pub fn apply_env_overrides(
    table: &mut toml::Table,
    env: &[(String, String)],
) -> Result<(), String> {
    for (name, raw) in env {
        let Some(rest) = name.strip_prefix(ENV_PREFIX) else {
            continue;
        };
        let path: Vec<String> = rest.split("__").map(str::to_lowercase).collect();
        if path.iter().any(String::is_empty) {
            return Err(format!("{name}: an empty key (PLEURA__SECTION__KEY)"));
        }
        let value = format!("v = {raw}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.clone()));
        let (key, tables) = path.split_last().expect("non-empty");
        let mut t = &mut *table;
        for (i, p) in tables.iter().enumerate() {
            let entry = t
                .entry(p.clone())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = entry
                .as_table_mut()
                .ok_or_else(|| format!("{name}: [{}] is not a table", tables[..=i].join(".")))?;
        }
        t.insert(key.clone(), value);
    }
    Ok(())
}

impl PleuraConfig {
    /// The layers in order: the defaults, the site file (`text`, may be
    /// empty), the environment's `PLEURA__…` overrides; then the whole is
    /// validated. A bad override's error names the variable.
    pub fn from_layers(text: &str, env: &[(String, String)]) -> Result<Self, String> {
        let overridden: Vec<&str> = env
            .iter()
            .filter(|(k, _)| k.starts_with(ENV_PREFIX))
            .map(|(k, _)| k.as_str())
            .collect();
        if overridden.is_empty() {
            // The file alone: its own line numbers in the errors.
            return Self::from_toml(text);
        }
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| e.to_string())?;
        apply_env_overrides(&mut table, env)?;
        let merged = toml::to_string(&table).map_err(|e| e.to_string())?;
        Self::from_toml(&merged)
            .map_err(|e| format!("{e} (with the environment's {})", overridden.join(", ")))
    }

    /// Parse TOML text and validate it.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let cfg: Self = parse_toml(text)?;
        cfg.options(RatioSet::REFERENCE_DEFAULT, None)?;
        cfg.synth.validate().map_err(|e| format!("[synth]: {e}"))?;
        cfg.pose.validate().map_err(|e| format!("[pose]: {e}"))?;
        cfg.cell.validate().map_err(|e| format!("[cell]: {e}"))?;
        cfg.motion
            .envelope
            .validate()
            .map_err(|e| format!("[motion.envelope]: {e}"))?;
        cfg.motion
            .approach
            .validate()
            .map_err(|e| format!("[motion.approach]: {e}"))?;
        cfg.motion
            .park
            .validate()
            .map_err(|e| format!("[motion.park]: {e}"))?;
        if cfg.motion.approach.contact_force_n > cfg.motion.envelope.max_contact_force_n {
            return Err(format!(
                "[motion.approach] contact_force_n = {} exceeds [motion.envelope] max_contact_force_n = {}",
                cfg.motion.approach.contact_force_n, cfg.motion.envelope.max_contact_force_n
            ));
        }
        cfg.robot.validate()?;
        cfg.server.validate().map_err(|e| format!("[server] {e}"))?;
        cfg.daemon.validate().map_err(|e| format!("[daemon] {e}"))?;
        cfg.journal
            .validate()
            .map_err(|e| format!("[journal] {e}"))?;
        cfg.calibration
            .validate()
            .map_err(|e| format!("[calibration] {e}"))?;
        pleura_camera::config::validate_cameras(&cfg.cameras)
            .map_err(|e| format!("[[cameras]]: {e}"))?;
        Ok(cfg)
    }

    /// Localization options from this config, the given ratios and the
    /// target model (if any).
    pub fn options(
        &self,
        ratios: RatioSet,
        linear: Option<crate::method::LinearModel>,
    ) -> Result<LocalizeOptions, String> {
        let mut o = LocalizeOptions::new(self.localize.mode);
        o.ratios = ratios;
        o.linear = linear;
        o.gates = self.localize.gates;
        o.surface = self.localize.surface;
        if self.localize.threads > 0 {
            o.threads = self.localize.threads;
        }
        o.validate()?;
        Ok(o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses() {
        let text = include_str!("../config/pleura.toml");
        let cfg = PleuraConfig::from_toml(text).expect("valid");
        assert_eq!(cfg.localize.mode, Mode::Default);
        // The shipped file documents the defaults: every value equal.
        assert_eq!(cfg, PleuraConfig::default());
    }

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
            .collect()
    }

    #[test]
    fn environment_overrides_layer_over_the_site_file_strictly() {
        let site = "[pose]\nthreads = 3\n[server]\nmax_clients = 4\n";
        let cfg = PleuraConfig::from_layers(
            site,
            &env(&[
                ("PLEURA__POSE__THREADS", "4"),
                ("PLEURA__LOCALIZE__SURFACE__USE_ROI", "false"),
                ("PLEURA__SERVER__LISTEN", "127.0.0.1:9000"),
                ("PLEURA__CELL__HEAD_DIRECTION_IN_BASE", "[-1.0, 0.0, 0.0]"),
                ("PLEURA_LOG", "debug"),
            ]),
        )
        .expect("valid");
        assert_eq!(cfg.pose.threads, 4, "the environment wins over the file");
        assert_eq!(cfg.server.max_clients, 4, "the file wins over the defaults");
        assert!(!cfg.localize.surface.use_roi);
        assert_eq!(cfg.server.listen, "127.0.0.1:9000");
        assert_eq!(cfg.cell.head_direction_in_base, [-1.0, 0.0, 0.0]);
        // No coercion, and the error names the variable.
        for (k, v) in [
            ("PLEURA__LOCALIZE__SURFACE__USE_ROI", "yes"),
            ("PLEURA__POSE__THREADS", "100000"),
            ("PLEURA__POSE__NO_SUCH_KEY", "1"),
            ("PLEURA__POSE__THREADS__DEEPER", "1"),
            ("PLEURA____THREADS", "1"),
        ] {
            let e = PleuraConfig::from_layers(site, &env(&[(k, v)])).expect_err(k);
            assert!(e.contains(k) || e.contains("[pose.threads]"), "{k}: {e}");
        }
    }

    #[test]
    fn the_replay_cell_config_parses() {
        let cfg = PleuraConfig::from_toml(include_str!("../config/replay.toml")).expect("valid");
        assert_eq!(cfg.daemon.replay_front, "sim-fixtures/torso-01");
        assert_eq!(cfg.robot.driver, RobotDriver::FakeUr);
        assert!(cfg
            .robot
            .ur_rtde
            .host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|h| h.is_loopback()));
    }

    #[test]
    fn partial_sections_keep_the_other_defaults() {
        // Regression: a [localize.surface.tsdf] section with one key used to
        // fail with "missing field voxel_m".
        let cfg = PleuraConfig::from_toml("[localize.surface.tsdf]\nsdf_trunc_m = 0.03\n")
            .expect("valid");
        let t = cfg.localize.surface.tsdf;
        assert!((t.sdf_trunc_m - 0.03).abs() < 1e-12);
        assert_eq!(t.block_resolution, 16);
        assert!((t.voxel_m - 1.0 / 512.0).abs() < 1e-15);
    }

    #[test]
    fn robot_and_motion_errors_name_the_key() {
        for (bad, key) in [
            (
                "[robot.ur_rtde]\nfrequency_hz = 0.0\n",
                "[robot.ur_rtde] frequency_hz",
            ),
            (
                "[robot.ur_rtde]\nread_timeout_s = inf\n",
                "[robot.ur_rtde] read_timeout_s",
            ),
            ("[robot.sim]\ncycle_s = -1.0\n", "[robot.sim] cycle_s"),
            (
                "[robot.checks]\nat_rest_mps = 1.0\n",
                "[robot.checks] at_rest_mps",
            ),
            ("[motion.envelope]\nreach_m = 0.9\n", "reach_m"),
            ("[motion.approach]\nhold_s = 0.0\n", "hold_s"),
        ] {
            let e = PleuraConfig::from_toml(bad).expect_err(bad);
            assert!(e.contains(key), "{bad}: {e}");
        }
    }

    #[test]
    fn bad_values_are_rejected_not_clamped() {
        for bad in [
            "[localize]\nmode = \"fast\"\n",
            "[localize.gates]\nmin_confidence = 1.5\n",
            "[localize.surface]\ndownsample_m = 0.0\n",
            "[localize]\nunknown_key = 1\n",
            "[localize.surface.tsdf]\nvoxel_m = -1.0\n",
            "[synth.population]\nheight_m = [1.9, 1.5]\n",
            "[synth]\ndefault_pose_model = \"nosuch\"\n",
            "[pose]\nmodel = \"nosuch\"\n",
            "[pose]\ndetector = \"blazepose-full\"\n",
            "[pose]\nthreads = 0\n",
            "[motion.envelope]\nmax_speed_mps = 1.0\n",
            "[motion.approach]\ncontact_force_n = 140.0\n",
            "[motion.approach]\ncontact_force_n = 40.0\n",
            "[motion.envelope]\nshoulder_height_m = -1.0\n",
            "[robot]\ndriver = \"ur5\"\n",
            "[robot.ur_rtde]\nfrequency_hz = 0.0\n",
            "[robot.ur_rtde]\nfrequency_hz = nan\n",
            "[robot.ur_rtde]\nwatchdog_hz = 1000.0\n",
            "[robot.ur_rtde]\nstop_timeout_s = -1.0\n",
            "[robot.ur_rtde]\nhost = \"\"\n",
            "[robot.sim]\ncycle_s = 0.0\n",
            "[robot.checks]\nstop_decel_mps2 = 0.0\n",
            "# key: position_m\n[robot.checks.start_tolerance]\nposition_m = 0.5\nangle_deg = 1.0\n",
            "[robot]\nunknown = 1\n",
            "[calibration]\nfloor_z_m = 2.0\n",
            "[calibration]\nfloor_z_m = nan\n",
            "[calibration]\nmax_reprojection_px = 0.0\n",
            "[calibration]\nmax_loo_translation_mm = 1000.0\n",
            // No coercion: a string is not a bool, a float not an integer.
            "[localize.surface]\nuse_roi = \"yes\"\n",
            "[localize]\nthreads = 2.5\n",
            "[localize]\nthreads = \"4\"\n",
            "[pose]\nthreads = 100000\n",
            // Safety limits that an edge value used to switch off.
            "[motion.envelope]\nkeep_out_m = 0.0\n",
            "[motion.approach]\nmax_localization_age_s = 1e12\n",
            "[synth.cell]\ncamera_pullback_m = -100.0\n",
            "[synth.cell]\ncamera_pullback_m = nan\n",
            "[cell]\nhead_direction_in_base = [0.0, 0.0]\n",
            "[server]\nlisten = \"0.0.0.0:7878\"\n",
            "[server]\nlisten = \"localhost:7878\"\n",
            "[server]\nhttp_listen = \"0.0.0.0:7879\"\n",
            "[server]\nhttp_listen = \"localhost:7879\"\n",
            "[server]\nmax_pages = 0\n",
            "[server]\ntoken = \"short\"\n",
            "[server]\nmax_clients = 0\n",
            "[server]\nmax_line_bytes = 100\n",
            "[server]\nmax_requests_per_s = nan\n",
            "[daemon]\nmax_displacement_m = 0.0\n",
            "[daemon]\nkeypoints = \"guess\"\n",
            "[cell]\nhead_direction_in_base = [0.0, 0.0, 0.0]\n",
            "[synth.depth_noise]\nbaseline_m = 0.0\n",
            // Regression (fuzz): found by the fuzz harness, each aborted or
            // exhausted memory before it was refused here.
            "[localize.surface.tsdf]\nsdf_trunc_m = 40000000.0\n",
            "[synth]\nthreads = 100000\n",
            "# key: mean\n[[pose.models]]\nname = \"m\"\npath = \"m.onnx\"\ndecoder = \"blazepose\"\ninput = [256, 256]\nmean = [0.0, nan, 0.0]\nstd = [1.0, 1.0, 1.0]\nchannel_order = \"rgb\"\nlayout = \"nhwc\"\nkeypoints = \"blazepose33\"\n",
            concat!("# key: width\n[[synth.cell.cameras]]\nname = \"a\"\nbase_from_color = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]\ncolor = [600.0, 600.0, 320.0, 240.0]\ndepth = [600.0, 600.0, 320.0, 240.0]\nwidth = 640\nheight = 480\ndepth_origin_in_color_m = [0.015, 0.0, 0.0]\n", "[[synth.cell.cameras]]\nname = \"b\"\nbase_from_color = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]\ncolor = [600.0, 600.0, 320.0, 240.0]\ndepth = [600.0, 600.0, 320.0, 240.0]\nwidth = 640000000\nheight = 480\ndepth_origin_in_color_m = [0.015, 0.0, 0.0]\n"),
            "# key: \"a\" appears twice\n[synth]\ndefault_pose_model = \"a\"\n[[synth.pose_models]]\nkey = \"a\"\nlabel = \"x\"\nquality = 0.1\nshared_fraction = 0.5\nside_hip_miss = 0.0\nside_hip_swap = 0.0\n[[synth.pose_models]]\nkey = \"a\"\nlabel = \"y\"\nquality = 0.2\nshared_fraction = 0.5\nside_hip_miss = 0.0\nside_hip_swap = 0.0\n",
        ] {
            let Err(e) = PleuraConfig::from_toml(bad) else {
                panic!("accepted: {bad}");
            };
            // Refused for its own value: the message names the key (the
            // last one set, or what a `# key:` comment names where a case
            // sets several).
            let key = bad
                .lines()
                .rev()
                .find_map(|l| l.strip_prefix("# key: "))
                .or_else(|| {
                    bad.lines()
                        .rev()
                        .find_map(|l| l.split_once(" = ").map(|(k, _)| k.trim()))
                })
                .expect("a key");
            assert!(e.contains(key), "{bad:?} refused for another reason: {e}");
            // A key the configuration does not know is refused as such;
            // every other case must be refused for its value.
            assert!(
                key.contains("unknown") || !e.contains("unknown field"),
                "{bad:?} refused as an unknown key: {e}"
            );
        }
    }
}
