//! pleura: scan-target localization for a robotic lung-ultrasound cell.
//!
//! The core (`geometry`, `method`, `scene`) is pure: no async runtime, no
//! hardware, no file I/O. `ingest` converts the replay driver's captures
//! into scenes. See `ARCHITECTURE.md`.

pub mod geometry;
pub mod ingest;
pub mod method;
pub mod scene;
pub mod config;
pub mod overlay;
pub mod synth_simple;
