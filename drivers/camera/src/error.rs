//! Typed errors of the capture reader: every error names the file and, where
//! there is one, the field (JSON path) that is wrong.

use std::fmt;
use std::path::PathBuf;

/// What is wrong with one file or field of a capture.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("file is missing")]
    MissingFile,
    #[error("not a regular file (a FIFO, a device or a folder is never read)")]
    NotARegularFile,
    #[error("file is {size} bytes, more than the {limit} bytes allowed")]
    TooLarge { size: u64, limit: u64 },
    #[error("cannot read: {0}")]
    Io(String),
    #[error("not valid JSON for this file: {0}")]
    Json(String),
    #[error("unknown format version {found:?} (this build reads {expected:?})")]
    UnknownFormat { found: String, expected: String },
    #[error("cannot decode image: {0}")]
    Decode(String),
    #[error("image is {found_w}x{found_h}, the intrinsics say {expected_w}x{expected_h}")]
    WrongSize {
        expected_w: u32,
        expected_h: u32,
        found_w: u32,
        found_h: u32,
    },
    #[error("wrong pixel format: expected {expected}, found {found}")]
    WrongPixelFormat { expected: String, found: String },
    #[error("value is not finite")]
    NotFinite,
    #[error("value {value} is out of range: {why}")]
    OutOfRange { value: f64, why: String },
    #[error("matrix is not a rigid transform: {why}")]
    NotRigid { why: String },
    #[error("{0}")]
    Invalid(String),
    /// The capture was read without decoding its colour images
    /// ([`crate::ColorRead::HeaderOnly`]) and this needs them.
    #[error("the colour image was not decoded (the capture was read for its depth only)")]
    NotDecoded,
    /// A camera (or the recording playing in its place) failed.
    #[error("camera fault ({kind}): {detail}")]
    Camera { kind: CameraFault, detail: String },
}

/// What went wrong with a camera, typed so that the daemon and the operator
/// can tell a missing device from a stalled stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraFault {
    /// librealsense itself is unusable (no context, wrong version).
    Library,
    /// No device with the configured serial is connected.
    NotFound,
    /// The device or recording is not the one configured (serial, streams).
    Mismatch,
    /// The recording cannot be opened or read.
    Recording,
    /// No frame within the frame timeout (a stalled or unplugged camera,
    /// or a recording that ended).
    FrameTimeout,
    /// The device did not come back after a hardware reset in time.
    ResetTimeout,
    /// A frame arrived without a stream it must have, or malformed.
    BadFrame,
    /// The views were not captured close enough in time.
    Skew,
    /// The camera's task is not running (stopped, or busy with another capture).
    Unavailable,
    /// A librealsense call blocked past `[[cameras]] call_timeout_ms`.
    CallTimeout,
}

impl std::fmt::Display for CameraFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Library => "library",
            Self::NotFound => "not_found",
            Self::Mismatch => "mismatch",
            Self::Recording => "recording",
            Self::FrameTimeout => "frame_timeout",
            Self::ResetTimeout => "reset_timeout",
            Self::BadFrame => "bad_frame",
            Self::Skew => "skew",
            Self::Unavailable => "unavailable",
            Self::CallTimeout => "call_timeout",
        })
    }
}

impl CaptureError {
    /// A camera fault of the camera at `origin` (its recording or serial),
    /// `camera` its name.
    pub fn camera(
        origin: impl Into<PathBuf>,
        camera: &str,
        kind: CameraFault,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(
            origin,
            camera,
            Problem::Camera {
                kind,
                detail: detail.into(),
            },
        )
    }

    /// The camera fault, when this is one.
    #[must_use]
    pub fn camera_fault(&self) -> Option<CameraFault> {
        match &self.problem {
            Problem::Camera { kind, .. } => Some(*kind),
            _ => None,
        }
    }
}

/// An error reading or validating a capture folder.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureError {
    /// The file the problem is in (capture.json, an image, keypoints.json ...).
    pub file: PathBuf,
    /// JSON path of the offending field, e.g. `cameras[1].color_intrinsics.fx`;
    /// empty when the problem concerns the whole file.
    pub field: String,
    pub problem: Problem,
}

impl CaptureError {
    pub fn new(file: impl Into<PathBuf>, field: impl Into<String>, problem: Problem) -> Self {
        Self {
            file: file.into(),
            field: field.into(),
            problem,
        }
    }
}

impl fmt::Display for CaptureError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}: {}", self.file.display(), self.problem)
        } else {
            write!(
                f,
                "{}: {}: {}",
                self.file.display(),
                self.field,
                self.problem
            )
        }
    }
}

impl std::error::Error for CaptureError {}
