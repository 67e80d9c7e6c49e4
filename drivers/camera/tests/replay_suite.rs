//! The replay driver through the shared driver suite.

mod common;

use std::path::PathBuf;

use pleura_camera::{read_capture, ReplaySource, RgbdSource};

fn torso() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sim-fixtures/torso-01")
}

#[test]
fn replay_source_passes_the_driver_suite() {
    let want = read_capture(&torso()).expect("fixture");
    common::suite::lifecycle(ReplaySource::new(vec![torso()]), &want);
}

#[test]
fn replay_source_refuses_a_folder_without_a_capture() {
    let mut s = ReplaySource::new(vec![PathBuf::from("/nonexistent/pleura")]);
    assert!(s.connect().is_err());
    let mut s = ReplaySource::new(Vec::new());
    assert!(s.connect().is_err());
}
