//! Signed-distance primitives, their smooth union and ray casting.
//!
//! The body is a smooth union (cubic smooth-min, C²) of ellipsoids and
//! round cones (Quílez's formulations): a closed surface whose normal is
//! the normalised gradient everywhere. Rays are sphere-traced against only
//! the primitives whose inflated bounding spheres they pass through —
//! exact, because the cubic smooth-min equals the plain minimum once two
//! distances differ by more than the blend width — and refined by bisection.

use nalgebra::{Point3, Vector3};

/// One primitive, in the body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned ellipsoid (centre, semi-axes).
    Ellipsoid { c: Point3<f64>, r: Vector3<f64> },
    /// A cone with spherical caps: radius `ra` at `a`, `rb` at `b`.
    RoundCone {
        a: Point3<f64>,
        b: Point3<f64>,
        ra: f64,
        rb: f64,
    },
}

impl Shape {
    /// Signed distance (exact for round cones; a close bound for
    /// ellipsoids, exact on the surface).
    #[must_use]
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        match *self {
            Shape::Ellipsoid { c, r } => {
                let q = p - c;
                let k0 = q.component_div(&r).norm();
                let k1 = q.component_div(&r.component_mul(&r)).norm();
                if k1 < 1e-12 {
                    -r.min()
                } else {
                    k0 * (k0 - 1.0) / k1
                }
            }
            Shape::RoundCone { a, b, ra, rb } => round_cone(p, &a, &b, ra, rb),
        }
    }

    /// A sphere containing the primitive.
    #[must_use]
    pub fn bounding_sphere(&self) -> (Point3<f64>, f64) {
        match *self {
            Shape::Ellipsoid { c, r } => (c, r.max()),
            Shape::RoundCone { a, b, ra, rb } => {
                let m = Point3::from((a.coords + b.coords) / 2.0);
                (m, (b - a).norm() / 2.0 + ra.max(rb))
            }
        }
    }
}

fn round_cone(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>, r1: f64, r2: f64) -> f64 {
    let ba = b - a;
    let l2 = ba.dot(&ba);
    let rr = r1 - r2;
    let a2 = l2 - rr * rr;
    let il2 = 1.0 / l2;
    let pa = p - a;
    let y = pa.dot(&ba);
    let z = y - l2;
    let x2 = (pa * l2 - ba * y).norm_squared();
    let y2 = y * y * l2;
    let z2 = z * z * l2;
    let k = rr.signum() * rr * rr * x2;
    if z.signum() * a2 * z2 > k {
        return (x2 + z2).sqrt() * il2 - r2;
    }
    if y.signum() * a2 * y2 < k {
        return (x2 + y2).sqrt() * il2 - r1;
    }
    ((x2 * a2 * il2).sqrt() + y * rr) * il2 - r1
}

/// Cubic smooth minimum of blend width `k` (equals `min` when `|a−b| ≥ k`).
#[must_use]
pub fn smooth_min(a: f64, b: f64, k: f64) -> f64 {
    let diff = (a - b).abs();
    if diff >= k {
        return a.min(b);
    }
    let h = (k - diff) / k;
    a.min(b) - h * h * h * k / 6.0
}

/// A primitive with its distance constants precomputed.
#[derive(Debug, Clone, Copy)]
enum Prim {
    Ellipsoid {
        c: Point3<f64>,
        inv_r: Vector3<f64>,
        inv_r2: Vector3<f64>,
        r_min: f64,
    },
    Cone(Shape),
}

impl Prim {
    fn new(s: &Shape) -> Self {
        match *s {
            Shape::Ellipsoid { c, r } => Prim::Ellipsoid {
                c,
                inv_r: r.map(|x| 1.0 / x),
                inv_r2: r.map(|x| 1.0 / (x * x)),
                r_min: r.min(),
            },
            cone @ Shape::RoundCone { .. } => Prim::Cone(cone),
        }
    }

    #[inline]
    fn distance(&self, p: &Point3<f64>) -> f64 {
        match self {
            Prim::Ellipsoid {
                c,
                inv_r,
                inv_r2,
                r_min,
            } => {
                let q = p - c;
                let k0 = q.component_mul(inv_r).norm();
                let k1 = q.component_mul(inv_r2).norm();
                if k1 < 1e-12 {
                    -r_min
                } else {
                    k0 * (k0 - 1.0) / k1
                }
            }
            Prim::Cone(s) => s.distance(p),
        }
    }
}

/// A smooth union of primitives with a material tag each.
#[derive(Debug, Clone)]
pub struct Union {
    pub shapes: Vec<Shape>,
    prims: Vec<Prim>,
    /// Material index per shape (for colour).
    pub materials: Vec<u8>,
    pub blend_m: f64,
    spheres: Vec<(Point3<f64>, f64)>,
    /// Axis-aligned box around everything.
    pub bounds: [Point3<f64>; 2],
}

/// A ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub point: Point3<f64>,
    /// Outward unit normal.
    pub normal: Vector3<f64>,
    pub material: u8,
}

/// Ray/box slab test: the parameter interval inside `[lo, hi]`.
#[must_use]
pub fn ray_box(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    lo: &Point3<f64>,
    hi: &Point3<f64>,
) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-15 {
            if o[a] < lo[a] || o[a] > hi[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[a];
        let (mut ta, mut tb) = ((lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    Some((t0, t1))
}

impl Union {
    #[must_use]
    pub fn new(shapes: Vec<Shape>, materials: Vec<u8>, blend_m: f64) -> Self {
        let margin = 1.5 * blend_m;
        let spheres: Vec<(Point3<f64>, f64)> = shapes
            .iter()
            .map(|s| {
                let (c, r) = s.bounding_sphere();
                (c, r + margin)
            })
            .collect();
        let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut hi = -lo;
        for (c, r) in &spheres {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] - r);
                hi[a] = hi[a].max(c[a] + r);
            }
        }
        Self {
            prims: shapes.iter().map(Prim::new).collect(),
            shapes,
            materials,
            blend_m,
            spheres,
            bounds: [lo, hi],
        }
    }

    /// Signed distance of the whole union.
    #[must_use]
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.distance_among(p, 0..self.shapes.len())
    }

    fn distance_among(&self, p: &Point3<f64>, idx: impl Iterator<Item = usize>) -> f64 {
        let mut d = f64::INFINITY;
        for i in idx {
            let di = self.prims[i].distance(p);
            d = if d.is_infinite() {
                di
            } else {
                smooth_min(d, di, self.blend_m)
            };
        }
        d
    }

    /// Outward normal: normalised gradient (tetrahedral differences).
    #[must_use]
    pub fn normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.normal_among(p, &(0..self.shapes.len()).collect::<Vec<_>>())
    }

    fn normal_among(&self, p: &Point3<f64>, idx: &[usize]) -> Vector3<f64> {
        let e = 1e-5;
        let ks = [
            Vector3::new(1.0, -1.0, -1.0),
            Vector3::new(-1.0, -1.0, 1.0),
            Vector3::new(-1.0, 1.0, -1.0),
            Vector3::new(1.0, 1.0, 1.0),
        ];
        let g = ks.iter().fold(Vector3::zeros(), |acc, k| {
            acc + k * self.distance_among(&(p + k * e), idx.iter().copied())
        });
        let n = g.norm();
        if n > 0.0 {
            g / n
        } else {
            Vector3::z()
        }
    }

    /// First hit along `o + t·d` (`d` unit) for `t` in `(0, t_max)`.
    #[must_use]
    pub fn cast(&self, o: &Point3<f64>, d: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        self.cast_from(o, d, 0.0, t_max)
    }

    /// As [`Union::cast`], marching from `t_hint` (a lower bound of the hit
    /// from neighbouring rays). If the ray is already inside there, the hint
    /// was wrong and the full ray is cast.
    #[must_use]
    pub fn cast_from(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        t_hint: f64,
        t_max: f64,
    ) -> Option<Hit> {
        self.march(o, d, t_hint, t_max).0
    }

    /// A cast that also reports the ray's clearance when it misses: a lower
    /// bound of the distance from every point of the ray (up to `t_max`) to
    /// the surface. A ray that stays within the clearance of this one cannot
    /// hit either (the distance is 1-Lipschitz).
    #[must_use]
    pub fn cast_with_clearance(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
    ) -> (Option<Hit>, f64) {
        self.march(o, d, 0.0, t_max)
    }

    #[allow(clippy::too_many_lines)]
    fn march(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        t_hint: f64,
        t_max: f64,
    ) -> (Option<Hit>, f64) {
        // Outside every inflated sphere the union is at least this far.
        let far = 1.5 * self.blend_m - self.blend_m / 6.0;
        let Some((t_box, t_out)) = ray_box(o, d, &self.bounds[0], &self.bounds[1]) else {
            return (None, far);
        };
        let retry = || self.march(o, d, 0.0, t_max);
        let t_in = t_box.max(t_hint);
        let t_end = t_out.min(t_max);
        if t_in >= t_end {
            return if t_hint > t_box { retry() } else { (None, far) };
        }
        // Candidates: primitives whose inflated sphere the segment meets.
        let mut cand: Vec<usize> = Vec::with_capacity(self.shapes.len());
        for (i, (c, r)) in self.spheres.iter().enumerate() {
            let oc = c - o;
            let tc = oc.dot(d).clamp(t_in, t_end);
            if (o + d * tc - c).norm_squared() <= r * r {
                cand.push(i);
            }
        }
        if cand.is_empty() {
            return (None, far);
        }
        let f = |t: f64| self.distance_among(&(o + d * t), cand.iter().copied());
        let mut t = t_in;
        let mut dist = f(t);
        if dist < 0.0 {
            // Inside at the start: a wrong hint, or (without one) not a
            // camera situation.
            return if t_hint > t_box { retry() } else { (None, 0.0) };
        }
        // The clearance is only meaningful for a ray marched from its start.
        let mut clearance = if t_hint > t_box { 0.0 } else { far.min(dist) };
        // Over-relaxed sphere tracing (Keinert et al. 2014): step ω·d and
        // fall back to ω = 1 when consecutive spheres do not overlap.
        let (mut omega, mut step, mut prev_dist) = (1.4f64, 0.0f64, 0.0f64);
        let mut converged = false;
        for _ in 0..256 {
            let failed = omega > 1.0 && (dist < 0.0 || dist + prev_dist < step);
            if failed {
                t -= step;
                omega = 1.0;
                dist = f(t);
                prev_dist = 0.0;
                step = 0.0;
                continue;
            }
            if step > 0.0 {
                // Between two samples the distance is at least this.
                clearance = clearance.min(0.5 * (dist + prev_dist - step));
            }
            if dist < 5e-4 {
                converged = true;
                break;
            }
            step = dist * omega;
            prev_dist = dist;
            if t + step >= t_end {
                if omega > 1.0 {
                    omega = 1.0;
                    continue;
                }
                clearance = clearance.min(dist - (t_end - t));
                return (None, clearance.max(0.0));
            }
            t += step;
            dist = f(t);
            if dist < 0.0 && omega <= 1.0 {
                // Overshot (the ellipsoid distance is a bound only near the
                // surface): bisect between the last outside point and here.
                let (mut lo, mut hi) = (t - step, t);
                for _ in 0..14 {
                    let mid = 0.5 * (lo + hi);
                    if f(mid) > 0.0 {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                t = lo;
                dist = f(t);
                converged = true;
                break;
            }
        }
        if !converged {
            return (None, 0.0);
        }
        // Newton along the ray to the zero crossing (quadratic convergence).
        for _ in 0..6 {
            if dist.abs() < 1e-7 {
                break;
            }
            let hh = 1e-6;
            let slope = (f(t + hh) - dist) / hh;
            if slope > -1e-3 {
                break;
            }
            t -= (dist / slope).clamp(-0.005, 0.005);
            dist = f(t);
        }
        if t >= t_end || dist.abs() > 1e-3 {
            return (None, 0.0);
        }
        let p = o + d * t;
        let normal = self.normal_among(&p, &cand);
        let material = {
            let mut best = (f64::INFINITY, 0u8);
            for &i in &cand {
                let di = self.prims[i].distance(&p);
                if di < best.0 {
                    best = (di, self.materials[i]);
                }
            }
            best.1
        };
        (
            Some(Hit {
                t,
                point: p,
                normal,
                material,
            }),
            0.0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_cone_distance_by_hand() {
        let s = Shape::RoundCone {
            a: Point3::origin(),
            b: Point3::new(1.0, 0.0, 0.0),
            ra: 0.2,
            rb: 0.2,
        };
        // A capsule: 0.3 from the axis → 0.1 outside; beyond the cap.
        assert!((s.distance(&Point3::new(0.5, 0.3, 0.0)) - 0.1).abs() < 1e-12);
        assert!((s.distance(&Point3::new(1.5, 0.0, 0.0)) - 0.3).abs() < 1e-12);
        assert!((s.distance(&Point3::new(0.5, 0.0, 0.0)) + 0.2).abs() < 1e-12);
    }

    #[test]
    fn ellipsoid_surface_and_cast() {
        let e = Shape::Ellipsoid {
            c: Point3::new(0.0, 0.0, 0.0),
            r: Vector3::new(0.3, 0.2, 0.1),
        };
        assert!(e.distance(&Point3::new(0.3, 0.0, 0.0)).abs() < 1e-12);
        let u = Union::new(vec![e], vec![0], 0.02);
        let hit = u
            .cast(&Point3::new(0.1, 0.05, 1.0), &-Vector3::z(), 5.0)
            .expect("hit");
        // (x/a)² + (y/b)² + (z/c)² = 1 at the hit.
        let p = hit.point;
        let s = (p.x / 0.3).powi(2) + (p.y / 0.2).powi(2) + (p.z / 0.1).powi(2);
        assert!((s - 1.0).abs() < 1e-4, "{s}");
        // Analytic normal ∝ (x/a², y/b², z/c²).
        let n = Vector3::new(p.x / 0.09, p.y / 0.04, p.z / 0.01).normalize();
        assert!(hit.normal.dot(&n) > 0.999_99);
        assert!(u
            .cast(&Point3::new(1.0, 1.0, 1.0), &Vector3::z(), 5.0)
            .is_none());
    }

    #[test]
    fn culling_does_not_change_hits() {
        // Two far-apart spheres plus a blended pair: casting with culling
        // must equal marching the full union.
        let shapes = vec![
            Shape::Ellipsoid {
                c: Point3::new(0.0, 0.0, 0.0),
                r: Vector3::new(0.1, 0.1, 0.1),
            },
            Shape::Ellipsoid {
                c: Point3::new(0.15, 0.0, 0.0),
                r: Vector3::new(0.08, 0.08, 0.08),
            },
            Shape::Ellipsoid {
                c: Point3::new(2.0, 0.0, 0.0),
                r: Vector3::new(0.1, 0.1, 0.1),
            },
        ];
        let u = Union::new(shapes, vec![0, 0, 0], 0.05);
        for i in 0..50 {
            let x = -0.08 + 0.28 * f64::from(i) / 50.0;
            let o = Point3::new(x, 0.02, 1.0);
            let d = -Vector3::z();
            let hit = u.cast(&o, &d, 5.0).expect("hit");
            // Full-union bisection along the same ray.
            let (mut lo, mut hi) = (0.0, 1.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if u.distance(&(o + d * mid)) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            assert!((hit.t - hi).abs() < 1e-4, "x {x}: {} vs {hi}", hit.t);
        }
    }
}
