//! A live camera for `calibrate run` and `calibrate check`: one
//! `[[cameras]]` entry opened through librealsense (a D415 by serial, or a
//! recording it plays), streaming while the arm moves; a view is taken from
//! frames that arrive after the arm has settled.

use pleura_camera::replay::View;

use super::super::Failure;

/// The colour image and what the device says about it.
pub struct Frame {
    pub view: View,
}

#[cfg(feature = "realsense")]
pub struct LiveCamera {
    src: pleura_camera::realsense::RealSenseSource,
}

#[cfg(feature = "realsense")]
impl LiveCamera {
    /// Open `[[cameras]]` entry `name` (only it) and wait until it streams.
    pub fn open(cfg: &pleura::config::PleuraConfig, name: &str) -> Result<Self, Failure> {
        use pleura_camera::RgbdSource as _;
        let mut one = cfg.clone();
        one.cameras.retain(|c| c.name == name);
        if one.cameras.is_empty() {
            return Err(not_live(name));
        }
        let mut src = super::super::cameras::source(&one)?;
        src.connect().map_err(unavailable)?;
        src.activate().map_err(unavailable)?;
        Ok(Self { src })
    }

    /// One view from frames that arrive after now.
    pub fn grab(&mut self) -> Result<Frame, Failure> {
        use pleura_camera::RgbdSource as _;
        let mut c = self.src.capture().map_err(unavailable)?;
        let view = c
            .views
            .pop()
            .ok_or_else(|| unavailable(anyhow::anyhow!("the camera gave no view")))?;
        Ok(Frame { view })
    }
}

#[cfg(feature = "realsense")]
impl Drop for LiveCamera {
    fn drop(&mut self) {
        use pleura_camera::RgbdSource as _;
        let _ = self.src.shutdown();
    }
}

#[cfg(feature = "realsense")]
fn unavailable(e: impl Into<anyhow::Error>) -> Failure {
    Failure {
        error: e.into(),
        code: super::super::ctl::EXIT_UNAVAILABLE,
    }
}

/// Without the `realsense` feature no live camera can exist.
#[cfg(not(feature = "realsense"))]
pub enum LiveCamera {}

#[cfg(not(feature = "realsense"))]
impl LiveCamera {
    pub fn open(cfg: &pleura::config::PleuraConfig, name: &str) -> Result<Self, Failure> {
        if !cfg.cameras.iter().any(|c| c.name == name) {
            return Err(not_live(name));
        }
        Err(Failure::config(anyhow::anyhow!(
            "camera {name}: this pleura was built without the `realsense` feature (scripts/setup_realsense.sh, then cargo build --features realsense), so it cannot read a camera; --render-truth calibrates a simulated cell"
        )))
    }

    pub fn grab(&mut self) -> Result<Frame, Failure> {
        match *self {}
    }
}

/// A camera that is not a `[[cameras]]` entry has no live stream.
fn not_live(name: &str) -> Failure {
    Failure::config(anyhow::anyhow!(
        "camera {name} is not a [[cameras]] entry (a replay capture's camera cannot see the arm move): configure it (docs/cameras.md), or give --render-truth to calibrate a simulated cell"
    ))
}

/// The tag centre's distance along the colour camera's optical axis in the
/// view's depth image (m): the tag found in the colour image, the depth
/// registered to the colour grid (unless the device already aligned it),
/// the median over the tag's inner half (its corners pulled halfway to its
/// centre: clear of the edges, where depth mixes tag and background).
/// `None` when the tag is not found, the depth → colour extrinsic is
/// unknown, or fewer than 20 depth pixels fall inside.
#[cfg(feature = "apriltag")]
pub fn tag_depth_m(view: &View, spec: &pleura::calib::tag::TagSpec) -> Option<f64> {
    use nalgebra::Point2;
    let color = view.color.as_ref()?;
    let (w, h) = (color.width as usize, color.height as usize);
    let mut det = super::detect::TagDetector::new(spec.family).ok()?;
    let found = det.find(&super::grey_of(color), w, h, spec).ok()??;
    let m = &view.meta;
    let depth_m: Vec<f32> = if m.depth_registered_to_color {
        if (view.depth.width as usize, view.depth.height as usize) != (w, h) {
            return None;
        }
        view.depth
            .raw
            .iter()
            .map(|&r| (f64::from(r) * view.depth.scale_m) as f32)
            .collect()
    } else {
        let e = m.color_from_depth?;
        let c_from_d = nalgebra::Matrix4::from_fn(|i, j| e[i][j]);
        pleura::geometry::registration::register_depth_to_color(
            &view.depth.raw,
            view.depth.scale_m,
            &pleura::ingest::camera_from_meta(&m.depth_intrinsics),
            &pleura::ingest::camera_from_meta(&m.color_intrinsics),
            &c_from_d,
        )
    };
    let c = found
        .corners
        .iter()
        .fold(Point2::origin(), |a, p| a + p.coords / 4.0);
    let q: Vec<Point2<f64>> = found.corners.iter().map(|p| c + (p - c) * 0.5).collect();
    let inside = |x: f64, y: f64| {
        let s: Vec<f64> = (0..4)
            .map(|i| {
                let (a, b) = (q[i], q[(i + 1) % 4]);
                (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x)
            })
            .collect();
        s.iter().all(|v| *v >= 0.0) || s.iter().all(|v| *v <= 0.0)
    };
    let (x0, x1) = q
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.x), hi.max(p.x))
        });
    let (y0, y1) = q
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.y), hi.max(p.y))
        });
    let mut z = Vec::new();
    for y in (y0.floor().max(0.0) as usize)..=(y1.ceil() as usize).min(h - 1) {
        for x in (x0.floor().max(0.0) as usize)..=(x1.ceil() as usize).min(w - 1) {
            let d = depth_m[y * w + x];
            if d > 0.0 && inside(x as f64, y as f64) {
                z.push(f64::from(d));
            }
        }
    }
    if z.len() < 20 {
        return None;
    }
    z.sort_by(f64::total_cmp);
    Some(z[z.len() / 2])
}

#[cfg(all(test, feature = "apriltag"))]
mod tests {
    use nalgebra::Point2;
    use pleura::calib::render::{render, Look};
    use pleura::calib::tag::{bitmap, Family, TagSpec};

    /// The project's capture's first view, its colour a tag 120 px wide
    /// at the centre and its depth a plane `raw` units away.
    fn view(raw: u16) -> (pleura_camera::View, TagSpec) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sim-fixtures/torso-01");
        let mut v = pleura_camera::read_capture(&dir)
            .expect("fixture")
            .views
            .remove(0);
        let spec = TagSpec {
            family: Family::TagStandard41h12,
            id: 0,
            size_m: 0.072,
        };
        let (w, h) = (
            v.meta.color_intrinsics.width,
            v.meta.color_intrinsics.height,
        );
        let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
        let c = [(-60.0, 60.0), (60.0, 60.0), (60.0, -60.0), (-60.0, -60.0)]
            .map(|(x, y)| Point2::new(cx + x, cy + y));
        let grey = render(
            w,
            h,
            &spec,
            &bitmap(spec.family, spec.id).expect("bitmap"),
            &c,
            &Look::default(),
        )
        .expect("rendered");
        v.color = Some(pleura_camera::ColorImage {
            width: w,
            height: h,
            rgb: grey.iter().flat_map(|&g| [g, g, g]).collect(),
        });
        v.depth.raw = vec![raw; v.depth.raw.len()];
        (v, spec)
    }

    /// The depth at the tag is the plane's distance in the colour frame:
    /// registered through the fixture's extrinsic (a 15 mm baseline along
    /// x, which leaves z), or read as it is when the device aligned it; no
    /// extrinsic and no alignment, or no tag, gives none.
    #[test]
    fn the_tag_depth_is_the_depth_inside_the_tag() {
        let (v, spec) = view(500);
        let z = super::tag_depth_m(&v, &spec).expect("a depth");
        assert!((z - 0.5).abs() < 1e-6, "{z}");
        let (mut v, spec) = view(730);
        v.meta.color_from_depth = None;
        assert_eq!(super::tag_depth_m(&v, &spec), None);
        v.meta.depth_registered_to_color = true;
        let z = super::tag_depth_m(&v, &spec).expect("a depth");
        assert!((z - 0.73).abs() < 1e-6, "{z}");
        let (mut v, spec) = view(500);
        v.color = v.color.map(|mut c| {
            c.rgb.fill(120);
            c
        });
        assert_eq!(super::tag_depth_m(&v, &spec), None);
    }
}
