//! The localization method (METHOD.md): keypoints → triangulation → fused
//! surface → ratio-model targets → surface normal → probe pose.
//!
//! Pure: takes a [`crate::scene::Scene`] and options, returns a
//! [`localize::Localization`]. No I/O, no async, no hardware.

pub mod breadth;
pub mod coverage;
pub mod displacement;
pub mod keypoints;
pub mod laterality;
pub mod localize;
pub mod model;
pub mod on_patient;
pub mod options;
pub mod patches;
pub mod refusal;
pub mod single_view;
pub mod surface;
pub mod targets;

pub use localize::{
    finish, finish_timed, localize, localize_timed, prepare, prepare_timed, Localization,
    LocalizeError, Prepared, TargetResult,
};
pub use model::LinearModel;
pub use options::{Gates, LocalizeOptions, Mode, SurfaceOptions};
pub use refusal::TargetRefusal;
pub use targets::{RatioSet, Ratios};
