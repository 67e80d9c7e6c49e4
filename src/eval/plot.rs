//! Small raster charts for the evaluation report (the paper's figures):
//! a success-rate heat map and box plots with the points over them. Text
//! uses the public-domain 8×8 font of `font8x8`. Returns RGB buffers; the
//! binary encodes them as PNG.

use font8x8::legacy::BASIC_LEGACY;

/// An RGB image.
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

type Rgb = [u8; 3];
const INK: Rgb = [30, 30, 30];
const GRID: Rgb = [215, 215, 215];

impl Canvas {
    #[must_use]
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![255; (width * height * 3) as usize],
        }
    }

    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && x < i64::from(self.width) && y < i64::from(self.height) {
            let i = ((y as u32 * self.width + x as u32) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.put(x, y, c);
            }
        }
    }

    pub fn hline(&mut self, x0: i64, x1: i64, y: i64, c: Rgb) {
        self.rect(x0, y, x1, y, c);
    }

    pub fn vline(&mut self, x: i64, y0: i64, y1: i64, c: Rgb) {
        self.rect(x, y0, x, y1, c);
    }

    /// Text at (x, y) (top-left), `scale` pixels per font pixel.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
        for (k, ch) in s.chars().enumerate() {
            let g = BASIC_LEGACY[(ch as usize).min(127)];
            for (row, bits) in g.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        let px = x + (k as i64 * 8 + col) * scale;
                        let py = y + row as i64 * scale;
                        self.rect(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
        }
    }

    /// Width of `s` in pixels at `scale`.
    #[must_use]
    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 8 * scale
    }
}

/// White → blue colour ramp for a share in [0, 1].
fn ramp(v: f64) -> Rgb {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * v).round() as u8;
    [lerp(247.0, 8.0), lerp(251.0, 48.0), lerp(255.0, 107.0)]
}

/// Success-rate heat map: one row per label, one column per threshold;
/// each cell shows its percentage.
#[must_use]
pub fn heat_map(title: &str, rows: &[(String, Vec<f64>)], thresholds: &[f64]) -> Canvas {
    let (cell_w, cell_h, left, top) = (62i64, 40i64, 130i64, 70i64);
    let w = left + cell_w * thresholds.len() as i64 + 30;
    let h = top + cell_h * rows.len() as i64 + 60;
    let mut c = Canvas::new(w as u32, h as u32);
    c.text(10, 12, title, 2, INK);
    for (j, t) in thresholds.iter().enumerate() {
        let s = format!("{t:.0}");
        let x = left + j as i64 * cell_w + (cell_w - Canvas::text_width(&s, 2)) / 2;
        c.text(x, top + cell_h * rows.len() as i64 + 10, &s, 2, INK);
    }
    c.text(
        left,
        top + cell_h * rows.len() as i64 + 34,
        "error threshold (mm)",
        2,
        INK,
    );
    for (i, (label, vals)) in rows.iter().enumerate() {
        let y = top + i as i64 * cell_h;
        c.text(10, y + (cell_h - 16) / 2, label, 2, INK);
        for (j, v) in vals.iter().enumerate() {
            let x = left + j as i64 * cell_w;
            let col = if v.is_nan() { GRID } else { ramp(*v) };
            c.rect(x + 1, y + 1, x + cell_w - 1, y + cell_h - 1, col);
            let s = if v.is_nan() {
                "-".to_owned()
            } else {
                format!("{:.0}", v * 100.0)
            };
            let ink = if *v > 0.55 { [255, 255, 255] } else { INK };
            c.text(
                x + (cell_w - Canvas::text_width(&s, 2)) / 2,
                y + (cell_h - 16) / 2,
                &s,
                2,
                ink,
            );
        }
    }
    c
}

/// Quartiles and 1.5-IQR whisker ends of sorted values.
fn box_stats(v: &[f64]) -> [f64; 5] {
    let q = |p: f64| {
        let x = p * (v.len() - 1) as f64;
        let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (x - lo as f64)
    };
    let (q1, q2, q3) = (q(0.25), q(0.5), q(0.75));
    let iqr = q3 - q1;
    let lo = v
        .iter()
        .copied()
        .find(|x| *x >= q1 - 1.5 * iqr)
        .unwrap_or(q1);
    let hi = v
        .iter()
        .rev()
        .copied()
        .find(|x| *x <= q3 + 1.5 * iqr)
        .unwrap_or(q3);
    [lo, q1, q2, q3, hi]
}

/// Box plots (quartiles, whiskers at 1.5 IQR, median line) with every value
/// drawn as a dot beside its box. The axis ends above the highest whisker;
/// values beyond it are drawn on the top line and counted ("+n").
#[must_use]
pub fn box_plot(title: &str, unit: &str, groups: &[(String, Vec<f64>)]) -> Canvas {
    let (left, top, plot_h, slot) = (90i64, 70i64, 360i64, 110i64);
    let w = (left + slot * groups.len().max(1) as i64 + 30).max(Canvas::text_width(title, 2) + 20);
    let h = top + plot_h + 60;
    let mut c = Canvas::new(w as u32, h as u32);
    c.text(10, 12, title, 2, INK);
    let sorted: Vec<Vec<f64>> = groups
        .iter()
        .map(|(_, v)| {
            let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
            v.sort_by(f64::total_cmp);
            v
        })
        .collect();
    let max = sorted
        .iter()
        .filter(|v| !v.is_empty())
        .map(|v| box_stats(v)[4])
        .fold(0.0f64, f64::max);
    let top_v = nice_ceiling((max * 1.25).max(1e-9));
    let y_of = |v: f64| top + plot_h - ((v.min(top_v) / top_v) * plot_h as f64).round() as i64;
    for k in 0..=5 {
        let v = top_v * f64::from(k) / 5.0;
        let y = y_of(v);
        c.hline(left, w - 20, y, GRID);
        let s = format!("{v:.0}");
        c.text(left - 10 - Canvas::text_width(&s, 1), y - 4, &s, 1, INK);
    }
    c.text(10, top - 20, unit, 1, INK);
    for (i, ((label, _), v)) in groups.iter().zip(&sorted).enumerate() {
        let x0 = left + i as i64 * slot + 20;
        c.text(x0, top + plot_h + 12, label, 2, INK);
        let n = format!("n={}", v.len());
        c.text(x0, top + plot_h + 34, &n, 1, INK);
        if v.is_empty() {
            continue;
        }
        let [lo, q1, q2, q3, hi] = box_stats(v);
        let (bx0, bx1) = (x0, x0 + 44);
        c.rect(bx0, y_of(q3), bx1, y_of(q1), [198, 219, 239]);
        for y in [y_of(q3), y_of(q1)] {
            c.hline(bx0, bx1, y, INK);
        }
        c.vline(bx0, y_of(q3), y_of(q1), INK);
        c.vline(bx1, y_of(q3), y_of(q1), INK);
        c.rect(bx0, y_of(q2) - 1, bx1, y_of(q2) + 1, [200, 40, 40]);
        let mid = (bx0 + bx1) / 2;
        c.vline(mid, y_of(hi), y_of(q3), INK);
        c.vline(mid, y_of(q1), y_of(lo), INK);
        c.hline(mid - 10, mid + 10, y_of(hi), INK);
        c.hline(mid - 10, mid + 10, y_of(lo), INK);
        for (k, x) in v.iter().enumerate() {
            let jitter = ((k * 7919) % 23) as i64;
            let px = bx1 + 8 + jitter;
            let py = y_of(*x);
            c.rect(px - 1, py - 1, px + 1, py + 1, [60, 60, 160]);
        }
        let above = v.iter().filter(|x| **x > top_v).count();
        if above > 0 {
            c.text(bx1 + 6, top - 12, &format!("+{above}"), 1, [200, 40, 40]);
        }
    }
    c
}

/// 1, 2, 5 × 10^k at or above `v`.
fn nice_ceiling(v: f64) -> f64 {
    let e = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0] {
        if m * e >= v {
            return m * e;
        }
    }
    10.0 * e
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heat_map_cells_follow_the_ramp() {
        let c = heat_map("t", &[("T1".into(), vec![0.0, 1.0])], &[5.0, 10.0]);
        let px = |x: u32, y: u32| {
            let i = ((y * c.width + x) * 3) as usize;
            [c.rgb[i], c.rgb[i + 1], c.rgb[i + 2]]
        };
        // Corners of the two cells (away from the text).
        assert_eq!(px(130 + 3, 70 + 3), ramp(0.0));
        assert_eq!(px(130 + 62 + 3, 70 + 3), ramp(1.0));
    }

    #[test]
    fn nice_ceilings() {
        for (v, want) in [(3.2, 5.0), (17.0, 20.0), (100.0, 100.0)] {
            assert!((nice_ceiling(v) - want).abs() < 1e-9, "{v}");
        }
    }
}
