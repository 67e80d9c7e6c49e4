//! Decoding keypoint heatmaps (`ViTPose`, `HRNet`, `SimpleBaseline`): per joint
//! the arg-max, refined to sub-pixel precision, mapped to input pixels
//! (`(j + 0.5)·stride − 0.5`, pixel centres aligned, so a flip is exact) and
//! through the crop back to the image. The flip test averages the heatmaps
//! of the mirrored input, mirrored back with left/right joints swapped.

use serde::{Deserialize, Serialize};

use crate::crop::Crop;
use crate::spec::Output;
use crate::PoseError;

/// Sub-pixel refinement of the arg-max.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Refine {
    /// The integer arg-max.
    None,
    /// A quarter pixel towards the higher neighbour (`SimpleBaseline`).
    Quarter,
    /// Second-order Taylor expansion of the log-heatmap (DARK, Zhang et al.
    /// 2020): exact for a Gaussian peak.
    Dark,
}

/// COCO-17 left/right pairs (for the flip test).
pub const COCO_FLIP_PAIRS: [(usize, usize); 8] = [
    (1, 2),
    (3, 4),
    (5, 6),
    (7, 8),
    (9, 10),
    (11, 12),
    (13, 14),
    (15, 16),
];

/// Heatmaps of one image: `joints × height × width`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmaps {
    pub joints: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl Heatmaps {
    /// Heatmaps from a model output `1×K×h×w` (or `K×h×w`).
    pub fn from_output(model: &str, out: &Output) -> Result<Self, PoseError> {
        let (joints, height, width) = match out.shape.as_slice() {
            [1, k, h, w] | [k, h, w] => (*k, *h, *w),
            _ => return Err(out.bad_shape(model, "1×K×h×w heatmaps")),
        };
        if joints == 0 || height < 3 || width < 3 {
            return Err(out.bad_shape(model, "1×K×h×w heatmaps, h and w ≥ 3"));
        }
        out.check_finite(model)?;
        Ok(Self {
            joints,
            height,
            width,
            data: out.data.clone(),
        })
    }

    fn at(&self, j: usize, x: usize, y: usize) -> f32 {
        self.data[(j * self.height + y) * self.width + x]
    }

    /// Average with the heatmaps of the horizontally flipped input:
    /// mirror them back and swap each left/right pair.
    #[must_use]
    pub fn averaged_with_flipped(&self, flipped: &Heatmaps, pairs: &[(usize, usize)]) -> Self {
        let mut partner: Vec<usize> = (0..self.joints).collect();
        for &(a, b) in pairs {
            if a < self.joints && b < self.joints {
                partner[a] = b;
                partner[b] = a;
            }
        }
        let mut out = self.clone();
        for (j, &pj) in partner.iter().enumerate() {
            for y in 0..self.height {
                for x in 0..self.width {
                    let f = flipped.at(pj, self.width - 1 - x, y);
                    out.data[(j * self.height + y) * self.width + x] = 0.5 * (self.at(j, x, y) + f);
                }
            }
        }
        out
    }

    /// Per joint: (x, y) in heatmap pixels and the peak value.
    #[must_use]
    pub fn peaks(&self, refine: Refine) -> Vec<(f64, f64, f64)> {
        (0..self.joints)
            .map(|j| {
                let (mut bx, mut by, mut best) = (0usize, 0usize, f32::NEG_INFINITY);
                for y in 0..self.height {
                    for x in 0..self.width {
                        let v = self.at(j, x, y);
                        if v > best {
                            (bx, by, best) = (x, y, v);
                        }
                    }
                }
                let (mut fx, mut fy) = (bx as f64, by as f64);
                let inner = bx >= 1 && by >= 1 && bx + 1 < self.width && by + 1 < self.height;
                match refine {
                    Refine::None => {}
                    Refine::Quarter => {
                        if inner {
                            let dx = f64::from(self.at(j, bx + 1, by) - self.at(j, bx - 1, by));
                            let dy = f64::from(self.at(j, bx, by + 1) - self.at(j, bx, by - 1));
                            fx += 0.25 * dx.signum() * f64::from(u8::from(dx != 0.0));
                            fy += 0.25 * dy.signum() * f64::from(u8::from(dy != 0.0));
                        }
                    }
                    Refine::Dark => {
                        if inner {
                            let l =
                                |x: usize, y: usize| f64::from(self.at(j, x, y).max(1e-10)).ln();
                            let dx = 0.5 * (l(bx + 1, by) - l(bx - 1, by));
                            let dy = 0.5 * (l(bx, by + 1) - l(bx, by - 1));
                            let dxx = l(bx + 1, by) - 2.0 * l(bx, by) + l(bx - 1, by);
                            let dyy = l(bx, by + 1) - 2.0 * l(bx, by) + l(bx, by - 1);
                            let dxy = 0.25
                                * (l(bx + 1, by + 1) - l(bx + 1, by - 1) - l(bx - 1, by + 1)
                                    + l(bx - 1, by - 1));
                            let det = dxx * dyy - dxy * dxy;
                            if det.abs() > 1e-12 {
                                let ox = -(dyy * dx - dxy * dy) / det;
                                let oy = -(dxx * dy - dxy * dx) / det;
                                fx += ox.clamp(-1.0, 1.0);
                                fy += oy.clamp(-1.0, 1.0);
                            }
                        }
                    }
                }
                (fx, fy, f64::from(best))
            })
            .collect()
    }

    /// Decode into image pixels through `crop` (input = stride × heatmap).
    #[must_use]
    pub fn decode(&self, crop: &Crop, refine: Refine) -> Vec<[f64; 3]> {
        let sx = crop.input[0] as f64 / self.width as f64;
        let sy = crop.input[1] as f64 / self.height as f64;
        self.peaks(refine)
            .into_iter()
            .map(|(x, y, s)| {
                let u = (x + 0.5) * sx - 0.5;
                let v = (y + 0.5) * sy - 0.5;
                let [ix, iy] = crop.image_from_input(u, v);
                [ix, iy, s]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gaussian heatmaps with peaks at known sub-pixel positions.
    fn gaussians(peaks: &[(f64, f64)], w: usize, h: usize, sigma: f64) -> Heatmaps {
        let mut data = Vec::with_capacity(peaks.len() * w * h);
        for &(px, py) in peaks {
            for y in 0..h {
                for x in 0..w {
                    let d2 = (x as f64 - px).powi(2) + (y as f64 - py).powi(2);
                    data.push((-d2 / (2.0 * sigma * sigma)).exp() as f32);
                }
            }
        }
        Heatmaps {
            joints: peaks.len(),
            height: h,
            width: w,
            data,
        }
    }

    #[test]
    fn dark_recovers_gaussian_peaks_exactly_and_beats_the_others() {
        let truth = [(10.3, 20.7), (30.0, 5.0), (24.49, 40.51), (1.8, 62.2)];
        let hm = gaussians(&truth, 48, 64, 2.0);
        let err = |r: Refine| {
            hm.peaks(r)
                .iter()
                .zip(&truth)
                .map(|(p, t)| ((p.0 - t.0).powi(2) + (p.1 - t.1).powi(2)).sqrt())
                .fold(0.0f64, f64::max)
        };
        assert!(err(Refine::Dark) < 1e-3, "dark {}", err(Refine::Dark));
        assert!(err(Refine::Quarter) <= 0.36 && err(Refine::None) <= 0.71);
        assert!(err(Refine::Dark) < err(Refine::Quarter));
    }

    #[test]
    fn decode_maps_heatmap_peaks_through_the_crop() {
        // A 192 × 256 input of a box at (100, 50) sized 150 × 200 (aspect
        // 0.75 already), no padding: image x = 100 + u · 150/192 (+ centre terms).
        let crop = Crop::from_box([100.0, 50.0, 150.0, 200.0], [192, 256], 1.0);
        // Input pixel (u, v) = (96.5·… ) chosen via the inverse map.
        let target = [170.25, 130.75];
        let [u, v] = crop.input_from_image(target[0], target[1]);
        let hx = (u + 0.5) / 4.0 - 0.5;
        let hy = (v + 0.5) / 4.0 - 0.5;
        let hm = gaussians(&[(hx, hy)], 48, 64, 2.0);
        let k = hm.decode(&crop, Refine::Dark);
        assert!(
            (k[0][0] - target[0]).abs() < 0.01 && (k[0][1] - target[1]).abs() < 0.01,
            "{k:?}"
        );
    }

    #[test]
    fn flip_test_swaps_pairs_and_mirrors_exactly() {
        // Joint 5 (left shoulder) at x = 10.2; in the flipped image it is
        // the right shoulder (6) at W − 1 − 10.2.
        let (w, h) = (48usize, 64usize);
        let mut peaks = vec![(24.0, 32.0); 17];
        peaks[5] = (10.2, 20.0);
        peaks[6] = (37.6, 20.5);
        let hm = gaussians(&peaks, w, h, 2.0);
        let mut fpeaks = peaks.clone();
        for (j, p) in peaks.iter().enumerate() {
            let partner = COCO_FLIP_PAIRS
                .iter()
                .find_map(|&(a, b)| {
                    if a == j {
                        Some(b)
                    } else if b == j {
                        Some(a)
                    } else {
                        None
                    }
                })
                .unwrap_or(j);
            fpeaks[partner] = ((w - 1) as f64 - p.0, p.1);
        }
        let flipped = gaussians(&fpeaks, w, h, 2.0);
        let avg = hm.averaged_with_flipped(&flipped, &COCO_FLIP_PAIRS);
        let p = avg.peaks(Refine::Dark);
        assert!(
            (p[5].0 - 10.2).abs() < 1e-3 && (p[6].0 - 37.6).abs() < 1e-3,
            "{:?} {:?}",
            p[5],
            p[6]
        );
    }
}
