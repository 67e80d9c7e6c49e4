//! The driver test suite every `RgbdSource` passes: the lifecycle (each
//! call refused out of order, with the state unchanged), and the frame
//! contents against the capture the source was made from.

use pleura_camera::{Capture, RgbdSource, SourceState};

/// How close a driver's intrinsics must be to the capture's: librealsense
/// carries them as f32, the replay reader as f64.
pub const F32_REL: f64 = 1e-6;

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= F32_REL * b.abs().max(1.0),
        "{what}: {a} vs {b}"
    );
}

/// Every view of `got` carries `want`'s images and calibration.
pub fn same_frames(got: &Capture, want: &Capture) {
    assert_eq!(got.views.len(), want.views.len(), "number of views");
    for w in &want.views {
        let g = got
            .views
            .iter()
            .find(|g| g.meta.name == w.meta.name)
            .unwrap_or_else(|| panic!("no view {}", w.meta.name));
        let n = &w.meta.name;
        for (gi, wi, s) in [
            (&g.meta.color_intrinsics, &w.meta.color_intrinsics, "colour"),
            (&g.meta.depth_intrinsics, &w.meta.depth_intrinsics, "depth"),
        ] {
            assert_eq!((gi.width, gi.height), (wi.width, wi.height), "{n} {s} size");
            assert_eq!(gi.model, wi.model, "{n} {s} model");
            for (a, b, f) in [
                (gi.fx, wi.fx, "fx"),
                (gi.fy, wi.fy, "fy"),
                (gi.cx, wi.cx, "cx"),
                (gi.cy, wi.cy, "cy"),
            ] {
                close(a, b, &format!("{n} {s} {f}"));
            }
            for (a, b) in gi.coeffs.iter().zip(&wi.coeffs) {
                close(*a, *b, &format!("{n} {s} coeffs"));
            }
        }
        match (&g.meta.color_from_depth, &w.meta.color_from_depth) {
            (Some(a), Some(b)) => {
                for r in 0..4 {
                    for c in 0..4 {
                        close(a[r][c], b[r][c], &format!("{n} color_from_depth[{r}][{c}]"));
                    }
                }
            }
            (a, b) => assert_eq!(a.is_some(), b.is_some(), "{n} color_from_depth"),
        }
        assert_eq!(
            g.meta.base_from_color, w.meta.base_from_color,
            "{n} base_from_color"
        );
        close(
            g.meta.depth_scale_m,
            w.meta.depth_scale_m,
            &format!("{n} depth scale"),
        );
        assert_eq!(g.depth.raw, w.depth.raw, "{n} depth values");
        assert!(g.color.is_some(), "{n} colour decoded");
        assert_eq!(g.color, w.color, "{n} colour values");
    }
}

/// Drive `src` through its lifecycle; every capture it gives equals
/// `want`'s frames.
pub fn lifecycle<S: RgbdSource>(mut src: S, want: &Capture) {
    assert_eq!(src.state(), SourceState::Constructed);
    assert!(src.capture().is_err(), "capture before connect");
    assert!(src.activate().is_err(), "activate before connect");
    assert!(src.deactivate().is_err(), "deactivate before connect");
    assert_eq!(
        src.state(),
        SourceState::Constructed,
        "refusals change nothing"
    );
    src.connect().expect("connect");
    assert_eq!(src.state(), SourceState::Connected);
    assert!(src.connect().is_err(), "connect twice");
    assert!(src.capture().is_err(), "capture before activate");
    src.activate().expect("activate");
    assert_eq!(src.state(), SourceState::Active);
    let a = src.capture().expect("capture");
    same_frames(&a, want);
    let b = src.capture().expect("second capture");
    same_frames(&b, want);
    src.deactivate().expect("deactivate");
    assert_eq!(src.state(), SourceState::Inactive);
    assert!(src.capture().is_err(), "capture while inactive");
    src.activate().expect("activate again");
    same_frames(&src.capture().expect("capture after reactivation"), want);
    src.shutdown().expect("shutdown");
    assert_eq!(src.state(), SourceState::Shutdown);
    assert!(src.capture().is_err(), "capture after shutdown");
}
