//! Localization options: the mode, the ratios, the surface parameters and
//! the gates that default mode applies. Defaults are documented per field;
//! [`LocalizeOptions::validate`] rejects out-of-range values (never clamps).

use serde::{Deserialize, Serialize};

use super::model::LinearModel;
use super::targets::RatioSet;
use crate::geometry::tsdf::TsdfParams;

/// Which method to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The method as published, quirks included (for comparison only).
    Paper,
    /// pleura's method: registered depth, oriented normals, anatomical
    /// directions, gated inputs, bounded nearest-neighbour search.
    Default,
}

impl Mode {
    /// The name used on the command line and in files.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Default => "default",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "paper" => Ok(Self::Paper),
            "default" => Ok(Self::Default),
            other => Err(format!("unknown mode {other:?} (paper or default)")),
        }
    }
}

/// Refusal thresholds of default mode. Paper mode reports the same checks
/// as warnings and refuses nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gates {
    /// A view's keypoint is used only at or above this confidence (0–1;
    /// default 0.3: `ViTPose`'s shoulders on the real capture score 0.72–0.91,
    /// its hidden hips 0.15–0.20).
    pub min_confidence: f64,
    /// Largest reprojection error of a triangulated keypoint in any view
    /// used, pixels (default 8: two views that disagree by more than that
    /// are not seeing the same joint).
    pub max_reprojection_px: f64,
    /// Largest planar distance from a query to the nearest surface point,
    /// metres (default 0.01: one down-sampling voxel; farther means the
    /// surface was not observed there).
    pub max_nn_xy_m: f64,
    /// Largest |`z_surface` − `z_triangulated`| of a keypoint, metres (default
    /// 0.25: the hip joints of heavy synthetic subjects, triangulated, lie
    /// up to 0.17 m under the skin; the faulty hip of the real capture lay
    /// 0.5 m below the surface).
    pub max_depth_correction_m: f64,
    /// How deep under the skin a triangulated joint may lie, metres,
    /// `[shoulder, hip]` (default `[0.15, 0.25]`: on the synthetic
    /// population shoulders lie 0.03–0.10 m and hips 0.07–0.18 m under the
    /// skin, the real capture's shoulders 0.013–0.025 m): deeper, the
    /// surface over it is not the body around that joint (a plane with no
    /// patient on it put the left shoulder 0.21 m under), and the joint is
    /// unusable.
    pub max_joint_depth_m: [f64; 2],
    /// How far above the skin a triangulated joint may appear, metres
    /// (default 0.03, the triangulation's and the depth's noise together):
    /// a joint lies inside the body, never above it.
    pub max_joint_height_m: f64,
    /// Largest drop of a target's surface point below the lower of its two
    /// model inputs' skin heights, metres (default 0.10: on the synthetic
    /// population every scan target lies above that; a target beyond the
    /// body's edge lands on the stretcher ≈ 0.2 m lower).
    pub max_target_drop_m: f64,
    /// A view that fused less than this fraction of its depth pixels is
    /// reported (default 0.2: the torso alone covers more of a D415 view).
    pub min_view_depth_fraction: f64,
    /// The depth sensor's range, metres (default `[0.16, 10]`: the D415's
    /// minimum Z at its lowest resolution, its ideal maximum); samples
    /// outside are counted and not fused.
    pub depth_range_m: [f64; 2],
    /// A target's surface point must lie this far inside the patient's
    /// silhouette in the best view that sees it, metres (default 0.005:
    /// the outermost row of segmentation samples, ≈ 3.6 mm inside at the
    /// cell's 1.1 m, is refused, the next, ≈ 11 mm, kept; [0.002, 0.1]).
    pub min_silhouette_margin_m: f64,
    /// Default mode: a keypoint usable in one view only is placed from
    /// that view's depth, flagged (`method::single_view`; default true).
    pub single_view: bool,
    /// How far under the skin a single-view joint is taken to lie,
    /// vertically, metres, `[shoulder, hip]`, where its mirror joint was
    /// not triangulated in the same capture (default `[0.06, 0.12]`: the
    /// synthetic population's medians, 0.04–0.08 and 0.10–0.15 m p10–p90;
    /// the real capture's triangulated shoulders lie 0.013–0.025 m under).
    pub single_view_depth_m: [f64; 2],
    /// The largest depth step around a single-view keypoint's ray hit,
    /// metres (default 0.03: more means the ray meets a silhouette, where
    /// a pixel's error moves the hit onto the stretcher).
    pub single_view_max_depth_step_m: f64,
    /// The steepest a single-view ray may meet the base's horizontal, as
    /// the smallest |z| of its unit direction (default 0.5, 60° from the
    /// vertical: flatter rays turn depth error into planar error
    /// one-for-one and more).
    pub single_view_min_ray_z: f64,
    /// The least distance of a single-view keypoint from its image's edge,
    /// pixels (default 10: a pose model extrapolates joints beyond the
    /// frame to its border, and one view cannot check them; atp-vitpose-01's
    /// hips sit 3–7 px from cam0's bottom edge).
    pub single_view_min_edge_px: f64,
}

impl Default for Gates {
    fn default() -> Self {
        Self {
            min_confidence: 0.3,
            max_reprojection_px: 8.0,
            max_nn_xy_m: 0.01,
            max_depth_correction_m: 0.25,
            max_joint_depth_m: [0.15, 0.25],
            max_joint_height_m: 0.03,
            max_target_drop_m: 0.10,
            min_view_depth_fraction: 0.2,
            depth_range_m: [0.16, 10.0],
            min_silhouette_margin_m: 0.005,
            single_view: true,
            single_view_depth_m: [0.06, 0.12],
            single_view_max_depth_step_m: 0.03,
            single_view_min_ray_z: 0.5,
            single_view_min_edge_px: 10.0,
        }
    }
}

/// Surface reconstruction parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceOptions {
    pub tsdf: TsdfParams,
    /// Down-sampling voxel, metres (reference 0.01).
    pub downsample_m: f64,
    /// Normal estimation radius, metres (reference 0.1).
    pub normal_radius_m: f64,
    /// Normal estimation neighbour cap (reference 30).
    pub normal_max_nn: usize,
    /// Fuse only the region of interest around the subject (default mode;
    /// paper mode always fuses the whole scene, as the reference).
    pub use_roi: bool,
    /// Margin of the region of interest around keypoints and predicted
    /// targets, metres (default 0.15: the normal radius plus slack).
    pub roi_margin_m: f64,
    /// The region's floor below the lowest reliable keypoint, metres
    /// (default 0.10: joints lie mid-torso; the stretcher is lower).
    pub roi_below_m: f64,
    /// The region's ceiling above the highest reliable keypoint, metres
    /// (default 0.35: room for a deep chest or abdomen).
    pub roi_above_m: f64,
    /// Default mode: fuse the region only where it is queried, growing
    /// each patch until the answer is provably the whole region's
    /// (`method::patches`). Off: the region is fused whole.
    pub patches: bool,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        Self {
            tsdf: TsdfParams::default(),
            downsample_m: 0.01,
            normal_radius_m: 0.1,
            normal_max_nn: 30,
            use_roi: true,
            roi_margin_m: 0.15,
            roi_below_m: 0.10,
            roi_above_m: 0.35,
            patches: true,
        }
    }
}

/// Everything `localize` needs besides the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizeOptions {
    pub mode: Mode,
    pub ratios: RatioSet,
    /// Default mode: the target model past two ratios
    /// ([`super::model`]); when set, each target's ratios come from it and
    /// `ratios` is not used. Paper mode keeps the paper's ratios.
    pub linear: Option<LinearModel>,
    pub surface: SurfaceOptions,
    pub gates: Gates,
    /// Worker threads for fusion and normals (≥ 1).
    pub threads: usize,
    /// Paper mode: the tool orientation the smallest rotation starts from
    /// (rotation vector; default tool Z pointing down, `[π, 0, 0]`).
    pub paper_start_rotvec: [f64; 3],
}

impl LocalizeOptions {
    /// Defaults for a mode.
    #[must_use]
    pub fn new(mode: Mode) -> Self {
        Self {
            mode,
            ratios: RatioSet::REFERENCE_DEFAULT,
            linear: None,
            surface: SurfaceOptions::default(),
            gates: Gates::default(),
            threads: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
            paper_start_rotvec: [std::f64::consts::PI, 0.0, 0.0],
        }
    }

    /// Reject values outside their documented ranges.
    pub fn validate(&self) -> Result<(), String> {
        let g = &self.gates;
        let s = &self.surface;
        let checks: [(bool, &str); 21] = [
            (
                (0.0..=100.0).contains(&g.single_view_min_edge_px),
                "gates.single_view_min_edge_px must be in [0, 100]",
            ),
            (
                g.single_view_depth_m.iter().all(|d| (0.0..=0.3).contains(d)),
                "gates.single_view_depth_m must be two depths in [0, 0.3] m",
            ),
            (
                g.single_view_max_depth_step_m > 0.0 && g.single_view_max_depth_step_m <= 0.2,
                "gates.single_view_max_depth_step_m must be in (0, 0.2]",
            ),
            (
                g.single_view_min_ray_z > 0.0 && g.single_view_min_ray_z <= 1.0,
                "gates.single_view_min_ray_z must be in (0, 1]",
            ),
            (
                (0.0..=1.0).contains(&g.min_view_depth_fraction),
                "gates.min_view_depth_fraction must be in [0, 1]",
            ),
            (
                g.depth_range_m[0] >= 0.0
                    && g.depth_range_m[0] < g.depth_range_m[1]
                    && g.depth_range_m[1] <= 20.0,
                "gates.depth_range_m must be [min, max] with 0 ≤ min < max ≤ 20",
            ),
            (
                s.roi_below_m >= 0.03 && s.roi_below_m <= 2.0,
                "surface.roi_below_m must be in [0.03, 2]",
            ),
            (
                s.roi_above_m >= 0.03 && s.roi_above_m <= 2.0,
                "surface.roi_above_m must be in [0.03, 2]",
            ),
            (
                (0.0..=1.0).contains(&g.min_confidence),
                "gates.min_confidence must be in [0, 1]",
            ),
            (
                g.max_reprojection_px > 0.0 && g.max_reprojection_px.is_finite(),
                "gates.max_reprojection_px must be > 0",
            ),
            (
                g.max_nn_xy_m > 0.0 && g.max_nn_xy_m <= 0.2,
                "gates.max_nn_xy_m must be in (0, 0.2]",
            ),
            (
                g.max_depth_correction_m > 0.0 && g.max_depth_correction_m <= 0.5,
                "gates.max_depth_correction_m must be in (0, 0.5]",
            ),
            (
                g.max_joint_depth_m.iter().all(|d| *d > 0.0 && *d <= 0.5),
                "gates.max_joint_depth_m must be two depths in (0, 0.5] m",
            ),
            (
                g.max_joint_height_m >= 0.0 && g.max_joint_height_m <= 0.2,
                "gates.max_joint_height_m must be in [0, 0.2] m",
            ),
            (
                g.max_target_drop_m > 0.0 && g.max_target_drop_m <= 1.0,
                "gates.max_target_drop_m must be in (0, 1]",
            ),
            (
                (0.002..=0.1).contains(&g.min_silhouette_margin_m),
                "gates.min_silhouette_margin_m must be in [0.002, 0.1] (the check cannot be switched off)",
            ),
            (
                s.downsample_m >= 0.002 && s.downsample_m <= 0.05,
                "surface.downsample_m must be in [0.002, 0.05]",
            ),
            (
                s.normal_radius_m > s.downsample_m && s.normal_radius_m <= 0.5,
                "surface.normal_radius_m must be in (downsample_m, 0.5]",
            ),
            (
                (3..=500).contains(&s.normal_max_nn),
                "surface.normal_max_nn must be in [3, 500]",
            ),
            (
                s.roi_margin_m >= s.normal_radius_m && s.roi_margin_m <= 1.0,
                "surface.roi_margin_m must be in [normal_radius_m, 1]",
            ),
            (
                self.threads >= 1 && self.threads <= 256,
                "threads must be in [1, 256]",
            ),
        ];
        if let Some((_, why)) = checks.iter().find(|(ok, _)| !ok) {
            return Err((*why).to_owned());
        }
        if let Some(m) = &self.linear {
            if self.mode == Mode::Paper {
                return Err(
                    "paper mode places targets with the paper's two ratios: a target model is default mode's"
                        .to_owned(),
                );
            }
            m.validate().map_err(|e| format!("target model: {e}"))?;
        }
        s.tsdf.validate().map_err(|e| e.to_string())
    }
}
