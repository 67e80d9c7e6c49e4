//! Every validation rule of the capture reader, each with the file and
//! field it must name.

use std::path::{Path, PathBuf};

use pleura_camera::format::{validate_rigid, FORMAT_V1};
use pleura_camera::{
    read_capture, write_capture, CameraMeta, Capture, CaptureMeta, ColorImage, DepthImage,
    DistortionModel, IntrinsicsMeta, KeypointsFile, Posture, Problem, View,
};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pleura-cam-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn k(w: u32, h: u32) -> IntrinsicsMeta {
    IntrinsicsMeta {
        width: w,
        height: h,
        fx: 10.0,
        fy: 10.0,
        cx: 4.0,
        cy: 3.0,
        model: DistortionModel::None,
        coeffs: [0.0; 5],
    }
}

fn identity() -> [[f64; 4]; 4] {
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn capture() -> Capture {
    let views = (0..2)
        .map(|i| View {
            meta: CameraMeta {
                name: format!("cam{i}"),
                serial: None,
                color: format!("cam{i}_color.png"),
                depth: format!("cam{i}_depth.png"),
                depth_scale_m: 0.001,
                depth_registered_to_color: false,
                color_intrinsics: k(8, 6),
                depth_intrinsics: k(8, 6),
                color_from_depth: None,
                base_from_color: identity(),
                device: None,
            },
            color: Some(ColorImage::new(8, 6)),
            depth: DepthImage {
                width: 8,
                height: 6,
                raw: vec![700; 48],
                scale_m: 0.001,
            },
        })
        .collect::<Vec<_>>();
    Capture {
        dir: PathBuf::new(),
        meta: CaptureMeta {
            format: FORMAT_V1.into(),
            posture: Posture::Front,
            source: "test".into(),
            cameras: views.iter().map(|v| v.meta.clone()).collect(),
            head_direction_in_base: None,
        },
        views,
        keypoints: Some(KeypointsFile {
            model: "test".into(),
            layout: "coco17".into(),
            views: [("cam0".to_owned(), vec![[1.0, 2.0, 0.9]; 17])]
                .into_iter()
                .collect(),
        }),
        truth: None,
    }
}

fn written(name: &str) -> PathBuf {
    let d = tmp(name);
    write_capture(&d, &capture()).expect("writes");
    d
}

fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json");
    f(&mut v);
    std::fs::write(path, serde_json::to_string(&v).expect("ser")).expect("write");
}

#[test]
fn round_trip() {
    let d = written("ok");
    let c = read_capture(&d).expect("reads");
    assert_eq!(c.views.len(), 2);
    assert_eq!(c.views[0].depth.raw, vec![700; 48]);
    assert!(c.keypoints.is_some() && c.truth.is_none());
}

#[test]
fn missing_capture_json() {
    let d = written("nojson");
    std::fs::remove_file(d.join("capture.json")).expect("rm");
    let e = read_capture(&d).expect_err("must fail");
    assert_eq!(e.problem, Problem::MissingFile);
    assert!(e.file.ends_with("capture.json"));
}

#[test]
fn unknown_format_version() {
    let d = written("fmt");
    edit_json(&d.join("capture.json"), |v| {
        v["format"] = "pleura-capture/9".into();
    });
    let e = read_capture(&d).expect_err("must fail");
    assert_eq!(e.field, "format");
    assert!(matches!(e.problem, Problem::UnknownFormat { .. }));
}

#[test]
fn missing_image() {
    let d = written("noimg");
    std::fs::remove_file(d.join("cam1_depth.png")).expect("rm");
    let e = read_capture(&d).expect_err("must fail");
    assert_eq!(e.problem, Problem::MissingFile);
    assert!(e.file.ends_with("cam1_depth.png"));
}

#[test]
fn wrong_size() {
    let d = written("size");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][0]["color_intrinsics"]["width"] = 10.into();
    });
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam0_color.png"));
    assert!(
        matches!(
            e.problem,
            Problem::WrongSize {
                expected_w: 10,
                found_w: 8,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn wrong_bit_depth() {
    let d = written("bits");
    image::GrayImage::new(8, 6)
        .save(d.join("cam0_depth.png"))
        .expect("save");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam0_depth.png"));
    assert!(matches!(e.problem, Problem::WrongPixelFormat { .. }), "{e}");
    let d = written("bits2");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(8, 6)
        .save(d.join("cam1_color.png"))
        .expect("save");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam1_color.png"));
    assert!(matches!(e.problem, Problem::WrongPixelFormat { .. }), "{e}");
}

#[test]
fn corrupt_image() {
    let d = written("corrupt");
    std::fs::write(d.join("cam0_color.png"), b"not a png").expect("write");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam0_color.png"));
    assert!(
        matches!(e.problem, Problem::Decode(_) | Problem::Io(_)),
        "{e}"
    );
}

#[test]
fn non_rigid_and_non_finite_matrices() {
    let d = written("rigid");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][1]["base_from_color"][0][0] = 1.1.into();
    });
    let e = read_capture(&d).expect_err("must fail");
    assert_eq!(e.field, "cameras[1].base_from_color");
    assert!(matches!(e.problem, Problem::NotRigid { .. }));
    let d = written("lastrow");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][0]["color_from_depth"] =
            serde_json::json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]);
    });
    let e = read_capture(&d).expect_err("must fail");
    assert_eq!(e.field, "cameras[0].color_from_depth");
    // JSON cannot carry NaN; the validator itself must still reject it.
    let mut m = identity();
    m[1][3] = f64::NAN;
    let e = validate_rigid(&m, Path::new("x.json"), "m").expect_err("nan");
    assert_eq!(
        (e.field.as_str(), e.problem),
        ("m[1][3]", Problem::NotFinite)
    );
    let mut m = identity();
    m[0][0] = -1.0; // a reflection is orthonormal but not a rotation
    assert!(validate_rigid(&m, Path::new("x.json"), "m").is_err());
}

#[test]
fn bad_intrinsics_and_scale() {
    for (field, value, name) in [
        (
            "fx",
            serde_json::json!(0.0),
            "cameras[0].color_intrinsics.fx",
        ),
        ("model", serde_json::json!("fisheye"), ""),
        // Regression (fuzz): a principal point of 1e308 passed and a
        // projection's pixel overflowed integer arithmetic (a panic).
        (
            "cy",
            serde_json::json!(1e308),
            "cameras[0].color_intrinsics.cy",
        ),
        (
            "cx",
            serde_json::json!(-0.5),
            "cameras[0].color_intrinsics.cx",
        ),
        (
            "cx",
            serde_json::json!(8.5),
            "cameras[0].color_intrinsics.cx",
        ),
        (
            "fy",
            serde_json::json!(1e6),
            "cameras[0].color_intrinsics.fy",
        ),
    ] {
        let d = written(&format!("intr-{field}"));
        edit_json(&d.join("capture.json"), |v| {
            v["cameras"][0]["color_intrinsics"][field] = value;
        });
        let e = read_capture(&d).expect_err("must fail");
        assert_eq!(e.field, name, "{e}");
    }
    let d = written("scale");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][0]["depth_scale_m"] = (-1.0).into();
    });
    assert_eq!(
        read_capture(&d).expect_err("fail").field,
        "cameras[0].depth_scale_m"
    );
    let d = written("reg");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][0]["depth_registered_to_color"] = true.into();
        v["cameras"][0]["depth_intrinsics"]["fx"] = 11.0.into();
    });
    assert_eq!(
        read_capture(&d).expect_err("fail").field,
        "cameras[0].depth_intrinsics"
    );
    let d = written("dup");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][1]["name"] = "cam0".into();
    });
    assert_eq!(read_capture(&d).expect_err("fail").field, "cameras[1].name");
    let d = written("path");
    edit_json(&d.join("capture.json"), |v| {
        v["cameras"][1]["color"] = "../../etc/passwd".into();
    });
    assert_eq!(
        read_capture(&d).expect_err("fail").field,
        "cameras[1].color"
    );
}

#[test]
fn bad_keypoints_and_truth() {
    let d = written("kp-rows");
    edit_json(&d.join("keypoints.json"), |v| {
        v["views"]["cam0"] = serde_json::json!([[1, 2, 0.5]]);
    });
    let e = read_capture(&d).expect_err("fail");
    assert!(
        e.file.ends_with("keypoints.json") && e.field == "views.cam0",
        "{e}"
    );
    let d = written("kp-view");
    edit_json(&d.join("keypoints.json"), |v| {
        v["views"]["cam7"] = v["views"]["cam0"].clone();
    });
    assert_eq!(read_capture(&d).expect_err("fail").field, "views.cam7");
    let d = written("kp-conf");
    edit_json(&d.join("keypoints.json"), |v| {
        v["views"]["cam0"][3][2] = 3.0.into();
    });
    assert_eq!(
        read_capture(&d).expect_err("fail").field,
        "views.cam0[3][2]"
    );
    let d = written("truth");
    std::fs::write(
        d.join("truth.json"),
        r#"{"targets": {"T1": {"position_in_base": [0,0,0], "normal_in_base": [0,0,2]}}}"#,
    )
    .expect("write");
    let e = read_capture(&d).expect_err("fail");
    assert!(
        e.file.ends_with("truth.json") && e.field == "targets.T1.normal_in_base",
        "{e}"
    );
    let d = written("truth-json");
    std::fs::write(d.join("truth.json"), "{").expect("write");
    assert!(matches!(
        read_capture(&d).expect_err("fail").problem,
        Problem::Json(_)
    ));
}

#[test]
fn replay_source_lifecycle() {
    use pleura_camera::{ReplaySource, RgbdSource, SourceState};
    let d = written("src");
    let mut s = ReplaySource::new(vec![d]);
    assert!(s.capture().is_err(), "capture before connect must fail");
    s.connect().expect("connect");
    s.activate().expect("activate");
    assert_eq!(s.state(), SourceState::Active);
    assert_eq!(s.capture().expect("capture").views.len(), 2);
    s.deactivate().expect("deactivate");
    assert!(s.capture().is_err());
    s.shutdown().expect("shutdown");
    let mut bad = ReplaySource::new(vec![tmp("nothing")]);
    assert!(bad.connect().is_err());
}

#[test]
fn special_files_oversized_files_and_truncated_images_are_refused_naming_the_file() {
    // capture.json that is /dev/zero: refused without reading.
    let d = written("devzero");
    std::fs::remove_file(d.join("capture.json")).expect("rm");
    std::os::unix::fs::symlink("/dev/zero", d.join("capture.json")).expect("symlink");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("capture.json"));
    assert_eq!(e.problem, Problem::NotARegularFile);
    // A FIFO as keypoints.json: refused at once (opening it would block).
    let d = written("fifo");
    std::fs::remove_file(d.join("keypoints.json")).expect("rm");
    let made = std::process::Command::new("mkfifo")
        .arg(d.join("keypoints.json"))
        .status();
    if made.is_ok_and(|s| s.success()) {
        let t = std::time::Instant::now();
        let e = read_capture(&d).expect_err("must fail");
        assert!(e.file.ends_with("keypoints.json"), "{e}");
        assert_eq!(e.problem, Problem::NotARegularFile);
        assert!(t.elapsed() < std::time::Duration::from_secs(2));
    }
    // An oversized capture.json.
    let d = written("big");
    std::fs::write(d.join("capture.json"), vec![b' '; 17 << 20]).expect("write");
    let e = read_capture(&d).expect_err("must fail");
    assert!(matches!(e.problem, Problem::TooLarge { .. }), "{e}");
    // A depth PNG larger than its intrinsics: refused from its header.
    let d = written("huge");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(4000, 3000)
        .save(d.join("cam0_depth.png"))
        .expect("save");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam0_depth.png"));
    assert!(
        matches!(e.problem, Problem::WrongSize { found_w: 4000, .. }),
        "{e}"
    );
    // A colour JPEG truncated to half its bytes.
    let d = written("jpeg");
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 90)
        .encode_image(&image::RgbImage::from_fn(8, 6, |x, y| {
            image::Rgb([(x * 30) as u8, (y * 40) as u8, 9])
        }))
        .expect("jpeg");
    std::fs::write(d.join("cam0_color.png"), &jpg[..jpg.len() / 2]).expect("write");
    let e = read_capture(&d).expect_err("must fail");
    assert!(e.file.ends_with("cam0_color.png"));
    assert!(matches!(e.problem, Problem::Decode(_)), "{e}");
    // The whole JPEG reads.
    std::fs::write(d.join("cam0_color.png"), &jpg).expect("write");
    read_capture(&d).expect("a whole JPEG reads");
}

#[test]
fn both_compressions_round_trip_every_sample_exactly() {
    for (name, c) in [
        ("png-default", pleura_camera::PngCompression::Default),
        ("png-fast", pleura_camera::PngCompression::Fast),
    ] {
        let mut cap = capture();
        for (i, v) in cap.views.iter_mut().enumerate() {
            for (j, d) in v.depth.raw.iter_mut().enumerate() {
                // Both bytes vary: a swapped byte order would show.
                *d = (j as u16 * 1031 + i as u16 * 7) | 0x0100;
            }
            for (j, p) in v.color.as_mut().expect("colour").rgb.iter_mut().enumerate() {
                *p = (j * 37 % 251) as u8;
            }
        }
        let d = tmp(name);
        pleura_camera::write_capture_compressed(&d, &cap, c).expect("writes");
        let back = read_capture(&d).expect("reads");
        for (a, b) in cap.views.iter().zip(&back.views) {
            assert_eq!(a.depth.raw, b.depth.raw, "{name}");
            assert!(b.color.is_some(), "{name}");
            assert_eq!(a.color, b.color, "{name}");
        }
    }
}

/// Read for depth only, the colour images are checked, not decoded: what
/// their header can show is still refused, a corrupt pixel stream is not
/// read at all, and asking for the colour says it was not decoded.
#[test]
fn colour_checked_not_decoded() {
    use pleura_camera::{read_capture_with, ColorRead};
    let d = written("hdr-ok");
    let c = read_capture_with(&d, ColorRead::HeaderOnly).expect("reads");
    assert!(c.views.iter().all(|v| v.color.is_none()));
    assert_eq!(c.views[0].depth.raw, vec![700; 48]);
    let e = c.views[1].color_image().expect_err("not decoded");
    assert_eq!(e.problem, Problem::NotDecoded);
    assert!(e.file.ends_with("cam1_color.png"), "{e}");
    let full = read_capture(&d).expect("reads");
    assert_eq!(
        full.views[1].color_image().expect("decoded"),
        &ColorImage::new(8, 6)
    );
    // Size and pixel format come from the header: still refused.
    let d = written("hdr-size");
    image::RgbImage::new(9, 6)
        .save(d.join("cam0_color.png"))
        .expect("save");
    let e = read_capture_with(&d, ColorRead::HeaderOnly).expect_err("size");
    assert!(
        matches!(e.problem, Problem::WrongSize { found_w: 9, .. }),
        "{e}"
    );
    let d = written("hdr-gray");
    image::GrayImage::new(8, 6)
        .save(d.join("cam1_color.png"))
        .expect("save");
    let e = read_capture_with(&d, ColorRead::HeaderOnly).expect_err("format");
    assert!(e.file.ends_with("cam1_color.png"));
    assert!(matches!(e.problem, Problem::WrongPixelFormat { .. }), "{e}");
    // Not an image at all, and a missing file.
    let d = written("hdr-junk");
    std::fs::write(d.join("cam0_color.png"), b"not an image").expect("write");
    let e = read_capture_with(&d, ColorRead::HeaderOnly).expect_err("junk");
    assert!(matches!(e.problem, Problem::Decode(_)), "{e}");
    std::fs::remove_file(d.join("cam0_color.png")).expect("rm");
    let e = read_capture_with(&d, ColorRead::HeaderOnly).expect_err("missing");
    assert_eq!(e.problem, Problem::MissingFile);
    // A PNG with one byte changed anywhere (a pixel, a header field, a
    // CRC), one byte more or one less: every chunk's CRC is checked, so
    // each is refused as decoding refuses it.
    let png = std::fs::read(written("hdr-png").join("cam0_color.png")).expect("read");
    for (name, bytes) in [
        ("flip-idat", {
            let mut b = png.clone();
            let i = png.len() - 20;
            b[i] ^= 0x10;
            b
        }),
        ("flip-ihdr", {
            let mut b = png.clone();
            b[24] ^= 0x01;
            b
        }),
        (
            "inserted",
            [&png[..png.len() - 12], &[0u8][..], &png[png.len() - 12..]].concat(),
        ),
        ("cut", png[..png.len() - 1].to_vec()),
        ("trailing", [&png[..], &[0u8, 1, 2][..]].concat()),
    ] {
        let d = written(&format!("hdr-{name}"));
        std::fs::write(d.join("cam0_color.png"), &bytes).expect("write");
        let e = read_capture_with(&d, ColorRead::HeaderOnly).expect_err(name);
        assert!(e.file.ends_with("cam0_color.png"), "{name}: {e}");
        assert!(
            matches!(e.problem, Problem::Decode(_) | Problem::WrongSize { .. }),
            "{name}: {e}"
        );
    }
    // A JPEG: truncated (no end-of-image marker) is refused either way; its
    // pixel stream cut short but the marker kept is not read when only
    // checked (JPEG has no checksum; whether decoding refuses it depends on
    // where the entropy code breaks: tests/cli.rs has a case it does).
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 90)
        .encode_image(&image::RgbImage::from_fn(8, 6, |x, y| {
            image::Rgb([(x * 30) as u8, (y * 40) as u8, 9])
        }))
        .expect("jpeg");
    let d = written("hdr-jpeg-truncated");
    std::fs::write(d.join("cam0_color.png"), &jpg[..jpg.len() - 4]).expect("write");
    for how in [ColorRead::Decode, ColorRead::HeaderOnly] {
        let e = read_capture_with(&d, how).expect_err("truncated");
        assert!(matches!(e.problem, Problem::Decode(_)), "{how:?}: {e}");
    }
    let d = written("hdr-jpeg-cut");
    let cut = [&jpg[..jpg.len() - 6], &[0xFF, 0xD9][..]].concat();
    std::fs::write(d.join("cam0_color.png"), &cut).expect("write");
    let c = read_capture_with(&d, ColorRead::HeaderOnly).expect("header and marker intact");
    assert!(c.views[0].color.is_none());
}
