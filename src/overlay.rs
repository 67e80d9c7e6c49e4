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
