//! The synthetic body a truth file describes, rebuilt for the evaluation:
//! `pleura synth` records the subject, its posture and `base_from_body` in
//! `truth.json`'s `subject`; the same (deterministic) body gives the
//! distance from any placement to the true skin.

use std::collections::BTreeMap;

use nalgebra::{Matrix4, Point3, Vector3};
use serde::Deserialize;

use super::anatomy::{build_body, oracle_subject, Body, Subject, SynthPosture};
use crate::geometry::transform::{inverse, transform_point, transform_vector};

/// A rebuilt synthetic body in the base frame.
pub struct TruthBody {
    body: Body,
    subject: Subject,
    base_from_body: Matrix4<f64>,
    body_from_base: Matrix4<f64>,
}

#[derive(Deserialize)]
struct Record {
    generator: String,
    posture: SynthPosture,
    subject: Subject,
    base_from_body: [[f64; 4]; 4],
}

impl TruthBody {
    /// The body `truth.json`'s `subject` describes: `None` when another
    /// generator (or an annotator) wrote it; an error when `pleura synth`
    /// did and the record does not rebuild.
    pub fn from_truth(subject: &serde_json::Value) -> Result<Option<Self>, String> {
        if subject.get("generator").and_then(|g| g.as_str()) != Some("pleura synth") {
            return Ok(None);
        }
        let r: Record = serde_json::from_value(subject.clone())
            .map_err(|e| format!("truth.json subject (pleura synth): {e}"))?;
        debug_assert_eq!(r.generator, "pleura synth");
        let base_from_body = pleura_camera::format::matrix4(&r.base_from_body);
        let body_from_base = inverse(&base_from_body)
            .ok_or("truth.json subject: base_from_body is not invertible")?;
        Ok(Some(Self {
            body: build_body(&r.subject, r.posture),
            subject: r.subject,
            base_from_body,
            body_from_base,
        }))
    }

    /// `p` (base frame) walked onto the zero level set along the field's
    /// gradient, in the body frame; `None` where the walk does not converge.
    fn onto_skin(&self, p: &Point3<f64>) -> Option<Point3<f64>> {
        let mut q = transform_point(&self.body_from_base, p);
        for _ in 0..50 {
            let d = self.body.surface.distance(&q);
            if d.abs() < 1e-6 {
                break;
            }
            q -= self.body.surface.normal(&q) * d;
        }
        (self.body.surface.distance(&q).abs() <= 1e-4).then_some(q)
    }

    /// The true skin's outward normal (base frame) at the skin point
    /// nearest `p`: what a perfect normal estimate would give at a
    /// placement.
    #[must_use]
    pub fn skin_normal_in_base(&self, p: &Point3<f64>) -> Option<Vector3<f64>> {
        let q = self.onto_skin(p)?;
        Some(transform_vector(&self.base_from_body, &self.body.surface.normal(&q)).normalize())
    }

    /// Where an oracle predictor places each target of this posture (base
    /// frame, point and outward normal): it knows every measurement of the
    /// subject and the body's pose but not the per-side intercostal draws
    /// (`anatomy::oracle_subject`), and puts the target on the true skin
    /// above its planar position exactly as the generator puts the truth.
    #[must_use]
    pub fn oracle_targets(&self) -> BTreeMap<String, (Point3<f64>, Vector3<f64>)> {
        self.targets_of(&oracle_subject(&self.subject))
    }

    /// `subject`'s targets (its planar positions) on this body's skin.
    fn targets_of(&self, subject: &Subject) -> BTreeMap<String, (Point3<f64>, Vector3<f64>)> {
        let oracle = build_body(subject, self.body.posture);
        let mut out = BTreeMap::new();
        for name in oracle.target_names() {
            let [x, y] = oracle.target_xy[name];
            // The oracle's planar position on the true body's skin.
            if let Some((pt, n)) = self.body.skin_above(x, y) {
                out.insert(
                    name.to_owned(),
                    (
                        transform_point(&self.base_from_body, &pt),
                        transform_vector(&self.base_from_body, &n).normalize(),
                    ),
                );
            }
        }
        out
    }

    /// Whether `p` (base frame) lies inside the body (its field is
    /// negative there).
    #[must_use]
    pub fn inside(&self, p: &Point3<f64>) -> bool {
        self.body
            .surface
            .distance(&transform_point(&self.body_from_base, p))
            < 0.0
    }

    /// Distance (m) from `p` (base frame) to the skin: the point is walked
    /// onto the zero level set along the field's gradient and the distance
    /// measured to where it lands (the field itself is only a bound away
    /// from the surface).
    #[must_use]
    pub fn skin_distance_m(&self, p: &Point3<f64>) -> f64 {
        let start = transform_point(&self.body_from_base, p);
        match self.onto_skin(p) {
            Some(q) => (q - start).norm(),
            // Did not converge (a saddle of the union): the field's bound.
            None => self.body.surface.distance(&start).abs(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{render_subject, SynthConfig};

    #[test]
    fn the_truth_targets_lie_on_the_rebuilt_skin_and_offsets_measure_true() {
        let cfg = SynthConfig {
            render_color: false,
            ..SynthConfig::default()
        };
        for posture in [SynthPosture::Front, SynthPosture::Side] {
            let sc = render_subject(&cfg, 5, 0, posture);
            let truth = sc.capture.truth.expect("truth");
            let body = TruthBody::from_truth(&truth.subject)
                .expect("rebuilds")
                .expect("synthetic");
            for (name, t) in &truth.targets {
                let p = Point3::from(t.position_in_base);
                let n = nalgebra::Vector3::from(t.normal_in_base).normalize();
                // Independent of the renderer's own skin look-up: the
                // recorded point and normal, moved along the normal.
                let d0 = body.skin_distance_m(&p);
                assert!(d0 < 5e-4, "{posture:?} {name}: {:.2} mm", d0 * 1e3);
                for off in [0.005, 0.02, 0.05] {
                    let d = body.skin_distance_m(&(p + n * off));
                    assert!(
                        (d - off).abs() < 0.1 * off + 5e-4,
                        "{posture:?} {name}: {:.1} mm off the skin measured {:.1}",
                        off * 1e3,
                        d * 1e3
                    );
                }
            }
        }
    }

    /// The oracle differs from the truth only by the intercostal draw: with
    /// the draws at their middles it places every target exactly on the
    /// truth; otherwise its error runs along the body (x) by the draw's
    /// distance from the middle times the space's height, and its normals
    /// are the true skin's.
    #[test]
    fn the_oracle_misses_the_truth_by_the_intercostal_draw_alone() {
        let cfg = SynthConfig {
            render_color: false,
            ..SynthConfig::default()
        };
        for posture in [SynthPosture::Front, SynthPosture::Side] {
            let sc = render_subject(&cfg, 9, 2, posture);
            let truth = sc.capture.truth.expect("truth");
            let body = TruthBody::from_truth(&truth.subject)
                .expect("rebuilds")
                .expect("synthetic");
            let oracle = body.oracle_targets();
            assert_eq!(
                oracle.keys().collect::<Vec<_>>(),
                truth.targets.keys().collect::<Vec<_>>()
            );
            let s = body.subject.clone();
            let space = s.notch_to_4th_ics_m / 3.2;
            for (name, (p, n)) in &oracle {
                let t = &truth.targets[name];
                let tp = Point3::from(t.position_in_base);
                let (lo, hi) = crate::synth::anatomy::ICS_RANGES
                    .iter()
                    .find(|r| r.0 == name)
                    .map(|r| (r.1, r.2))
                    .expect("range");
                let along = (s.ics[name] - 0.5 * (lo + hi)).abs() * space;
                let err = (p - tp).norm();
                // Along the body by the draw (plus the skin's slope in z;
                // T4's axillary line follows the breadth at its level).
                assert!(err >= 0.9 * along - 1e-4, "{name}: {err} < {along}");
                assert!(err <= 1.6 * along + 2e-3, "{name}: {err} ≫ {along}");
                let tn = body.skin_normal_in_base(p).expect("on the skin");
                assert!(
                    tn.dot(n) > 1.0 - 1e-6,
                    "{name}: oracle normal is not the skin's"
                );
            }
            // The same placement with the subject's own draws is the
            // generator's truth, to the bit of its arithmetic: only the
            // draws separate the oracle from the truth.
            for (name, (p, n)) in body.targets_of(&s) {
                let t = &truth.targets[&name];
                assert!(
                    (p - Point3::from(t.position_in_base)).norm() < 1e-12,
                    "{name}"
                );
                let tn = Vector3::from(t.normal_in_base).normalize();
                assert!((n - tn).norm() < 1e-12, "{name}");
            }
        }
    }

    #[test]
    fn other_generators_have_no_body_and_a_broken_record_is_an_error() {
        assert!(TruthBody::from_truth(&serde_json::json!({"id": "p1"}))
            .expect("ok")
            .is_none());
        assert!(TruthBody::from_truth(&serde_json::Value::Null)
            .expect("ok")
            .is_none());
        let e = TruthBody::from_truth(&serde_json::json!({"generator": "pleura synth"}))
            .err()
            .expect("error");
        assert!(e.contains("truth.json subject"), "{e}");
    }
}
