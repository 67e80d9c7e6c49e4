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

/// A PNG's pixels by the png decoder alone: 16-bit grey as numbers, 8-bit
/// RGB as bytes.
fn png_pixels(path: &std::path::Path) -> (u32, u32, png::ColorType, png::BitDepth, Vec<u8>) {
    let f = std::io::BufReader::new(std::fs::File::open(path).expect("open"));
    let mut r = png::Decoder::new(f).read_info().expect("png header");
    let mut buf = vec![0; r.output_buffer_size().expect("size")];
    let info = r.next_frame(&mut buf).expect("png data");
    buf.truncate(info.buffer_size());
    (
        info.width,
        info.height,
        info.color_type,
        info.bit_depth,
        buf,
    )
}

/// What the replay source gives is what the folder holds, read by the
/// test itself: `capture.json` as plain JSON, each PNG by the png decoder
/// (not through `read_capture`, which the suite's `want` comes from).
#[test]
// Exact: a number read from JSON is the number the reader must carry.
#[allow(clippy::float_cmp)]
fn replay_source_gives_the_folders_own_pixels_and_calibration() {
    let dir = torso();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("capture.json")).expect("read"))
            .expect("json");
    let mut src = ReplaySource::new(vec![dir.clone()]);
    src.connect().expect("connect");
    src.activate().expect("activate");
    let got = src.capture().expect("capture");
    let cams = meta["cameras"].as_array().expect("cameras");
    assert_eq!(got.views.len(), cams.len());
    for cam in cams {
        let name = cam["name"].as_str().expect("name");
        let v = got
            .views
            .iter()
            .find(|v| v.meta.name == name)
            .unwrap_or_else(|| panic!("no view {name}"));
        for (k, i) in [
            ("color_intrinsics", &v.meta.color_intrinsics),
            ("depth_intrinsics", &v.meta.depth_intrinsics),
        ] {
            let j = &cam[k];
            assert_eq!(
                (u64::from(i.width), u64::from(i.height)),
                (
                    j["width"].as_u64().expect("w"),
                    j["height"].as_u64().expect("h")
                ),
                "{name} {k}"
            );
            for (a, f) in [(i.fx, "fx"), (i.fy, "fy"), (i.cx, "cx"), (i.cy, "cy")] {
                assert_eq!(a, j[f].as_f64().expect("number"), "{name} {k}.{f}");
            }
        }
        for r in 0..4 {
            for c in 0..4 {
                assert_eq!(
                    v.meta.base_from_color[r][c],
                    cam["base_from_color"][r][c].as_f64().expect("number"),
                    "{name} base_from_color[{r}][{c}]"
                );
            }
        }
        assert_eq!(
            v.depth.scale_m,
            cam["depth_scale_m"].as_f64().expect("scale"),
            "{name} depth scale"
        );
        let (w, h, ct, bd, bytes) = png_pixels(&dir.join(cam["depth"].as_str().expect("depth")));
        assert_eq!(
            (ct, bd),
            (png::ColorType::Grayscale, png::BitDepth::Sixteen)
        );
        assert_eq!((v.depth.width, v.depth.height), (w, h), "{name} depth size");
        let depth: Vec<u16> = bytes
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(v.depth.raw, depth, "{name} depth pixels");
        assert!(
            depth.iter().any(|d| *d > 0),
            "{name}: a depth image with no depth proves little"
        );
        let (w, h, ct, bd, rgb) = png_pixels(&dir.join(cam["color"].as_str().expect("color")));
        assert_eq!((ct, bd), (png::ColorType::Rgb, png::BitDepth::Eight));
        let c = v.color.as_ref().expect("colour decoded");
        assert_eq!((c.width, c.height), (w, h), "{name} colour size");
        assert_eq!(c.rgb, rgb, "{name} colour pixels");
    }
}

#[test]
fn replay_source_refuses_a_folder_without_a_capture() {
    let mut s = ReplaySource::new(vec![PathBuf::from("/nonexistent/pleura")]);
    assert!(s.connect().is_err());
    let mut s = ReplaySource::new(Vec::new());
    assert!(s.connect().is_err());
}
