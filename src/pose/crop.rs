//! The top-down person crop: a person box grown to the model's aspect ratio
//! and padded (1.25 by default, as ViTPose/HRNet), the image resampled into
//! the model's input tensor, and the map back from input pixels to image
//! pixels.
//!
//! Coordinates: pixel indices with pixel centres at integers (pixel 0 spans
//! [−0.5, 0.5)), in the image and in the input. Internally the map is
//! affine in continuous coordinates (`c = index + 0.5`), so a horizontal
//! flip of the input (`u → W − 1 − u`) is exact in both.

use serde::{Deserialize, Serialize};

/// Channel order of the input tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// A crop of the image that maps onto the model input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    /// Centre of the crop in continuous image coordinates.
    pub centre: [f64; 2],
    /// Size of the crop in image pixels (aspect = input's).
    pub size: [f64; 2],
    /// Model input size (width, height).
    pub input: [usize; 2],
}

impl Crop {
    /// The crop of a person box `[x, y, w, h]` (pixel indices of its
    /// top-left corner, size in pixels): grown to the input's aspect ratio,
    /// then scaled by `padding`.
    #[must_use]
    pub fn from_box(bbox: [f64; 4], input: [usize; 2], padding: f64) -> Self {
        let [x, y, w, h] = bbox;
        let aspect = input[0] as f64 / input[1] as f64;
        let (mut w, mut h) = (w.max(1.0), h.max(1.0));
        if w > aspect * h {
            h = w / aspect;
        } else {
            w = h * aspect;
        }
        Self {
            // Continuous coordinates (index + 0.5) of the box centre: the
            // corner pixel's left edge is at `x` there.
            centre: [x + bbox[2].max(1.0) / 2.0, y + bbox[3].max(1.0) / 2.0],
            size: [w * padding, h * padding],
            input,
        }
    }

    /// Image pixels per input pixel (x, y).
    #[must_use]
    pub fn scale(&self) -> [f64; 2] {
        [
            self.size[0] / self.input[0] as f64,
            self.size[1] / self.input[1] as f64,
        ]
    }

    /// Input pixel index → image pixel index.
    #[must_use]
    pub fn image_from_input(&self, u: f64, v: f64) -> [f64; 2] {
        let s = self.scale();
        [
            self.centre[0] + (u + 0.5 - self.input[0] as f64 / 2.0) * s[0] - 0.5,
            self.centre[1] + (v + 0.5 - self.input[1] as f64 / 2.0) * s[1] - 0.5,
        ]
    }

    /// Image pixel index → input pixel index.
    #[must_use]
    pub fn input_from_image(&self, x: f64, y: f64) -> [f64; 2] {
        let s = self.scale();
        [
            (x + 0.5 - self.centre[0]) / s[0] + self.input[0] as f64 / 2.0 - 0.5,
            (y + 0.5 - self.centre[1]) / s[1] + self.input[1] as f64 / 2.0 - 0.5,
        ]
    }

    /// Resample the image into a CHW float tensor: bilinear, outside the
    /// image = 0 before normalisation, `(value / 255 − mean) / std` per
    /// channel in `order`; `flip` mirrors it horizontally.
    #[must_use]
    pub fn tensor(
        &self,
        image: super::RgbImage<'_>,
        mean: [f32; 3],
        std: [f32; 3],
        order: ChannelOrder,
        flip: bool,
    ) -> Vec<f32> {
        let [iw, ih] = self.input;
        let (w, h) = (i64::from(image.width), i64::from(image.height));
        let mut out = vec![0f32; 3 * iw * ih];
        let px = |x: i64, y: i64, c: usize| -> f32 {
            if x < 0 || y < 0 || x >= w || y >= h {
                0.0
            } else {
                f32::from(image.rgb[((y * w + x) * 3) as usize + c])
            }
        };
        for v in 0..ih {
            for u in 0..iw {
                let su = if flip { iw - 1 - u } else { u };
                let [x, y] = self.image_from_input(su as f64, v as f64);
                let (x0, y0) = (x.floor(), y.floor());
                let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
                let (x0, y0) = (x0 as i64, y0 as i64);
                for c in 0..3 {
                    let val = px(x0, y0, c) * (1.0 - fx) * (1.0 - fy)
                        + px(x0 + 1, y0, c) * fx * (1.0 - fy)
                        + px(x0, y0 + 1, c) * (1.0 - fx) * fy
                        + px(x0 + 1, y0 + 1, c) * fx * fy;
                    let k = match order {
                        ChannelOrder::Rgb => c,
                        ChannelOrder::Bgr => 2 - c,
                    };
                    out[k * iw * ih + v * iw + u] = (val / 255.0 - mean[c]) / std[c];
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_grows_to_the_input_aspect_and_padding() {
        // A tall box 100 × 300 for a 192 × 256 input: width grows to 225.
        let c = Crop::from_box([10.0, 20.0, 100.0, 300.0], [192, 256], 1.25);
        assert!((c.size[0] - 225.0 * 1.25).abs() < 1e-9);
        assert!((c.size[1] - 300.0 * 1.25).abs() < 1e-9);
        // A wide box: height grows.
        let d = Crop::from_box([0.0, 0.0, 400.0, 100.0], [192, 256], 1.0);
        assert!((d.size[1] - 400.0 * 256.0 / 192.0).abs() < 1e-9);
        // Box centre: corner 10 (index) + 100 px wide → centre index 59.5.
        let [x, _] = c.image_from_input(95.5, 0.0);
        assert!((x - 59.5).abs() < 1e-9, "{x}");
    }

    #[test]
    fn input_and_image_maps_are_inverse() {
        let c = Crop::from_box([37.0, 12.0, 210.0, 140.0], [192, 256], 1.25);
        for (x, y) in [(0.0, 0.0), (100.3, 55.7), (639.0, 479.0)] {
            let [u, v] = c.input_from_image(x, y);
            let [x2, y2] = c.image_from_input(u, v);
            assert!((x - x2).abs() < 1e-9 && (y - y2).abs() < 1e-9);
        }
    }

    #[test]
    fn tensor_samples_the_right_pixels_and_flips_exactly() {
        // A 1:1 crop of a gradient image: the tensor equals the image.
        let (w, h) = (64u32, 48u32);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 3) as u8, (y * 5) as u8, 7]
            })
            .collect();
        let img = crate::pose::RgbImage {
            width: w,
            height: h,
            rgb: &rgb,
        };
        let c = Crop::from_box([0.0, 0.0, 64.0, 48.0], [64, 48], 1.0);
        let t = c.tensor(img, [0.0; 3], [1.0 / 255.0; 3], ChannelOrder::Rgb, false);
        let at = |t: &[f32], ch: usize, u: usize, v: usize| t[ch * 64 * 48 + v * 64 + u];
        assert!((at(&t, 0, 10, 5) - 30.0).abs() < 1e-4);
        assert!((at(&t, 1, 10, 5) - 25.0).abs() < 1e-4);
        let f = c.tensor(img, [0.0; 3], [1.0 / 255.0; 3], ChannelOrder::Bgr, true);
        // Flipped: input column u shows image column 63 − u; BGR swaps channels.
        assert!((at(&f, 2, 10, 5) - at(&t, 0, 53, 5)).abs() < 1e-4);
        assert!((at(&f, 0, 10, 5) - 7.0).abs() < 1e-4);
    }
}
