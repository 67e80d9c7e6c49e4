//! Point-cloud operations: voxel down-sampling, PCA normals, orientation.

use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};

use super::kdtree::KdTree;
use super::tsdf::BlockHasher;

/// Where the down-sampling grid is anchored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GridAnchor {
    /// `Open3D` `voxel_down_sample`: the cloud's min bound − half a voxel. The
    /// grid then moves with whatever the cloud contains (the whole room).
    MinBound,
    /// A fixed lattice at integer multiples of the voxel size in the base
    /// frame: the same voxels whatever the extent of the cloud, so a region
    /// of interest down-samples exactly like the full scene.
    Lattice,
}

/// Average the points falling into each voxel. Output order is by voxel
/// index (deterministic).
#[must_use]
pub fn voxel_down_sample(
    points: &[Point3<f64>],
    voxel_m: f64,
    anchor: GridAnchor,
) -> Vec<Point3<f64>> {
    if points.is_empty() {
        return Vec::new();
    }
    let origin = match anchor {
        GridAnchor::MinBound => {
            let mut m = Vector3::repeat(f64::INFINITY);
            for p in points {
                m = m.inf(&p.coords);
            }
            m - Vector3::repeat(voxel_m * 0.5)
        }
        GridAnchor::Lattice => Vector3::zeros(),
    };
    // Any hash gives the same cells (they are sorted below).
    let mut acc: HashMap<[i64; 3], (Vector3<f64>, u32), BuildHasherDefault<BlockHasher>> =
        HashMap::with_capacity_and_hasher(points.len() / 16 + 1, BuildHasherDefault::default());
    for p in points {
        let r = (p.coords - origin) / voxel_m;
        let key = [r.x.floor() as i64, r.y.floor() as i64, r.z.floor() as i64];
        let e = acc.entry(key).or_insert((Vector3::zeros(), 0));
        e.0 += p.coords;
        e.1 += 1;
    }
    let mut cells: Vec<([i64; 3], Vector3<f64>, u32)> =
        acc.into_iter().map(|(k, (s, n))| (k, s, n)).collect();
    cells.sort_unstable_by_key(|c| c.0);
    cells
        .into_iter()
        .map(|(_, s, n)| Point3::from(s / f64::from(n)))
        .collect()
}

/// Unit normal of the best-fit plane (eigenvector of the smallest
/// eigenvalue of the neighbourhood covariance); `None` for fewer than 3
/// points or a degenerate neighbourhood.
#[must_use]
pub fn pca_normal(points: &[Point3<f64>]) -> Option<Vector3<f64>> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let mean = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    cov /= n;
    if cov.amax() == 0.0 || !cov.iter().all(|v| v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(cov);
    let imin = super::argmin(eig.eigenvalues.iter())?;
    let v = eig.eigenvectors.column(imin).into_owned();
    let norm = v.norm();
    (norm > 0.0).then(|| v / norm)
}

/// How a neighbourhood becomes a normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalFit {
    /// Best-fit plane (`Open3D`, the reference). On a curved surface sampled
    /// unevenly (a 1 cm lattice cutting a chest) the plane tilts by about 1°
    /// towards the denser side.
    Plane,
    /// Best-fit quadric height field in the plane's frame, differentiated
    /// at the query point (an osculating jet, Cazals & Pouget 2005): the
    /// curvature no longer biases the normal.
    Quadric,
}

/// A local second-order surface `h = a + b·x + c·y + d·x² + e·xy + f·y²`
/// in a frame centred on `origin` with axes `u`, `v` (tangent) and `n`
/// (the neighbourhood's plane normal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalQuadric {
    pub origin: Point3<f64>,
    pub u: Vector3<f64>,
    pub v: Vector3<f64>,
    pub n: Vector3<f64>,
    pub coef: [f64; 6],
}

impl LocalQuadric {
    /// Least-squares fit to `neighbours` around `origin` (an osculating
    /// jet, Cazals & Pouget 2005). `None` for fewer than 6 points or a
    /// singular fit (points on a line).
    #[must_use]
    pub fn fit(origin: &Point3<f64>, neighbours: &[Point3<f64>]) -> Option<Self> {
        if neighbours.len() < 6 {
            return None;
        }
        let n = pca_normal(neighbours)?;
        let helper = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let u = n.cross(&helper).normalize();
        let v = n.cross(&u);
        let mut ata = nalgebra::Matrix6::<f64>::zeros();
        let mut atb = nalgebra::Vector6::<f64>::zeros();
        for q in neighbours {
            let d = q - origin;
            let (x, y, h) = (d.dot(&u), d.dot(&v), d.dot(&n));
            let row = nalgebra::Vector6::new(1.0, x, y, x * x, x * y, y * y);
            ata += row * row.transpose();
            atb += row * h;
        }
        let sol = ata.cholesky()?.solve(&atb);
        let coef = [sol[0], sol[1], sol[2], sol[3], sol[4], sol[5]];
        coef.iter().all(|c| c.is_finite()).then_some(Self {
            origin: *origin,
            u,
            v,
            n,
            coef,
        })
    }

    fn local(&self, p: &Point3<f64>) -> (f64, f64, f64) {
        let d = p - self.origin;
        (d.dot(&self.u), d.dot(&self.v), d.dot(&self.n))
    }

    fn height(&self, x: f64, y: f64) -> f64 {
        let [a, b, c, d, e, f] = self.coef;
        a + b * x + c * y + d * x * x + e * x * y + f * y * y
    }

    /// Unit normal of the fitted surface above local (x, y), on the side of `n`.
    #[must_use]
    pub fn normal_at(&self, p: &Point3<f64>) -> Vector3<f64> {
        let (x, y, _) = self.local(p);
        let [_, b, c, d, e, f] = self.coef;
        let (hx, hy) = (b + 2.0 * d * x + e * y, c + e * x + 2.0 * f * y);
        (self.n - self.u * hx - self.v * hy).normalize()
    }

    /// Where the vertical line through base (x, y) meets the fitted
    /// surface, by Newton's method from `z0`; `None` if the surface is
    /// (nearly) vertical there or the iteration does not settle.
    #[must_use]
    pub fn on_vertical(&self, x: f64, y: f64, z0: f64) -> Option<Point3<f64>> {
        let mut z = z0;
        for _ in 0..8 {
            let p = Point3::new(x, y, z);
            let (lx, ly, lh) = self.local(&p);
            let g = lh - self.height(lx, ly);
            let [_, b, c, d, e, f] = self.coef;
            let (hx, hy) = (b + 2.0 * d * lx + e * ly, c + e * lx + 2.0 * f * ly);
            let dg = self.n.z - hx * self.u.z - hy * self.v.z;
            if dg.abs() < 0.2 {
                return None;
            }
            let step = g / dg;
            z -= step;
            if step.abs() < 1e-9 {
                return Some(Point3::new(x, y, z));
            }
        }
        None
    }
}

/// Normal at `p` from a [`LocalQuadric`] fit of its neighbours, falling
/// back to the plane fit where the quadric is singular.
#[must_use]
pub fn quadric_normal(p: &Point3<f64>, neighbours: &[Point3<f64>]) -> Option<Vector3<f64>> {
    match LocalQuadric::fit(p, neighbours) {
        Some(q) => Some(q.normal_at(p)),
        None => pca_normal(neighbours),
    }
}

/// A 3-D k-d tree over a cloud, for normals and local fits.
#[must_use]
pub fn point_tree(points: &[Point3<f64>]) -> KdTree<3> {
    KdTree::new(points.iter().map(|p| [p.x, p.y, p.z]).collect())
}

/// The `max_nn` nearest points of `points` (indexed by `tree`) within `radius_m` of `q`.
#[must_use]
pub fn neighbourhood(
    points: &[Point3<f64>],
    tree: &KdTree<3>,
    q: &Point3<f64>,
    max_nn: usize,
    radius_m: f64,
) -> Vec<Point3<f64>> {
    tree.knn_within(&[q.x, q.y, q.z], max_nn, radius_m)
        .iter()
        .map(|n| points[n.index])
        .collect()
}

/// PCA normals over the `max_nn` nearest neighbours within `radius_m`
/// (`Open3D` `KDTreeSearchParamHybrid`). Unoriented: the sign is whatever
/// the eigen-solver returns; orient them afterwards. Points whose
/// neighbourhood is degenerate get `None`.
#[must_use]
pub fn estimate_normals(
    points: &[Point3<f64>],
    tree: &KdTree<3>,
    radius_m: f64,
    max_nn: usize,
    fit: NormalFit,
    threads: usize,
) -> Vec<Option<Vector3<f64>>> {
    let threads = threads.max(1);
    let chunk = points.len().div_ceil(threads).max(1);
    let mut out = Vec::with_capacity(points.len());
    std::thread::scope(|s| {
        let handles: Vec<_> = points
            .chunks(chunk)
            .map(|part| {
                std::thread::Builder::new()
                    .name("normals".into())
                    .spawn_scoped(s, move || {
                        part.iter()
                            .map(|p| {
                                let buf = neighbourhood(points, tree, p, max_nn, radius_m);
                                match fit {
                                    NormalFit::Plane => pca_normal(&buf),
                                    NormalFit::Quadric => quadric_normal(p, &buf),
                                }
                            })
                            .collect::<Vec<_>>()
                    })
                    .expect("spawning a scoped thread")
            })
            .collect();
        for h in handles {
            out.extend(h.join().unwrap_or_default());
        }
    });
    out
}

/// Flip `n` so that it points towards the nearest of `viewpoints` from `p`.
#[must_use]
pub fn orient_towards_nearest(
    p: &Point3<f64>,
    n: &Vector3<f64>,
    viewpoints: &[Point3<f64>],
) -> Vector3<f64> {
    let Some(v) = viewpoints
        .iter()
        .min_by(|a, b| (*a - p).norm_squared().total_cmp(&(*b - p).norm_squared()))
    else {
        return *n;
    };
    if n.dot(&(v - p)) < 0.0 {
        -n
    } else {
        *n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn down_sample_averages_per_voxel() {
        let pts = vec![
            Point3::new(0.001, 0.001, 0.001),
            Point3::new(0.003, 0.005, 0.007),
            Point3::new(0.015, 0.0, 0.0),
        ];
        let out = voxel_down_sample(&pts, 0.01, GridAnchor::Lattice);
        assert_eq!(out.len(), 2);
        assert!((out[0] - Point3::new(0.002, 0.003, 0.004)).norm() < 1e-15);
    }

    #[test]
    fn min_bound_anchor_follows_the_cloud() {
        // Open3D semantics: the first point sits half a voxel inside its cell.
        let pts = vec![Point3::new(0.004, 0.0, 0.0), Point3::new(0.0085, 0.0, 0.0)];
        assert_eq!(voxel_down_sample(&pts, 0.01, GridAnchor::MinBound).len(), 1);
        assert_eq!(voxel_down_sample(&pts, 0.01, GridAnchor::Lattice).len(), 1);
        let pts = vec![Point3::new(0.004, 0.0, 0.0), Point3::new(0.0095, 0.0, 0.0)];
        assert_eq!(voxel_down_sample(&pts, 0.01, GridAnchor::MinBound).len(), 2);
    }

    #[test]
    fn normals_of_a_tilted_plane() {
        let n = Vector3::new(0.3, -0.2, 1.0).normalize();
        let (u, v) = (Vector3::new(1.0, 0.0, -0.3), Vector3::new(0.0, 1.0, 0.2));
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                pts.push(Point3::from(
                    u * (f64::from(i) * 0.01) + v * (f64::from(j) * 0.01),
                ));
            }
        }
        let normals = estimate_normals(&pts, &point_tree(&pts), 0.1, 30, NormalFit::Plane, 2);
        for (p, m) in pts.iter().zip(&normals) {
            let m = orient_towards_nearest(p, &m.expect("planar"), &[Point3::new(0.0, 0.0, 5.0)]);
            assert!(m.dot(&n) > (1.0f64).to_radians().cos(), "{m} vs {n}");
        }
    }

    #[test]
    fn degenerate_neighbourhoods_have_no_normal() {
        assert!(pca_normal(&[Point3::origin(), Point3::new(1.0, 0.0, 0.0)]).is_none());
        assert!(pca_normal(&[Point3::origin(); 5]).is_none());
    }
}
