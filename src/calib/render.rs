//! A tag rendered into a camera image (for `calibrate synth` and tests):
//! the printed bitmap on white paper, mapped into the image through the
//! plane's homography (an undistorted camera), 4 × 4 supersampled, then a
//! little defocus (Gaussian blur) and sensor noise. Corner noise is
//! exact: the homography maps the tag's corners to their given (noisy)
//! pixels, so a detector sees precisely the displaced corners.

use nalgebra::{Matrix3, Point2, Vector3};

use super::pnp::homography;
use super::tag::{Bitmap, TagSpec};
use crate::synth::rng::Rng;

/// How a tag image looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    /// Gaussian blur σ (px): defocus.
    pub blur_px: f64,
    /// Sensor noise σ (grey levels of 255).
    pub noise_grey: f64,
    pub seed: u64,
}

impl Default for Look {
    fn default() -> Self {
        Self {
            blur_px: 0.6,
            noise_grey: 2.0,
            seed: 1,
        }
    }
}

/// A grey image `width × height` (row-major) showing `tag` with its four
/// corners at `corners_px` (the detector's order).
#[must_use]
pub fn render(
    width: u32,
    height: u32,
    tag: &TagSpec,
    bitmap: &Bitmap,
    corners_px: &[Point2<f64>; 4],
    look: &Look,
) -> Option<Vec<u8>> {
    let obj = tag.corners();
    let plane: Vec<Point2<f64>> = obj.iter().map(|p| Point2::new(p.x, p.y)).collect();
    // Image from plane; invert for plane from image.
    let h = homography(&plane, corners_px)?;
    let hinv = h.try_inverse()?;
    let (w, hh) = (width as usize, height as usize);
    let mut img = vec![0f64; w * hh];
    for y in 0..hh {
        for x in 0..w {
            // A soft background: grey with a gentle gradient.
            let bg = 90.0 + 40.0 * (x as f64 / w as f64) + 20.0 * (y as f64 / hh as f64);
            let mut acc = 0.0;
            let mut any = false;
            for sy in 0..4 {
                for sx in 0..4 {
                    let px = Vector3::new(
                        x as f64 + (f64::from(sx) + 0.5) / 4.0 - 0.5,
                        y as f64 + (f64::from(sy) + 0.5) / 4.0 - 0.5,
                        1.0,
                    );
                    let q = hinv * px;
                    let v = if q.z.abs() < 1e-12 {
                        bg
                    } else {
                        match tag.white_at(bitmap, q.x / q.z, q.y / q.z) {
                            None => bg,
                            Some(true) => {
                                any = true;
                                235.0
                            }
                            Some(false) => {
                                any = true;
                                20.0
                            }
                        }
                    };
                    acc += v;
                }
            }
            img[y * w + x] = if any { acc / 16.0 } else { bg };
        }
    }
    let img = blur(&img, w, hh, look.blur_px);
    let mut rng = Rng::new(&[look.seed, 0x7a9]);
    Some(
        img.iter()
            .map(|v| {
                (v + rng.normal() * look.noise_grey)
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect(),
    )
}

fn blur(img: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return img.to_vec();
    }
    let r = (3.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let ks: f64 = k.iter().sum();
    let pass = |src: &[f64], horizontal: bool| {
        let mut out = vec![0.0; src.len()];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let d = j as i64 - r;
                    let (xx, yy) = if horizontal {
                        ((x as i64 + d).clamp(0, w as i64 - 1) as usize, y)
                    } else {
                        (x, (y as i64 + d).clamp(0, h as i64 - 1) as usize)
                    };
                    acc += kv * src[yy * w + xx];
                }
                out[y * w + x] = acc / ks;
            }
        }
        out
    };
    pass(&pass(img, true), false)
}

/// The homography's matrix type, for callers that map points.
pub type Homography = Matrix3<f64>;
