#![allow(clippy::doc_markdown)] // UR3e, ur_rtde are prose here
//! The motion safety envelope, in the types. Every pose the arm is
//! commanded to passes [`Envelope::validate_move`] or
//! [`Envelope::validate_contact`] first, and those are the only ways to
//! make a [`ValidatedMove`] or a [`ValidatedContact`] — the only commands
//! the robot drivers (`pleura-robot`) accept. Both the core (which plans)
//! and the drivers (which command) depend on this crate; it depends on
//! neither, so neither can bypass it.
//!
//! Checks, each a typed [`EnvelopeError`]: finite numbers, rotation
//! matrices, the whole straight path inside the workspace box, inside the
//! reach sphere about the shoulder and outside the keep-out cylinder about
//! the base axis, the probe axis within a cone of −normal near the skin
//! (where it may not turn either), speed and acceleration within the limits
//! of the move's kind, a contact search along −normal no longer than its
//! limit and stopping on a force within the envelope's.
//!
//! Nothing outside the validator can make a validated command: the fields
//! are private and there is no `Default` or `Deserialize`.
//!
//! ```compile_fail
//! // A validated move cannot be written down by hand …
//! let m = pleura_envelope::ValidatedMove { request: todo!() };
//! ```
//!
//! ```compile_fail
//! // … nor defaulted …
//! let m = pleura_envelope::ValidatedMove::default();
//! ```
//!
//! ```compile_fail
//! // … nor read from a file or a socket.
//! fn parse<T: serde::de::DeserializeOwned>() {}
//! parse::<pleura_envelope::ValidatedContact>();
//! ```
//!
//! It is made by validating a request:
//!
//! ```
//! use nalgebra::{Matrix3, Point3, Vector3};
//! use pleura_envelope::{Envelope, EnvelopeConfig, MoveKind, MoveRequest, ToolPose};
//! let env = Envelope::new(EnvelopeConfig::default()).unwrap();
//! // Probe straight down (a 180° turn about the base's x axis).
//! let down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
//! let at = |z| ToolPose { position_in_base: Point3::new(0.3, 0.1, z), base_from_tool: down };
//! let m = env
//!     .validate_move(MoveRequest {
//!         kind: MoveKind::Transit,
//!         from: at(0.3),
//!         target: at(0.1),
//!         speed_mps: 0.05,
//!         accel_mps2: 0.3,
//!         normal_in_base: Some(Vector3::z()),
//!     })
//!     .unwrap();
//! assert_eq!(m.target_pose6()[2], 0.1);
//! // (The configuration, unlike the commands, is plain data.)
//! fn parse<T: serde::de::DeserializeOwned>() {}
//! parse::<EnvelopeConfig>();
//! let _ = EnvelopeConfig::default();
//! ```

mod config;
pub mod pose;
mod validate;

pub use config::{EnvelopeConfig, MoveKind, ISO_TS_15066_CHEST_N, UR3E_SHOULDER_HEIGHT_M};
pub use pose::{pose_distance, Pose6, PoseTolerance, ToolPose};
pub use validate::{
    ContactRequest, Envelope, EnvelopeError, MoveRequest, ValidatedContact, ValidatedMove,
    CONTACT_AXIS_TOLERANCE_RAD, NEAR_SKIN_MAX_TURN_RAD,
};

#[cfg(test)]
mod tests;
