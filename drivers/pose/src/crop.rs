//! The top-down person crop: a person box grown to the model's aspect ratio
//! and padded (1.25 by default, as ViTPose/HRNet), the image resampled into
//! the model's input tensor, and the map back from input pixels to image
//! pixels.
//!
//! Coordinates: pixel indices with pixel centres at integers (pixel 0 spans
//! [−0.5, 0.5)), in the image and in the input. Internally the map is
//! affine in continuous coordinates (`c = index + 0.5`), so a horizontal
//! flip of the input (`u → W − 1 − u`) is exact in both. A crop may be
//! rotated (`BlazePose` aligns its crop with the body): the input's axes are
//! the image's turned by `rotation` (radians, clockwise on screen since
//! image y points down).

use serde::{Deserialize, Serialize};

/// Channel order of the input tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// Memory layout of the input tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// `N×3×H×W` (PyTorch exports: ViTPose, HRNet, RTMPose, YOLO).
    Nchw,
    /// `N×H×W×3` (TensorFlow/TFLite exports: `BlazePose`).
    Nhwc,
}

/// How the input tensor is filled: `(value / 255 − mean) / std` per
/// channel (RGB order for `mean`/`std`), in `order` and `layout`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalisation {
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub order: ChannelOrder,
    pub layout: Layout,
}

/// A crop of the image that maps onto the model input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    /// Centre of the crop in continuous image coordinates.
    pub centre: [f64; 2],
    /// Size of the crop in image pixels (aspect = input's).
    pub size: [f64; 2],
    /// Rotation of the crop's axes in the image (radians).
    pub rotation: f64,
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
            rotation: 0.0,
            input,
        }
    }

    /// A square, rotated crop centred on pixel `centre` (index), `side`
    /// image pixels across (`BlazePose`'s region of interest).
    #[must_use]
    pub fn rotated_square(centre: [f64; 2], side: f64, rotation: f64, input: [usize; 2]) -> Self {
        Self {
            centre: [centre[0] + 0.5, centre[1] + 0.5],
            size: [side, side * input[1] as f64 / input[0] as f64],
            rotation,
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
        let ox = (u + 0.5 - self.input[0] as f64 / 2.0) * s[0];
        let oy = (v + 0.5 - self.input[1] as f64 / 2.0) * s[1];
        let (sn, c) = self.rotation.sin_cos();
        [
            self.centre[0] + c * ox - sn * oy - 0.5,
            self.centre[1] + sn * ox + c * oy - 0.5,
        ]
    }

    /// Image pixel index → input pixel index.
    #[must_use]
    pub fn input_from_image(&self, x: f64, y: f64) -> [f64; 2] {
        let s = self.scale();
        let (dx, dy) = (x + 0.5 - self.centre[0], y + 0.5 - self.centre[1]);
        let (sn, c) = self.rotation.sin_cos();
        let (ox, oy) = (c * dx + sn * dy, -sn * dx + c * dy);
        [
            ox / s[0] + self.input[0] as f64 / 2.0 - 0.5,
            oy / s[1] + self.input[1] as f64 / 2.0 - 0.5,
        ]
    }

    /// Resample the image into a float tensor: bilinear, outside the
    /// image = 0 before normalisation; `flip` mirrors it horizontally.
    #[must_use]
    pub fn tensor(&self, image: crate::RgbImage<'_>, norm: &Normalisation, flip: bool) -> Vec<f32> {
        let Normalisation {
            mean,
            std,
            order,
            layout,
        } = *norm;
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
                    let at = match layout {
                        Layout::Nchw => k * iw * ih + v * iw + u,
                        Layout::Nhwc => (v * iw + u) * 3 + k,
                    };
                    out[at] = (val / 255.0 - mean[c]) / std[c];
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
        let img = crate::RgbImage {
            width: w,
            height: h,
            rgb: &rgb,
        };
        let c = Crop::from_box([0.0, 0.0, 64.0, 48.0], [64, 48], 1.0);
        let mut norm = Normalisation {
            mean: [0.0; 3],
            std: [1.0 / 255.0; 3],
            order: ChannelOrder::Rgb,
            layout: Layout::Nchw,
        };
        let t = c.tensor(img, &norm, false);
        let at = |t: &[f32], ch: usize, u: usize, v: usize| t[ch * 64 * 48 + v * 64 + u];
        assert!((at(&t, 0, 10, 5) - 30.0).abs() < 1e-4);
        assert!((at(&t, 1, 10, 5) - 25.0).abs() < 1e-4);
        norm.order = ChannelOrder::Bgr;
        let f = c.tensor(img, &norm, true);
        // Flipped: input column u shows image column 63 − u; BGR swaps channels.
        assert!((at(&f, 2, 10, 5) - at(&t, 0, 53, 5)).abs() < 1e-4);
        assert!((at(&f, 0, 10, 5) - 7.0).abs() < 1e-4);
        // NHWC holds the same values interleaved.
        norm.order = ChannelOrder::Rgb;
        norm.layout = Layout::Nhwc;
        let n = c.tensor(img, &norm, false);
        assert!((n[(5 * 64 + 10) * 3 + 1] - at(&t, 1, 10, 5)).abs() < 1e-6);
    }

    #[test]
    fn rotated_crop_maps_are_inverse_and_turn_the_axes() {
        // A quarter turn: the input's +u axis points along the image's +y.
        let c = Crop::rotated_square(
            [100.0, 80.0],
            256.0,
            std::f64::consts::FRAC_PI_2,
            [256, 256],
        );
        // Input centre (127.5, 127.5) is the image centre pixel (100, 80).
        let [x, y] = c.image_from_input(127.5, 127.5);
        assert!(
            (x - 100.0).abs() < 1e-9 && (y - 80.0).abs() < 1e-9,
            "{x} {y}"
        );
        let [x, y] = c.image_from_input(137.5, 127.5);
        assert!(
            (x - 100.0).abs() < 1e-9 && (y - 90.0).abs() < 1e-9,
            "{x} {y}"
        );
        for (x, y) in [(0.0, 0.0), (12.3, 45.6), (300.0, -20.0)] {
            let [u, v] = c.input_from_image(x, y);
            let [x2, y2] = c.image_from_input(u, v);
            assert!((x - x2).abs() < 1e-9 && (y - y2).abs() < 1e-9);
        }
    }
}
