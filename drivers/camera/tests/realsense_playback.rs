//! The RealSense driver through the real librealsense, playing recordings
//! of capture folders made with pyrealsense2's software device and recorder
//! (`scripts/make_recordings.py`). `cargo test --features realsense --
//! realsense playback recording` selects these.
#![cfg(feature = "realsense")]

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::recordings::{self, Recordings};
use pleura_camera::realsense::{
    Backoff, CameraWorker, Health, RealSenseCamera, RealSenseSource, Report,
};
use pleura_camera::{read_capture, CameraFault, Capture, Problem, RealSenseConfig, RgbdSource};

fn fixture() -> Capture {
    read_capture(&recordings::torso()).expect("torso-01 reads")
}

/// Loops, 20 frames at 30 Hz, no noise.
fn plain() -> Option<Recordings> {
    recordings::make("plain", &recordings::torso(), &["--frames", "20"])
}

fn config(rec: &Recordings, name: &str, want: &Capture) -> RealSenseConfig {
    let (serial, file) = &rec.cameras[name];
    let mut c = RealSenseConfig::playback(name, file);
    c.serial = Some(serial.clone());
    c.loop_playback = true;
    c.settle_frames = 2;
    c.frame_timeout_ms = 2000;
    c.base_from_color = Some(
        want.views
            .iter()
            .find(|v| v.meta.name == name)
            .expect("view")
            .meta
            .base_from_color,
    );
    c
}

fn source(
    rec: &Recordings,
    want: &Capture,
    tweak: impl Fn(&mut RealSenseConfig),
) -> RealSenseSource {
    let cams = want
        .views
        .iter()
        .map(|v| {
            let mut c = config(rec, &v.meta.name, want);
            tweak(&mut c);
            let bfc = c.base_from_color.expect("calibrated");
            (c, bfc)
        })
        .collect();
    RealSenseSource::new(cams, Backoff::default(), Duration::from_millis(200), 3)
}

fn camera(c: RealSenseConfig) -> RealSenseCamera {
    let bfc = c.base_from_color.unwrap_or([
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]);
    RealSenseCamera::new(c, bfc)
}

#[test]
fn playback_source_passes_the_driver_suite() {
    let Some(rec) = plain() else { return };
    let want = fixture();
    common::suite::lifecycle(source(&rec, &want, |_| {}), &want);
}

#[test]
fn playback_two_devices_by_serial_carry_the_fixture_and_their_stamps() {
    let Some(rec) = plain() else { return };
    let want = fixture();
    let mut src = source(&rec, &want, |_| {});
    src.connect().expect("connect");
    src.activate().expect("activate");
    let got = src.capture().expect("capture");
    common::suite::same_frames(&got, &want);
    let skew = src.last_skew_ms().expect("skew measured");
    assert!((0.0..=200.0).contains(&skew), "skew {skew} ms");
    for v in &got.views {
        let (serial, file) = &rec.cameras[&v.meta.name];
        assert_eq!(v.meta.serial.as_deref(), Some(serial.as_str()));
        assert!(!v.meta.depth_registered_to_color);
        let d = v.meta.device.as_ref().expect("device record");
        assert_eq!(d.product, "Intel RealSense D415");
        assert_eq!(d.firmware, "5.16.0.1");
        assert_eq!(d.usb, "3.2");
        assert_eq!(d.preset, "recorded");
        assert_eq!(
            d.playback.as_deref(),
            Some(file.display().to_string().as_str())
        );
        assert_eq!(d.depth_frames, 1);
        assert_eq!(d.depth.domain, "hardware_clock");
        // The script stamps frame n at n / 30 s on the device clock.
        assert!(
            (d.depth.timestamp_ms - d.depth.number as f64 * 1000.0 / 30.0).abs() < 1e-3,
            "{:?}",
            d.depth
        );
        assert!(d.color.host_s > 1.7e9 && d.color.host_s.is_finite());
    }
    // Captures are taken from frames that arrive after the request.
    let again = src.capture().expect("second capture");
    for (a, b) in got.views.iter().zip(&again.views) {
        let (a, b) = (
            a.meta.device.as_ref().expect("d"),
            b.meta.device.as_ref().expect("d"),
        );
        assert!(
            b.color.host_s > a.color.host_s,
            "{} then {}",
            a.color.host_s,
            b.color.host_s
        );
    }
    src.shutdown().expect("shutdown");
}

/// librealsense's align against our own reprojection: each depth pixel
/// deprojected with the depth intrinsics, moved by `color_from_depth`,
/// its footprint (the projections of its corners) filled in colour, the
/// nearest surface kept — what librealsense's align block is documented to
/// do. Where both have depth, 99 % of the values lie within the range of
/// our reprojection around the pixel (±1 unit); the coverage is the same
/// to 1 %.
#[test]
fn playback_aligned_depth_matches_an_independent_reprojection() {
    let Some(rec) = plain() else { return };
    let want = fixture();
    let mut src = source(&rec, &want, |c| c.align_depth_to_color = true);
    src.connect().expect("connect");
    src.activate().expect("activate");
    let got = src.capture().expect("capture");
    for w in &want.views {
        let g = got
            .views
            .iter()
            .find(|g| g.meta.name == w.meta.name)
            .expect("view");
        assert!(g.meta.depth_registered_to_color);
        assert_eq!(g.meta.depth_intrinsics, g.meta.color_intrinsics);
        let (ci, di) = (&w.meta.color_intrinsics, &w.meta.depth_intrinsics);
        assert_eq!((g.depth.width, g.depth.height), (ci.width, ci.height));
        let m = w.meta.color_from_depth.expect("extrinsic");
        let mut ours = vec![0u16; (ci.width * ci.height) as usize];
        for y in 0..di.height {
            for x in 0..di.width {
                let raw = w.depth.raw_at(x, y);
                if raw == 0 {
                    continue;
                }
                let z = f64::from(raw) * w.depth.scale_m;
                // The pixel's footprint: its corners projected into colour.
                let corner = |dx: f64, dy: f64| {
                    let p = [
                        (f64::from(x) + dx - di.cx) / di.fx * z,
                        (f64::from(y) + dy - di.cy) / di.fy * z,
                        z,
                    ];
                    let q: Vec<f64> = (0..3)
                        .map(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
                        .collect();
                    (
                        (q[0] / q[2] * ci.fx + ci.cx + 0.5).floor(),
                        (q[1] / q[2] * ci.fy + ci.cy + 0.5).floor(),
                    )
                };
                let (u0, v0) = corner(-0.5, -0.5);
                let (u1, v1) = corner(0.5, 0.5);
                let (w_, h_) = (f64::from(ci.width), f64::from(ci.height));
                if u0 < 0.0 || v0 < 0.0 || u1 >= w_ || v1 >= h_ {
                    continue;
                }
                for v in v0 as u32..=v1 as u32 {
                    for u in u0 as u32..=u1 as u32 {
                        let i = (v * ci.width + u) as usize;
                        if ours[i] == 0 || raw < ours[i] {
                            ours[i] = raw;
                        }
                    }
                }
            }
        }
        // A colour pixel on a footprint's border can take either
        // neighbour's depth (float rounding decides): agree means within
        // the range our reprojection has in its 3x3 neighbourhood, ±1 unit.
        let (wc, hc) = (ci.width as usize, ci.height as usize);
        let (mut both, mut agree, mut theirs_n, mut ours_n) = (0usize, 0usize, 0usize, 0usize);
        for (i, (a, b)) in g.depth.raw.iter().zip(&ours).enumerate() {
            theirs_n += usize::from(*a != 0);
            ours_n += usize::from(*b != 0);
            if *a == 0 || *b == 0 {
                continue;
            }
            both += 1;
            let (x, y) = (i % wc, i / wc);
            let (mut lo, mut hi) = (u16::MAX, 0u16);
            for yy in y.saturating_sub(1)..=(y + 1).min(hc - 1) {
                for xx in x.saturating_sub(1)..=(x + 1).min(wc - 1) {
                    let o = ours[yy * wc + xx];
                    if o != 0 {
                        lo = lo.min(o);
                        hi = hi.max(o);
                    }
                }
            }
            agree += usize::from(*a + 1 >= lo && *a <= hi + 1);
        }
        let n = &w.meta.name;
        assert!(
            ours_n > 10_000,
            "{n}: our reprojection covers {ours_n} pixels"
        );
        assert!(
            (theirs_n as f64 - ours_n as f64).abs() <= 0.01 * ours_n as f64,
            "{n}: aligned depth covers {theirs_n} pixels, the reprojection {ours_n}"
        );
        assert!(
            agree as f64 >= 0.99 * both as f64,
            "{n}: {agree} of {both} shared pixels agree"
        );
    }
}

/// Each pixel is 50 mm off in one frame of every five: one frame shows
/// it, the median of five distinct frames gives the recording back.
#[test]
fn playback_temporal_median_restores_noisy_recordings() {
    let Some(rec) = recordings::make(
        "noisy",
        &recordings::torso(),
        &["--frames", "30", "--noise-every", "5"],
    ) else {
        return;
    };
    let want = fixture();
    let mut one = source(&rec, &want, |_| {});
    one.connect().expect("connect");
    one.activate().expect("activate");
    let single = one.capture().expect("capture");
    for (g, w) in single.views.iter().zip(&want.views) {
        let off = g
            .depth
            .raw
            .iter()
            .zip(&w.depth.raw)
            .filter(|(a, b)| a != b)
            .count();
        let valid = w.depth.raw.iter().filter(|v| **v != 0).count();
        assert!(
            (off as f64) > 0.1 * valid as f64,
            "{}: a single frame differs at only {off} of {valid} pixels",
            w.meta.name
        );
    }
    one.shutdown().expect("shutdown");
    let mut med = source(&rec, &want, |c| c.median_frames = 5);
    med.connect().expect("connect");
    med.activate().expect("activate");
    let got = med.capture().expect("capture");
    common::suite::same_frames(&got, &want);
    for v in &got.views {
        assert_eq!(v.meta.device.as_ref().expect("device").depth_frames, 5);
    }
}

/// A recording that ends (no loop): the frame timeout is a camera fault,
/// reported; the worker closes it and opens it again, and the camera is
/// back (a recording starts over when reopened).
#[test]
fn playback_recording_that_ends_is_a_frame_timeout_fault_then_recovers() {
    let Some(rec) = plain() else { return };
    let want = fixture();
    let mut c = config(&rec, "cam0", &want);
    c.loop_playback = false;
    c.frame_timeout_ms = 300;
    let seen: Arc<Mutex<Vec<Health>>> = Arc::default();
    let s2 = seen.clone();
    let mut w = CameraWorker::spawn(
        c.clone(),
        c.base_from_color.expect("calibrated"),
        Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(400),
        },
        Some(Arc::new(move |_, r: Report<'_>| {
            if let Report::Health(h) = r {
                s2.lock().expect("lock").push(h.clone());
            }
        })),
    )
    .expect("spawn");
    assert!(matches!(
        w.wait_started(Duration::from_secs(10)),
        Health::Streaming { .. }
    ));
    let first = w
        .grab(Duration::from_secs(5))
        .expect("a frame while it plays");
    common::suite::same_frames(
        &Capture {
            views: vec![first.view],
            ..want.clone()
        },
        &Capture {
            views: vec![want.views[0].clone()],
            ..want.clone()
        },
    );
    // 20 frames at 30 Hz: it ends within a second; then grabs fail typed.
    let end = Instant::now() + Duration::from_secs(10);
    let err = loop {
        match w.grab(Duration::from_secs(3)) {
            Ok(_) => assert!(Instant::now() < end, "the recording never ended"),
            Err(e) => break e,
        }
    };
    assert!(
        matches!(
            err.camera_fault(),
            Some(CameraFault::FrameTimeout | CameraFault::Unavailable)
        ),
        "{err}"
    );
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let h = seen.lock().expect("lock").clone();
        let fault = h.iter().position(|h| {
            matches!(h, Health::Fault { error, retry_in } if error.camera_fault() == Some(CameraFault::FrameTimeout) && !retry_in.is_zero())
        });
        if let Some(i) = fault {
            if h[i..].iter().any(|h| matches!(h, Health::Streaming { .. })) {
                break;
            }
        }
        assert!(Instant::now() < end, "no fault then recovery: {h:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let msg = seen
        .lock()
        .expect("lock")
        .iter()
        .find_map(|h| match h {
            Health::Fault { error, .. } => Some(error.to_string()),
            _ => None,
        })
        .expect("fault");
    assert!(msg.contains("Frame didn't arrive within 300 ms"), "{msg}");
    assert!(msg.contains("cam0"), "{msg}");
    w.grab(Duration::from_secs(5))
        .expect("a frame after recovery");
    w.stop();
    assert_eq!(w.health(), Health::Stopped);
}

#[test]
fn realsense_unknown_serial_is_not_found_and_a_wrong_recording_a_mismatch() {
    let Some(rec) = plain() else { return };
    let quit = AtomicBool::new(false);
    let mut c = RealSenseConfig::playback("cam0", "unused.bag");
    c.playback = None;
    c.serial = Some("000000000000".into());
    let mut cam = camera(c);
    let e = cam.connect().expect_err("no such device");
    assert_eq!(e.camera_fault(), Some(CameraFault::NotFound), "{e}");
    assert!(e.to_string().contains("000000000000"), "{e}");
    let want = fixture();
    let mut c = config(&rec, "cam0", &want);
    c.serial = Some("999999999999".into());
    let mut cam = camera(c);
    cam.connect().expect("the file exists");
    let e = cam.activate(&quit).expect_err("serial differs");
    assert_eq!(e.camera_fault(), Some(CameraFault::Mismatch), "{e}");
    assert!(e.to_string().contains(&rec.cameras["cam0"].0), "{e}");
}

#[test]
fn playback_corrupt_or_missing_recording_is_refused() {
    let Some(rec) = plain() else { return };
    let quit = AtomicBool::new(false);
    let dir = rec.dir.join("bad");
    std::fs::create_dir_all(&dir).expect("dir");
    let good = std::fs::read(&rec.cameras["cam0"].1).expect("read");
    let cases: [(&str, Vec<u8>); 3] = [
        ("garbage.bag", b"this is not a rosbag\n".repeat(100)),
        ("truncated.bag", good[..good.len() / 3].to_vec()),
        ("empty.bag", Vec::new()),
    ];
    for (name, bytes) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).expect("write");
        let mut c = RealSenseConfig::playback("cam0", &p);
        c.settle_frames = 2;
        c.frame_timeout_ms = 500;
        let mut cam = camera(c);
        cam.connect().expect("the file exists");
        let e = match cam.activate(&quit) {
            Err(e) => e,
            Ok(()) => cam
                .grab(&quit)
                .expect_err("a corrupt recording gives no frames"),
        };
        assert!(
            matches!(
                e.camera_fault(),
                Some(CameraFault::Recording | CameraFault::FrameTimeout)
            ),
            "{name}: {e}"
        );
        assert!(e.to_string().contains(name), "{name}: {e}");
    }
    let mut cam = camera(RealSenseConfig::playback(
        "cam0",
        Path::new("/nonexistent/x.bag"),
    ));
    let e = cam.connect().expect_err("missing");
    assert_eq!(e.problem, Problem::MissingFile);
    let mut cam = camera(RealSenseConfig::playback("cam0", &rec.dir));
    assert_eq!(
        cam.connect().expect_err("a folder").problem,
        Problem::NotARegularFile
    );
}

/// A rotated depth-to-colour extrinsic and distortion coefficients survive
/// the recording: librealsense's column-major rotation is read back as the
/// capture's row-major matrix, not its transpose.
#[test]
fn playback_rotated_extrinsic_and_distortion_round_trip() {
    let dir = std::env::temp_dir().join(format!("pleura-rot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    for f in std::fs::read_dir(recordings::torso()).expect("torso") {
        let f = f.expect("entry").path();
        std::fs::copy(&f, dir.join(f.file_name().expect("name"))).expect("copy");
    }
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("capture.json")).expect("read"))
            .expect("json");
    // 5° about an oblique axis: not symmetric, so a transpose shows.
    let (a, k) = (5f64.to_radians(), [0.6f64, 0.0, 0.8]);
    let (s, c) = a.sin_cos();
    let r = |i: usize, j: usize| {
        let kk = k[i] * k[j] * (1.0 - c);
        let cross = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
        kk + if i == j { c } else { 0.0 } + s * cross[i][j]
    };
    let m: Vec<Vec<f64>> = (0..4)
        .map(|i| {
            (0..4)
                .map(|j| match (i, j) {
                    (3, 3) => 1.0,
                    (3, _) => 0.0,
                    (_, 3) => [0.015, -0.002, 0.001][i],
                    _ => r(i, j),
                })
                .collect()
        })
        .collect();
    for cam in meta["cameras"].as_array_mut().expect("cameras") {
        cam["color_from_depth"] = serde_json::json!(m);
        cam["color_intrinsics"]["model"] = "inverse_brown_conrady".into();
        cam["color_intrinsics"]["coeffs"] = serde_json::json!([0.12, -0.25, 0.001, -0.0005, 0.09]);
    }
    std::fs::write(
        dir.join("capture.json"),
        serde_json::to_string_pretty(&meta).expect("json"),
    )
    .expect("write");
    let want = read_capture(&dir).expect("edited capture reads");
    let Some(rec) = recordings::make("rotated", &dir, &["--frames", "10"]) else {
        return;
    };
    let mut src = source(&rec, &want, |_| {});
    src.connect().expect("connect");
    src.activate().expect("activate");
    common::suite::same_frames(&src.capture().expect("capture"), &want);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A camera that is closed leaves none of librealsense's threads behind.
/// Before, two handles realsense-rust 1.3 never releases (the pipeline
/// profile's device, forgotten by `stop`, and a frame's sensor, taken per
/// frame for the depth units) kept every played device alive with its
/// threads, four a camera, until exit, where one reaching the end of its
/// recording logged through a logger already destroyed: the exit-time
/// SIGSEGV of this binary, about one run in ten. librealsense's threads
/// take the name of the thread that made them, so the camera runs on a
/// thread of its own name and none of that name may outlive it.
#[test]
fn a_closed_camera_leaves_no_librealsense_thread_behind() {
    let Some(rec) = plain() else { return };
    let want = fixture();
    let named = |name: &str| {
        std::fs::read_dir("/proc/self/task")
            .expect("/proc/self/task")
            .filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("comm")).ok())
            .filter(|c| c.trim() == name)
            .count()
    };
    for (name, explicit) in [("rs-leak-shut", true), ("rs-leak-drop", false)] {
        let c = config(&rec, "cam0", &want);
        let streaming = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                let quit = AtomicBool::new(false);
                let mut cam = camera(c);
                cam.connect().expect("connect");
                cam.activate(&quit).expect("activate");
                for _ in 0..3 {
                    cam.grab(&quit).expect("a frame");
                }
                let n = named(name);
                if explicit {
                    cam.shutdown();
                }
                drop(cam);
                n
            })
            .expect("spawn")
            .join()
            .expect("the camera's thread");
        assert!(
            streaming > 1,
            "{name}: librealsense's threads not seen ({streaming})"
        );
        let end = Instant::now() + Duration::from_secs(3);
        while named(name) > 0 && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert_eq!(
            named(name),
            0,
            "{name}: librealsense threads outlived the camera"
        );
    }
}
