//! The evaluation's figures (the paper's): a success-rate heat map and box
//! plots with the points over them, drawn with `plotters` into memory —
//! an RGB raster for PNG and an SVG document from the same drawing code —
//! with real text (`DejaVu` Sans, embedded: no system fonts). Pure: the
//! binary writes the files.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// A figure: its raster (RGB, row-major) and the same drawing as SVG.
pub struct Figure {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub svg: String,
}

type Rgb = [u8; 3];
const INK: RGBColor = RGBColor(30, 30, 30);
const GRID: RGBColor = RGBColor(215, 215, 215);
const FONT: &str = "sans-serif";

/// The embedded font, registered once for every figure.
fn fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are DejaVu's own TTF files: they parse.
        let _ = register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

type Drawn = Result<(), String>;

/// Draw `f` on a raster and on an SVG of the same size.
fn figure(
    width: u32,
    height: u32,
    f: &dyn Fn(&DrawingArea<BitMapBackend<'_>, Shift>) -> Drawn,
    g: &dyn Fn(&DrawingArea<SVGBackend<'_>, Shift>) -> Drawn,
) -> Figure {
    fonts();
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    let mut svg = String::new();
    {
        let area = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        let _ = area.fill(&WHITE);
        if let Err(e) = f(&area).and_then(|()| area.present().map_err(|e| e.to_string())) {
            let _ = area.draw(&Text::new(
                format!("figure failed: {e}"),
                (10, 10),
                (FONT, 14),
            ));
        }
    }
    {
        let area = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        let _ = area.fill(&WHITE);
        let _ = g(&area).and_then(|()| area.present().map_err(|e| e.to_string()));
    }
    Figure {
        width,
        height,
        rgb,
        svg,
    }
}

/// White → blue colour ramp for a share in [0, 1].
fn ramp(v: f64) -> Rgb {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * v).round() as u8;
    [lerp(247.0, 8.0), lerp(251.0, 48.0), lerp(255.0, 107.0)]
}

fn rgb(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Success-rate heat map: one row per label, one column per threshold;
/// each cell shows its percentage.
#[must_use]
pub fn heat_map(title: &str, rows: &[(String, Vec<f64>)], thresholds: &[f64]) -> Figure {
    let (cell_w, cell_h) = (62u32, 40u32);
    let w = 150 + cell_w * thresholds.len().max(1) as u32 + 30;
    let h = 90 + cell_h * rows.len().max(1) as u32 + 70;
    figure(w, h, &|a| draw_heat(a, title, rows, thresholds), &|a| {
        draw_heat(a, title, rows, thresholds)
    })
}

fn draw_heat<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    rows: &[(String, Vec<f64>)],
    thresholds: &[f64],
) -> Drawn {
    let (nx, ny) = (thresholds.len().max(1), rows.len().max(1));
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..nx as f64, 0.0..ny as f64)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(0)
        .y_labels(0)
        .x_desc("error threshold (mm)")
        .axis_desc_style((FONT, 15))
        .draw()
        .map_err(err)?;
    // Row and column labels at the cells' centres (the mesh would put them
    // on the cells' edges).
    let label = |h, v| TextStyle::from((FONT, 15).into_font()).pos(Pos::new(h, v));
    for (i, (name, _)) in rows.iter().enumerate() {
        let (x, y) = chart.backend_coord(&(0.0, (ny - 1 - i) as f64 + 0.5));
        area.draw(&Text::new(
            name.clone(),
            (x - 8, y),
            label(HPos::Right, VPos::Center),
        ))
        .map_err(err)?;
    }
    for (j, t) in thresholds.iter().enumerate() {
        let (x, y) = chart.backend_coord(&(j as f64 + 0.5, 0.0));
        area.draw(&Text::new(
            format!("{t:.0}"),
            (x, y + 6),
            label(HPos::Center, VPos::Top),
        ))
        .map_err(err)?;
    }
    for (i, (_, vals)) in rows.iter().enumerate() {
        let y0 = (ny - 1 - i) as f64;
        for (j, v) in vals.iter().enumerate().take(nx) {
            let x0 = j as f64;
            let fill = if v.is_nan() { GRID } else { rgb(ramp(*v)) };
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0 + 0.02, y0 + 0.04), (x0 + 0.98, y0 + 0.96)],
                    fill.filled(),
                )))
                .map_err(err)?;
            let s = if v.is_nan() {
                "-".to_owned()
            } else {
                format!("{:.0}", v * 100.0)
            };
            let ink = if *v > 0.55 { WHITE } else { INK };
            let style = TextStyle::from((FONT, 16).into_font()).color(&ink).pos(
                plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Center,
                ),
            );
            chart
                .draw_series(std::iter::once(Text::new(s, (x0 + 0.5, y0 + 0.5), style)))
                .map_err(err)?;
        }
    }
    Ok(())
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
pub fn box_plot(title: &str, unit: &str, groups: &[(String, Vec<f64>)]) -> Figure {
    let w =
        (110 + 110 * groups.len().max(1) as u32 + 30).max(12 * title.chars().count() as u32 + 40);
    let h = 500;
    let sorted: Vec<Vec<f64>> = groups
        .iter()
        .map(|(_, v)| {
            let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
            v.sort_by(f64::total_cmp);
            v
        })
        .collect();
    let names: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
    figure(
        w,
        h,
        &|a| draw_boxes(a, title, unit, &names, &sorted),
        &|a| draw_boxes(a, title, unit, &names, &sorted),
    )
}

fn draw_boxes<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    unit: &str,
    names: &[String],
    sorted: &[Vec<f64>],
) -> Drawn {
    let max = sorted
        .iter()
        .filter(|v| !v.is_empty())
        .map(|v| box_stats(v)[4])
        .fold(0.0f64, f64::max);
    let top_v = nice_ceiling((max * 1.25).max(1e-9));
    let n = names.len().max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..n as f64, 0.0..top_v)
        .map_err(err)?;
    let counts: Vec<String> = sorted
        .iter()
        .zip(names)
        .map(|(v, name)| format!("{name} (n={})", v.len()))
        .collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(GRID)
        .x_labels(n * 2 + 1)
        .x_label_formatter(&|x| {
            // A label at each slot's middle only.
            let j = x.floor() as usize;
            if (x - j as f64 - 0.5).abs() < 1e-6 {
                counts.get(j).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(unit)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .draw()
        .map_err(err)?;
    let y = |v: f64| v.min(top_v);
    for (i, v) in sorted.iter().enumerate() {
        if v.is_empty() {
            continue;
        }
        let [lo, q1, q2, q3, hi] = box_stats(v);
        let (x0, x1) = (i as f64 + 0.15, i as f64 + 0.5);
        let mid = f64::midpoint(x0, x1);
        chart
            .draw_series([
                Rectangle::new([(x0, y(q1)), (x1, y(q3))], RGBColor(198, 219, 239).filled()),
                Rectangle::new([(x0, y(q1)), (x1, y(q3))], INK.stroke_width(1)),
            ])
            .map_err(err)?;
        chart
            .draw_series([
                PathElement::new(
                    vec![(x0, y(q2)), (x1, y(q2))],
                    RGBColor(200, 40, 40).stroke_width(3),
                ),
                PathElement::new(vec![(mid, y(q3)), (mid, y(hi))], INK.stroke_width(1)),
                PathElement::new(vec![(mid, y(q1)), (mid, y(lo))], INK.stroke_width(1)),
                PathElement::new(
                    vec![(mid - 0.08, y(hi)), (mid + 0.08, y(hi))],
                    INK.stroke_width(1),
                ),
                PathElement::new(
                    vec![(mid - 0.08, y(lo)), (mid + 0.08, y(lo))],
                    INK.stroke_width(1),
                ),
            ])
            .map_err(err)?;
        chart
            .draw_series(v.iter().enumerate().map(|(k, x)| {
                let jitter = ((k * 7919) % 23) as f64 / 23.0 * 0.3;
                Circle::new(
                    (x1 + 0.05 + jitter, y(*x)),
                    2,
                    RGBColor(60, 60, 160).filled(),
                )
            }))
            .map_err(err)?;
        let above = v.iter().filter(|x| **x > top_v).count();
        if above > 0 {
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("+{above}"),
                    (x1 + 0.05, top_v),
                    (FONT, 13).into_font().color(&RGBColor(200, 40, 40)),
                )))
                .map_err(err)?;
        }
    }
    Ok(())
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

    fn count(f: &Figure, c: Rgb) -> usize {
        f.rgb.chunks(3).filter(|p| *p == c).count()
    }

    #[test]
    fn heat_map_cells_follow_the_ramp_and_its_text_is_text() {
        let f = heat_map("success", &[("T1".into(), vec![0.0, 1.0])], &[5.0, 10.0]);
        assert_eq!(f.rgb.len(), (f.width * f.height * 3) as usize);
        // Each cell is a block of its ramp colour (a cell is over 40 × 30 px).
        assert!(count(&f, ramp(0.0)) > 1000, "{}", count(&f, ramp(0.0)));
        assert!(count(&f, ramp(1.0)) > 1000, "{}", count(&f, ramp(1.0)));
        // The SVG holds the same drawing with real text.
        for s in ["success", "T1", "100", "error threshold (mm)"] {
            assert!(f.svg.contains(s), "{s} in the SVG");
        }
        assert!(f.svg.contains("<text"), "SVG text elements");
        // Antialiased glyphs in the raster: greys that no fill uses.
        let greys = f
            .rgb
            .chunks(3)
            .filter(|p| p[0] == p[1] && p[1] == p[2] && (60..200).contains(&p[0]))
            .count();
        assert!(greys > 20, "{greys}");
    }

    #[test]
    fn box_plot_labels_each_group_with_its_count() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        let f = box_plot(
            "position error",
            "mm",
            &[("T1".into(), v), ("T2".into(), vec![])],
        );
        for s in ["position error", "mm", "T1 (n=20)", "T2 (n=0)"] {
            assert!(f.svg.contains(s), "{s} in the SVG: {:.300}", f.svg);
        }
        // The box's fill and the median's red are in the raster.
        assert!(count(&f, [198, 219, 239]) > 200);
        assert!(count(&f, [200, 40, 40]) > 20);
    }

    #[test]
    fn box_stats_are_tukeys() {
        let v: Vec<f64> = (0..=100).map(f64::from).chain([1000.0]).collect();
        let [lo, q1, q2, q3, hi] = box_stats(&v);
        // 102 values: quartiles by linear interpolation at 0.25·101 etc.
        assert!((q1 - 25.25).abs() < 1e-9 && (q2 - 50.5).abs() < 1e-9 && (q3 - 75.75).abs() < 1e-9);
        // Whiskers at the last values within 1.5 IQR: 0 and 100 (1000 is out).
        assert_eq!((lo, hi), (0.0, 100.0));
    }

    #[test]
    fn nice_ceilings() {
        for (v, want) in [(3.2, 5.0), (17.0, 20.0), (100.0, 100.0)] {
            assert!((nice_ceiling(v) - want).abs() < 1e-9, "{v}");
        }
    }
}
