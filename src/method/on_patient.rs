//! Targets on the patient, or refused: each view's depth is segmented
//! ([`crate::pose::person`]: the support plane, the largest connected
//! surface standing on it, its silhouette) and a target's surface point is
//! checked in every view whose depth sees it:
//!
//! - no seeing view may put it on the support (the stretcher): below the
//!   segmentation's subject height above the support plane;
//! - at least one seeing view must put it on the subject's surface;
//! - where it is on the subject, the best view must put it at least
//!   `min_silhouette_margin_m` inside the silhouette (the surface at the
//!   body's edge is where the look-up flips between body and stretcher).
//!
//! A point that views have in their images but no view's depth sees was
//! interpolated by the fusion, not observed: refused too.

use nalgebra::{Matrix4, Point3};
use serde::Serialize;

use super::refusal::TargetRefusal;
use crate::geometry::transform::transform_point;
use crate::pose::person::{segment_person_by, DepthBoxOptions, PersonSegmentation};
use crate::scene::{Scene, SceneView};

/// Each view's segmentation, made once per scene.
#[derive(Debug, Clone)]
pub struct PatientViews {
    /// Per view (scene order): its name, its segmentation (or why there is
    /// none) and the depth camera's pose inverse (depth from base).
    views: Vec<(String, Result<PersonSegmentation, String>, Matrix4<f64>)>,
    /// Segmentation settings (their subject height is the support test's).
    opts: DepthBoxOptions,
}

/// What one view says about a target's surface point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewEvidence {
    pub view: String,
    /// The view's depth sees the point.
    pub sees: bool,
    /// On the subject's connected surface.
    pub on_patient: bool,
    /// Distance inside the silhouette (m; none when the point is off it
    /// or the silhouette is out of view).
    pub silhouette_margin_m: Option<f64>,
    /// Height above the support plane (m).
    pub height_above_support_m: f64,
}

/// Depth tolerance (m) for a view to see a point (the surface is fused
/// from these samples; the D415's noise at 1 m is a few mm).
const SEES_TOL_M: f64 = 0.02;

impl PatientViews {
    /// Segment every view's depth (views without depth, or where no
    /// subject is found, carry the reason).
    #[must_use]
    pub fn segment(scene: &Scene, base_from_depth: &[Matrix4<f64>]) -> Self {
        let opts = DepthBoxOptions::for_patient();
        // Each view on its own thread (they share nothing).
        let views = std::thread::scope(|s| {
            let handles: Vec<_> = scene
                .views
                .iter()
                .zip(base_from_depth)
                .map(|(v, pose)| {
                    std::thread::Builder::new()
                        .name("segment".into())
                        .spawn_scoped(s, move || Self::segment_view(v, pose, &opts))
                        .expect("spawning a scoped thread")
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a segmentation thread panicked"))
                .collect()
        });
        Self { views, opts }
    }

    /// One view's segmentation (or why there is none) and its depth
    /// camera's pose inverse.
    fn segment_view(
        v: &SceneView,
        pose: &Matrix4<f64>,
        opts: &DepthBoxOptions,
    ) -> (String, Result<PersonSegmentation, String>, Matrix4<f64>) {
        let n = (v.depth_camera.width as usize) * (v.depth_camera.height as usize);
        let depth_from_base = pose.try_inverse().unwrap_or_else(Matrix4::identity);
        let seg = if v.depth_raw.len() == n {
            // Metres as f32, read only where the segmentation samples.
            let metres = |i: usize| (f64::from(v.depth_raw[i]) * v.depth_scale_m) as f32;
            segment_person_by(n, metres, &v.depth_camera, opts).map_err(|e| e.to_string())
        } else {
            Err("no depth image".to_owned())
        };
        (v.name.clone(), seg, depth_from_base)
    }

    /// Every segmented view's samples of the subject in the base frame,
    /// each with its distance to its view's silhouette in cells
    /// ([`PersonSegmentation::subject_samples`]).
    #[must_use]
    pub fn subject_samples(&self, scene: &Scene) -> Vec<(Point3<f64>, f32)> {
        let mut out = Vec::new();
        for ((_, seg, depth_from_base), v) in self.views.iter().zip(&scene.views) {
            let (Ok(seg), Some(base_from_depth)) = (seg, depth_from_base.try_inverse()) else {
                continue;
            };
            out.extend(
                seg.subject_samples(&v.depth_camera)
                    .map(|(p, e)| (transform_point(&base_from_depth, &p), e)),
            );
        }
        out
    }

    /// Of `views`, those whose patient was not segmented.
    #[must_use]
    pub fn unsegmented(&self, views: &[String]) -> Vec<String> {
        self.views
            .iter()
            .filter(|(n, s, _)| s.is_err() && views.contains(n))
            .map(|(n, _, _)| n.clone())
            .collect()
    }

    /// Why a view has no segmentation, for the report.
    #[must_use]
    pub fn failures(&self) -> Vec<String> {
        self.views
            .iter()
            .filter_map(|(n, s, _)| {
                s.as_ref()
                    .err()
                    .map(|e| format!("{n}: the patient is not segmented ({e}): targets this view places are refused"))
            })
            .collect()
    }

    /// Every segmented view's evidence about `p` (base frame).
    #[must_use]
    pub fn evidence(&self, p: &Point3<f64>, scene: &Scene) -> Vec<ViewEvidence> {
        let mut out = Vec::new();
        for ((name, seg, depth_from_base), v) in self.views.iter().zip(&scene.views) {
            let Ok(seg) = seg else { continue };
            let q = transform_point(depth_from_base, p);
            if q.z <= 0.0 {
                continue;
            }
            let Some(px) = v.depth_camera.project(&q) else {
                continue;
            };
            let Some(at) = seg.judge(px.x, px.y, q.z, SEES_TOL_M) else {
                continue;
            };
            let m_per_px = q.z / v.depth_camera.fx;
            out.push(ViewEvidence {
                view: name.clone(),
                sees: at.sees,
                on_patient: at.on_subject,
                silhouette_margin_m: (at.on_subject && at.edge_px.is_finite())
                    .then_some(at.edge_px * m_per_px),
                height_above_support_m: seg.height_above_support_m(&q),
            });
        }
        out
    }

    /// The refusals the evidence calls for (see the module).
    #[must_use]
    pub fn judge(&self, evidence: &[ViewEvidence], min_margin_m: f64) -> Vec<TargetRefusal> {
        let seeing: Vec<&ViewEvidence> = evidence.iter().filter(|e| e.sees).collect();
        if seeing.is_empty() {
            if evidence.is_empty() {
                // No segmented view has the point in its image.
                return Vec::new();
            }
            return vec![TargetRefusal::Unobserved {
                views: evidence.iter().map(|e| e.view.clone()).collect(),
            }];
        }
        if let Some(e) = seeing
            .iter()
            .find(|e| e.height_above_support_m < self.opts.min_height_m)
        {
            return vec![TargetRefusal::OnSupport {
                view: e.view.clone(),
                height_m: e.height_above_support_m,
                limit_m: self.opts.min_height_m,
            }];
        }
        let on: Vec<&&ViewEvidence> = seeing.iter().filter(|e| e.on_patient).collect();
        if on.is_empty() {
            return vec![TargetRefusal::OffPatient {
                views: seeing.iter().map(|e| e.view.clone()).collect(),
            }];
        }
        let best = on
            .iter()
            .map(|e| e.silhouette_margin_m.unwrap_or(f64::INFINITY))
            .fold(f64::NEG_INFINITY, f64::max);
        if best < min_margin_m {
            return vec![TargetRefusal::AtSilhouetteEdge {
                margin_m: best,
                limit_m: min_margin_m,
            }];
        }
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(view: &str, sees: bool, on: bool, margin: Option<f64>, h: f64) -> ViewEvidence {
        ViewEvidence {
            view: view.into(),
            sees,
            on_patient: on,
            silhouette_margin_m: margin,
            height_above_support_m: h,
        }
    }

    fn judge(e: &[ViewEvidence]) -> Vec<TargetRefusal> {
        PatientViews {
            views: Vec::new(),
            opts: DepthBoxOptions::for_patient(),
        }
        .judge(e, 0.01)
    }

    #[test]
    fn the_rules_in_order() {
        // Seen on the patient, well inside: accepted.
        assert!(judge(&[ev("a", true, true, Some(0.05), 0.2)]).is_empty());
        // A view that does not see the point has no say.
        assert!(judge(&[
            ev("a", true, true, Some(0.05), 0.2),
            ev("b", false, false, None, 0.0)
        ])
        .is_empty());
        // In view but nothing sees it: interpolated, not observed.
        assert!(matches!(
            judge(&[ev("a", false, false, None, 0.0)])[..],
            [TargetRefusal::Unobserved { ref views }] if views == &["a".to_owned()]
        ));
        // No segmented view has it in its image: not judged here.
        assert!(judge(&[]).is_empty());
        // On the stretcher in one seeing view.
        assert!(matches!(
            judge(&[
                ev("a", true, true, Some(0.05), 0.2),
                ev("b", true, false, None, 0.01)
            ])[..],
            [TargetRefusal::OnSupport { ref view, .. }] if view == "b"
        ));
        // Above the support but off the subject's surface in every view.
        assert!(matches!(
            judge(&[ev("a", true, false, None, 0.2)])[..],
            [TargetRefusal::OffPatient { .. }]
        ));
        // At the silhouette in every view; the best view decides.
        assert!(matches!(
            judge(&[
                ev("a", true, true, Some(0.004), 0.2),
                ev("b", true, true, Some(0.007), 0.2)
            ])[..],
            [TargetRefusal::AtSilhouetteEdge { margin_m, .. }] if (margin_m - 0.007).abs() < 1e-12
        ));
        assert!(judge(&[
            ev("a", true, true, Some(0.004), 0.2),
            ev("b", true, true, Some(0.02), 0.2)
        ])
        .is_empty());
        // No silhouette in view: inside.
        assert!(judge(&[ev("a", true, true, None, 0.2)]).is_empty());
    }
}
