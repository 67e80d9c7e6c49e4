//! The parametric supine body: subject sampling, the primitives of its
//! surface in each posture, its joint centres and its anatomically placed
//! scan targets. The model and its sources are in `docs/synthetic.md`.
//!
//! Body frame: x caudal (towards the feet), y the subject's left, z
//! anterior (up, away from the stretcher); z = 0 is the stretcher top and
//! x = 0 the level of the shoulder joints in the front posture. Lengths in
//! metres; every dimension is a fraction of stature `H`, scaled for girth
//! by `(BMI / 22.5)^e` and jittered per subject.

use std::collections::BTreeMap;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::rng::Rng;
use super::sdf::{Shape, Union};

/// Materials of the primitives (used for colour only).
pub const SKIN: u8 = 0;
pub const SHORTS: u8 = 1;
pub const HAIR: u8 = 2;

/// Sex, for the sex-specific proportions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sex {
    Male,
    Female,
}

/// Scan posture of METHOD.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SynthPosture {
    /// Arms along the torso (targets T1, T2 and mirrors).
    Front,
    /// Hands behind the head (T4 and mirror).
    Side,
}

/// The population subjects are drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Population {
    /// Stature range, drawn uniformly (an evaluation set should cover its
    /// range evenly rather than mimic a census).
    pub height_m: [f64; 2],
    /// Mass range; BMI is drawn and mass = BMI·H² must fall in it.
    pub mass_kg: [f64; 2],
    /// BMI ~ Normal(mean, sd) truncated to `bmi_range`.
    pub bmi_mean: f64,
    pub bmi_sd: f64,
    pub bmi_range: [f64; 2],
    /// Share of female subjects.
    pub female_fraction: f64,
    /// Coefficient of variation of every breadth/depth beyond what stature,
    /// sex and BMI explain.
    pub shape_cv: f64,
}

impl Default for Population {
    fn default() -> Self {
        Self {
            height_m: [1.55, 1.95],
            mass_kg: [45.0, 130.0],
            bmi_mean: 24.5,
            bmi_sd: 4.0,
            bmi_range: [17.0, 42.0],
            female_fraction: 0.5,
            shape_cv: 0.04,
        }
    }
}

/// The named populations of `pleura synth --population`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PopulationPreset {
    /// Both sexes, 1.55–1.95 m, 45–130 kg, BMI 24.5 ± 4 ([`Population::default`]).
    General,
    /// The paper's: men only, 168–187 cm, 50–130 kg, with a BMI
    /// distribution of young East Asian men ([`Population::paper`]).
    Paper,
}

impl std::str::FromStr for PopulationPreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "general" => Ok(Self::General),
            "paper" => Ok(Self::Paper),
            _ => Err(format!("population {s:?}: expected general or paper")),
        }
    }
}

impl PopulationPreset {
    #[must_use]
    pub fn population(self) -> Population {
        match self {
            Self::General => Population::default(),
            Self::Paper => Population::paper(),
        }
    }
}

impl Population {
    /// The paper's subjects, restricted as the paper's were: 30 East Asian
    /// men aged 20–27, 168–187 cm, 50–130 kg (Long et al., the
    /// participants). Stature uniform over the paper's range (as the
    /// general population's, to cover it evenly); BMI ~ N(23.0, 3.5)
    /// truncated to [17, 40], about the national surveys' figures for men
    /// in their twenties in China, Japan and Korea (means 22.5–24, sd
    /// 3–4). The proportions stay the generator's (stature-scaled, sexed,
    /// not ethnic: docs/synthetic.md); age is not modelled.
    #[must_use]
    pub fn paper() -> Self {
        Self {
            height_m: [1.68, 1.87],
            mass_kg: [50.0, 130.0],
            bmi_mean: 23.0,
            bmi_sd: 3.5,
            bmi_range: [17.0, 40.0],
            female_fraction: 0.0,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let ok_range = |r: [f64; 2], lo: f64, hi: f64| r[0] >= lo && r[1] <= hi && r[0] <= r[1];
        if !ok_range(self.height_m, 1.0, 2.3) {
            return Err(format!(
                "height_m {:?} must lie within [1.0, 2.3] m",
                self.height_m
            ));
        }
        if !ok_range(self.mass_kg, 25.0, 250.0) {
            return Err(format!(
                "mass_kg {:?} must lie within [25, 250] kg",
                self.mass_kg
            ));
        }
        if !ok_range(self.bmi_range, 12.0, 70.0) || self.bmi_sd <= 0.0 || self.bmi_sd.is_nan() {
            return Err("bmi_range must lie within [12, 70] and bmi_sd be > 0".into());
        }
        let bmi_lo = self.mass_kg[0] / self.height_m[1].powi(2);
        let bmi_hi = self.mass_kg[1] / self.height_m[0].powi(2);
        if bmi_hi < self.bmi_range[0] || bmi_lo > self.bmi_range[1] {
            return Err(
                "no BMI in bmi_range is reachable with these height and mass ranges".into(),
            );
        }
        if !(0.0..=1.0).contains(&self.female_fraction) || !(0.0..0.3).contains(&self.shape_cv) {
            return Err("female_fraction must be in [0, 1] and shape_cv in [0, 0.3)".into());
        }
        Ok(())
    }
}

/// One subject: everything that is the same in both postures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Subject {
    pub id: String,
    pub sex: Sex,
    pub height_m: f64,
    pub mass_kg: f64,
    pub bmi: f64,
    /// Breadths and depths (m).
    pub biacromial_m: f64,
    pub shoulder_joint_half_m: f64,
    pub chest_breadth_m: f64,
    pub chest_depth_m: f64,
    pub waist_breadth_m: f64,
    pub waist_depth_m: f64,
    pub hip_breadth_m: f64,
    pub hip_depth_m: f64,
    /// Lateral offset of the COCO hip keypoint from the midline.
    pub hip_keypoint_half_m: f64,
    pub clavicle_m: f64,
    /// Suprasternal notch to the 4th intercostal space at the MCL, along the body.
    pub notch_to_4th_ics_m: f64,
    /// Notch level relative to the shoulder joints (negative = cranial).
    pub notch_x_m: f64,
    /// Anterior axillary line as a fraction of the chest's half-breadth at
    /// the target's level (measured on the trunk at mid-depth).
    pub aax_fraction: f64,
    /// Intercostal space (continuous index) of each scan target.
    pub ics: BTreeMap<String, f64>,
    /// Female breast size factor (0 for male subjects).
    pub breast: f64,
    /// Skin albedo (linear RGB).
    pub skin_rgb: [f64; 3],
    /// Placement on the stretcher: shift (x, y) and yaw (radians).
    pub placement: [f64; 3],
}

/// The intercostal space each scan target is drawn in, per subject and
/// side, uniformly (continuous index: 2.0–3.0 is the 2nd space).
pub const ICS_RANGES: [(&str, f64, f64); 6] = [
    ("T1", 2.0, 3.0),
    ("T1L", 2.0, 3.0),
    ("T2", 4.0, 5.0),
    ("T2L", 4.0, 5.0),
    ("T4", 4.0, 5.0),
    ("T4L", 4.0, 5.0),
];

/// `s` as an oracle predictor knows it: every measurement, but each
/// per-side intercostal draw replaced by the middle of its range (the
/// median of the uniform draw, which minimises the expected distance along
/// the body). Placing `build_body(&oracle_subject(s), posture)`'s targets
/// on the true skin gives the error no model of the measurements can
/// remove: the generator's floor.
#[must_use]
pub fn oracle_subject(s: &Subject) -> Subject {
    let mut o = s.clone();
    for (name, lo, hi) in ICS_RANGES {
        if let Some(u) = o.ics.get_mut(name) {
            *u = 0.5 * (lo + hi);
        }
    }
    o
}

fn girth(bmi: f64, e: f64) -> f64 {
    (bmi / 22.5).powf(e)
}

/// Draw subject `index` of the stream `seed` (the same whatever the
/// number of subjects asked for).
#[must_use]
pub fn sample_subject(pop: &Population, seed: u64, index: u64) -> Subject {
    let mut r = Rng::new(&[seed, index, 0x005B_1EC7]);
    let sex = if r.chance(pop.female_fraction) {
        Sex::Female
    } else {
        Sex::Male
    };
    let h = r.uniform(pop.height_m[0], pop.height_m[1]);
    let mut bmi = pop.bmi_mean;
    for attempt in 0..1000 {
        bmi = pop.bmi_mean + pop.bmi_sd * r.normal();
        let m = bmi * h * h;
        if (pop.bmi_range[0]..=pop.bmi_range[1]).contains(&bmi)
            && (pop.mass_kg[0]..=pop.mass_kg[1]).contains(&m)
        {
            break;
        }
        if attempt == 999 {
            bmi = (pop.mass_kg[0] / (h * h)).max(pop.bmi_range[0]);
        }
    }
    let mass = bmi * h * h;
    let cv = pop.shape_cv;
    let jit = |r: &mut Rng| 1.0 + cv * r.normal().clamp(-2.5, 2.5);
    let f = sex == Sex::Female;
    // Proportions of stature (see docs/synthetic.md for the sources).
    let pick = |m: f64, w: f64| if f { w } else { m };
    let biacromial = pick(0.229, 0.222) * h * girth(bmi, 0.10) * jit(&mut r);
    let chest_breadth = pick(0.186, 0.178) * h * girth(bmi, 0.35) * jit(&mut r);
    let chest_depth = pick(0.142, 0.148) * h * girth(bmi, 0.60) * jit(&mut r);
    let waist_breadth = pick(0.180, 0.172) * h * girth(bmi, 0.60) * jit(&mut r);
    let waist_depth = pick(0.132, 0.128) * h * girth(bmi, 1.00) * jit(&mut r);
    let hip_breadth = pick(0.197, 0.222) * h * girth(bmi, 0.40) * jit(&mut r);
    let hip_depth = pick(0.136, 0.146) * h * girth(bmi, 0.70) * jit(&mut r);
    let clavicle = pick(0.087, 0.082) * h * jit(&mut r);
    let notch_to_4th = 0.098 * h * (1.0 + 1.5 * cv * r.normal().clamp(-2.5, 2.5));
    let mut ics = BTreeMap::new();
    for (name, lo, hi) in ICS_RANGES {
        ics.insert(name.to_owned(), r.uniform(lo, hi));
    }
    let tone = r.uniform(0.0, 1.0);
    let skin_rgb = [0.80 - 0.45 * tone, 0.58 - 0.36 * tone, 0.48 - 0.32 * tone];
    Subject {
        id: format!("s{index:03}"),
        sex,
        height_m: h,
        mass_kg: mass,
        bmi,
        biacromial_m: biacromial,
        shoulder_joint_half_m: biacromial / 2.0 - 0.016,
        chest_breadth_m: chest_breadth,
        chest_depth_m: chest_depth,
        waist_breadth_m: waist_breadth,
        waist_depth_m: waist_depth,
        hip_breadth_m: hip_breadth,
        hip_depth_m: hip_depth,
        hip_keypoint_half_m: pick(0.058, 0.062) * h * girth(bmi, 0.25) * jit(&mut r),
        clavicle_m: clavicle,
        notch_to_4th_ics_m: notch_to_4th,
        notch_x_m: -0.018 * h + 0.004 * h * r.normal().clamp(-2.5, 2.5),
        aax_fraction: (0.80 + 0.03 * r.normal()).clamp(0.70, 0.90),
        ics,
        breast: if f {
            r.uniform(0.4, 0.9) * girth(bmi, 0.5)
        } else {
            0.0
        },
        skin_rgb,
        placement: [
            0.015 * r.normal().clamp(-2.0, 2.0),
            0.01 * r.normal().clamp(-2.0, 2.0),
            (2.0f64).to_radians() * r.normal().clamp(-2.0, 2.0),
        ],
    }
}

/// The body in one posture: its surface, joints and landmarks.
#[derive(Debug, Clone)]
pub struct Body {
    pub posture: SynthPosture,
    pub surface: Union,
    /// COCO-17 joint centres in the body frame, by COCO name.
    pub joints: BTreeMap<&'static str, Point3<f64>>,
    /// Anatomical (x, y) of each scan target in the body frame.
    pub target_xy: BTreeMap<String, [f64; 2]>,
}

/// COCO-17 names in index order (one list, the pose crate's).
pub use pleura_pose::COCO_NAMES;

fn p(x: f64, y: f64, z: f64) -> Point3<f64> {
    Point3::new(x, y, z)
}

fn ell(c: Point3<f64>, r: [f64; 3]) -> Shape {
    Shape::Ellipsoid {
        c,
        r: Vector3::from(r),
    }
}

fn cone(a: Point3<f64>, b: Point3<f64>, ra: f64, rb: f64) -> Shape {
    Shape::RoundCone { a, b, ra, rb }
}

/// Build the body of `s` in `posture`.
#[must_use]
#[allow(clippy::too_many_lines)]
pub fn build_body(s: &Subject, posture: SynthPosture) -> Body {
    let h = s.height_m;
    let side = posture == SynthPosture::Side;
    let (dc, dw, dh) = (s.chest_depth_m, s.waist_depth_m, s.hip_depth_m);
    let (wc, ww, wh) = (s.chest_breadth_m, s.waist_breadth_m, s.hip_breadth_m);
    let g = girth(s.bmi, 0.5);
    // Trunk: a chain of overlapping ellipsoids, blended.
    let mut shapes: Vec<(Shape, u8)> = vec![
        (
            ell(
                p(0.055 * h, 0.0, 0.46 * dc),
                [0.095 * h, 0.49 * wc, 0.46 * dc],
            ),
            SKIN,
        ),
        (
            ell(
                p(0.145 * h, 0.0, 0.50 * dc),
                [0.090 * h, 0.50 * wc, 0.50 * dc],
            ),
            SKIN,
        ),
        (
            ell(
                p(0.228 * h, 0.0, 0.50 * dw),
                [0.075 * h, 0.50 * ww, 0.50 * dw],
            ),
            SKIN,
        ),
        (
            ell(
                p(0.292 * h, 0.0, 0.50 * dh),
                [0.070 * h, 0.50 * wh, 0.50 * dh],
            ),
            SHORTS,
        ),
    ];
    // Shoulders (deltoids) around the joint centres; the scapulae rotate
    // upwards when the arms are raised, moving the joints cranially.
    let sh_x = if side { -0.012 * h } else { 0.0 };
    let sh_y = s.shoulder_joint_half_m - if side { 0.004 * h } else { 0.0 };
    let sh_z = 0.44 * dc;
    let delt = [0.045 * h, 0.036 * h * g.powf(0.6), 0.034 * h * g.powf(0.6)];
    for sgn in [-1.0, 1.0] {
        shapes.push((ell(p(sh_x + 0.004 * h, sgn * sh_y, sh_z), delt), SKIN));
    }
    // Female breasts on the chest wall below the mid-clavicular line.
    if s.breast > 0.0 {
        let b = s.breast;
        for sgn in [-1.0, 1.0] {
            shapes.push((
                ell(
                    p(0.112 * h, sgn * 0.052 * h, 0.80 * dc),
                    [0.040 * h * b, 0.036 * h * b, 0.22 * dc + 0.012 * h * b],
                ),
                SKIN,
            ));
        }
    }
    // Neck and head (resting on the stretcher).
    let head_r = [0.066 * h, 0.046 * h, 0.055 * h];
    let head_c = p(-0.150 * h, 0.0, head_r[2] - 0.004);
    shapes.push((
        cone(
            p(-0.020 * h, 0.0, 0.40 * dc),
            p(-0.095 * h, 0.0, 0.050 * h),
            0.034 * h * g.powf(0.5),
            0.030 * h,
        ),
        SKIN,
    ));
    shapes.push((ell(head_c, head_r), SKIN));
    shapes.push((
        ell(
            p(head_c.x - 0.012 * h, 0.0, head_c.z - 0.004 * h),
            [head_r[0] * 0.98, head_r[1] * 1.02, head_r[2] * 0.98],
        ),
        HAIR,
    ));
    // Arms.
    let (ua, fa) = (0.186 * h, 0.146 * h);
    let (r_ua, r_el, r_wr) = (0.028 * h * g, 0.022 * h * g, 0.016 * h * g.powf(0.5));
    let mut joints: BTreeMap<&'static str, Point3<f64>> = BTreeMap::new();
    for (sgn, sh_name, el_name, wr_name) in [
        (-1.0, "right_shoulder", "right_elbow", "right_wrist"),
        (1.0, "left_shoulder", "left_elbow", "left_wrist"),
    ] {
        let shoulder = p(sh_x, sgn * sh_y, sh_z);
        let (elbow, wrist) = if side {
            let dir = Vector3::new(-0.70, sgn * 0.64, 0.31).normalize();
            let elbow = shoulder + dir * ua;
            let aim = p(head_c.x - 0.02 * h, sgn * 0.035 * h, 0.035);
            let wrist = elbow + (aim - elbow).normalize() * fa;
            (elbow, wrist)
        } else {
            // Arms along the torso, resting on the stretcher beside it.
            let lateral = 0.5 * wc.max(ww) + r_el + 0.006;
            let elbow = p(ua * 0.97, sgn * lateral, r_el + 0.004);
            let wrist = p(
                elbow.x + fa * 0.99,
                sgn * (lateral - 0.004 * h),
                r_wr + 0.004,
            );
            (elbow, wrist)
        };
        shapes.push((cone(shoulder, elbow, r_ua, r_el), SKIN));
        shapes.push((cone(elbow, wrist, r_el, r_wr), SKIN));
        let hand_dir = (wrist - elbow).normalize();
        shapes.push((
            cone(wrist, wrist + hand_dir * 0.08 * h, r_wr, 0.012 * h),
            SKIN,
        ));
        joints.insert(sh_name, shoulder);
        joints.insert(el_name, elbow);
        joints.insert(wr_name, wrist);
    }
    // Hips, thighs, shanks.
    let hip_x = 0.272 * h;
    let hip_z = 0.42 * dh;
    let (r_th, r_kn, r_an) = (0.046 * h * g, 0.030 * h * g.powf(0.6), 0.019 * h);
    for (sgn, hip_name, knee_name, ankle_name) in [
        (-1.0, "right_hip", "right_knee", "right_ankle"),
        (1.0, "left_hip", "left_knee", "left_ankle"),
    ] {
        let hip_joint = p(hip_x, sgn * 0.050 * h, hip_z);
        let knee = p(0.515 * h, sgn * 0.060 * h, r_kn + 0.01);
        let ankle = p(0.760 * h, sgn * 0.065 * h, r_an + 0.02);
        shapes.push((cone(hip_joint, knee, r_th, r_kn), SHORTS));
        shapes.push((cone(knee, ankle, r_kn, r_an), SKIN));
        joints.insert(hip_name, p(hip_x, sgn * s.hip_keypoint_half_m, hip_z));
        joints.insert(knee_name, knee);
        joints.insert(ankle_name, ankle);
    }
    // Face keypoints on the head ellipsoid (face up).
    let top = head_c.z + head_r[2];
    joints.insert("nose", p(head_c.x + 0.010 * h, 0.0, top + 0.012 * h));
    for (sgn, eye, ear) in [
        (-1.0, "right_eye", "right_ear"),
        (1.0, "left_eye", "left_ear"),
    ] {
        joints.insert(
            eye,
            p(head_c.x - 0.006 * h, sgn * 0.018 * h, top - 0.004 * h),
        );
        joints.insert(ear, p(head_c.x + 0.004 * h, sgn * head_r[1], head_c.z));
    }
    // Scan targets by anatomy: mid-clavicular line through the clavicle's
    // midpoint, anterior axillary line at a fraction of the chest
    // half-breadth, levels by intercostal space (ribs descend laterally).
    let mcl = 0.012 * h + 0.5 * s.clavicle_m * 0.98;
    let level = |u: f64| s.notch_x_m + s.notch_to_4th_ics_m * (u - 0.8) / 3.2;
    // The trunk alone (before limbs and breasts) gives the chest's local
    // half-breadth for the anterior axillary line.
    let trunk = Union::new(
        shapes.iter().take(4).map(|(sh, _)| *sh).collect(),
        vec![SKIN; 4],
        0.03,
    );
    let half_breadth = |x: f64| {
        let (mut lo, mut hi) = (0.0, 0.6);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if trunk.distance(&p(x, mid, 0.5 * dc)) < 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    };
    let mut target_xy = BTreeMap::new();
    for (name, u) in &s.ics {
        let left = name.ends_with('L');
        let sgn = if left { 1.0 } else { -1.0 };
        let (x, y) = if name.starts_with("T4") {
            let x = level(*u) + 0.012 * h;
            (x, sgn * s.aax_fraction * half_breadth(x))
        } else {
            (level(*u), sgn * mcl)
        };
        target_xy.insert(name.clone(), [x, y]);
    }
    let (sh, mats): (Vec<Shape>, Vec<u8>) = shapes.into_iter().unzip();
    Body {
        posture,
        surface: Union::new(sh, mats, 0.03),
        joints,
        target_xy,
    }
}

impl Body {
    /// The skin point above body-frame (x, y) and its outward normal.
    #[must_use]
    pub fn skin_above(&self, x: f64, y: f64) -> Option<(Point3<f64>, Vector3<f64>)> {
        let o = Point3::new(x, y, self.surface.bounds[1].z + 0.1);
        self.surface
            .cast(&o, &-Vector3::z(), 2.0)
            .map(|h| (h.point, h.normal))
    }

    /// Targets of this posture (front: T1, T2 and mirrors; side: T4, T4L).
    #[must_use]
    pub fn target_names(&self) -> Vec<&str> {
        self.target_xy
            .keys()
            .map(String::as_str)
            .filter(|n| (self.posture == SynthPosture::Side) == n.starts_with("T4"))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampled_subjects_respect_the_population() {
        let pop = Population::default();
        for i in 0..200 {
            let s = sample_subject(&pop, 11, i);
            assert!((1.55..=1.95).contains(&s.height_m));
            assert!((45.0..=130.0).contains(&s.mass_kg), "{}", s.mass_kg);
            assert!((s.bmi - s.mass_kg / s.height_m.powi(2)).abs() < 1e-9);
        }
        // Subject i does not depend on how many are drawn.
        assert_eq!(sample_subject(&pop, 11, 5), sample_subject(&pop, 11, 5));
        assert_ne!(sample_subject(&pop, 11, 5), sample_subject(&pop, 12, 5));
    }

    #[test]
    fn the_paper_population_is_restricted_as_the_papers_was() {
        let pop: Population = "paper"
            .parse::<PopulationPreset>()
            .expect("preset")
            .population();
        pop.validate().expect("valid");
        let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
        for i in 0..300 {
            let s = sample_subject(&pop, 7, i);
            assert_eq!(s.sex, Sex::Male, "subject {i}");
            assert!((1.68..=1.87).contains(&s.height_m), "{}", s.height_m);
            assert!((50.0..=130.0).contains(&s.mass_kg), "{}", s.mass_kg);
            assert!(s.breast == 0.0);
            lo = lo.min(s.height_m);
            hi = hi.max(s.height_m);
        }
        // The range is covered, not a corner of it.
        assert!(lo < 1.70 && hi > 1.85, "{lo}..{hi}");
        assert_eq!(
            "general"
                .parse::<PopulationPreset>()
                .map(PopulationPreset::population),
            Ok(Population::default())
        );
        assert!("census".parse::<PopulationPreset>().is_err());
    }

    #[test]
    fn joints_lie_inside_and_targets_on_the_skin() {
        let pop = Population::default();
        for i in 0..8 {
            let s = sample_subject(&pop, 3, i);
            for posture in [SynthPosture::Front, SynthPosture::Side] {
                let b = build_body(&s, posture);
                for n in ["left_shoulder", "right_shoulder", "left_hip", "right_hip"] {
                    assert!(b.surface.distance(&b.joints[n]) < 0.0, "{n} outside");
                }
                for name in b.target_names() {
                    let [x, y] = b.target_xy[name];
                    let (pt, n) = b.skin_above(x, y).unwrap_or_else(|| {
                        panic!("{name} of subject {i} {posture:?} at ({x}, {y}) misses the body")
                    });
                    assert!(b.surface.distance(&pt).abs() < 1e-4);
                    assert!(n.z > 0.2, "{name}: normal {n:?} not anterior");
                    assert!(pt.z > 0.05, "{name} on the stretcher, not the chest");
                }
            }
        }
    }
}
