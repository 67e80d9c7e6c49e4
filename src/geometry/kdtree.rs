//! A static k-d tree over `K`-dimensional points: exact nearest neighbour
//! (ties go to the lowest point index, as `numpy.argmin` over the cloud
//! does) and k-nearest within a radius (`Open3D`'s hybrid search).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

const LEAF: usize = 8;

#[derive(Debug, Clone)]
enum Node {
    Leaf {
        lo: u32,
        hi: u32,
    },
    Split {
        dim: u8,
        value: f64,
        left: u32,
        right: u32,
    },
}

/// A balanced k-d tree built once over a point set.
#[derive(Debug, Clone)]
pub struct KdTree<const K: usize> {
    pts: Vec<[f64; K]>,
    idx: Vec<u32>,
    nodes: Vec<Node>,
}

/// A neighbour: index into the points the tree was built from, and the
/// squared distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub dist2: f64,
}

impl Eq for Neighbour {}
impl PartialOrd for Neighbour {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Neighbour {
    fn cmp(&self, other: &Self) -> Ordering {
        self.dist2
            .total_cmp(&other.dist2)
            .then(self.index.cmp(&other.index))
    }
}

fn dist2<const K: usize>(a: &[f64; K], b: &[f64; K]) -> f64 {
    let mut s = 0.0;
    for k in 0..K {
        let d = a[k] - b[k];
        s += d * d;
    }
    s
}

impl<const K: usize> KdTree<K> {
    /// Build over `pts` (non-finite points are never returned).
    #[must_use]
    pub fn new(pts: Vec<[f64; K]>) -> Self {
        let mut idx: Vec<u32> = (0..pts.len() as u32)
            .filter(|&i| pts[i as usize].iter().all(|v| v.is_finite()))
            .collect();
        let mut nodes = Vec::with_capacity(2 * idx.len() / LEAF + 1);
        let n = idx.len();
        if n > 0 {
            Self::build(&pts, &mut idx, &mut nodes, 0, n);
        }
        Self { pts, idx, nodes }
    }

    /// Number of points indexed.
    #[must_use]
    pub fn len(&self) -> usize {
        self.idx.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.idx.is_empty()
    }

    fn build(
        pts: &[[f64; K]],
        idx: &mut [u32],
        nodes: &mut Vec<Node>,
        lo: usize,
        hi: usize,
    ) -> u32 {
        let me = nodes.len() as u32;
        if hi - lo <= LEAF {
            nodes.push(Node::Leaf {
                lo: lo as u32,
                hi: hi as u32,
            });
            return me;
        }
        // Split on the widest dimension at the median.
        let mut lo_b = [f64::INFINITY; K];
        let mut hi_b = [f64::NEG_INFINITY; K];
        for &i in &idx[lo..hi] {
            for k in 0..K {
                lo_b[k] = lo_b[k].min(pts[i as usize][k]);
                hi_b[k] = hi_b[k].max(pts[i as usize][k]);
            }
        }
        let dim = (0..K)
            .max_by(|&a, &b| (hi_b[a] - lo_b[a]).total_cmp(&(hi_b[b] - lo_b[b])))
            .unwrap_or(0);
        let mid = usize::midpoint(lo, hi);
        idx[lo..hi].select_nth_unstable_by(mid - lo, |&a, &b| {
            pts[a as usize][dim].total_cmp(&pts[b as usize][dim])
        });
        let value = pts[idx[mid] as usize][dim];
        nodes.push(Node::Leaf { lo: 0, hi: 0 });
        let left = Self::build(pts, idx, nodes, lo, mid);
        let right = Self::build(pts, idx, nodes, mid, hi);
        nodes[me as usize] = Node::Split {
            dim: dim as u8,
            value,
            left,
            right,
        };
        me
    }

    /// The nearest point; ties go to the lowest index (the heap orders by
    /// distance, then index, and the search descends into equally distant
    /// cells).
    #[must_use]
    pub fn nearest(&self, q: &[f64; K]) -> Option<Neighbour> {
        self.knn_within(q, 1, f64::INFINITY).into_iter().next()
    }

    /// Up to `k` nearest points within `radius`, nearest first.
    #[must_use]
    pub fn knn_within(&self, q: &[f64; K], k: usize, radius: f64) -> Vec<Neighbour> {
        let mut heap = BinaryHeap::with_capacity(k + 1);
        if k > 0 && !self.nodes.is_empty() {
            self.knn_rec(0, q, k, radius * radius, &mut heap);
        }
        let mut v = heap.into_vec();
        v.sort();
        v
    }

    fn knn_rec(
        &self,
        node: u32,
        q: &[f64; K],
        k: usize,
        r2: f64,
        heap: &mut BinaryHeap<Neighbour>,
    ) {
        match self.nodes[node as usize] {
            Node::Leaf { lo, hi } => {
                for &i in &self.idx[lo as usize..hi as usize] {
                    let c = Neighbour {
                        index: i as usize,
                        dist2: dist2(&self.pts[i as usize], q),
                    };
                    if c.dist2 > r2 {
                        continue;
                    }
                    if heap.len() < k {
                        heap.push(c);
                    } else if heap.peek().is_some_and(|w| c < *w) {
                        heap.pop();
                        heap.push(c);
                    }
                }
            }
            Node::Split {
                dim,
                value,
                left,
                right,
            } => {
                let d = q[dim as usize] - value;
                let (near, far) = if d < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.knn_rec(near, q, k, r2, heap);
                let worst = if heap.len() < k {
                    r2
                } else {
                    heap.peek().map_or(r2, |w| w.dist2)
                };
                if d * d <= worst {
                    self.knn_rec(far, q, k, r2, heap);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator so the tests need no crate.
    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn nearest_matches_brute_force_with_ties_to_lowest_index() {
        let mut s = 7;
        // Quantised coordinates make exact ties common.
        let pts: Vec<[f64; 2]> = (0..3000)
            .map(|_| [(lcg(&mut s) * 50.0).round(), (lcg(&mut s) * 50.0).round()])
            .collect();
        let tree = KdTree::new(pts.clone());
        for _ in 0..500 {
            let q = [
                (lcg(&mut s) * 60.0 - 5.0).round() + 0.5,
                (lcg(&mut s) * 60.0 - 5.0).round(),
            ];
            let brute = pts
                .iter()
                .enumerate()
                .map(|(i, p)| Neighbour {
                    index: i,
                    dist2: dist2(p, &q),
                })
                .min()
                .expect("non-empty");
            assert_eq!(tree.nearest(&q), Some(brute));
        }
    }

    #[test]
    fn knn_within_matches_brute_force() {
        let mut s = 11;
        let pts: Vec<[f64; 3]> = (0..2000)
            .map(|_| [lcg(&mut s), lcg(&mut s), lcg(&mut s)])
            .collect();
        let tree = KdTree::new(pts.clone());
        for _ in 0..200 {
            let q = [lcg(&mut s), lcg(&mut s), lcg(&mut s)];
            let mut brute: Vec<Neighbour> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| Neighbour {
                    index: i,
                    dist2: dist2(p, &q),
                })
                .filter(|n| n.dist2 <= 0.15 * 0.15)
                .collect();
            brute.sort();
            brute.truncate(30);
            assert_eq!(tree.knn_within(&q, 30, 0.15), brute);
        }
    }

    #[test]
    fn empty_and_non_finite() {
        let t = KdTree::<2>::new(vec![]);
        assert!(t.nearest(&[0.0, 0.0]).is_none());
        let t = KdTree::new(vec![[f64::NAN, 0.0], [1.0, 1.0]]);
        assert_eq!(t.len(), 1);
        assert_eq!(t.nearest(&[0.0, 0.0]).map(|n| n.index), Some(1));
    }
}
