//! AprilTag detection (feature `apriltag`): the AprilTag 3 C library
//! through the `apriltag` crate, on a grey image; sub-pixel corners from
//! its edge refinement, in its order (the tag frame of `pleura::calib::tag`),
//! in the pixel convention of pleura's intrinsics.
//!
//! The AprilTag library puts a pixel's centre at (i + ½, j + ½) (its
//! `value_for_pixel` samples at `px − 0.5`; its line fit adds 0.5 "for
//! pixel center bias"); librealsense's and OpenCV's intrinsics, and so the
//! pinhole model here, put it at (i, j). Its corners are shifted by −½ px
//! on both axes on the way out: uncorrected, every corner sits half a pixel
//! right of and below where the intrinsics project it, which biases every
//! tag pose (about 0.05° of camera rotation, ~1 mm at the tag) the same way.

use nalgebra::Point2;
use pleura::calib::tag::{Family, TagSpec};

/// One detection of the wanted tag.
#[derive(Debug, Clone, Copy)]
pub struct Found {
    pub corners: [Point2<f64>; 4],
    pub hamming: usize,
    pub margin: f32,
}

/// The detector for a family.
pub struct TagDetector {
    det: apriltag::Detector,
}

impl TagDetector {
    pub fn new(family: Family) -> Result<Self, String> {
        let fam = match family {
            Family::Tag36h11 => apriltag::Family::tag_36h11(),
            Family::TagStandard41h12 => apriltag::Family::tag_standard_41h12(),
        };
        let mut det = apriltag::DetectorBuilder::new()
            .add_family_bits(fam, 1)
            .build()
            .map_err(|e| format!("AprilTag detector: {e}"))?;
        // Full resolution (no decimation): corner accuracy matters more
        // than speed here; edges refined to sub-pixel.
        det.set_decimation(1.0);
        det.set_refine_edges(true);
        det.set_thread_number(1);
        Ok(Self { det })
    }

    /// The tag `spec.id` in a grey image, if seen exactly once.
    pub fn find(
        &mut self,
        grey: &[u8],
        width: usize,
        height: usize,
        spec: &TagSpec,
    ) -> Result<Option<Found>, String> {
        if grey.len() != width * height {
            return Err(format!(
                "image is {} bytes, not {width}x{height}",
                grey.len()
            ));
        }
        let mut img =
            apriltag::Image::zeros_with_stride(width, height, width).map_err(|e| e.to_string())?;
        let stride = img.stride();
        let buf = img.as_slice_mut();
        for y in 0..height {
            buf[y * stride..y * stride + width].copy_from_slice(&grey[y * width..(y + 1) * width]);
        }
        let found: Vec<Found> = self
            .det
            .detect(&img)
            .into_iter()
            .filter(|d| d.id() == spec.id as usize)
            .map(|d| Found {
                corners: d.corners().map(|c| Point2::new(c[0] - 0.5, c[1] - 0.5)),
                hamming: d.hamming(),
                margin: d.decision_margin(),
            })
            .collect();
        match found.len() {
            0 => Ok(None),
            1 => Ok(Some(found[0])),
            n => Err(format!("tag {} seen {n} times in one image", spec.id)),
        }
    }
}
