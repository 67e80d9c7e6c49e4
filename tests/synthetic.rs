//! The synthetic-subject generator against independent geometry: analytic
//! ray/sphere depth, truth on the rendered depth, exact projections, and
//! determinism.

mod common;

use nalgebra::{Matrix4, Point2, Point3, Vector3};
use pleura::geometry::camera::PinholeCamera;
use pleura::geometry::transform::{inverse, transform_point};
use pleura::ingest::camera_from_meta;
use pleura::synth::anatomy::SynthPosture;
use pleura::synth::render::{render_depth, DepthNoise, World};
use pleura::synth::sdf::{Hit, Shape, Union};
use pleura::synth::{cell_base_from_color, render_subject, Cell, SynthConfig};

/// A single sphere built through the body's own SDF machinery.
struct Ball(Union);

impl World for Ball {
    fn cast_from(&self, o: &Point3<f64>, d: &Vector3<f64>, t_hint: f64) -> Option<Hit> {
        self.0.cast_from(o, d, t_hint, 10.0)
    }
    fn albedo(&self, _: u8) -> [f64; 3] {
        [0.5; 3]
    }
    fn is_subject(&self, _: u8) -> bool {
        true
    }
}

/// Analytic first intersection of a ray with a sphere.
fn ray_sphere(o: &Point3<f64>, d: &Vector3<f64>, c: &Point3<f64>, r: f64) -> Option<f64> {
    let oc = o - c;
    let b = oc.dot(d);
    let disc = b * b - (oc.norm_squared() - r * r);
    (disc >= 0.0).then(|| -b - disc.sqrt())
}

#[test]
fn sphere_depth_matches_the_analytic_surface_within_the_d415_noise() {
    let (c, r) = (Point3::new(0.0, 0.0, 0.0), 0.25);
    let ball = Ball(Union::new(
        vec![Shape::Ellipsoid {
            c,
            r: Vector3::new(r, r, r),
        }],
        vec![0],
        0.02,
    ));
    let cam = PinholeCamera::ideal(320, 240, 300.0, 300.0, 160.0, 120.0);
    // Camera 1 m above the centre looking down (camera y = −world y).
    let mut world_from_cam = Matrix4::identity();
    world_from_cam[(1, 1)] = -1.0;
    world_from_cam[(2, 2)] = -1.0;
    world_from_cam[(2, 3)] = 1.0;
    let noise = DepthNoise {
        stereo_occlusion: false,
        ..DepthNoise::default()
    };
    let (raw, _, _) = render_depth(&ball, &cam, &world_from_cam, &noise, 1e-4, 5, 2);
    let (mut sum, mut sum2, mut n, mut holes_inside) = (0.0, 0.0, 0usize, 0usize);
    for v in 0..240usize {
        for u in 0..320usize {
            let p = cam.deproject(&Point2::new(u as f64, v as f64), 1.0);
            let d = (transform_point(&world_from_cam, &p) - Point3::new(0.0, 0.0, 1.0)).normalize();
            let o = Point3::new(0.0, 0.0, 1.0);
            let Some(t) = ray_sphere(&o, &d, &c, r) else {
                assert_eq!(raw[v * 320 + u], 0, "depth where the ray misses the sphere");
                continue;
            };
            let hit = o + d * t;
            let z_true = 1.0 - hit.z; // camera z = 1 − world z
            let normal = (hit - c) / r;
            let grazing = (-d).dot(&normal) < noise.grazing_deg[0].to_radians().cos();
            let meas = raw[v * 320 + u];
            if meas == 0 {
                if !grazing {
                    holes_inside += 1;
                }
                continue;
            }
            let sigma = noise.sigma_m(z_true, cam.fx);
            let e = (f64::from(meas) * 1e-4 - z_true) / sigma;
            sum += e;
            sum2 += e * e;
            n += 1;
        }
    }
    let (mean, rms) = (sum / n as f64, (sum2 / n as f64).sqrt());
    assert!(n > 10_000, "{n} valid pixels");
    assert_eq!(holes_inside, 0, "holes away from grazing angles");
    // Residuals in units of the model's σ(Z): unbiased, unit RMS.
    assert!(mean.abs() < 0.05, "bias {mean} σ");
    assert!((rms - 1.0).abs() < 0.05, "rms {rms} σ");
}

fn small_config() -> SynthConfig {
    SynthConfig::default().resolved()
}

#[test]
fn truth_targets_lie_on_the_rendered_depth() {
    // Independent of the SDF: the truth point, projected into each depth
    // camera, must agree with the depth image there (noise-free render).
    let mut cfg = small_config();
    cfg.depth_noise.noise_scale = 0.0;
    for posture in [SynthPosture::Front, SynthPosture::Side] {
        let sc = render_subject(&cfg, 7, 0, posture);
        let truth = sc.capture.truth.as_ref().expect("truth");
        assert!(!truth.targets.is_empty());
        let mut checked = 0;
        for (name, t) in &truth.targets {
            for v in &sc.capture.views {
                if !t.pixels.contains_key(&v.meta.name) {
                    continue; // hidden from this camera
                }
                let bfc = pleura_camera::format::matrix4(&v.meta.base_from_color);
                let cfd = pleura_camera::format::matrix4(
                    v.meta.color_from_depth.as_ref().expect("extrinsic"),
                );
                let dfb = inverse(&(bfc * cfd)).expect("rigid");
                let q = transform_point(&dfb, &Point3::from(t.position_in_base));
                let dcam = camera_from_meta(&v.meta.depth_intrinsics);
                let px = dcam.project(&q).expect("in front");
                let (u, w) = (px.x.round() as u32, px.y.round() as u32);
                let raw = v.depth.raw_at(u, w);
                if raw == 0 {
                    continue; // a stereo hole: nothing to compare
                }
                let z = f64::from(raw) * v.depth.scale_m;
                // Half a pixel of slope plus 1 mm quantisation.
                assert!(
                    (z - q.z).abs() < 0.006,
                    "{name} in {}: depth {z} vs truth {}",
                    v.meta.name,
                    q.z
                );
                checked += 1;
            }
        }
        assert!(checked >= 2, "{posture:?}: {checked} checks");
    }
}

#[test]
fn exact_keypoints_are_the_projections_of_the_truth_joints() {
    let cfg = small_config();
    let sc = render_subject(&cfg, 3, 1, SynthPosture::Front);
    let truth = sc.capture.truth.as_ref().expect("truth");
    let (_, exact) = sc
        .keypoint_sets
        .iter()
        .find(|(k, _)| k == "exact")
        .expect("exact set");
    for v in &sc.capture.views {
        let cam = camera_from_meta(&v.meta.color_intrinsics);
        let cfb = inverse(&pleura_camera::format::matrix4(&v.meta.base_from_color)).expect("rigid");
        let rows = &exact.views[&v.meta.name];
        for (i, name) in [(5, "left_shoulder"), (6, "right_shoulder")] {
            let p = Point3::from(truth.keypoints_in_base[name]);
            let px = cam.project(&transform_point(&cfb, &p)).expect("projects");
            assert!((px.x - rows[i][0]).abs() < 1e-9 && (px.y - rows[i][1]).abs() < 1e-9);
            assert!(rows[i][2] > 0.9, "confidence {}", rows[i][2]);
        }
    }
    // The default set (ViTPose-L-like) differs from the exact one, by a
    // few pixels, not tens.
    let kp = sc.capture.keypoints.as_ref().expect("keypoints.json");
    let d: f64 = ["cam0", "cam1"]
        .iter()
        .map(|c| {
            let (a, b) = (kp.views[*c][6], exact.views[*c][6]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .sum();
    assert!(d > 0.0 && d < 40.0, "shoulder offset {d} px");
}

#[test]
fn images_do_not_depend_on_thread_count_or_subject_count() {
    let mut a = small_config();
    a.threads = 1;
    let mut b = small_config();
    b.threads = 3;
    let x = render_subject(&a, 11, 2, SynthPosture::Side);
    let y = render_subject(&b, 11, 2, SynthPosture::Side);
    assert!(x.capture == y.capture, "thread count changed the capture");
}

#[test]
fn cell_cameras_are_the_real_capture_turned_90_degrees() {
    let Some(dir) = common::shared_fixture("atp-vitpose-01") else {
        return;
    };
    let cap = pleura_camera::read_capture(&dir).expect("reads");
    for (i, v) in cap.views.iter().enumerate() {
        let real = pleura_camera::format::matrix4(&v.meta.base_from_color);
        let mut rz = Matrix4::identity();
        rz[(0, 0)] = 0.0;
        rz[(0, 1)] = -1.0;
        rz[(1, 0)] = 1.0;
        rz[(1, 1)] = 0.0;
        let turned = rz * real;
        let ours = pleura_camera::format::matrix4(&cell_base_from_color(i));
        assert!((turned - ours).abs().max() < 1e-12, "cam{i}");
        assert_eq!(
            Cell::default().cameras[i].base_from_color,
            cell_base_from_color(i)
        );
        // The simple fixture's copy of the same poses (regression: two
        // translations were mistyped by 0.4 and 0.7 nm).
        let simple =
            pleura_camera::format::matrix4(&pleura::synth_simple::REFERENCE_BASE_FROM_COLOR[i]);
        assert!((real - simple).abs().max() < 1e-15, "simple cam{i}");
    }
}

#[test]
fn a_target_beyond_the_body_edge_is_refused_not_placed_on_the_stretcher() {
    use pleura::method::{localize, LocalizeOptions, Mode, Ratios};
    let cfg = small_config();
    let mut sc = render_subject(&cfg, 1, 2, SynthPosture::Side);
    let exact = sc
        .keypoint_sets
        .iter()
        .find(|(k, _)| k == "exact")
        .map(|(_, f)| f.clone());
    sc.capture.keypoints = exact;
    let scene = pleura::ingest::scene_from_capture(&sc.capture);
    let mut opts = LocalizeOptions::new(Mode::Default);
    let ok = localize(&scene, &opts).expect("localizes");
    assert!(ok.targets["T4"].usable, "{:?}", ok.targets["T4"].refusals);
    // Pushed 0.8·|S1S3| laterally: beyond the chest wall, onto the stretcher
    // (regression: it used to be placed there, 0.2 m below the skin).
    opts.ratios.t4 = Ratios { r1: 0.35, r2: -0.8 };
    let loc = localize(&scene, &opts).expect("localizes");
    let t = &loc.targets["T4"];
    assert!(
        !t.usable
            && t.refusals
                .iter()
                .any(|r| matches!(r, pleura::method::TargetRefusal::OffBody { .. })),
        "{t:?}"
    );
    let z = t.position_in_base.expect("placed before the check")[2];
    assert!(
        (z - cfg.cell.patient_origin_in_base[2]).abs() < 0.02,
        "z {z}"
    );
}

#[test]
fn the_person_box_from_depth_holds_the_torso_keypoints() {
    use pleura::geometry::registration::register_depth_to_color;
    use pleura::pose::person::{person_box_from_depth, DepthBoxOptions};
    let cfg = small_config();
    for posture in [SynthPosture::Front, SynthPosture::Side] {
        let sc = render_subject(&cfg, 2, 4, posture);
        let truth = sc.capture.truth.as_ref().expect("truth");
        for v in &sc.capture.views {
            let ccam = camera_from_meta(&v.meta.color_intrinsics);
            let dcam = camera_from_meta(&v.meta.depth_intrinsics);
            let cfd = pleura_camera::format::matrix4(
                v.meta.color_from_depth.as_ref().expect("extrinsic"),
            );
            let reg = register_depth_to_color(&v.depth.raw, v.depth.scale_m, &dcam, &ccam, &cfd);
            let b =
                person_box_from_depth(&reg, &ccam, &DepthBoxOptions::default()).expect("a person");
            let cfb =
                inverse(&pleura_camera::format::matrix4(&v.meta.base_from_color)).expect("rigid");
            for j in ["left_shoulder", "right_shoulder", "left_hip", "right_hip"] {
                let px = ccam
                    .project(&transform_point(
                        &cfb,
                        &Point3::from(truth.keypoints_in_base[j]),
                    ))
                    .expect("projects");
                assert!(
                    px.x >= b[0] - 8.0
                        && px.x <= b[0] + b[2] + 8.0
                        && px.y >= b[1] - 8.0
                        && px.y <= b[1] + b[3] + 8.0,
                    "{posture:?} {}: {j} at {px:?} outside {b:?}",
                    v.meta.name
                );
            }
            // The subject, not the whole view.
            assert!(b[2] * b[3] < 0.9 * 640.0 * 480.0, "{b:?}");
        }
    }
}

#[test]
fn skipping_colour_changes_nothing_else() {
    let with = small_config();
    let mut without = small_config();
    without.render_color = false;
    let a = render_subject(&with, 4, 3, SynthPosture::Front);
    let b = render_subject(&without, 4, 3, SynthPosture::Front);
    for (va, vb) in a.capture.views.iter().zip(&b.capture.views) {
        assert_eq!(va.depth, vb.depth);
        assert!(vb
            .color_image()
            .expect("colour")
            .rgb
            .iter()
            .all(|c| *c == 0));
        assert!(va
            .color_image()
            .expect("colour")
            .rgb
            .iter()
            .any(|c| *c != 0));
    }
    assert_eq!(a.keypoint_sets, b.keypoint_sets);
    assert_eq!(a.capture.truth, b.capture.truth);
}

#[test]
fn the_person_hint_points_to_the_head_and_scales_like_the_body() {
    use nalgebra::Vector3;
    use pleura::pose::hint::person_hint;
    use pleura::pose::person::DepthBoxOptions;
    let cfg = small_config();
    let sc = render_subject(&cfg, 3, 5, SynthPosture::Front);
    let truth = sc.capture.truth.as_ref().expect("truth");
    let scene = pleura::ingest::scene_from_capture(&sc.capture);
    let k = |j: &str| Point3::from(truth.keypoints_in_base[j]);
    let mid = |a: &str, b: &str| Point3::from((k(a).coords + k(b).coords) / 2.0);
    // Feet → head in the base frame, from the truth joints.
    let head = mid("left_shoulder", "right_shoulder") - mid("left_hip", "right_hip");
    for v in &scene.views {
        let (hint, region) = person_hint(
            v,
            Some(Vector3::new(head.x, head.y, 0.0)),
            &DepthBoxOptions::default(),
        )
        .expect("a person");
        let cfb = inverse(&v.base_from_color).expect("rigid");
        let px = |p: Point3<f64>| {
            v.color_camera
                .project(&transform_point(&cfb, &p))
                .expect("projects")
        };
        // Independent check: the image direction hips → shoulders.
        let d = px(mid("left_shoulder", "right_shoulder")) - px(mid("left_hip", "right_hip"));
        let d = d / d.norm();
        let h = hint.head_direction.expect("projected");
        let angle = (d.x * h[0] + d.y * h[1])
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(
            angle < 20.0,
            "{}: head direction {h:?} vs hips→shoulders {d:?}: {angle:.1}°",
            v.name
        );
        // Scale: the shoulder width in pixels ≈ metres × pixels per metre.
        let w_m = (k("left_shoulder") - k("right_shoulder")).norm();
        let w_px = (px(k("left_shoulder")) - px(k("right_shoulder"))).norm();
        let ppm = hint.pixels_per_metre.expect("scale");
        assert!(
            (w_m * ppm / w_px - 1.0).abs() < 0.3,
            "{}: {w_m} m × {ppm} px/m vs {w_px} px",
            v.name
        );
        assert!(
            region.share > 0.05 && region.median_depth_m > 0.3,
            "{region:?}"
        );
        // Without a configured direction: none (the model then assumes up).
        let (plain, _) = person_hint(v, None, &DepthBoxOptions::default()).expect("a person");
        assert!(plain.head_direction.is_none());
    }
}

/// Paper mode fuses the whole scene at the reference's 1/512 m voxels; a
/// rendered cell (stretcher, floor within 4 m) holds ~35 000 blocks of
/// them (1.1 GiB at 8 bytes a voxel, 0.7 GiB at 5). Regression: the
/// volume's budget was 1 GiB of 8-byte voxels, so `pleura eval --mode
/// paper` skipped every synthetic capture ("more than 32768 blocks").
#[test]
fn paper_mode_fuses_a_whole_rendered_cell_within_the_voxel_budget() {
    use pleura::method::{localize, LocalizeOptions, Mode};
    let cfg = SynthConfig {
        render_color: false,
        ..small_config()
    };
    let mut sc = render_subject(&cfg, 1, 0, SynthPosture::Front);
    sc.capture.keypoints = sc
        .keypoint_sets
        .iter()
        .find(|(k, _)| k == "exact")
        .map(|(_, f)| f.clone());
    let scene = pleura::ingest::scene_from_capture(&sc.capture);
    let loc = localize(&scene, &LocalizeOptions::new(Mode::Paper)).expect("paper mode fuses");
    assert!(
        loc.surface.blocks > 32_768,
        "the cell no longer needs more than the old budget's blocks: {}",
        loc.surface.blocks
    );
    for t in ["T1", "T2"] {
        assert!(loc.targets[t].position_in_base.is_some(), "{t}");
    }
}
