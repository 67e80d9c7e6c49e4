//! The camera-side driver trait and its replay implementation.
//!
//! Lifecycle as STYLE.md: construct from config (no I/O) → `connect` →
//! `activate` → `capture`… → `deactivate` → `shutdown`.

use std::path::PathBuf;

use crate::error::{CaptureError, Problem};
use crate::replay::{read_capture, Capture};

/// Where a source is in its lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceState {
    Constructed,
    Connected,
    Active,
    Inactive,
    Shutdown,
}

/// Something that delivers synchronised two-view RGB-D captures.
pub trait RgbdSource {
    /// Open the device (or recording). No frames flow yet.
    fn connect(&mut self) -> Result<(), CaptureError>;
    /// Start streaming.
    fn activate(&mut self) -> Result<(), CaptureError>;
    /// One capture of all cameras at (as near as the hardware allows) one instant.
    fn capture(&mut self) -> Result<Capture, CaptureError>;
    fn deactivate(&mut self) -> Result<(), CaptureError>;
    fn shutdown(&mut self) -> Result<(), CaptureError>;
    fn state(&self) -> SourceState;
}

/// Plays recorded capture folders in order, then wraps around.
#[derive(Debug)]
pub struct ReplaySource {
    dirs: Vec<PathBuf>,
    next: usize,
    state: SourceState,
}

impl ReplaySource {
    /// Construct from a list of capture folders; touches nothing on disk.
    #[must_use]
    pub fn new(dirs: Vec<PathBuf>) -> Self {
        Self {
            dirs,
            next: 0,
            state: SourceState::Constructed,
        }
    }

    fn require(&self, want: SourceState, op: &str) -> Result<(), CaptureError> {
        if self.state == want {
            Ok(())
        } else {
            Err(CaptureError::new(
                "",
                "",
                Problem::Invalid(format!(
                    "{op} needs state {want:?}, source is {:?}",
                    self.state
                )),
            ))
        }
    }
}

impl RgbdSource for ReplaySource {
    fn connect(&mut self) -> Result<(), CaptureError> {
        self.require(SourceState::Constructed, "connect")?;
        if self.dirs.is_empty() {
            return Err(CaptureError::new(
                "",
                "",
                Problem::Invalid("no capture folders to replay".into()),
            ));
        }
        for d in &self.dirs {
            if !d.join("capture.json").is_file() {
                return Err(CaptureError::new(
                    d.join("capture.json"),
                    "",
                    Problem::MissingFile,
                ));
            }
        }
        self.state = SourceState::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), CaptureError> {
        if self.state == SourceState::Inactive {
            self.state = SourceState::Connected;
        }
        self.require(SourceState::Connected, "activate")?;
        self.state = SourceState::Active;
        Ok(())
    }

    fn capture(&mut self) -> Result<Capture, CaptureError> {
        self.require(SourceState::Active, "capture")?;
        let dir = &self.dirs[self.next % self.dirs.len()];
        self.next += 1;
        read_capture(dir)
    }

    fn deactivate(&mut self) -> Result<(), CaptureError> {
        self.require(SourceState::Active, "deactivate")?;
        self.state = SourceState::Inactive;
        Ok(())
    }

    fn shutdown(&mut self) -> Result<(), CaptureError> {
        self.state = SourceState::Shutdown;
        Ok(())
    }

    fn state(&self) -> SourceState {
        self.state
    }
}
