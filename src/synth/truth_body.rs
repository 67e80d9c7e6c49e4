//! The synthetic body a truth file describes, rebuilt for the evaluation:
//! `pleura synth` records the subject, its posture and `base_from_body` in
//! `truth.json`'s `subject`; the same (deterministic) body gives the
//! distance from any placement to the true skin.

use nalgebra::{Matrix4, Point3};
use serde::Deserialize;

use super::anatomy::{build_body, Body, Subject, SynthPosture};
use crate::geometry::transform::{inverse, transform_point};

/// A rebuilt synthetic body in the base frame.
pub struct TruthBody {
    body: Body,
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
            body_from_base,
        }))
    }

    /// Distance (m) from `p` (base frame) to the skin: the point is walked
    /// onto the zero level set along the field's gradient and the distance
    /// measured to where it lands (the field itself is only a bound away
    /// from the surface).
    #[must_use]
    pub fn skin_distance_m(&self, p: &Point3<f64>) -> f64 {
        let start = transform_point(&self.body_from_base, p);
        let mut q = start;
        for _ in 0..50 {
            let d = self.body.surface.distance(&q);
            if d.abs() < 1e-6 {
                break;
            }
            q -= self.body.surface.normal(&q) * d;
        }
        if self.body.surface.distance(&q).abs() > 1e-4 {
            // Did not converge (a saddle of the union): the field's bound.
            return self.body.surface.distance(&start).abs();
        }
        (q - start).norm()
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
