//! The capture → pose → targets pipeline (`pleura::pipeline`) with a
//! stand-in pose service: a model that returns the capture's own keypoints
//! must give the targets `keypoints.json` gives; a model that fails or
//! times out on a view names that view, and a localization that then fails
//! keeps those reasons.

#[path = "common/mod.rs"]
mod common;

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Duration;

use pleura::config::PleuraConfig;
use pleura::method::LocalizeOptions;
use pleura::pipeline::{localize_capture, Keypoints};
use pleura_pose::{OwnedImage, PersonHint, PoseError, PoseResult, PoseService};

/// Answers each call with the next queued result, and records the hints.
struct Scripted {
    answers: Mutex<VecDeque<Result<Vec<[f64; 3]>, PoseError>>>,
    hints: Mutex<Vec<(Option<String>, PersonHint, Duration)>>,
}

impl PoseService for Scripted {
    fn estimate(
        &self,
        model: Option<&str>,
        image: OwnedImage,
        hint: PersonHint,
        timeout: Duration,
    ) -> Result<PoseResult, PoseError> {
        assert_eq!(
            image.rgb.len(),
            image.width as usize * image.height as usize * 3
        );
        self.hints
            .lock()
            .expect("lock")
            .push((model.map(str::to_owned), hint, timeout));
        let a = self
            .answers
            .lock()
            .expect("lock")
            .pop_front()
            .expect("an answer per view");
        a.map(|keypoints| PoseResult {
            model: model.unwrap_or("default").to_owned(),
            keypoints,
            timing_ms: std::collections::BTreeMap::new(),
            provider: "stand-in".into(),
            crops: Vec::new(),
            person_box: None,
        })
    }
}

fn capture() -> pleura_camera::Capture {
    pleura_camera::read_capture(&common::sim_fixture("torso-01")).expect("capture")
}

fn opts() -> LocalizeOptions {
    PleuraConfig::default()
        .options(pleura::method::RatioSet::REFERENCE_DEFAULT, None)
        .expect("default options")
}

#[test]
fn a_model_giving_the_files_keypoints_gives_the_files_targets() {
    let cap = capture();
    let cfg = PleuraConfig::default();
    let kp = cap.keypoints.clone().expect("keypoints.json");
    let service = Scripted {
        answers: Mutex::new(
            cap.views
                .iter()
                .map(|v| Ok(kp.views[&v.meta.name].clone()))
                .collect(),
        ),
        hints: Mutex::new(Vec::new()),
    };
    let from_file =
        localize_capture(&cap, None, &cfg, &opts(), Keypoints::File, None).expect("file");
    let from_model = localize_capture(
        &cap,
        None,
        &cfg,
        &opts(),
        Keypoints::Model {
            service: &service,
            model: Some("m"),
        },
        None,
    )
    .expect("model");
    assert_eq!(from_model.scene.keypoint_model.as_deref(), Some("m"));
    for (name, t) in &from_file.localization.targets {
        let m = &from_model.localization.targets[name];
        assert_eq!(t.usable, m.usable, "{name}");
        assert_eq!(t.position_in_base, m.position_in_base, "{name}");
    }
    // Each view was asked once, for the named model, with the person's box
    // from depth and the configured bound.
    let hints = service.hints.lock().expect("lock");
    assert_eq!(hints.len(), cap.views.len());
    for (model, hint, timeout) in hints.iter() {
        assert_eq!(model.as_deref(), Some("m"));
        assert!(
            hint.bbox.is_some() && hint.pixels_per_metre.is_some(),
            "{hint:?}"
        );
        assert_eq!(*timeout, cfg.pose.timeout());
    }
}

#[test]
fn a_view_the_model_fails_or_times_out_on_is_named_and_kept_when_localization_fails() {
    let cap = capture();
    let cfg = PleuraConfig::default();
    let service = Scripted {
        answers: Mutex::new(VecDeque::from([
            Err(PoseError::Timeout { after_s: 10.0 }),
            Err(PoseError::NoPerson("blank".into())),
        ])),
        hints: Mutex::new(Vec::new()),
    };
    let e = localize_capture(
        &cap,
        None,
        &cfg,
        &opts(),
        Keypoints::Model {
            service: &service,
            model: None,
        },
        None,
    )
    .expect_err("no keypoints in any view");
    let all = e.warnings.join("\n");
    assert!(
        all.contains("cam0") && all.contains("did not answer within 10 s"),
        "{all}"
    );
    assert!(
        all.contains("cam1") && all.contains("no person found"),
        "{all}"
    );
    assert!(e.to_string().contains("keypoints"), "{e}");
    // The default model is the configured one.
    assert!(service
        .hints
        .lock()
        .expect("lock")
        .iter()
        .all(|(m, _, _)| m.as_deref() == Some(cfg.pose.model.as_str())));
}
