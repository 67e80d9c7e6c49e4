//! The operator's check picture: keypoints and targets drawn on a colour
//! image. Pure pixel arithmetic on an RGB buffer.

use pleura_camera::ColorImage;

/// Colours used on the overlay.
pub const OK: [u8; 3] = [40, 220, 60];
pub const BAD: [u8; 3] = [235, 40, 40];
pub const KEYPOINT: [u8; 3] = [40, 160, 255];

/// A mark at `(x, y)` of size `r` can be drawn with integer pixel
/// arithmetic (a keypoint or a projection far off the image is skipped,
/// not wrapped or overflowed).
fn drawable(x: f64, y: f64, r: f64) -> bool {
    const FAR: f64 = 1e7;
    x.abs() < FAR && y.abs() < FAR && (0.0..1e4).contains(&r)
}

/// A filled disc.
pub fn disc(img: &mut ColorImage, x: f64, y: f64, r: f64, c: [u8; 3]) {
    if !drawable(x, y, r) {
        return;
    }
    let (x0, y0) = (x.round() as i64, y.round() as i64);
    let ri = r.ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            if (dx * dx + dy * dy) as f64 <= r * r {
                img.put(x0 + dx, y0 + dy, c);
            }
        }
    }
}

/// A ring (outline circle).
pub fn ring(img: &mut ColorImage, x: f64, y: f64, r: f64, c: [u8; 3]) {
    let n = (r * 8.0).max(16.0) as usize;
    for i in 0..n {
        let a = i as f64 / n as f64 * std::f64::consts::TAU;
        disc(img, x + r * a.cos(), y + r * a.sin(), 1.0, c);
    }
}

/// A cross of half-size `r`.
pub fn cross(img: &mut ColorImage, x: f64, y: f64, r: f64, c: [u8; 3]) {
    if !drawable(x, y, r) {
        return;
    }
    let ri = r as i64;
    for d in -ri..=ri {
        for w in -1..=1 {
            img.put(x.round() as i64 + d, y.round() as i64 + w, c);
            img.put(x.round() as i64 + w, y.round() as i64 + d, c);
        }
    }
}

/// A straight line.
pub fn line(img: &mut ColorImage, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
    let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 4000);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        disc(
            img,
            a[0] + (b[0] - a[0]) * t,
            a[1] + (b[1] - a[1]) * t,
            0.8,
            c,
        );
    }
}

/// A label in the public-domain 8×8 font at `scale` (pixels per font
/// pixel), its top-left corner at `(x, y)`, on a black outline so that it
/// reads on skin and on sheets alike. Characters the font lacks are blank.
pub fn label(img: &mut ColorImage, x: f64, y: f64, text: &str, scale: i64, c: [u8; 3]) {
    use font8x8::legacy::BASIC_LEGACY;
    if !drawable(x, y, 0.0) {
        return;
    }
    let (x0, y0) = (x.round() as i64, y.round() as i64);
    let s = scale.clamp(1, 8);
    let mut ink = Vec::new();
    for (k, ch) in text.chars().take(200).enumerate() {
        let Some(rows) = BASIC_LEGACY.get(ch as usize) else {
            continue;
        };
        for (r, bits) in rows.iter().enumerate() {
            for b in 0..8 {
                if bits & (1 << b) != 0 {
                    ink.push((x0 + (k as i64 * 8 + b) * s, y0 + r as i64 * s));
                }
            }
        }
    }
    for (colour, grow) in [([0u8, 0, 0], 1), (c, 0)] {
        for &(px, py) in &ink {
            for dy in -grow..s + grow {
                for dx in -grow..s + grow {
                    img.put(px + dx, py + dy, colour);
                }
            }
        }
    }
}

/// Blend a registered depth map (metres on the colour grid, 0 = none) over
/// the colour image: near is red, far is blue, no depth is darkened. An
/// operator sees at once whether depth and colour line up.
pub fn depth_tint(img: &mut ColorImage, depth_m: &[f32]) {
    let mut valid: Vec<f32> = depth_m.iter().copied().filter(|d| *d > 0.0).collect();
    if valid.is_empty() || depth_m.len() != img.rgb.len() / 3 {
        return;
    }
    // 5th–95th percentile, so a far floor does not flatten the subject.
    valid.sort_by(f32::total_cmp);
    let lo = valid[valid.len() / 20];
    let hi = valid[valid.len() * 19 / 20];
    let span = (hi - lo).max(1e-3);
    for (i, &d) in depth_m.iter().enumerate() {
        let px = &mut img.rgb[i * 3..i * 3 + 3];
        if d <= 0.0 {
            for c in px.iter_mut() {
                *c /= 3;
            }
            continue;
        }
        let t = ((d - lo) / span).clamp(0.0, 1.0);
        let tint = [255.0 * (1.0 - t), 64.0, 255.0 * t];
        for (c, k) in px.iter_mut().zip(tint) {
            *c = f32::midpoint(f32::from(*c), k) as u8;
        }
    }
}

/// The depth-on-colour check picture of one view: its depth registered
/// onto the colour image and tinted over it (shows how well the two line
/// up). `None` when `color` is not the view's colour image size.
#[must_use]
pub fn depth_on_color(view: &crate::scene::SceneView, color: &ColorImage) -> Option<ColorImage> {
    if (color.width, color.height) != (view.color_camera.width, view.color_camera.height) {
        return None;
    }
    let c_from_d = view
        .color_from_depth
        .unwrap_or_else(nalgebra::Matrix4::identity);
    let reg = crate::geometry::registration::register_depth_to_color(
        &view.depth_raw,
        view.depth_scale_m,
        &view.depth_camera,
        &view.color_camera,
        &c_from_d,
    );
    let mut img = color.clone();
    depth_tint(&mut img, &reg);
    Some(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(w: u32, h: u32) -> ColorImage {
        ColorImage {
            width: w,
            height: h,
            rgb: vec![128; (w * h * 3) as usize],
        }
    }

    #[test]
    fn a_label_is_its_glyphs_in_colour_on_a_black_outline_within_its_box() {
        let mut img = grey(64, 32);
        label(&mut img, 4.0, 4.0, "T1", 1, OK);
        let px = |x: usize, y: usize| {
            let i = (y * 64 + x) * 3;
            [img.rgb[i], img.rgb[i + 1], img.rgb[i + 2]]
        };
        let (mut ink, mut outline) = (0, 0);
        for y in 0..32 {
            for x in 0..64 {
                match px(x, y) {
                    c if c == OK => {
                        ink += 1;
                        // Inside the two 8×8 cells from (4, 4).
                        assert!((4..20).contains(&x) && (4..12).contains(&y), "({x}, {y})");
                    }
                    [0, 0, 0] => outline += 1,
                    _ => {}
                }
            }
        }
        // The font's 'T' (rows 3F 2D 0C 0C 0C 0C 1E) has 22 pixels, its
        // '1' (0C 0E 0C 0C 0C 0C 3F) 19.
        assert_eq!(ink, 41);
        assert!(outline > ink, "{outline}");
        // Off the image or absurdly far: nothing drawn, nothing wraps.
        let mut img = grey(16, 16);
        label(&mut img, 1e9, 3.0, "T4L: refused", 2, BAD);
        label(&mut img, 14.0, 14.0, "T4L", 1, BAD);
        assert!(img.rgb.chunks(3).filter(|c| *c == BAD).count() <= 4);
    }
}
