//! The project's own simple synthetic capture: an analytic torso-like
//! height field on a stretcher, seen by two D415-like cameras placed where
//! the real capture `atp-vitpose-01` had them, with exact ground truth.
//!
//! The surface is `z = h(x, y)`: the floor, a stretcher top, an elliptic
//! torso (semi-axes `half_width_m`, `depth_m`) with rounded shoulder caps
//! and a spherical head. Joint centres sit inside the body; the truth
//! targets are placed by the front/side ratio models on the *analytic*
//! surface with the analytic normal, so they are independent of the fused
//! surface the pipeline builds. Depth is ray-cast exactly and quantised to
//! 1 mm; there is no noise (the synthetic-subject generator adds the D415
//! noise model).

use std::collections::BTreeMap;

use nalgebra::{Matrix4, Point2, Point3, Vector3};
use pleura_camera::format::rows4;
use pleura_camera::{
    CameraMeta, Capture, CaptureMeta, ColorImage, DepthImage, IntrinsicsMeta, KeypointsFile,
    Posture, TruthFile, TruthTarget, View, FORMAT_V1,
};

use crate::geometry::camera::PinholeCamera;
use crate::geometry::transform::{inverse, origin, transform_point};
use crate::ingest::camera_from_meta;
use crate::method::targets::{front_target, side_target, RatioSet, SignRule};

/// The real capture's colour-camera poses (`base_from_color` of
/// `atp-vitpose-01`, Charuco hand-eye of the reference cell).
pub const REFERENCE_BASE_FROM_COLOR: [[[f64; 4]; 4]; 2] = [
    [
        [
            0.859_882_916_634_406_2,
            0.027_122_091_741_212_82,
            0.509_770_309_368_583_6,
            0.139_596_037_836_731_13,
        ],
        [
            0.028_143_304_900_332_216,
            -0.999_587_585_694_807_1,
            0.005_710_345_463_405_248_6,
            -0.118_878_817_181_606_13,
        ],
        [
            0.509_714_947_565_645_3,
            0.009_436_390_338_868_063,
            -0.860_291_589_177_567_3,
            0.568_704_832_782_255_9,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ],
    [
        [
            0.922_517_813_588_59,
            -0.012_488_297_570_053_3,
            0.385_752_424_393_528_14,
            0.232_653_196_885_185_93,
        ],
        [
            0.060_295_320_330_955_09,
            -0.982_541_217_687_089_2,
            -0.176_003_480_248_002_97,
            0.124_439_179_358_698_78,
        ],
        [
            0.381_215_636_694_206_9,
            0.185_625_409_812_324_03,
            -0.905_658_786_068_916_6,
            0.480_751_701_539_298_2,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ],
];

/// D415 colour intrinsics of the reference cell.
pub const D415_COLOR: [f64; 4] = [
    613.220_275_88,
    612.145_812_99,
    318.161_682_13,
    235.910_720_83,
];
/// D415 depth intrinsics of the reference cell.
pub const D415_DEPTH: [f64; 4] = [
    595.137_451_17,
    595.137_451_17,
    318.537_109_38,
    245.474_929_81,
];

/// The torso and cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorsoSpec {
    /// Torso midline x (base frame; the body lies along base y, head at +y).
    pub center_x_m: f64,
    pub stretcher_z_m: f64,
    pub floor_z_m: f64,
    pub half_width_m: f64,
    pub depth_m: f64,
    pub shoulder_y_m: f64,
    pub hip_y_m: f64,
    /// Lateral offset of the shoulder joints from the midline.
    pub shoulder_offset_m: f64,
    pub hip_offset_m: f64,
    /// Depth sensor origin in the colour sensor frame (D415: ≈15 mm along x).
    pub depth_offset_m: [f64; 3],
}

impl Default for TorsoSpec {
    fn default() -> Self {
        Self {
            center_x_m: 0.48,
            stretcher_z_m: -0.17,
            floor_z_m: -1.0,
            half_width_m: 0.24,
            depth_m: 0.16,
            shoulder_y_m: 0.12,
            hip_y_m: -0.22,
            shoulder_offset_m: 0.15,
            hip_offset_m: 0.11,
            depth_offset_m: [0.015, 0.0, 0.0],
        }
    }
}

impl TorsoSpec {
    /// Surface height at (x, y).
    #[must_use]
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let mut z = if (0.05..=0.95).contains(&x) && (-1.1..=0.7).contains(&y) {
            self.stretcher_z_m
        } else {
            self.floor_z_m
        };
        let u = (x - self.center_x_m) / self.half_width_m;
        if u.abs() < 1.0 && y > self.hip_y_m - 0.15 {
            let cap = 0.07;
            let along = if y > self.shoulder_y_m {
                let s = (y - self.shoulder_y_m) / cap;
                (1.0 - s * s).max(0.0).sqrt()
            } else {
                1.0
            };
            z = z.max(self.stretcher_z_m + self.depth_m * along * (1.0 - u * u).sqrt());
        }
        let head = Point3::new(
            self.center_x_m,
            self.shoulder_y_m + 0.22,
            self.stretcher_z_m + 0.09,
        );
        let d2 = (x - head.x).powi(2) + (y - head.y).powi(2);
        let r = 0.095;
        if d2 < r * r {
            z = z.max(head.z + (r * r - d2).sqrt());
        }
        z
    }

    /// Upward unit normal of the surface at (x, y), by central differences.
    #[must_use]
    pub fn normal(&self, x: f64, y: f64) -> Vector3<f64> {
        let e = 1e-5;
        let dx = (self.height(x + e, y) - self.height(x - e, y)) / (2.0 * e);
        let dy = (self.height(x, y + e) - self.height(x, y - e)) / (2.0 * e);
        Vector3::new(-dx, -dy, 1.0).normalize()
    }

    fn surface_point(&self, x: f64, y: f64) -> Point3<f64> {
        Point3::new(x, y, self.height(x, y))
    }

    /// Joint centres in the base frame (inside the body).
    #[must_use]
    pub fn joints(&self) -> BTreeMap<&'static str, Point3<f64>> {
        let zs = self.stretcher_z_m + 0.07;
        let zh = self.stretcher_z_m + 0.09;
        BTreeMap::from([
            (
                "right_shoulder",
                Point3::new(
                    self.center_x_m - self.shoulder_offset_m,
                    self.shoulder_y_m,
                    zs,
                ),
            ),
            (
                "left_shoulder",
                Point3::new(
                    self.center_x_m + self.shoulder_offset_m,
                    self.shoulder_y_m,
                    zs,
                ),
            ),
            (
                "right_hip",
                Point3::new(self.center_x_m - self.hip_offset_m, self.hip_y_m, zh),
            ),
            (
                "left_hip",
                Point3::new(self.center_x_m + self.hip_offset_m, self.hip_y_m, zh),
            ),
        ])
    }

    /// Truth targets: the ratio models on the analytic surface (keypoints
    /// lifted to the skin above them), anatomical directions, analytic
    /// normals.
    #[must_use]
    pub fn truth_targets(
        &self,
        ratios: &RatioSet,
    ) -> BTreeMap<String, (Point3<f64>, Vector3<f64>)> {
        let j = self.joints();
        let skin = |n: &str| {
            let p = j[n];
            self.surface_point(p.x, p.y)
        };
        let caudal = SignRule::Towards(-Vector3::y());
        let mut out = BTreeMap::new();
        let mut put = |name: &str, m: Option<crate::method::targets::ModelTrace>| {
            if let Some(m) = m {
                let p = self.surface_point(m.target.x, m.target.y);
                out.insert(name.to_owned(), (p, self.normal(p.x, p.y)));
            }
        };
        put(
            "T1",
            front_target(
                &skin("right_shoulder"),
                &skin("left_shoulder"),
                ratios.t1,
                caudal,
            ),
        );
        put(
            "T2",
            front_target(
                &skin("right_shoulder"),
                &skin("left_shoulder"),
                ratios.t2,
                caudal,
            ),
        );
        put(
            "T1L",
            front_target(
                &skin("left_shoulder"),
                &skin("right_shoulder"),
                ratios.t1,
                caudal,
            ),
        );
        put(
            "T2L",
            front_target(
                &skin("left_shoulder"),
                &skin("right_shoulder"),
                ratios.t2,
                caudal,
            ),
        );
        put(
            "T4",
            side_target(
                &skin("right_shoulder"),
                &skin("right_hip"),
                ratios.t4,
                SignRule::Towards(Vector3::x()),
            ),
        );
        put(
            "T4L",
            side_target(
                &skin("left_shoulder"),
                &skin("left_hip"),
                ratios.t4,
                SignRule::Towards(-Vector3::x()),
            ),
        );
        out
    }

    /// First intersection of a ray with the surface (march + bisection).
    #[must_use]
    pub fn cast(&self, from: &Point3<f64>, dir: &Vector3<f64>) -> Option<Point3<f64>> {
        let above = |p: &Point3<f64>| p.z > self.height(p.x, p.y);
        let (step, max_t) = (0.004, 4.0);
        let mut t = 0.05;
        let mut prev = t;
        while t < max_t {
            let p = from + dir * t;
            if !above(&p) {
                let (mut lo, mut hi) = (prev, t);
                for _ in 0..40 {
                    let mid = 0.5 * (lo + hi);
                    if above(&(from + dir * mid)) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                return Some(from + dir * hi);
            }
            prev = t;
            t += step;
        }
        None
    }
}

fn intrinsics(k: [f64; 4]) -> IntrinsicsMeta {
    crate::synth::intrinsics(k, 640, 480)
}

fn ray(
    camera: &PinholeCamera,
    base_from_cam: &Matrix4<f64>,
    u: f64,
    v: f64,
) -> (Point3<f64>, Vector3<f64>) {
    let p = camera.deproject(&Point2::new(u, v), 1.0);
    let o = origin(base_from_cam);
    let d = transform_point(base_from_cam, &p) - o;
    (o, d.normalize())
}

/// Render the capture (both cameras, keypoints, truth).
#[must_use]
pub fn render(spec: &TorsoSpec) -> Capture {
    let ratios = RatioSet::REFERENCE_DEFAULT;
    let color_from_depth = crate::geometry::transform::from_rt(
        &nalgebra::Matrix3::identity(),
        &Vector3::from(spec.depth_offset_m),
    );
    let light = Vector3::new(0.3, 0.4, 1.0).normalize();
    let mut views = Vec::new();
    let mut kp_views = BTreeMap::new();
    for (i, bfc) in REFERENCE_BASE_FROM_COLOR.iter().enumerate() {
        let name = format!("cam{i}");
        let base_from_color = pleura_camera::format::matrix4(bfc);
        let base_from_depth = base_from_color * color_from_depth;
        let cmeta = intrinsics(D415_COLOR);
        let dmeta = intrinsics(D415_DEPTH);
        let ccam = camera_from_meta(&cmeta);
        let dcam = camera_from_meta(&dmeta);
        let depth_from_base = inverse(&base_from_depth).unwrap_or_else(Matrix4::identity);
        let mut raw = vec![0u16; 640 * 480];
        for v in 0..480 {
            for u in 0..640 {
                let (o, d) = ray(&dcam, &base_from_depth, f64::from(u), f64::from(v));
                if let Some(hit) = spec.cast(&o, &d) {
                    let z = transform_point(&depth_from_base, &hit).z;
                    raw[(v * 640 + u) as usize] = (z / 0.001).round().clamp(0.0, 65535.0) as u16;
                }
            }
        }
        let mut color = ColorImage::new(640, 480);
        for v in 0..480u32 {
            for u in 0..640u32 {
                let (o, d) = ray(&ccam, &base_from_color, f64::from(u), f64::from(v));
                let c = spec.cast(&o, &d).map_or([20, 20, 30], |hit| {
                    let n = spec.normal(hit.x, hit.y);
                    let shade = 0.25 + 0.75 * n.dot(&light).max(0.0);
                    let skin = hit.z > spec.stretcher_z_m + 0.005;
                    let base = if skin {
                        [225.0, 180.0, 155.0]
                    } else {
                        [90.0, 110.0, 140.0]
                    };
                    [
                        (base[0] * shade) as u8,
                        (base[1] * shade) as u8,
                        (base[2] * shade) as u8,
                    ]
                });
                color.put(i64::from(u), i64::from(v), c);
            }
        }
        let color_from_base = inverse(&base_from_color).unwrap_or_else(Matrix4::identity);
        let mut rows = vec![[0.0, 0.0, 0.0]; 17];
        for (jname, p) in spec.joints() {
            let idx = match jname {
                "left_shoulder" => 5,
                "right_shoulder" => 6,
                "left_hip" => 11,
                _ => 12,
            };
            if let Some(px) = ccam.project(&transform_point(&color_from_base, &p)) {
                rows[idx] = [px.x, px.y, 0.95];
            }
        }
        kp_views.insert(name.clone(), rows);
        views.push(View {
            meta: CameraMeta {
                name: name.clone(),
                serial: None,
                color: format!("{name}_color.png"),
                depth: format!("{name}_depth.png"),
                depth_scale_m: 0.001,
                depth_registered_to_color: false,
                color_intrinsics: cmeta,
                depth_intrinsics: dmeta,
                color_from_depth: Some(rows4(&color_from_depth)),
                base_from_color: *bfc,
                device: None,
            },
            color: Some(color),
            depth: DepthImage {
                width: 640,
                height: 480,
                raw,
                scale_m: 0.001,
            },
        });
    }
    let truth = TruthFile {
        targets: spec
            .truth_targets(&ratios)
            .into_iter()
            .map(|(n, (p, nrm))| {
                let pixels = views
                    .iter()
                    .filter_map(|v| {
                        let bfc = pleura_camera::format::matrix4(&v.meta.base_from_color);
                        let cfb = inverse(&bfc)?;
                        let px = camera_from_meta(&v.meta.color_intrinsics)
                            .project(&transform_point(&cfb, &p))?;
                        Some((v.meta.name.clone(), [px.x, px.y]))
                    })
                    .collect();
                (
                    n,
                    TruthTarget {
                        position_in_base: [p.x, p.y, p.z],
                        normal_in_base: [nrm.x, nrm.y, nrm.z],
                        pixels,
                    },
                )
            })
            .collect(),
        keypoints_in_base: spec
            .joints()
            .into_iter()
            .map(|(n, p)| (n.to_owned(), [p.x, p.y, p.z]))
            .collect(),
        subject: serde_json::json!({"kind": "analytic torso height field", "ratios": "reference default", "spec": format!("{spec:?}")}),
    };
    Capture {
        dir: std::path::PathBuf::new(),
        meta: CaptureMeta {
            format: FORMAT_V1.to_owned(),
            posture: Posture::Unknown,
            source: "pleura make-fixture: analytic torso height field, cameras at the reference cell's poses, exact depth quantised to 1 mm, no noise".to_owned(),
            cameras: views.iter().map(|v| v.meta.clone()).collect(),
            // The body lies along base y, head at +y.
            head_direction_in_base: Some([0.0, 1.0, 0.0]),
        },
        views,
        keypoints: Some(KeypointsFile {
            model: "exact projection of the joint centres (synthetic)".to_owned(),
            layout: "coco17".to_owned(),
            views: kp_views,
        }),
        truth: Some(truth),
    }
}
