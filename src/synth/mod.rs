//! Synthetic subjects: parametric supine bodies seen by simulated D415s,
//! written in the capture format with exact ground truth (`pleura synth`).
//!
//! Pure: it returns captures in memory; the binary writes them. Subject
//! `i` of seed `S` is the same whatever the number of subjects asked for,
//! and every image is the same whatever the thread count.

pub mod anatomy;
pub mod pose;
pub mod render;
pub mod rng;
pub mod sdf;
pub mod truth_body;

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Matrix4, Point2, Point3, Rotation3, Vector3};
use pleura_camera::format::rows4;
use pleura_camera::{
    CameraMeta, Capture, CaptureMeta, ColorImage, DepthImage, DistortionModel, IntrinsicsMeta,
    KeypointsFile, Posture, TruthFile, TruthTarget, View, FORMAT_V1,
};
use serde::{Deserialize, Serialize};

use crate::geometry::camera::PinholeCamera;
use crate::geometry::transform::{from_rt, inverse, transform_point, transform_vector};
use anatomy::{build_body, sample_subject, Body, Population, Subject, SynthPosture, COCO_NAMES};
use pose::{PoseModel, COCO_SIGMAS};
use render::{render_color, render_depth, CellWorld, DepthNoise, World};
use rng::Rng;

/// One simulated camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthCamera {
    pub name: String,
    /// Colour sensor pose, row-major 4×4.
    pub base_from_color: [[f64; 4]; 4],
    /// Colour intrinsics `[fx, fy, cx, cy]` (no distortion).
    pub color: [f64; 4],
    /// Depth intrinsics `[fx, fy, cx, cy]` (rectified, no distortion).
    pub depth: [f64; 4],
    pub width: u32,
    pub height: u32,
    /// Depth sensor origin in the colour frame (the D415's ≈15 mm offset).
    pub depth_origin_in_color_m: [f64; 3],
}

/// The cell: cameras, where the patient lies, the stretcher and light.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Cell {
    pub cameras: Vec<SynthCamera>,
    /// Body-frame origin (midline, shoulder-joint level, stretcher top) in base.
    pub patient_origin_in_base: [f64; 3],
    /// Angle of the body's caudal axis from base x, about base z (degrees).
    pub patient_yaw_deg: f64,
    pub stretcher_half_width_m: f64,
    /// Floor below the stretcher top (m).
    pub floor_below_m: f64,
    /// Direction towards the light, base frame.
    pub light_in_base: [f64; 3],
    /// Move every camera back along its optical axis by this much (m). The
    /// real capture was taken with the cameras on the robot's tool at
    /// 0.6–0.8 m and cuts off the hips; 0 reproduces its poses exactly.
    pub camera_pullback_m: f64,
}

/// The real cell's colour-camera poses (`atp-vitpose-01`,
/// [`crate::synth_simple::REFERENCE_BASE_FROM_COLOR`]) turned 90° about the
/// robot base's z axis (x ← −y, y ← x): in the capture the patient lies
/// along base y, head at +y; turned, the caudal axis is +x and the
/// patient's left +y, the frame in which the reference's base-frame sign
/// rules (front `t2.x ≥ 0`, side `t2.y ≥ 0`) are anatomically right. The
/// cameras' pose relative to the patient and their distance from the robot
/// base are those of the real capture. Exact: the turn only permutes and
/// negates entries.
#[must_use]
pub fn cell_base_from_color(i: usize) -> [[f64; 4]; 4] {
    let m = crate::synth_simple::REFERENCE_BASE_FROM_COLOR[i];
    [m[1].map(|v| -v), m[0], m[2], m[3]]
}

impl Default for Cell {
    fn default() -> Self {
        let cam = |i: usize| SynthCamera {
            name: format!("cam{i}"),
            base_from_color: cell_base_from_color(i),
            color: crate::synth_simple::D415_COLOR,
            depth: crate::synth_simple::D415_DEPTH,
            width: 640,
            height: 480,
            depth_origin_in_color_m: [0.015, 0.0, 0.0],
        };
        Self {
            cameras: vec![cam(0), cam(1)],
            // With no pull-back, (-0.11, 0.485) puts an average male's
            // shoulders (1.75 m, BMI 23) within ~20 px of where ViTPose found
            // them in the real capture, whose hips lay on the bottom edge.
            // Pulled back 0.45 m, the torso of a 1.55–1.95 m subject of BMI
            // up to 36 fits in both views once the patient lies 0.08 m
            // further cranially.
            patient_origin_in_base: [-0.19, 0.485, -0.17],
            patient_yaw_deg: 0.0,
            stretcher_half_width_m: 0.32,
            floor_below_m: 0.80,
            light_in_base: [0.3, -0.2, 1.0],
            camera_pullback_m: 0.45,
        }
    }
}

impl Cell {
    /// Check the numbers and that every camera, pulled back, still looks
    /// down on the patient from above.
    pub fn validate(&self) -> Result<(), String> {
        let c = "synth.cell";
        if !(0.0..=2.0).contains(&self.camera_pullback_m) {
            return Err(format!(
                "{c}.camera_pullback_m = {} not in [0, 2] m",
                self.camera_pullback_m
            ));
        }
        if !self.patient_yaw_deg.is_finite() || self.patient_yaw_deg.abs() > 360.0 {
            return Err(format!(
                "{c}.patient_yaw_deg = {} not in [-360, 360]",
                self.patient_yaw_deg
            ));
        }
        if !(0.1..=1.0).contains(&self.stretcher_half_width_m) {
            return Err(format!(
                "{c}.stretcher_half_width_m = {} not in [0.1, 1] m",
                self.stretcher_half_width_m
            ));
        }
        if !(0.1..=3.0).contains(&self.floor_below_m) {
            return Err(format!(
                "{c}.floor_below_m = {} not in [0.1, 3] m",
                self.floor_below_m
            ));
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&self.patient_origin_in_base) || !finite(&self.light_in_base) {
            return Err(format!(
                "{c}: patient_origin_in_base and light_in_base must be finite"
            ));
        }
        if self.light_in_base.iter().all(|v| *v == 0.0) {
            return Err(format!("{c}.light_in_base must not be zero"));
        }
        for cam in &self.cameras {
            let m = self.camera_pose(cam);
            let above = m[(2, 3)] - self.patient_origin_in_base[2];
            let down = m[(2, 2)];
            if !(0.2..=3.0).contains(&above) || down > -0.5 {
                return Err(format!(
                    "{c}: camera {} would be {above:.2} m above the stretcher looking {} (it must look down from 0.2 to 3 m above)",
                    cam.name,
                    if down > -0.5 { "sideways or up" } else { "down" }
                ));
            }
        }
        Ok(())
    }

    /// Feet → head in the base frame: against the caudal axis, which lies
    /// `patient_yaw_deg` from base x.
    #[must_use]
    pub fn head_direction_in_base(&self) -> [f64; 3] {
        let (s, c) = self.patient_yaw_deg.to_radians().sin_cos();
        [-c, -s, 0.0]
    }

    /// A camera's colour pose after the pull-back.
    #[must_use]
    pub fn camera_pose(&self, c: &SynthCamera) -> Matrix4<f64> {
        let mut m = pleura_camera::format::matrix4(&c.base_from_color);
        let axis = m.fixed_view::<3, 1>(0, 2).into_owned();
        let t = m.fixed_view::<3, 1>(0, 3).into_owned() - axis * self.camera_pullback_m;
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        m
    }
}

/// `[synth]`: everything `pleura synth` varies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthConfig {
    pub population: Population,
    pub cell: Cell,
    pub depth_noise: DepthNoise,
    /// Simulated pose models; each writes `keypoints-<key>.json`.
    pub pose_models: Vec<PoseModel>,
    /// The one also written as `keypoints.json`.
    pub default_pose_model: String,
    /// Rendering threads; 0 = one per core.
    pub threads: usize,
    /// Render the colour images (false leaves them black: for benchmarks
    /// whose evaluation reads only depth and simulated keypoints).
    pub render_color: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            population: Population::default(),
            cell: Cell::default(),
            depth_noise: DepthNoise::default(),
            pose_models: PoseModel::presets(),
            default_pose_model: "vitpose-l".to_owned(),
            threads: 0,
            render_color: true,
        }
    }
}

impl SynthConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.population.validate()?;
        self.depth_noise.validate()?;
        if self.cell.cameras.len() < 2 {
            return Err("synth.cell needs at least two cameras".into());
        }
        for c in &self.cell.cameras {
            pleura_camera::format::validate_rigid(
                &c.base_from_color,
                std::path::Path::new("[synth.cell.cameras]"),
                &format!("{}.base_from_color", c.name),
            )
            .map_err(|e| e.to_string())?;
            // The capture reader's checks, so that what synth writes reads back.
            for (which, k) in [("color", c.color), ("depth", c.depth)] {
                let meta = pleura_camera::IntrinsicsMeta {
                    width: c.width,
                    height: c.height,
                    fx: k[0],
                    fy: k[1],
                    cx: k[2],
                    cy: k[3],
                    model: pleura_camera::DistortionModel::None,
                    coeffs: [0.0; 5],
                };
                pleura_camera::format::validate_intrinsics(
                    &meta,
                    std::path::Path::new("[synth.cell.cameras]"),
                    &format!("{}.{which}", c.name),
                )
                .map_err(|e| e.to_string())?;
            }
            // A synthetic image is rendered in memory: keep it to the D415's
            // largest mode and below.
            if c.width > 1920 || c.height > 1080 {
                return Err(format!(
                    "camera {}: {}x{} is larger than the D415's 1920x1080",
                    c.name, c.width, c.height
                ));
            }
            if !c
                .depth_origin_in_color_m
                .iter()
                .all(|v| v.is_finite() && v.abs() <= 0.1)
            {
                return Err(format!(
                    "camera {}: depth_origin_in_color_m must be 3 finite numbers within 0.1 m",
                    c.name
                ));
            }
        }
        if self.threads > 256 {
            return Err(format!(
                "synth.threads = {} not in [0, 256] (0: one per core)",
                self.threads
            ));
        }
        if self.cell.cameras.len() > 8 {
            return Err("synth.cell: at most 8 cameras".into());
        }
        self.cell.validate()?;
        for m in &self.pose_models {
            m.validate()?;
        }
        let unique = |names: Vec<&str>, what: &str| -> Result<(), String> {
            let mut seen = std::collections::BTreeSet::new();
            match names.into_iter().find(|n| !seen.insert(*n)) {
                Some(n) => Err(format!("{what} {n:?} appears twice")),
                None => Ok(()),
            }
        };
        unique(
            self.cell.cameras.iter().map(|c| c.name.as_str()).collect(),
            "camera",
        )?;
        unique(
            self.pose_models.iter().map(|m| m.key.as_str()).collect(),
            "pose model",
        )?;
        if !self
            .pose_models
            .iter()
            .any(|m| m.key == self.default_pose_model)
        {
            return Err(format!(
                "default_pose_model {:?} is not among pose_models",
                self.default_pose_model
            ));
        }
        Ok(())
    }

    /// The same configuration with every pose model's quality factor
    /// resolved (deriving it from the AP costs a Monte Carlo run; do it once).
    #[must_use]
    pub fn resolved(&self) -> Self {
        let mut c = self.clone();
        for m in &mut c.pose_models {
            m.quality = Some(m.q());
        }
        c
    }

    fn threads(&self) -> usize {
        if self.threads > 0 {
            self.threads
        } else {
            std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
        }
    }
}

/// One rendered capture with every simulated pose model's keypoints.
pub struct SynthCapture {
    pub subject: Subject,
    pub posture: SynthPosture,
    /// `keypoints` holds the default model's; the others are in `keypoint_sets`.
    pub capture: Capture,
    /// `(key, file)` for every pose model (default included).
    pub keypoint_sets: Vec<(String, KeypointsFile)>,
}

/// Ideal-pinhole intrinsics `[fx, fy, cx, cy]` of a `w`×`h` image.
#[must_use]
pub fn intrinsics(k: [f64; 4], w: u32, h: u32) -> IntrinsicsMeta {
    IntrinsicsMeta {
        width: w,
        height: h,
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
        model: DistortionModel::None,
        coeffs: [0.0; 5],
    }
}

fn posture_code(p: SynthPosture) -> u64 {
    match p {
        SynthPosture::Front => 1,
        SynthPosture::Side => 2,
    }
}

/// `base_from_body` of subject `s`.
#[must_use]
pub fn base_from_body(cell: &Cell, s: &Subject) -> Matrix4<f64> {
    let yaw = cell.patient_yaw_deg.to_radians();
    let r0 = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    let shift = r0 * Vector3::new(s.placement[0], s.placement[1], 0.0);
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw + s.placement[2]);
    from_rt(
        r.matrix(),
        &(Vector3::from(cell.patient_origin_in_base) + shift),
    )
}

fn world_for<'a>(cell: &Cell, s: &Subject, body: &'a Body) -> CellWorld<'a> {
    CellWorld {
        body: &body.surface,
        stretcher_min: Point3::new(
            -0.25 * s.height_m - 0.35,
            -cell.stretcher_half_width_m,
            -0.6,
        ),
        stretcher_max: Point3::new(0.85 * s.height_m + 0.3, cell.stretcher_half_width_m, 0.0),
        floor_z: -cell.floor_below_m,
        skin_rgb: s.skin_rgb,
    }
}

/// Render subject `index` of `seed` in `posture`.
#[must_use]
#[allow(clippy::too_many_lines)]
pub fn render_subject(
    cfg: &SynthConfig,
    seed: u64,
    index: u64,
    posture: SynthPosture,
) -> SynthCapture {
    // Quality factors derived from an AP cost a Monte Carlo run each: once.
    let resolved = cfg.resolved();
    let cfg = &resolved;
    let subject = sample_subject(&cfg.population, seed, index);
    let body = build_body(&subject, posture);
    let world = world_for(&cfg.cell, &subject, &body);
    let b_from_body = base_from_body(&cfg.cell, &subject);
    let body_from_base = inverse(&b_from_body).unwrap_or_else(Matrix4::identity);
    let threads = cfg.threads();
    let light = transform_vector(&body_from_base, &Vector3::from(cfg.cell.light_in_base));
    let pcode = posture_code(posture);

    let mut views = Vec::new();
    let mut subject_px = Vec::new();
    for (ci, c) in cfg.cell.cameras.iter().enumerate() {
        let cmeta = intrinsics(c.color, c.width, c.height);
        let dmeta = intrinsics(c.depth, c.width, c.height);
        let ccam = crate::ingest::camera_from_meta(&cmeta);
        let dcam = crate::ingest::camera_from_meta(&dmeta);
        let base_from_color = cfg.cell.camera_pose(c);
        let color_from_depth = from_rt(
            &Matrix3::identity(),
            &Vector3::from(c.depth_origin_in_color_m),
        );
        let body_from_color = body_from_base * base_from_color;
        let body_from_depth = body_from_color * color_from_depth;
        let img_seed = rng::hash_words(&[seed, index, pcode, ci as u64]);
        let rgb = if cfg.render_color {
            render_color(&world, &ccam, &body_from_color, &light, img_seed, threads).0
        } else {
            vec![[0u8; 3]; (c.width * c.height) as usize]
        };
        let (raw, _, n_subject) = render_depth(
            &world,
            &dcam,
            &body_from_depth,
            &cfg.depth_noise,
            0.001,
            img_seed,
            threads,
        );
        subject_px.push(n_subject);
        let mut color = ColorImage::new(c.width, c.height);
        for (i, px) in rgb.iter().enumerate() {
            let (x, y) = (i % c.width as usize, i / c.width as usize);
            color.put(x as i64, y as i64, *px);
        }
        views.push(View {
            meta: CameraMeta {
                name: c.name.clone(),
                serial: None,
                color: format!("{}_color.png", c.name),
                depth: format!("{}_depth.png", c.name),
                depth_scale_m: 0.001,
                depth_registered_to_color: false,
                color_intrinsics: cmeta,
                depth_intrinsics: dmeta,
                color_from_depth: Some(rows4(&color_from_depth)),
                base_from_color: rows4(&base_from_color),
                device: None,
            },
            color: Some(color),
            depth: DepthImage {
                width: c.width,
                height: c.height,
                raw,
                scale_m: 0.001,
            },
        });
    }

    // Ground truth in the base frame.
    let joints_base: BTreeMap<&'static str, Point3<f64>> = body
        .joints
        .iter()
        .map(|(n, p)| (*n, transform_point(&b_from_body, p)))
        .collect();
    let cams: Vec<(PinholeCamera, Matrix4<f64>)> = views
        .iter()
        .map(|v| {
            let bfc = pleura_camera::format::matrix4(&v.meta.base_from_color);
            (
                crate::ingest::camera_from_meta(&v.meta.color_intrinsics),
                inverse(&bfc).unwrap_or_else(Matrix4::identity),
            )
        })
        .collect();
    let mut targets = BTreeMap::new();
    for name in body.target_names() {
        let [x, y] = body.target_xy[name];
        let Some((pt, n)) = body.skin_above(x, y) else {
            continue;
        };
        let pb = transform_point(&b_from_body, &pt);
        let nb = transform_vector(&b_from_body, &n);
        // Pixels only where the camera sees the point (an annotator cannot
        // click what is hidden).
        let pixels = views
            .iter()
            .zip(&cams)
            .filter_map(|(v, (cam, cfb))| {
                let px = cam.project(&transform_point(cfb, &pb))?;
                if !cam.contains(&px) {
                    return None;
                }
                let bfc = pleura_camera::format::matrix4(&v.meta.base_from_color);
                let eye =
                    transform_point(&body_from_base, &crate::geometry::transform::origin(&bfc));
                let to = pt - eye;
                let hit = world.cast(&eye, &to.normalize())?;
                (hit.t >= to.norm() - 0.002).then(|| (v.meta.name.clone(), [px.x, px.y]))
            })
            .collect();
        targets.insert(
            name.to_owned(),
            TruthTarget {
                position_in_base: [pb.x, pb.y, pb.z],
                normal_in_base: [nb.x, nb.y, nb.z],
                pixels,
            },
        );
    }

    // Simulated pose models.
    let mut keypoint_sets = Vec::new();
    for m in &cfg.pose_models {
        let file = simulate_keypoints(
            m,
            &joints_base,
            &views,
            &cams,
            &subject_px,
            posture,
            &Rng::new(&[
                seed,
                index,
                pcode,
                rng::hash_words(&m.key.bytes().map(u64::from).collect::<Vec<_>>()),
            ]),
        );
        keypoint_sets.push((m.key.clone(), file));
    }
    let default_kp = keypoint_sets
        .iter()
        .find(|(k, _)| *k == cfg.default_pose_model)
        .map(|(_, f)| f.clone());

    let subject_json = serde_json::json!({
        "generator": "pleura synth",
        "subject_id": subject.id,
        "seed": seed,
        "index": index,
        "posture": posture,
        "subject": subject,
        "pose_models": cfg.pose_models.iter().map(|m| serde_json::json!({"key": m.key, "label": m.label, "quality": m.q(), "shared_fraction": m.shared_fraction})).collect::<Vec<_>>(),
        "base_from_body": rows4(&b_from_body),
    });
    let truth = TruthFile {
        targets,
        keypoints_in_base: joints_base
            .iter()
            .map(|(n, p)| ((*n).to_owned(), [p.x, p.y, p.z]))
            .collect(),
        subject: subject_json,
    };
    let capture = Capture {
        dir: std::path::PathBuf::new(),
        meta: CaptureMeta {
            format: FORMAT_V1.to_owned(),
            posture: match posture {
                SynthPosture::Front => Posture::Front,
                SynthPosture::Side => Posture::Side,
            },
            source: format!(
                "pleura synth: subject {} (seed {seed}), {} posture; parametric body (docs/synthetic.md), simulated D415 depth noise and holes, simulated pose-model keypoints",
                subject.id,
                match posture {
                    SynthPosture::Front => "front",
                    SynthPosture::Side => "side",
                }
            ),
            cameras: views.iter().map(|v| v.meta.clone()).collect(),
            head_direction_in_base: Some(cfg.cell.head_direction_in_base()),
        },
        views,
        keypoints: default_kp,
        truth: Some(truth),
    };
    SynthCapture {
        subject,
        posture,
        capture,
        keypoint_sets,
    }
}

/// Simulated 2D keypoints of one pose model in every view.
fn simulate_keypoints(
    m: &PoseModel,
    joints: &BTreeMap<&'static str, Point3<f64>>,
    views: &[View],
    cams: &[(PinholeCamera, Matrix4<f64>)],
    subject_px: &[usize],
    posture: SynthPosture,
    rng: &Rng,
) -> KeypointsFile {
    let mut r = rng.clone();
    let q = m.q();
    let rho = m.shared_fraction;
    // Object scale per view (pixels) and in metres at the torso's range.
    let torso: Vec<Point3<f64>> = ["left_shoulder", "right_shoulder", "left_hip", "right_hip"]
        .iter()
        .filter_map(|n| joints.get(n).copied())
        .collect();
    let centre =
        torso.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / torso.len().max(1) as f64;
    let s_px: Vec<f64> = subject_px
        .iter()
        .map(|n| (*n as f64).sqrt().max(1.0))
        .collect();
    let s_m = cams
        .iter()
        .zip(&s_px)
        .map(|((cam, cfb), s)| {
            let z = transform_point(cfb, &Point3::from(centre)).z.max(0.1);
            s * z / cam.fx
        })
        .sum::<f64>()
        / cams.len().max(1) as f64;
    let shared: Vec<Vector3<f64>> = COCO_SIGMAS
        .iter()
        .map(|sig| {
            let sd = rho.sqrt() * q * sig * s_m / 2f64.sqrt();
            Vector3::new(r.normal(), r.normal(), r.normal()) * sd
        })
        .collect();
    let mut out = BTreeMap::new();
    for ((v, (cam, cfb)), s) in views.iter().zip(cams).zip(&s_px) {
        let (w, h) = (f64::from(cam.width), f64::from(cam.height));
        let mut rows = vec![[0.0; 3]; 17];
        for (i, name) in COCO_NAMES.iter().enumerate() {
            let Some(j) = joints.get(name) else { continue };
            let truth = cam.project(&transform_point(cfb, j));
            let moved = cam.project(&transform_point(cfb, &(j + shared[i])));
            let sd = (1.0 - rho).sqrt() * q * COCO_SIGMAS[i] * s / 2f64.sqrt();
            let (ex, ey) = (r.normal() * sd, r.normal() * sd);
            let conf_noise = 0.03 * r.normal();
            let (Some(t), Some(mv)) = (truth, moved) else {
                continue;
            };
            let px = Point2::new(mv.x + ex, mv.y + ey);
            let inside = |p: &Point2<f64>| p.x >= 0.0 && p.y >= 0.0 && p.x < w && p.y < h;
            if !inside(&t) {
                // Out of view: a top-down model still answers, inside the
                // image, with a low score.
                let c = 0.05 + 0.15 * r.unit();
                rows[i] = [px.x.clamp(1.0, w - 2.0), px.y.clamp(1.0, h - 2.0), c];
                continue;
            }
            let d2 = (px - t).norm_squared();
            let oks = (-d2 / (8.0 * (COCO_SIGMAS[i] * s).powi(2))).exp();
            let c = (0.30 + 0.65 * oks + conf_noise).clamp(0.05, 0.99);
            rows[i] = [px.x.clamp(0.0, w - 1.0), px.y.clamp(0.0, h - 1.0), c];
        }
        if posture == SynthPosture::Side {
            if r.chance(m.side_hip_swap) {
                rows.swap(11, 12);
            }
            if r.chance(m.side_hip_miss) {
                let k = if r.chance(0.5) { 11 } else { 12 };
                rows[k] = [0.0, 0.0, 0.0];
            }
        }
        out.insert(v.meta.name.clone(), rows);
    }
    KeypointsFile {
        model: format!("{} q={q:.3} shared={rho}", m.label),
        layout: "coco17".to_owned(),
        views: out,
    }
}
