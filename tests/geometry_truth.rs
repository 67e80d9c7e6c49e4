//! The fusion and normals against independent analytic truth: planes,
//! spheres and cylinders ray-cast into depth maps from known poses.
//! TSDF surface points must lie within half a voxel of the true surface;
//! PCA normals within 1° of the true normals.

use nalgebra::{Matrix4, Point2, Point3, Rotation3, Vector3};
use pleura::geometry::camera::PinholeCamera;
use pleura::geometry::cloud::{
    estimate_normals, orient_towards_nearest, point_tree, voxel_down_sample, GridAnchor, NormalFit,
};
use pleura::geometry::transform::{from_rt, origin, transform_point};
use pleura::geometry::tsdf::{DepthFrame, Tsdf, TsdfParams};

/// 0.1 mm depth units keep quantisation far below the tolerance.
const SCALE_M: f64 = 1e-4;

trait Shape {
    /// Smallest positive ray parameter of a hit.
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64>;
    fn distance(&self, p: &Point3<f64>) -> f64;
    fn normal(&self, p: &Point3<f64>) -> Vector3<f64>;
}

struct Plane {
    n: Vector3<f64>,
    c: f64,
}
impl Shape for Plane {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let t = (self.c - self.n.dot(&o.coords)) / self.n.dot(d);
        (t > 0.0).then_some(t)
    }
    fn distance(&self, p: &Point3<f64>) -> f64 {
        self.n.dot(&p.coords) - self.c
    }
    fn normal(&self, _: &Point3<f64>) -> Vector3<f64> {
        self.n
    }
}

struct Sphere {
    c: Point3<f64>,
    r: f64,
}
impl Shape for Sphere {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let oc = o - self.c;
        let b = oc.dot(d);
        let disc = b * b - (oc.norm_squared() - self.r * self.r);
        (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|t| *t > 0.0)
    }
    fn distance(&self, p: &Point3<f64>) -> f64 {
        (p - self.c).norm() - self.r
    }
    fn normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        (p - self.c).normalize()
    }
}

/// Cylinder with axis along base y through (0, y, zc).
struct Cylinder {
    zc: f64,
    r: f64,
}
impl Shape for Cylinder {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let (ox, oz) = (o.x, o.z - self.zc);
        let a = d.x * d.x + d.z * d.z;
        let b = ox * d.x + oz * d.z;
        let c = ox * ox + oz * oz - self.r * self.r;
        let disc = b * b - a * c;
        (disc >= 0.0 && a > 0.0)
            .then(|| (-b - disc.sqrt()) / a)
            .filter(|t| *t > 0.0)
    }
    fn distance(&self, p: &Point3<f64>) -> f64 {
        (p.x * p.x + (p.z - self.zc).powi(2)).sqrt() - self.r
    }
    fn normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        Vector3::new(p.x, 0.0, p.z - self.zc).normalize()
    }
}

fn camera() -> PinholeCamera {
    PinholeCamera::ideal(640, 480, 595.1, 595.1, 318.5, 245.5)
}

/// Base-from-camera poses: above the origin looking down, tilted.
fn poses() -> Vec<Matrix4<f64>> {
    [(0.0, 0.0, -0.12), (0.25, -0.2, 0.1)]
        .iter()
        .map(|&(tilt_x, tilt_y, dx)| {
            let r = Rotation3::from_euler_angles(std::f64::consts::PI + tilt_x, tilt_y, 0.0);
            from_rt(r.matrix(), &Vector3::new(dx, -0.05, 0.55))
        })
        .collect()
}

fn render(shape: &dyn Shape, base_from_camera: &Matrix4<f64>) -> Vec<u16> {
    let cam = camera();
    let camera_from_base = base_from_camera.try_inverse().expect("rigid");
    let o = origin(base_from_camera);
    let mut raw = vec![0u16; 640 * 480];
    for v in 0..480 {
        for u in 0..640 {
            let p = cam.deproject(&Point2::new(f64::from(u), f64::from(v)), 1.0);
            let d = (transform_point(base_from_camera, &p) - o).normalize();
            if let Some(t) = shape.hit(&o, &d) {
                let z = transform_point(&camera_from_base, &(o + d * t)).z;
                raw[(v * 640 + u) as usize] = (z / SCALE_M).round() as u16;
            }
        }
    }
    raw
}

fn fuse(shape: &dyn Shape) -> (Tsdf, Vec<Point3<f64>>, Vec<Point3<f64>>) {
    let mut tsdf = Tsdf::new(TsdfParams::default()).expect("params");
    let mut viewpoints = Vec::new();
    for pose in poses() {
        let raw = render(shape, &pose);
        let frame = DepthFrame {
            camera: camera(),
            camera_from_base: pose.try_inverse().expect("rigid"),
            raw: &raw,
            scale_m: SCALE_M,
        };
        tsdf.integrate(&frame, None, 2).expect("integrates");
        viewpoints.push(origin(&pose));
    }
    let pts = tsdf.extract_points(2);
    (tsdf, pts, viewpoints)
}

/// Check surface distance and normals where the surface faces the cameras
/// (within 60° of straight up) and lies inside `core` (away from the edges
/// of what was observed, where neighbourhoods are one-sided).
/// The README's figures, as printed: the fused surface within 0.35 mm
/// (well inside half a voxel, 0.98 mm) and default mode's normals within
/// 0.25°.
fn check(shape: &dyn Shape, core: impl Fn(&Point3<f64>) -> bool) {
    let (dist, deg) = measure(shape, core, NormalFit::Quadric);
    assert!(dist < 0.35e-3, "surface off by {dist} m (README: 0.35 mm)");
    assert!(deg < 0.25, "normal off by {deg} deg (README: 0.25°)");
}

/// Worst surface distance (m) and worst normal error (degrees).
fn measure(shape: &dyn Shape, core: impl Fn(&Point3<f64>) -> bool, fit: NormalFit) -> (f64, f64) {
    let (_, pts, viewpoints) = fuse(shape);
    let facing = |p: &Point3<f64>| shape.normal(p).z > 0.5;
    let mut n_checked = 0;
    let mut worst = 0.0f64;
    for p in pts.iter().filter(|p| facing(p) && core(p)) {
        worst = worst.max(shape.distance(p).abs());
        n_checked += 1;
    }
    assert!(n_checked > 1000, "only {n_checked} surface points checked");
    let down = voxel_down_sample(&pts, 0.01, GridAnchor::Lattice);
    let normals = estimate_normals(&down, &point_tree(&down), 0.1, 30, fit, 2);
    let mut worst_deg = 0.0f64;
    let mut m = 0;
    for (p, n) in down.iter().zip(&normals) {
        if !(facing(p) && core(p)) {
            continue;
        }
        let n = orient_towards_nearest(p, &n.expect("normal"), &viewpoints);
        let a = n.dot(&shape.normal(p)).clamp(-1.0, 1.0).acos().to_degrees();
        worst_deg = worst_deg.max(a);
        m += 1;
    }
    assert!(m > 50, "only {m} normals checked");
    eprintln!("{fit:?}: worst surface distance {worst:.2e} m, worst normal {worst_deg:.2} deg");
    (worst, worst_deg)
}

#[test]
fn tilted_plane() {
    let n = Vector3::new(0.08, -0.05, 1.0).normalize();
    check(&Plane { n, c: -0.1 }, |p| {
        p.x.abs() < 0.15 && (p.y + 0.05).abs() < 0.12
    });
}

#[test]
fn sphere() {
    check(
        &Sphere {
            c: Point3::new(0.0, -0.05, -0.2),
            r: 0.15,
        },
        |p| p.x.abs() < 0.07 && (p.y + 0.05).abs() < 0.07,
    );
}

#[test]
fn cylinder() {
    check(&Cylinder { zc: -0.25, r: 0.12 }, |p| {
        p.x.abs() < 0.06 && (p.y + 0.05).abs() < 0.1
    });
}

#[test]
fn plane_fit_is_biased_on_curved_surfaces_where_the_quadric_is_not() {
    // Why default mode uses the quadric: the reference's plane fit exceeds
    // 1° on this cylinder (chest-like curvature).
    let cyl = Cylinder { zc: -0.25, r: 0.12 };
    let core = |p: &Point3<f64>| p.x.abs() < 0.06 && (p.y + 0.05).abs() < 0.1;
    let (_, plane) = measure(&cyl, core, NormalFit::Plane);
    let (_, quadric) = measure(&cyl, core, NormalFit::Quadric);
    assert!(
        plane > 1.0,
        "the plane fit unexpectedly met 1 deg ({plane})"
    );
    assert!(
        quadric < 1.0 && quadric < plane / 4.0,
        "quadric {quadric} vs plane {plane}"
    );
}

#[test]
fn fusion_is_bounded_by_its_voxel_budget_and_its_parameters_by_range() {
    // Regression (fuzz): `sdf_trunc_m = 4e7` was accepted and fusion
    // allocated blocks until memory ran out.
    let huge = TsdfParams {
        sdf_trunc_m: 4e7,
        ..TsdfParams::default()
    };
    assert!(Tsdf::new(huge).is_err());
    for bad in [
        TsdfParams {
            voxel_m: 1e-5,
            ..TsdfParams::default()
        },
        TsdfParams {
            depth_trunc_m: f64::INFINITY,
            ..TsdfParams::default()
        },
        TsdfParams {
            sdf_trunc_m: f64::NAN,
            ..TsdfParams::default()
        },
    ] {
        assert!(Tsdf::new(bad).is_err(), "{bad:?}");
    }
    // Within range, a volume that would outgrow its budget stops with an
    // error instead of allocating: 5 MiB holds 256 blocks of 16³ voxels
    // at 5 bytes each (an f32 value and a byte of weight).
    let plane = Plane {
        n: Vector3::z(),
        c: -0.1,
    };
    let pose = poses()[0];
    let raw = render(&plane, &pose);
    let frame = DepthFrame {
        camera: camera(),
        camera_from_base: pose.try_inverse().expect("rigid"),
        raw: &raw,
        scale_m: SCALE_M,
    };
    let mut full = Tsdf::new(TsdfParams::default()).expect("params");
    full.integrate(&frame, None, 2)
        .expect("fits the default budget");
    assert!(full.block_count() > 256, "{} blocks", full.block_count());
    let mut small = Tsdf::with_voxel_budget(TsdfParams::default(), 5 << 20).expect("params");
    let e = small.integrate(&frame, None, 2).expect_err("over budget");
    assert!(e.to_string().contains("256 blocks"), "{e}");
    assert_eq!(small.block_count(), 0, "nothing allocated past the check");
}

#[test]
fn depth_exactly_at_the_truncation_is_fused_as_open3d_fuses_it() {
    // Open3D's `ConvertDepthToFloatImage` divides in f32 and compares the
    // f32 against the f64 truncation: a raw 1150 mm is 1.15f32 =
    // 1.14999998 m, under a 1.15 m truncation, so it is fused. Comparing in
    // f32 (1.15f32 >= 1.15f32) dropped it — and on synthetic scenes with a
    // table 1.15 m away, a thousand zero-crossing points with it (found
    // against Open3D 0.19, docs/benchmarks.md).
    use pleura::geometry::tsdf::fused_depth_m;
    assert_eq!(fused_depth_m(1150, 0.001, 1.15), Some(1150f32 / 1000f32));
    assert_eq!(fused_depth_m(1151, 0.001, 1.15), None);
    assert_eq!(fused_depth_m(0, 0.001, 1.15), None);
    assert_eq!(fused_depth_m(4000, 0.001, 4.0), None, "4.0f32 is 4.0");
    // A wall exactly at the truncation is a surface.
    let raw = vec![1150u16; 640 * 480];
    let wall = |trunc: f64| {
        let mut t = Tsdf::new(TsdfParams {
            depth_trunc_m: trunc,
            ..TsdfParams::default()
        })
        .expect("params");
        t.integrate(
            &DepthFrame {
                camera: camera(),
                camera_from_base: Matrix4::identity(),
                raw: &raw,
                scale_m: 0.001,
            },
            None,
            2,
        )
        .expect("fuses");
        t.extract_points(2)
    };
    let at = wall(1.15);
    assert!(!at.is_empty());
    assert!(at.iter().all(|p| (p.z - 1.15).abs() < 0.002), "on the wall");
    assert!(wall(1.1499).is_empty());
}
