//! Bounded, strict reading of the files a capture is made of. A file must
//! be a regular file (a FIFO would block the reader for ever, a device such
//! as `/dev/zero` would be read until memory runs out) no larger than its
//! kind's cap; an image's header is checked against the size the metadata
//! declares before any pixel is decoded; and a damaged image is an error,
//! not a decoder's best guess: PNG chunks are CRC-checked, JPEGs are
//! decoded in strict mode and must end with their end-of-image marker.

use std::io::{Cursor, Read};
use std::path::Path;

use image::{DynamicImage, ImageFormat};

use crate::error::{CaptureError, Problem};

/// Largest JSON file of a capture (capture.json, keypoints, truth).
pub const MAX_TEXT_BYTES: u64 = 16 << 20;
/// Largest image file (a 1280 × 720 16-bit PNG is under 2 MiB).
pub const MAX_IMAGE_BYTES: u64 = 64 << 20;
/// Largest image side accepted (pixels).
pub const MAX_IMAGE_SIDE: u32 = 8192;

fn problem(path: &Path, p: Problem) -> CaptureError {
    CaptureError::new(path, "", p)
}

/// The bytes of a regular file of at most `max` bytes.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>, CaptureError> {
    let meta = std::fs::metadata(path).map_err(|e| {
        problem(
            path,
            if e.kind() == std::io::ErrorKind::NotFound {
                Problem::MissingFile
            } else {
                Problem::Io(e.to_string())
            },
        )
    })?;
    if !meta.is_file() {
        return Err(problem(path, Problem::NotARegularFile));
    }
    if meta.len() > max {
        return Err(problem(
            path,
            Problem::TooLarge {
                size: meta.len(),
                limit: max,
            },
        ));
    }
    let f = std::fs::File::open(path).map_err(|e| problem(path, Problem::Io(e.to_string())))?;
    let mut buf = Vec::with_capacity(usize::try_from(meta.len()).unwrap_or(0));
    f.take(max + 1)
        .read_to_end(&mut buf)
        .map_err(|e| problem(path, Problem::Io(e.to_string())))?;
    if buf.len() as u64 > max {
        // It grew while being read.
        return Err(problem(
            path,
            Problem::TooLarge {
                size: buf.len() as u64,
                limit: max,
            },
        ));
    }
    Ok(buf)
}

/// A text (UTF-8) file of at most [`MAX_TEXT_BYTES`].
pub fn read_text_bounded(path: &Path) -> Result<String, CaptureError> {
    let b = read_bounded(path, MAX_TEXT_BYTES)?;
    String::from_utf8(b).map_err(|e| problem(path, Problem::Io(format!("not UTF-8: {e}"))))
}

/// Like [`read_text_bounded`], `None` when the file does not exist.
pub fn read_optional_text_bounded(path: &Path) -> Result<Option<String>, CaptureError> {
    match read_text_bounded(path) {
        Ok(t) => Ok(Some(t)),
        Err(e) if e.problem == Problem::MissingFile => Ok(None),
        Err(e) => Err(e),
    }
}

/// Decode an image file strictly; `expected` (width, height), when given,
/// is checked against the header before anything is decoded.
pub fn read_image(path: &Path, expected: Option<(u32, u32)>) -> Result<DynamicImage, CaptureError> {
    let bytes = read_bounded(path, MAX_IMAGE_BYTES)?;
    decode_image(path, &bytes, expected)
}

/// An image file checked without decoding its pixels: bounded read, a
/// known format, the size and the pixel format its header declares, and
/// its integrity as far as the format carries one: a PNG's chunks framed
/// end to end with every CRC right (any changed, inserted or missing byte
/// is caught, as decoding would catch it), a JPEG ending in its
/// end-of-image marker (a truncated stream; JPEG has no checksum, so a
/// changed byte in its pixel data is not caught here, and decoding catches
/// it only where it breaks the entropy code).
pub fn check_image_header(
    path: &Path,
    expected: (u32, u32),
    color: image::ColorType,
) -> Result<(), CaptureError> {
    use image::ImageDecoder as _;
    let bytes = read_bounded(path, MAX_IMAGE_BYTES)?;
    let decode = |e: String| problem(path, Problem::Decode(e));
    let format = image::guess_format(&bytes).map_err(|e| decode(e.to_string()))?;
    let decoder = image::ImageReader::with_format(Cursor::new(&bytes), format)
        .into_decoder()
        .map_err(|e| decode(e.to_string()))?;
    let (w, h) = decoder.dimensions();
    if (w, h) != expected {
        return Err(problem(
            path,
            Problem::WrongSize {
                expected_w: expected.0,
                expected_h: expected.1,
                found_w: w,
                found_h: h,
            },
        ));
    }
    if decoder.color_type() != color {
        return Err(problem(
            path,
            Problem::WrongPixelFormat {
                expected: format!("{color:?}"),
                found: format!("{:?}", decoder.color_type()),
            },
        ));
    }
    match format {
        ImageFormat::Png => png_chunks_intact(&bytes),
        ImageFormat::Jpeg => jpeg_ends_with_its_marker(&bytes),
        _ => Ok(()),
    }
    .map_err(decode)
}

/// A PNG's chunks from its signature to `IEND`, nothing after it, each
/// chunk's CRC right.
fn png_chunks_intact(bytes: &[u8]) -> Result<(), String> {
    const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    if !bytes.starts_with(&SIGNATURE) {
        return Err("PNG: no signature".into());
    }
    let mut at = SIGNATURE.len();
    loop {
        let Some(head) = bytes.get(at..at + 8) else {
            return Err("PNG: ends inside a chunk header (truncated?)".into());
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = &head[4..8];
        let Some(body) = bytes.get(at + 4..at + 8 + len) else {
            return Err("PNG: ends inside a chunk (truncated?)".into());
        };
        let Some(crc) = bytes.get(at + 8 + len..at + 12 + len) else {
            return Err("PNG: ends before a chunk's CRC (truncated?)".into());
        };
        if crc32fast::hash(body).to_be_bytes() != crc {
            return Err(format!(
                "PNG: chunk {} at byte {at} fails its CRC (damaged)",
                String::from_utf8_lossy(kind)
            ));
        }
        at += 12 + len;
        if kind == b"IEND" {
            return if at == bytes.len() {
                Ok(())
            } else {
                Err(format!("PNG: {} bytes after IEND", bytes.len() - at))
            };
        }
    }
}

/// A JPEG ending in its end-of-image marker (trailing zero padding, as some
/// writers leave it, allowed): what the strict decoder checks first.
fn jpeg_ends_with_its_marker(bytes: &[u8]) -> Result<(), String> {
    let end = bytes
        .iter()
        .rposition(|b| *b != 0)
        .map_or(&bytes[..0], |i| &bytes[..=i]);
    if end.ends_with(&[0xFF, 0xD9]) {
        Ok(())
    } else {
        Err("the JPEG ends without its end-of-image marker (truncated?)".into())
    }
}

/// [`read_image`] on bytes already in memory (`path` names them in errors).
pub fn decode_image(
    path: &Path,
    bytes: &[u8],
    expected: Option<(u32, u32)>,
) -> Result<DynamicImage, CaptureError> {
    let decode = |e: String| problem(path, Problem::Decode(e));
    let format = image::guess_format(bytes).map_err(|e| decode(e.to_string()))?;
    let (w, h) = image::ImageReader::with_format(Cursor::new(bytes), format)
        .into_dimensions()
        .map_err(|e| decode(e.to_string()))?;
    if let Some((ew, eh)) = expected {
        if (w, h) != (ew, eh) {
            return Err(problem(
                path,
                Problem::WrongSize {
                    expected_w: ew,
                    expected_h: eh,
                    found_w: w,
                    found_h: h,
                },
            ));
        }
    }
    if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(decode(format!(
            "{w}x{h} is not a camera image (sides 1 to {MAX_IMAGE_SIDE})"
        )));
    }
    if format == ImageFormat::Jpeg {
        return decode_jpeg_strict(bytes, w, h).map_err(decode);
    }
    let mut r = image::ImageReader::with_format(Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_BYTES * 4);
    r.limits(limits);
    r.decode().map_err(|e| decode(e.to_string()))
}

/// A JPEG decoded in strict mode to 8-bit RGB: a truncated stream (no
/// end-of-image marker) or a structural error is refused, where the
/// lenient decoder would fill in grey.
fn decode_jpeg_strict(bytes: &[u8], w: u32, h: u32) -> Result<DynamicImage, String> {
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    jpeg_ends_with_its_marker(bytes)?;
    let opts = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), opts);
    let pixels = d.decode().map_err(|e| format!("JPEG: {e}"))?;
    image::RgbImage::from_raw(w, h, pixels)
        .map(DynamicImage::ImageRgb8)
        .ok_or_else(|| "JPEG: decoded size does not match its header".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("pleura-read-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).expect("tmp");
        d
    }

    /// A 64 × 48 JPEG with some structure.
    fn jpeg() -> Vec<u8> {
        let img = image::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x ^ y) * 3) as u8])
        });
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode_image(&img)
            .expect("encode");
        out
    }

    #[test]
    fn fifos_devices_and_oversized_files_are_refused_without_reading() {
        let d = tmp("bounded");
        let f = d.join("big.json");
        std::fs::write(&f, vec![b' '; 2000]).expect("write");
        assert!(matches!(
            read_bounded(&f, 1000).map_err(|e| e.problem),
            Err(Problem::TooLarge {
                size: 2000,
                limit: 1000
            })
        ));
        assert_eq!(read_bounded(&f, 2000).expect("fits").len(), 2000);
        assert!(matches!(
            read_bounded(Path::new("/dev/zero"), MAX_TEXT_BYTES).map_err(|e| e.problem),
            Err(Problem::NotARegularFile)
        ));
        assert!(matches!(
            read_bounded(&d, MAX_TEXT_BYTES).map_err(|e| e.problem),
            Err(Problem::NotARegularFile)
        ));
        // A FIFO: opening it would block until a writer comes; it is refused
        // from its metadata alone.
        let fifo = d.join("fifo");
        let _ = std::fs::remove_file(&fifo);
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            let t = std::time::Instant::now();
            assert!(matches!(
                read_bounded(&fifo, MAX_TEXT_BYTES).map_err(|e| e.problem),
                Err(Problem::NotARegularFile)
            ));
            assert!(t.elapsed() < std::time::Duration::from_secs(1));
        }
    }

    #[test]
    fn a_truncated_or_damaged_image_is_an_error_not_a_guess() {
        let p = Path::new("x.jpg");
        let good = jpeg();
        let img = decode_image(p, &good, Some((64, 48))).expect("decodes");
        assert_eq!((img.width(), img.height()), (64, 48));
        // The header is checked before the pixels.
        assert!(matches!(
            decode_image(p, &good, Some((640, 480))).map_err(|e| e.problem),
            Err(Problem::WrongSize { found_w: 64, .. })
        ));
        for keep in [0.1, 0.5, 0.9, 0.99] {
            let cut = &good[..(good.len() as f64 * keep) as usize];
            assert!(
                matches!(
                    decode_image(p, cut, None).map_err(|e| e.problem),
                    Err(Problem::Decode(_))
                ),
                "truncated to {keep}"
            );
            // Zero padding (a half-written file) does not hide it.
            let mut padded = cut.to_vec();
            padded.resize(good.len(), 0);
            assert!(decode_image(p, &padded, None).is_err(), "padded {keep}");
        }
        // A PNG: every chunk carries a CRC, so any flipped bit in the
        // chunks up to the image data is found (the closing IEND chunk
        // holds no pixels).
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(32, 16, |x, y| {
            image::Rgb([x as u8, y as u8, 7])
        }))
        .write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
        .expect("png");
        assert!(decode_image(Path::new("x.png"), &png, Some((32, 16))).is_ok());
        for at in (8..png.len() - 12).step_by(3) {
            let mut bad = png.clone();
            bad[at] ^= 0x10;
            assert!(
                decode_image(Path::new("x.png"), &bad, Some((32, 16))).is_err(),
                "a flip at byte {at} of {} went unnoticed",
                png.len()
            );
        }
        let cut = &png[..png.len() - 20];
        assert!(decode_image(Path::new("x.png"), cut, None).is_err());
    }
}
