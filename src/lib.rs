//! pleura: scan-target localization for a robotic lung-ultrasound cell.
//!
//! The core (`geometry`, `method`, `scene`) is pure: no async runtime, no
//! hardware, no file I/O. `ingest` converts the replay driver's captures
//! into scenes; `pipeline` composes capture → pose → targets for every
//! caller. See `ARCHITECTURE.md`.

pub mod calib;
pub mod clock;
pub mod config;
pub mod coord;
pub mod eval;
pub mod geometry;
pub mod ingest;
pub mod method;
pub mod motion;
pub mod overlay;
pub mod pipeline;
pub mod pose;
pub mod protocol;
pub mod scene;
pub mod session;
pub mod synth;
pub mod synth_simple;
