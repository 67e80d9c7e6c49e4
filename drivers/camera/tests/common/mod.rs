//! Helpers shared by the camera crate's tests.
#![allow(dead_code)]

pub mod suite;

#[cfg(feature = "realsense")]
pub mod recordings;
