//! Reading and writing capture folders (`pleura-capture/1`).

use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageEncoder};

use crate::error::{CaptureError, Problem};
use crate::format::{
    parse_capture_meta, parse_keypoints, parse_truth, CameraMeta, CaptureMeta, KeypointsFile,
    TruthFile,
};
use crate::frame::{ColorImage, DepthImage};

/// One camera's frames and metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub meta: CameraMeta,
    /// `None` when the capture was read for its depth only
    /// ([`ColorRead::HeaderOnly`]); [`View::color_image`] says so as an
    /// error.
    pub color: Option<ColorImage>,
    pub depth: DepthImage,
}

impl View {
    /// The colour image, or why there is none.
    pub fn color_image(&self) -> Result<&ColorImage, CaptureError> {
        self.color
            .as_ref()
            .ok_or_else(|| CaptureError::new(&self.meta.color, "", Problem::NotDecoded))
    }
}

/// Whether [`read_capture_with`] decodes the colour images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorRead {
    Decode,
    /// Checked but not decoded ([`crate::read::check_image_header`]: a
    /// bounded read, format, size and 8-bit RGB from the header, a PNG's
    /// chunk CRCs, a JPEG's end marker): for work that reads depth and
    /// keypoints only (`pleura localize` with the capture's keypoints and
    /// no overlay). A damaged JPEG pixel stream that keeps its end marker
    /// then goes unnoticed (JPEG has no checksum), and unused.
    HeaderOnly,
}

/// A whole capture: all cameras at one instant, plus the optional files.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    /// Folder it was read from (empty for captures made in memory).
    pub dir: PathBuf,
    pub meta: CaptureMeta,
    pub views: Vec<View>,
    pub keypoints: Option<KeypointsFile>,
    pub truth: Option<TruthFile>,
}

fn read_text(path: &Path) -> Result<String, CaptureError> {
    crate::read::read_text_bounded(path)
}

fn read_optional_text(path: &Path) -> Result<Option<String>, CaptureError> {
    crate::read::read_optional_text_bounded(path)
}

fn open_image(path: &Path, width: u32, height: u32) -> Result<DynamicImage, CaptureError> {
    crate::read::read_image(path, Some((width, height)))
}

fn check_size(path: &Path, w: u32, h: u32, ew: u32, eh: u32) -> Result<(), CaptureError> {
    if (w, h) == (ew, eh) {
        Ok(())
    } else {
        Err(CaptureError::new(
            path,
            "",
            Problem::WrongSize {
                expected_w: ew,
                expected_h: eh,
                found_w: w,
                found_h: h,
            },
        ))
    }
}

fn color_type_name(img: &DynamicImage) -> String {
    format!("{:?}", img.color())
}

/// Read a colour image; it must be 8-bit RGB of the given size.
pub fn read_color(path: &Path, width: u32, height: u32) -> Result<ColorImage, CaptureError> {
    let img = open_image(path, width, height)?;
    let DynamicImage::ImageRgb8(rgb) = img else {
        return Err(CaptureError::new(
            path,
            "",
            Problem::WrongPixelFormat {
                expected: "8-bit RGB".into(),
                found: color_type_name(&img),
            },
        ));
    };
    check_size(path, rgb.width(), rgb.height(), width, height)?;
    Ok(ColorImage {
        width: rgb.width(),
        height: rgb.height(),
        rgb: rgb.into_raw(),
    })
}

/// Read a depth image; it must be 16-bit single-channel of the given size.
pub fn read_depth(
    path: &Path,
    width: u32,
    height: u32,
    scale_m: f64,
) -> Result<DepthImage, CaptureError> {
    let img = open_image(path, width, height)?;
    let DynamicImage::ImageLuma16(d) = img else {
        return Err(CaptureError::new(
            path,
            "",
            Problem::WrongPixelFormat {
                expected: "16-bit single channel".into(),
                found: color_type_name(&img),
            },
        ));
    };
    check_size(path, d.width(), d.height(), width, height)?;
    Ok(DepthImage {
        width: d.width(),
        height: d.height(),
        raw: d.into_raw(),
        scale_m,
    })
}

/// One camera's images, decoded.
type Decoded = (
    Result<Option<ColorImage>, CaptureError>,
    Result<DepthImage, CaptureError>,
);

/// A scoped thread's result, its panic carried on.
fn join_scoped<T>(h: std::thread::ScopedJoinHandle<'_, T>) -> T {
    h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))
}

/// Read and validate a capture folder. Optional files (`keypoints.json`,
/// `truth.json`) are `None` when absent and an error when malformed.
pub fn read_capture(dir: &Path) -> Result<Capture, CaptureError> {
    read_capture_with(dir, ColorRead::Decode)
}

/// [`read_capture`], the colour images decoded or only checked.
pub fn read_capture_with(dir: &Path, color: ColorRead) -> Result<Capture, CaptureError> {
    if !dir.is_dir() {
        return Err(CaptureError::new(
            dir,
            "",
            Problem::Invalid("not a capture folder".into()),
        ));
    }
    let meta_path = dir.join("capture.json");
    let meta = parse_capture_meta(&read_text(&meta_path)?, &meta_path)?;
    // Every image decoded on its own thread (decoding is most of reading a
    // capture); errors reported in the cameras' order, colour first.
    let decoded: Vec<Decoded> = std::thread::scope(|s| {
        let handles: Vec<_> = meta
            .cameras
            .iter()
            .map(|cam| {
                let c = s.spawn(move || {
                    let (path, w, h) = (
                        dir.join(&cam.color),
                        cam.color_intrinsics.width,
                        cam.color_intrinsics.height,
                    );
                    match color {
                        ColorRead::Decode => read_color(&path, w, h).map(Some),
                        ColorRead::HeaderOnly => {
                            crate::read::check_image_header(&path, (w, h), image::ColorType::Rgb8)
                                .map(|()| None)
                        }
                    }
                });
                let d = s.spawn(|| {
                    read_depth(
                        &dir.join(&cam.depth),
                        cam.depth_intrinsics.width,
                        cam.depth_intrinsics.height,
                        cam.depth_scale_m,
                    )
                });
                (c, d)
            })
            .collect();
        handles
            .into_iter()
            .map(|(c, d)| (join_scoped(c), join_scoped(d)))
            .collect()
    });
    let mut views = Vec::with_capacity(meta.cameras.len());
    for (cam, (color, depth)) in meta.cameras.iter().zip(decoded) {
        views.push(View {
            meta: cam.clone(),
            color: color?,
            depth: depth?,
        });
    }
    let names: Vec<String> = meta.cameras.iter().map(|c| c.name.clone()).collect();
    let kp_path = dir.join("keypoints.json");
    let keypoints = read_optional_text(&kp_path)?
        .map(|t| parse_keypoints(&t, &kp_path, &names))
        .transpose()?;
    let truth_path = dir.join("truth.json");
    let truth = read_optional_text(&truth_path)?
        .map(|t| parse_truth(&t, &truth_path))
        .transpose()?;
    Ok(Capture {
        dir: dir.to_path_buf(),
        meta,
        views,
        keypoints,
        truth,
    })
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> CaptureError {
    CaptureError::new(path, "", Problem::Io(e.to_string()))
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<(), CaptureError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| write_err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| write_err(path, e))
}

/// How hard PNG files are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngCompression {
    /// The encoder's default (smaller files).
    Default,
    /// Fast: for a recorder that must keep up (the daemon's journal).
    Fast,
}

fn png_encoder<W: std::io::Write>(w: W, c: PngCompression) -> image::codecs::png::PngEncoder<W> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    match c {
        PngCompression::Default => PngEncoder::new(w),
        PngCompression::Fast => {
            PngEncoder::new_with_quality(w, CompressionType::Fast, FilterType::Adaptive)
        }
    }
}

/// Encode an RGB image as PNG bytes.
pub fn encode_png_rgb(img: &ColorImage) -> Result<Vec<u8>, image::ImageError> {
    encode_png_rgb_with(img, PngCompression::Default)
}

/// Encode an RGB image as PNG bytes, compressed as `c` says.
pub fn encode_png_rgb_with(
    img: &ColorImage,
    c: PngCompression,
) -> Result<Vec<u8>, image::ImageError> {
    encode_png(
        &img.rgb,
        img.width,
        img.height,
        image::ExtendedColorType::Rgb8,
        c,
    )
}

fn encode_png(
    bytes: &[u8],
    width: u32,
    height: u32,
    kind: image::ExtendedColorType,
    c: PngCompression,
) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::new();
    png_encoder(&mut out, c).write_image(bytes, width, height, kind)?;
    Ok(out)
}

/// Write a capture folder. Colour files are written as PNG whatever their
/// name's extension says, unless the name ends in `.jpg`/`.jpeg`.
pub fn write_capture(dir: &Path, capture: &Capture) -> Result<(), CaptureError> {
    write_capture_compressed(dir, capture, PngCompression::Default)
}

/// [`write_capture`] with the PNG files compressed as `c` says.
pub fn write_capture_compressed(
    dir: &Path,
    capture: &Capture,
    c: PngCompression,
) -> Result<(), CaptureError> {
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
    write_json(&dir.join("capture.json"), &capture.meta)?;
    for view in &capture.views {
        let cpath = dir.join(&view.meta.color);
        let color = view.color_image()?;
        let is_jpeg = Path::new(&view.meta.color)
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"));
        if is_jpeg {
            let buf = image::RgbImage::from_raw(color.width, color.height, color.rgb.clone())
                .ok_or_else(|| {
                    write_err(&cpath, "colour buffer size does not match its dimensions")
                })?;
            buf.save_with_format(&cpath, image::ImageFormat::Jpeg)
                .map_err(|e| write_err(&cpath, e))?;
        } else {
            let bytes = encode_png(
                &color.rgb,
                color.width,
                color.height,
                image::ExtendedColorType::Rgb8,
                c,
            )
            .map_err(|e| write_err(&cpath, e))?;
            std::fs::write(&cpath, bytes).map_err(|e| write_err(&cpath, e))?;
        }
        let dpath = dir.join(&view.meta.depth);
        if view.depth.raw.len() != view.depth.width as usize * view.depth.height as usize {
            return Err(write_err(
                &dpath,
                "depth buffer size does not match its dimensions",
            ));
        }
        // The encoder takes 16-bit samples in native byte order.
        let ne: Vec<u8> = view
            .depth
            .raw
            .iter()
            .flat_map(|v| v.to_ne_bytes())
            .collect();
        let bytes = encode_png(
            &ne,
            view.depth.width,
            view.depth.height,
            image::ExtendedColorType::L16,
            c,
        )
        .map_err(|e| write_err(&dpath, e))?;
        std::fs::write(&dpath, bytes).map_err(|e| write_err(&dpath, e))?;
    }
    if let Some(kp) = &capture.keypoints {
        write_json(&dir.join("keypoints.json"), kp)?;
    }
    if let Some(t) = &capture.truth {
        write_json(&dir.join("truth.json"), t)?;
    }
    Ok(())
}

/// File name of an alternative keypoint set: `keypoints-<key>.json`.
#[must_use]
pub fn keypoints_file_name(key: &str) -> String {
    format!("keypoints-{key}.json")
}

/// Read the alternative keypoint set `key` of a capture
/// (`keypoints-<key>.json`, same schema as `keypoints.json`).
pub fn read_keypoints_named(
    dir: &Path,
    key: &str,
    cameras: &[String],
) -> Result<KeypointsFile, CaptureError> {
    let path = dir.join(keypoints_file_name(key));
    parse_keypoints(&read_text(&path)?, &path, cameras)
}

/// Write an alternative keypoint set (`keypoints-<key>.json`).
pub fn write_keypoints_named(
    dir: &Path,
    key: &str,
    keypoints: &KeypointsFile,
) -> Result<(), CaptureError> {
    write_json(&dir.join(keypoints_file_name(key)), keypoints)
}
