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
