//! RGB-D cameras for pleura: the `pleura-capture/1` replay format, the replay
//! driver that plays recorded captures, and the [`RgbdSource`] trait that the
//! real `RealSense` driver will implement too.
//!
//! This crate knows files, pixels and JSON; it knows nothing of the method.
//! It depends on `image`, `serde`, `nalgebra` and `thiserror` only, so it
//! builds on a machine without librealsense. See `README.md` in this folder.

pub mod call_watch;
pub mod config;
pub mod error;
pub mod format;
pub mod frame;
pub mod median;
pub mod pairing;
pub mod read;
pub mod replay;
pub mod source;

#[cfg(feature = "realsense")]
pub mod realsense;

pub use config::{RealSenseConfig, StreamMode, VisualPreset};
pub use error::{CameraFault, CaptureError, Problem};
pub use format::{
    CameraMeta, CaptureMeta, DeviceRecord, DistortionModel, FrameStamp, IntrinsicsMeta,
    KeypointsFile, Posture, TruthFile, TruthTarget, FORMAT_V1,
};
pub use frame::{ColorImage, DepthImage};
pub use median::DepthMedian;
pub use replay::{
    keypoints_file_name, read_capture, read_capture_with, read_keypoints_named, write_capture,
    write_capture_compressed, write_keypoints_named, Capture, ColorRead, PngCompression, View,
};
pub use source::{ReplaySource, RgbdSource, SourceState};
