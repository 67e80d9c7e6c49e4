//! What depth tells a pose model about the person before it runs: the box,
//! the scale (pixels per metre at the subject) and which way the head lies
//! in the image.

use nalgebra::{Matrix4, Point2, Vector3};

use super::person::{person_region_from_depth, DepthBoxOptions, PersonRegion};
use super::{PersonHint, PoseError};
use crate::geometry::registration::register_depth_to_color;
use crate::scene::SceneView;

/// The person hint of one view, from its depth registered to colour.
/// `head_in_base`: the patient's feet → head direction in the base frame
/// (`None`: the image's up).
pub fn person_hint(
    view: &SceneView,
    head_in_base: Option<Vector3<f64>>,
    opts: &DepthBoxOptions,
) -> Result<(PersonHint, PersonRegion), PoseError> {
    let color_from_depth = view.color_from_depth.unwrap_or_else(Matrix4::identity);
    let depth = register_depth_to_color(
        &view.depth_raw,
        view.depth_scale_m,
        &view.depth_camera,
        &view.color_camera,
        &color_from_depth,
    );
    let cam = &view.color_camera;
    let region = person_region_from_depth(&depth, cam, opts)?;
    let z = region.median_depth_m;
    let head_direction = head_in_base.and_then(|h| {
        // Project a 10 cm step along the head direction from the subject's
        // centre into the image.
        let color_from_base = view.base_from_color.try_inverse()?;
        let p = cam.deproject(&Point2::new(region.centroid[0], region.centroid[1]), z);
        let step = color_from_base.fixed_view::<3, 3>(0, 0) * h.try_normalize(1e-9)? * 0.1;
        let a = cam.project(&p)?;
        let b = cam.project(&(p + step))?;
        let d = b - a;
        (d.norm() > 1e-6).then(|| [d.x / d.norm(), d.y / d.norm()])
    });
    Ok((
        PersonHint {
            bbox: Some(region.bbox),
            pixels_per_metre: (z > 0.0).then(|| 0.5 * (cam.fx + cam.fy) / z),
            head_direction,
        },
        region,
    ))
}
