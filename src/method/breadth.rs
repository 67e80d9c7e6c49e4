//! The chest's breadth, measured on the patient's segmented depth (a
//! feature of the target model past two ratios, [`super::model`]).
//!
//! The anterior axillary line (T4) lies at a fraction of the chest's
//! half-breadth at the target's level, which the shoulder and hip
//! keypoints do not carry. Seen from above, the chest's widest extent is
//! its outline against the stretcher: every view's samples of the subject
//! (base frame) are projected onto the torso's frame in the plane — along
//! the shoulder-midpoint → hip-midpoint axis and across it — and, in thin
//! slices of the band where the lateral targets lie, the breadth is the
//! span across the axis from the right-most to the left-most sample.
//!
//! A slice counts only where both of its extremes are the body's own
//! outline: the sample that attains each must lie within
//! [`MAX_EDGE_CELLS`] of the subject's silhouette in its view (a body cut
//! by the image's border, or whose flank no view sees, attains its extreme
//! far from any silhouette and is not measured). The breadth is the median
//! over the counted slices (an arm touching the chest in a slice or two
//! does not move it); fewer than [`MIN_SLICES`] counted slices is a
//! missing measurement, said so, never a guess.

use nalgebra::{Point3, Vector2};

/// The band along the torso (fractions of the shoulder → hip axis from
/// the shoulders) where the breadth is measured: the lateral targets'
/// levels (the 4th–5th intercostal spaces lie at about 0.3–0.4).
pub const BAND: [f64; 2] = [0.25, 0.45];

/// Slices of the band.
pub const SLICES: usize = 8;

/// Slices needed for a measurement.
pub const MIN_SLICES: usize = 4;

/// An extreme counts as the outline when its sample lies within this many
/// cells of the subject's silhouette in its view (a cell is the
/// segmentation's stride, 4 px: ≈ 7 mm at 1 m; a view from the side sees
/// the flank past its widest point, a few cells inside its silhouette).
pub const MAX_EDGE_CELLS: f32 = 8.0;

/// One side's extreme in a slice: the distance across the axis (m) and its
/// sample's distance to the silhouette (cells).
#[derive(Debug, Clone, Copy)]
struct Extreme {
    across: f64,
    edge_cells: f32,
}

/// The chest's breadth (m) from the subject's samples (base frame, each
/// with its distance to the silhouette in cells), measured across the
/// axis from `shoulders` (their midpoint) to `hips` (theirs). `Err` says
/// why there is no measurement.
pub fn chest_breadth(
    samples: impl IntoIterator<Item = (Point3<f64>, f32)>,
    shoulders: &Point3<f64>,
    hips: &Point3<f64>,
) -> Result<f64, String> {
    let axis = Vector2::new(hips.x - shoulders.x, hips.y - shoulders.y);
    let len = axis.norm();
    if !(len.is_finite() && len > 0.05) {
        return Err("chest breadth: the shoulder → hip axis is degenerate".to_owned());
    }
    let along = axis / len;
    let across = Vector2::new(-along.y, along.x);
    let width = BAND[1] - BAND[0];
    let mut lo: [Option<Extreme>; SLICES] = [None; SLICES];
    let mut hi: [Option<Extreme>; SLICES] = [None; SLICES];
    for (p, edge_cells) in samples {
        let q = Vector2::new(p.x - shoulders.x, p.y - shoulders.y);
        let f = (q.dot(&along) / len - BAND[0]) / width;
        if !(0.0..1.0).contains(&f) {
            continue;
        }
        let k = ((f * SLICES as f64) as usize).min(SLICES - 1);
        let c = q.dot(&across);
        let e = Extreme {
            across: c,
            edge_cells,
        };
        if lo[k].is_none_or(|r| c < r.across) {
            lo[k] = Some(e);
        }
        if hi[k].is_none_or(|l| c > l.across) {
            hi[k] = Some(e);
        }
    }
    let outline = |e: &Extreme| e.edge_cells <= MAX_EDGE_CELLS;
    let mut spans: Vec<f64> = lo
        .iter()
        .zip(&hi)
        .filter_map(|(r, l)| {
            let (r, l) = ((*r)?, (*l)?);
            (r.across < 0.0 && l.across > 0.0 && outline(&r) && outline(&l))
                .then_some(l.across - r.across)
        })
        .collect();
    if spans.len() < MIN_SLICES {
        return Err(format!(
            "chest breadth: the chest's outline is seen in {} of {SLICES} slices (at least {MIN_SLICES} needed)",
            spans.len()
        ));
    }
    spans.sort_by(f64::total_cmp);
    let m = spans.len();
    Ok(if m % 2 == 1 {
        spans[m / 2]
    } else {
        0.5 * (spans[m / 2 - 1] + spans[m / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples of an elliptic cylinder of half-breadth `a` lying along −y
    /// (shoulders at y = 0, hips at y = −0.5), seen from above on a grid:
    /// the outline's samples at 1 cell from the silhouette, others far.
    fn body(a: f64, yaw: f64) -> Vec<(Point3<f64>, f32)> {
        let (c, s) = (yaw.cos(), yaw.sin());
        let mut out = Vec::new();
        for i in 0..=100 {
            let y = -0.6 * f64::from(i) / 100.0;
            for j in -40i32..=40 {
                let x = a * f64::from(j) / 40.0;
                let edge = if j.abs() == 40 { 1.0 } else { 20.0 };
                out.push((Point3::new(c * x - s * y, s * x + c * y, 0.1), edge));
            }
        }
        out
    }

    fn ends(yaw: f64) -> (Point3<f64>, Point3<f64>) {
        let (c, s) = (yaw.cos(), yaw.sin());
        (
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(s * 0.5, -c * 0.5, 0.0),
        )
    }

    #[test]
    fn the_span_across_the_axis_in_any_orientation() {
        for yaw in [0.0, 0.3, -1.0, 2.5] {
            let (sh, hp) = ends(yaw);
            let b = chest_breadth(body(0.15, yaw), &sh, &hp).expect("measured");
            assert!((b - 0.30).abs() < 1e-9, "yaw {yaw}: {b}");
        }
    }

    #[test]
    fn an_arm_in_a_few_slices_does_not_move_the_median() {
        let (sh, hp) = ends(0.0);
        let mut s = body(0.15, 0.0);
        // An arm against one flank over the top two slices (y from −0.125
        // to −0.145: along 0.25 to 0.29 of 0.5).
        for i in 0..5 {
            let y = -0.125 - 0.005 * f64::from(i);
            s.push((Point3::new(-0.22, y, 0.05), 1.0));
        }
        let b = chest_breadth(s, &sh, &hp).expect("measured");
        assert!((b - 0.30).abs() < 1e-9, "{b}");
    }

    #[test]
    fn a_flank_far_from_any_silhouette_is_not_measured() {
        let (sh, hp) = ends(0.0);
        // The right flank runs out of the image: its extremes are far from
        // the silhouette in every slice.
        let s: Vec<_> = body(0.15, 0.0)
            .into_iter()
            .map(|(p, e)| (p, if p.x < 0.0 { 20.0 } else { e }))
            .collect();
        let e = chest_breadth(s, &sh, &hp).expect_err("not measured");
        assert!(e.contains("0 of 8 slices"), "{e}");
        // A degenerate axis, and no sample in the band.
        assert!(chest_breadth(body(0.15, 0.0), &sh, &sh).is_err());
        assert!(chest_breadth(Vec::new(), &sh, &hp).is_err());
    }
}
