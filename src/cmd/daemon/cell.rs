//! The cell's blocking work, run on tokio's blocking pool one job at a
//! time: taking a capture (the camera tasks' first frames after the
//! request, cameras.rs), pose + targets through the shared pipeline, and
//! the patient check before an approach.

use std::path::PathBuf;
use std::sync::Arc;

use pleura::config::{KeypointSourceConfig, PleuraConfig};
use pleura::method::displacement::surface_shift;
use pleura::method::LocalizeOptions;
use pleura::motion::plan::TargetFix;
use pleura::pipeline::{localize_capture, scene_of, Keypoints, Localized};
use pleura::scene::Scene;
use pleura::session::{LocalizationRecord, Posture};
use pleura_camera::Capture;
use pleura_pose::PoseService;

/// One capture as the daemon took it.
pub struct Taken {
    pub capture: Capture,
    /// Wall time it was taken (s since the Unix epoch).
    pub at_s: f64,
    /// How long taking the frames took (ms).
    pub read_ms: f64,
    /// The spread of the cameras' frame times (ms).
    pub skew_ms: f64,
}

/// A finished localization: the record the session moves on, the scene
/// the patient check compares with, and the localizer's full answer.
pub struct Done {
    pub record: LocalizationRecord,
    pub scene: Scene,
    pub localized: Localized,
    /// Where its frames were written (`pleura-capture/1`), if they were.
    pub capture_dir: Option<String>,
    /// The spread of the cameras' frame times (ms).
    pub camera_skew_ms: f64,
    /// Each view's colour image and its file in `capture_dir` (the page
    /// draws on it; the check pictures are made from it).
    pub colors: Vec<ViewColor>,
}

/// One view's colour image as captured.
pub struct ViewColor {
    pub name: String,
    /// Its file name in the capture folder.
    pub file: String,
    pub image: pleura_camera::ColorImage,
}

/// The depth-on-colour check picture of each view, written into the
/// localization's capture folder (`<view>_depth_on_color.png`): the
/// files' names.
pub fn write_check_images(
    scene: &Scene,
    colors: &[(String, pleura_camera::ColorImage)],
    dir: &std::path::Path,
) -> Result<Vec<String>, String> {
    let mut files = Vec::new();
    for v in &scene.views {
        let Some((_, image)) = colors.iter().find(|c| c.0 == v.name) else {
            continue;
        };
        let Some(img) = pleura::overlay::depth_on_color(v, image) else {
            continue;
        };
        let name = format!("{}_depth_on_color.png", v.name);
        let bytes =
            pleura_camera::replay::encode_png_rgb_with(&img, pleura_camera::PngCompression::Fast)
                .map_err(|e| format!("encoding {name}: {e}"))?;
        std::fs::write(dir.join(&name), bytes).map_err(|e| format!("writing {name}: {e}"))?;
        files.push(name);
    }
    Ok(files)
}

/// The neighbourhood of a target the patient check compares (m).
pub const CHECK_RADIUS_M: f64 = 0.03;

/// What the blocking jobs share.
pub struct Cell {
    pub cfg: PleuraConfig,
    pub opts: LocalizeOptions,
    pub pose: Option<Arc<dyn PoseService>>,
    /// The capture tasks.
    pub cameras: super::cameras::Cameras,
    /// Where localizations' frames are written (`None`: not written).
    pub captures: Option<PathBuf>,
}

#[must_use]
pub fn now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(f64::NAN, |d| d.as_secs_f64())
}

impl Cell {
    /// Take both views: each camera task's first frame after now.
    pub fn capture(&self, posture: Posture) -> Result<Taken, String> {
        let t = std::time::Instant::now();
        // Inside the job's own timeout, so the camera's reason is the one told.
        let wait = std::time::Duration::from_secs_f64(0.9 * self.cfg.daemon.capture_timeout_s);
        let (capture, at_s, skew_ms) = self.cameras.capture(posture, wait)?;
        Ok(Taken {
            capture,
            at_s,
            read_ms: t.elapsed().as_secs_f64() * 1e3,
            skew_ms,
        })
    }

    /// Pose and targets for a capture.
    pub fn localize(&self, id: String, posture: Posture, taken: &Taken) -> Result<Done, String> {
        let keypoints = match (self.cfg.daemon.keypoints, &self.pose) {
            (KeypointSourceConfig::File, _) => Keypoints::File,
            (KeypointSourceConfig::Model, Some(p)) => Keypoints::Model {
                service: p.as_ref(),
                model: None,
            },
            (KeypointSourceConfig::Model, None) => {
                return Err("[daemon] keypoints = \"model\" but no pose worker runs".into())
            }
        };
        let clock = crate::cmd::WallClock::new();
        let mut localized = localize_capture(
            &taken.capture,
            Some(taken.at_s),
            &self.cfg,
            &self.opts,
            keypoints,
            Some(&clock),
        )
        .map_err(|e| {
            if e.warnings.is_empty() {
                e.error.to_string()
            } else {
                format!("{} ({})", e.error, e.warnings.join("; "))
            }
        })?;
        localized
            .localization
            .timing_ms
            .insert("capture".to_owned(), taken.read_ms);
        let t = std::time::Instant::now();
        let capture_dir = match &self.captures {
            None => None,
            Some(root) => {
                let dir = root.join(&id);
                let mut c = taken.capture.clone();
                c.keypoints = Some(keypoints_file(&localized.scene));
                // Fast compression: the journal must keep up with the cell.
                pleura_camera::write_capture_compressed(
                    &dir,
                    &c,
                    pleura_camera::PngCompression::Fast,
                )
                .map_err(|e| format!("journal: writing the frames: {e}"))?;
                durable(&dir).map_err(|e| {
                    format!(
                        "journal: making the frames durable ({}): {e}",
                        dir.display()
                    )
                })?;
                Some(dir.to_string_lossy().into_owned())
            }
        };
        localized
            .localization
            .timing_ms
            .insert("journal_frames".to_owned(), t.elapsed().as_secs_f64() * 1e3);
        let targets = localized
            .localization
            .targets
            .iter()
            .map(|(n, t)| (n.clone(), TargetFix::try_from(t)))
            .collect();
        let colors = taken
            .capture
            .views
            .iter()
            .map(|v| {
                v.color_image().map(|c| ViewColor {
                    name: v.meta.name.clone(),
                    file: v.meta.color.clone(),
                    image: c.clone(),
                })
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?;
        Ok(Done {
            record: LocalizationRecord {
                id,
                posture,
                captured_at_s: taken.at_s,
                targets,
            },
            scene: localized.scene.clone(),
            localized,
            capture_dir,
            camera_skew_ms: taken.skew_ms,
            colors,
        })
    }

    /// A fresh capture compared with the localization's around `fix`: the
    /// displacement (m).
    pub fn check_patient(
        &self,
        posture: Posture,
        before: &Scene,
        fix: &TargetFix,
    ) -> Result<f64, String> {
        let taken = self.capture(posture)?;
        let (after, _) = scene_of(&taken.capture, &self.cfg);
        surface_shift(before, &after, &fix.position_in_base, CHECK_RADIUS_M).map(|(d, _)| d)
    }
}

/// The keypoints the localization used, as `keypoints.json` writes them.
fn keypoints_file(scene: &Scene) -> pleura_camera::KeypointsFile {
    pleura_camera::KeypointsFile {
        model: scene
            .keypoint_model
            .clone()
            .unwrap_or_else(|| "keypoints.json of the replayed capture".into()),
        layout: "coco17".into(),
        views: scene
            .views
            .iter()
            .filter_map(|v| {
                v.keypoints.as_ref().map(|k| {
                    (
                        v.name.clone(),
                        k.iter().map(|p| [p.x, p.y, p.confidence]).collect(),
                    )
                })
            })
            .collect(),
    }
}

/// fsync a capture folder written for the journal: each file, the folder
/// (its entries) and its parent (the folder's own entry). The frames of a
/// localization are then as durable as its record before its reply: a
/// power cut after the reply loses neither.
fn durable(dir: &std::path::Path) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_file() {
            std::fs::File::open(&p)?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::File::open(parent)?.sync_all()?;
    }
    Ok(())
}
