//! The temporal median of depth for a still patient: the per-pixel median
//! of the last N depth frames, over the frames that measured the pixel.
//!
//! A D415's depth flickers by a few raw units and drops pixels at edges and
//! on dark skin from frame to frame; the median of a few frames removes
//! one-frame outliers without smearing (the patient lies still while the
//! cell localizes). A pixel keeps depth only where a strict majority of the
//! frames measured it (raw ≠ 0): depth is never invented where most frames
//! saw nothing. With an even count of measurements the lower middle value
//! is taken, so the result is always a value some frame measured.

use std::collections::VecDeque;

use crate::frame::DepthImage;

/// The last `n` depth frames and their per-pixel median.
#[derive(Debug, Clone)]
pub struct DepthMedian {
    n: usize,
    frames: VecDeque<DepthImage>,
}

impl DepthMedian {
    /// A median over `n` ≥ 1 frames (1 = pass-through).
    #[must_use]
    pub fn new(n: usize) -> Self {
        Self {
            n: n.max(1),
            frames: VecDeque::with_capacity(n.max(1)),
        }
    }

    /// Frames the median combines once full.
    #[must_use]
    pub fn window(&self) -> usize {
        self.n
    }

    /// Frames held now.
    #[must_use]
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Forget every frame (the camera restarted, the stream changed).
    pub fn clear(&mut self) {
        self.frames.clear();
    }

    /// Add a frame, dropping the oldest when full. A frame of another size
    /// or scale than those held starts the window afresh.
    pub fn push(&mut self, d: DepthImage) {
        if let Some(f) = self.frames.front() {
            if (f.width, f.height) != (d.width, d.height)
                || f.scale_m.to_bits() != d.scale_m.to_bits()
            {
                self.frames.clear();
            }
        }
        if self.frames.len() == self.n {
            self.frames.pop_front();
        }
        self.frames.push_back(d);
    }

    /// The window is full.
    #[must_use]
    pub fn ready(&self) -> bool {
        self.frames.len() == self.n
    }

    /// The median of the frames held (`None` when empty).
    #[must_use]
    pub fn median(&self) -> Option<DepthImage> {
        let first = self.frames.front()?;
        if self.frames.len() == 1 {
            return Some(first.clone());
        }
        let k = self.frames.len();
        let mut raw = vec![0u16; first.raw.len()];
        let mut buf: Vec<u16> = Vec::with_capacity(k);
        for (i, out) in raw.iter_mut().enumerate() {
            buf.clear();
            buf.extend(self.frames.iter().map(|f| f.raw[i]).filter(|&v| v != 0));
            if 2 * buf.len() <= k {
                continue;
            }
            buf.sort_unstable();
            *out = buf[(buf.len() - 1) / 2];
        }
        Some(DepthImage {
            width: first.width,
            height: first.height,
            raw,
            scale_m: first.scale_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(raw: Vec<u16>) -> DepthImage {
        DepthImage {
            width: raw.len() as u32,
            height: 1,
            raw,
            scale_m: 0.001,
        }
    }

    #[test]
    fn one_frame_outliers_vanish_and_the_majority_rule_holds() {
        let mut m = DepthMedian::new(5);
        // Pixel 0: one outlier per window. Pixel 1: measured in 2 of 5
        // frames only (no depth). Pixel 2: measured in 3 of 5 (kept).
        // Pixel 3: two values each twice plus a zero: lower middle of the
        // four measurements.
        let frames = [
            [1000, 0, 0, 10],
            [1000, 700, 0, 20],
            [1050, 700, 900, 10],
            [1000, 0, 910, 20],
            [1000, 0, 905, 0],
        ];
        for (i, f) in frames.iter().enumerate() {
            assert_eq!(m.ready(), i == 5);
            m.push(img(f.to_vec()));
        }
        assert!(m.ready());
        assert_eq!(m.median().map(|d| d.raw), Some(vec![1000, 0, 905, 10]));
    }

    #[test]
    fn a_frame_of_another_shape_restarts_the_window() {
        let mut m = DepthMedian::new(3);
        m.push(img(vec![1, 2]));
        m.push(img(vec![1, 2]));
        m.push(img(vec![1, 2, 3]));
        assert_eq!(m.len(), 1);
        assert!(!m.ready());
        assert_eq!(m.median().map(|d| d.raw), Some(vec![1, 2, 3]));
        assert!(DepthMedian::new(0).window() == 1);
    }
}
