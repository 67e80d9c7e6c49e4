//! The replay camera's answer, once: the project's synthetic capture
//! localized by the real pipeline (its targets, their fixes and the JSON
//! the protocol shows), so every simulated localization is the real one,
//! renamed and re-timed.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use pleura::config::PleuraConfig;
use pleura::coord::hub::Localized;
use pleura::motion::plan::{FixRefusal, TargetFix};
use pleura::pipeline::{localize_capture, Keypoints};
use pleura::session::{LocalizationRecord, Posture};
use serde_json::{json, Value};

/// The localization as the sim replays it.
pub struct Template {
    pub targets: BTreeMap<String, Result<TargetFix, FixRefusal>>,
    pub targets_json: Value,
}

pub fn template() -> &'static Template {
    static T: OnceLock<Template> = OnceLock::new();
    T.get_or_init(|| {
        let dir = super::common::sim_fixture("torso-01");
        let cap = pleura_camera::read_capture(&dir).expect("the project's capture");
        let cfg = PleuraConfig::default();
        let opts = cfg
            .options(pleura::method::RatioSet::REFERENCE_DEFAULT, None)
            .expect("default options");
        let l = localize_capture(&cap, Some(1.0), &cfg, &opts, Keypoints::File, None)
            .expect("the capture localizes");
        let targets: BTreeMap<_, _> = l
            .localization
            .targets
            .iter()
            .map(|(n, t)| (n.clone(), TargetFix::try_from(t)))
            .collect();
        assert!(
            ["T1", "T2", "T4"]
                .iter()
                .all(|t| matches!(targets.get(*t), Some(Ok(_)))),
            "the capture places T1, T2, T4: {targets:?}"
        );
        Template {
            targets,
            targets_json: serde_json::to_value(&l.localization.targets).expect("json"),
        }
    })
}

/// Localization `id`, captured at `at_s`; `single_view`: this target rests
/// on a joint placed from one view (as a real capture's may).
pub fn localized(id: &str, at_s: f64, single_view: Option<&str>) -> Localized {
    let t = template();
    let targets = t
        .targets
        .iter()
        .map(|(n, r)| {
            let r = r.clone().map(|mut f| {
                f.captured_at_s = at_s;
                if Some(n.as_str()) == single_view {
                    f.single_view_inputs = vec!["right_hip".into()];
                }
                f
            });
            (n.clone(), r)
        })
        .collect();
    Localized {
        record: LocalizationRecord {
            id: id.into(),
            posture: Posture::Front,
            captured_at_s: at_s,
            targets,
        },
        reply: json!({"ok": true, "localization_id": id, "captured_at_s": at_s,
            "targets": t.targets_json}),
        journal: json!({"localization_id": id, "captured_at_s": at_s}),
        event: json!({"event": "localized", "localization_id": id}),
        has_capture_dir: true,
    }
}

/// The targets a localization places (usable fixes).
pub fn placed() -> Vec<String> {
    template()
        .targets
        .iter()
        .filter(|(_, r)| r.is_ok())
        .map(|(n, _)| n.clone())
        .collect()
}
