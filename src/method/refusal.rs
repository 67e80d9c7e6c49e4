//! Why a target is refused, typed. Serialised as a stable `kind` (for
//! programs: the daemon, the operator's page) and a `message` (for people).

use serde::ser::SerializeStruct;
use serde::{Serialize, Serializer};

/// Why the localizer refused a target.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TargetRefusal {
    #[error("{joint} missing")]
    MissingKeypoint { joint: &'static str },
    #[error("needs {joint}, which is unusable: {why}")]
    UnusableKeypoint { joint: &'static str, why: String },
    #[error("no camera pose to tell anterior from posterior")]
    NoAnterior,
    #[error("shoulder line points at the cameras: cannot tell caudal")]
    AmbiguousCaudal,
    #[error("inconsistent laterality: {what}")]
    InconsistentLaterality { what: String, swapped: bool },
    #[error("laterality unverified: no evidence independent of the left/right labels says which way the head lies (set [cell] head_direction_in_base)")]
    LateralityUnverified,
    #[error("{a} and {b} coincide or are vertically aligned")]
    DegenerateInputs { a: &'static str, b: &'static str },
    #[error("the target model places nothing here: {why}")]
    ModelUndefined { why: String },
    #[error("no surface")]
    NoSurface,
    #[error("nearest surface point is {:.0} mm away in XY (limit {:.0} mm): the target is outside the observed surface", distance_m * 1e3, limit_m * 1e3)]
    OutsideSurface { distance_m: f64, limit_m: f64 },
    #[error("the surface there lies {:.0} mm below the skin at {a} and {b} (limit {:.0} mm): off the body", drop_m * 1e3, limit_m * 1e3)]
    OffBody {
        drop_m: f64,
        limit_m: f64,
        a: &'static str,
        b: &'static str,
    },
    #[error("{view}'s depth puts the surface there {:.0} mm above the support plane (the patient stands {:.0} mm above it): on the stretcher, not the patient", height_m * 1e3, limit_m * 1e3)]
    OnSupport {
        view: String,
        height_m: f64,
        limit_m: f64,
    },
    #[error("no view's depth sees the surface there ({} looked): the fusion interpolated it, nobody observed it", views.join(", "))]
    Unobserved { views: Vec<String> },
    #[error("the surface there is not the patient's in any view that sees it ({})", views.join(", "))]
    OffPatient { views: Vec<String> },
    #[error("the surface there lies {:.0} mm inside the patient's silhouette at best (limit {:.0} mm): at the body's edge", margin_m * 1e3, limit_m * 1e3)]
    AtSilhouetteEdge { margin_m: f64, limit_m: f64 },
    #[error("outside every camera image: nobody can check it")]
    NotVisible,
    #[error("the patient was not segmented in {}, which place this target: nothing checked that the surface here is the patient", views.join(", "))]
    PatientNotSegmented { views: Vec<String> },
    #[error("no probe orientation can be built on this normal")]
    NoOrientation,
}

impl TargetRefusal {
    /// The stable name of the kind.
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            Self::MissingKeypoint { .. } => "missing_keypoint",
            Self::UnusableKeypoint { .. } => "unusable_keypoint",
            Self::NoAnterior => "no_anterior",
            Self::AmbiguousCaudal => "ambiguous_caudal",
            Self::InconsistentLaterality { .. } => "inconsistent_laterality",
            Self::LateralityUnverified => "laterality_unverified",
            Self::DegenerateInputs { .. } => "degenerate_inputs",
            Self::ModelUndefined { .. } => "model_undefined",
            Self::NoSurface => "no_surface",
            Self::OutsideSurface { .. } => "outside_surface",
            Self::OffBody { .. } => "off_body",
            Self::OnSupport { .. } => "on_support",
            Self::OffPatient { .. } => "off_patient",
            Self::Unobserved { .. } => "unobserved",
            Self::AtSilhouetteEdge { .. } => "at_silhouette_edge",
            Self::NotVisible => "not_visible",
            Self::PatientNotSegmented { .. } => "patient_not_segmented",
            Self::NoOrientation => "no_orientation",
        }
    }
}

impl Serialize for TargetRefusal {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("TargetRefusal", 2)?;
        st.serialize_field("kind", self.kind())?;
        st.serialize_field("message", &self.to_string())?;
        st.end()
    }
}

/// Refusals joined for one line.
#[must_use]
pub fn joined(r: &[TargetRefusal]) -> String {
    r.iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_serialise_as_kind_and_message() {
        let r = TargetRefusal::OffBody {
            drop_m: 0.106,
            limit_m: 0.1,
            a: "right_shoulder",
            b: "right_hip",
        };
        let v = serde_json::to_value(&r).expect("json");
        assert_eq!(v["kind"], "off_body");
        assert_eq!(
            v["message"],
            "the surface there lies 106 mm below the skin at right_shoulder and right_hip (limit 100 mm): off the body"
        );
        assert_eq!(v.as_object().map(serde_json::Map::len), Some(2));
    }
}
