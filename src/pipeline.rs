//! Capture → pose → targets: the one composition of the method that the
//! command line (`pleura localize`, `pleura pose`) and the daemon share.
//! Pure like the rest of the core: the capture is handed in (already read),
//! the pose model is a [`PoseService`] handed in (the worker thread, or a
//! stand-in), time is a [`Clock`] handed in; nothing here reads a file,
//! starts a thread or logs — warnings are returned.

use pleura_camera::{Capture, ColorImage};
use pleura_pose::{require_shoulders, OwnedImage, PersonHint, PoseError, PoseResult, PoseService};

use crate::clock::{Clock, Stopwatch};
use crate::config::PleuraConfig;
use crate::method::{localize_timed, Localization, LocalizeError, LocalizeOptions};
use crate::pose::hint::person_hint;
use crate::pose::person::DepthBoxOptions;
use crate::scene::{Scene, SceneView};

/// Where the 2D keypoints come from.
#[derive(Clone, Copy)]
pub enum Keypoints<'a> {
    /// The capture's own (`keypoints.json`).
    File,
    /// A pose model run on each view's colour image, the person's region
    /// from depth; `model` `None` is `pose.model`.
    Model {
        service: &'a dyn PoseService,
        model: Option<&'a str>,
    },
}

/// A capture's scene with the cell configuration applied (the bed's head
/// direction), and the warning that applying it gave.
#[must_use]
pub fn scene_of(capture: &Capture, cfg: &PleuraConfig) -> (Scene, Option<String>) {
    let mut scene = crate::ingest::scene_from_capture(capture);
    let w = cfg.cell.apply(&mut scene);
    (scene, w)
}

/// The hint of a capture view: the person's region from depth; without
/// one, the scale from the view's median depth (and a warning).
#[must_use]
pub fn view_hint(cfg: &PleuraConfig, view: &SceneView) -> (PersonHint, Option<String>) {
    match person_hint(view, cfg.cell.head_direction(), &DepthBoxOptions::default()) {
        Ok((h, _)) => (h, None),
        Err(e) => {
            let mut z: Vec<f64> = view
                .depth_raw
                .iter()
                .filter(|&&d| d > 0)
                .map(|&d| f64::from(d) * view.depth_scale_m)
                .collect();
            z.sort_by(f64::total_cmp);
            let ppm = z
                .get(z.len() / 2)
                .map(|m| 0.5 * (view.color_camera.fx + view.color_camera.fy) / m);
            (
                PersonHint {
                    bbox: None,
                    pixels_per_metre: ppm,
                    head_direction: None,
                },
                Some(format!(
                    "{}: person region from depth: {e}; using the whole image",
                    view.name
                )),
            )
        }
    }
}

/// An image the pose service can own.
#[must_use]
pub fn owned(img: &ColorImage) -> OwnedImage {
    OwnedImage {
        width: img.width,
        height: img.height,
        rgb: img.rgb.clone(),
    }
}

/// With `pose.detector`: its person box replaces the depth box; on
/// failure the depth box stays (and a warning says so).
pub fn detect(
    service: &dyn PoseService,
    cfg: &PleuraConfig,
    color: &ColorImage,
    mut hint: PersonHint,
) -> (PersonHint, Option<String>) {
    if cfg.pose.detector.is_empty() {
        return (hint, None);
    }
    match service.estimate(
        Some(&cfg.pose.detector),
        owned(color),
        hint,
        cfg.pose.timeout(),
    ) {
        Ok(PoseResult {
            person_box: Some(b),
            ..
        }) => {
            hint.bbox = Some(b);
            (hint, None)
        }
        Ok(_) => (
            hint,
            Some(format!("detector {} returned no box", cfg.pose.detector)),
        ),
        Err(e) => (
            hint,
            Some(format!(
                "detector {}: {e}; using the box from depth",
                cfg.pose.detector
            )),
        ),
    }
}

/// Run the model on one view (hint from depth, optional detector) and
/// apply the shoulder gate.
pub fn estimate_view(
    service: &dyn PoseService,
    cfg: &PleuraConfig,
    model: Option<&str>,
    view: &SceneView,
    color: &ColorImage,
) -> (Result<PoseResult, PoseError>, Option<String>) {
    estimate_view_hinted(service, cfg, model, view_hint(cfg, view), color)
}

/// [`estimate_view`] with the view's depth hint already made.
fn estimate_view_hinted(
    service: &dyn PoseService,
    cfg: &PleuraConfig,
    model: Option<&str>,
    (hint, w1): (PersonHint, Option<String>),
    color: &ColorImage,
) -> (Result<PoseResult, PoseError>, Option<String>) {
    let (hint, w2) = detect(service, cfg, color, hint);
    let warning = match (w1, w2) {
        (Some(a), Some(b)) => Some(format!("{a}; {b}")),
        (a, b) => a.or(b),
    };
    let r = service
        .estimate(model, owned(color), hint, cfg.pose.timeout())
        .and_then(|r| require_shoulders(&r, cfg.pose.min_shoulder_confidence).map(|()| r));
    (r, warning)
}

/// Replace the scene's keypoints by the model's. A view the model fails on
/// gets none (the localizer then refuses what needs it) and a warning.
pub fn keypoints_from_model(
    service: &dyn PoseService,
    cfg: &PleuraConfig,
    model: Option<&str>,
    capture: &Capture,
    scene: &mut Scene,
) -> Vec<String> {
    let name = model.unwrap_or(&cfg.pose.model).to_owned();
    let mut warnings = Vec::new();
    // The views' depth hints are independent: made in parallel (a scoped
    // thread per view after the first), then the model runs view by view
    // on its worker.
    let hints: Vec<(PersonHint, Option<String>)> = std::thread::scope(|s| {
        let others = scene.views.get(1..).unwrap_or_default();
        let rest: Vec<_> = others
            .iter()
            .map(|v| s.spawn(move || view_hint(cfg, v)))
            .collect();
        let mut hints: Vec<_> = scene
            .views
            .first()
            .map(|v| view_hint(cfg, v))
            .into_iter()
            .collect();
        for (h, v) in rest.into_iter().zip(others) {
            // A panic in the hint is the depth code's bug: the whole image then.
            hints.push(h.join().unwrap_or_else(|_| {
                (
                    PersonHint::default(),
                    Some(format!(
                        "{}: person region from depth failed; using the whole image",
                        v.name
                    )),
                )
            }));
        }
        hints
    });
    for ((view, sv), hint) in capture.views.iter().zip(scene.views.iter_mut()).zip(hints) {
        let color = match view.color_image() {
            Ok(c) => c,
            Err(e) => {
                warnings.push(format!("{}: pose model {name}: {e}", sv.name));
                sv.keypoints = None;
                continue;
            }
        };
        let (r, w) = estimate_view_hinted(service, cfg, Some(&name), hint, color);
        warnings.extend(w);
        match r {
            Ok(r) => sv.keypoints = Some(crate::pose::to_keypoints(&r.keypoints)),
            Err(e) => {
                warnings.push(format!("{}: pose model {name}: {e}", sv.name));
                sv.keypoints = None;
            }
        }
    }
    scene.keypoint_model = Some(name);
    warnings
}

/// What [`localize_capture`] produced: the scene it localized (keypoints
/// as used) and the localization, its warnings including the pose's.
#[derive(Debug)]
pub struct Localized {
    pub scene: Scene,
    pub localization: Localization,
}

/// Localization failed; what the pose model said explains it.
#[derive(Debug, thiserror::Error)]
#[error("{error}")]
pub struct PipelineError {
    pub error: LocalizeError,
    /// The warnings gathered before the failure (the model's per-view
    /// reasons, the cell configuration's).
    pub warnings: Vec<String>,
}

/// Capture → keypoints (the file's or a model's) → targets. `captured_at_s`
/// is when the views were taken (s since the Unix epoch) where the caller
/// knows it (a replay folder does not say; its targets are then never moved
/// on). With a clock, `timing_ms` holds `pose` beside the localizer's
/// stages.
pub fn localize_capture(
    capture: &Capture,
    captured_at_s: Option<f64>,
    cfg: &PleuraConfig,
    opts: &LocalizeOptions,
    keypoints: Keypoints<'_>,
    clock: Option<&dyn Clock>,
) -> Result<Localized, PipelineError> {
    let watch = Stopwatch::new(clock);
    let (mut scene, cell_warning) = scene_of(capture, cfg);
    scene.captured_at_s = captured_at_s;
    let mut warnings: Vec<String> = cell_warning.into_iter().collect();
    let mut pose_ms = None;
    if let Keypoints::Model { service, model } = keypoints {
        let t = watch.mark();
        warnings.extend(keypoints_from_model(
            service, cfg, model, capture, &mut scene,
        ));
        pose_ms = watch.since_ms(t);
    }
    match localize_timed(&scene, opts, clock) {
        Ok(mut loc) => {
            if let Some(ms) = pose_ms {
                loc.timing_ms.insert("pose".to_owned(), ms);
            }
            warnings.append(&mut loc.warnings);
            loc.warnings = warnings;
            Ok(Localized {
                scene,
                localization: loc,
            })
        }
        Err(error) => Err(PipelineError { error, warnings }),
    }
}
