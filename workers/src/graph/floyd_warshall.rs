//! All-pairs shortest paths by Floyd–Warshall on a dense row-major `f32` matrix: blocked over the
//! intermediate node k (a block of K rows is finished first, then every other row is relaxed by the
//! whole block while those K rows stay in cache), with rows relaxed in parallel over rayon and the
//! inner loop compiled for AVX2 when the CPU has it (checked at run time; plain SIMD otherwise).
//!
//! Missing edges are `f32::INFINITY`; the diagonal is 0. Weights must be non-negative (distances).

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Intermediate nodes per block: 64 rows of a 1000-node matrix are 256 KB, inside a core's L2.
const BLOCK: usize = 64;

/// A square matrix of pairwise distances, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct DistanceMatrix {
    n: usize,
    d: Vec<f32>,
}

impl DistanceMatrix {
    /// Wraps row-major edge weights of `n` nodes (`f32::INFINITY` = no edge). The diagonal is set
    /// to 0. Fails if the size is not n² or a weight is negative or NaN.
    pub fn from_weights(n: usize, weights: Vec<f32>) -> Result<Self> {
        if weights.len() != n * n {
            return Err(Error::Shape(format!(
                "{} weights do not make a {n} × {n} matrix",
                weights.len()
            )));
        }
        if let Some(i) = weights.iter().position(|w| w.is_nan() || *w < 0.0) {
            return Err(Error::Shape(format!(
                "weight ({}, {}) = {} is not a distance ≥ 0",
                i / n,
                i % n,
                weights[i]
            )));
        }
        let mut d = weights;
        for i in 0..n {
            d[i * n + i] = 0.0;
        }
        Ok(Self { n, d })
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True for an empty graph.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The distance from `i` to `j`.
    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.d[i * self.n + j]
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.d[i * self.n..(i + 1) * self.n]
    }

    /// The matrix, row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.d
    }

    /// Replaces the weights by shortest-path distances, in place.
    pub fn floyd_warshall(&mut self) {
        let n = self.n;
        for k0 in (0..n).step_by(BLOCK) {
            let k1 = (k0 + BLOCK).min(n);
            // 1. The block's own rows, through the block's nodes, in order (plain Floyd–Warshall
            //    restricted to rows k0..k1).
            for k in k0..k1 {
                let row_k = self.d[k * n..(k + 1) * n].to_vec();
                for i in k0..k1 {
                    let a = self.d[i * n + k];
                    relax(&mut self.d[i * n..(i + 1) * n], a, &row_k);
                }
            }
            // 2. Every other row, through all of the block's (now final) rows.
            let (before, rest) = self.d.split_at_mut(k0 * n);
            let (block, after) = rest.split_at_mut((k1 - k0) * n);
            let block: &[f32] = block;
            let relax_rows = |rows: &mut [f32]| {
                rows.par_chunks_mut(n).for_each(|row| {
                    for (k, row_k) in (k0..k1).zip(block.chunks_exact(n)) {
                        relax(row, row[k], row_k);
                    }
                })
            };
            rayon::join(|| relax_rows(before), || relax_rows(after));
        }
    }
}

/// `row[j] = min(row[j], a + row_k[j])` for every j; nothing to do when `a` is infinite.
#[inline]
fn relax(row: &mut [f32], a: f32, row_k: &[f32]) {
    if a == f32::INFINITY {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { relax_avx2(row, a, row_k) };
            return;
        }
    }
    relax_portable(row, a, row_k);
}

#[inline(always)]
fn relax_portable(row: &mut [f32], a: f32, row_k: &[f32]) {
    for (x, &y) in row.iter_mut().zip(row_k) {
        let c = a + y;
        *x = if c < *x { c } else { *x };
    }
}

/// The same loop, compiled with AVX2 (8 lanes).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn relax_avx2(row: &mut [f32], a: f32, row_k: &[f32]) {
    relax_portable(row, a, row_k);
}

/// The shortest path from `from` to `to` as node indices (both included), reconstructed from the
/// original edge `weights` and the solved `dist`: each hop goes to a neighbour m with
/// w(i, m) + D(m, to) = D(i, to). `None` when `to` is unreachable.
pub fn shortest_path(
    weights: &DistanceMatrix,
    dist: &DistanceMatrix,
    from: usize,
    to: usize,
) -> Option<Vec<usize>> {
    let n = dist.len();
    if from >= n || to >= n || dist.get(from, to) == f32::INFINITY {
        return None;
    }
    let mut path = vec![from];
    let mut i = from;
    while i != to {
        let target = dist.get(i, to);
        // The neighbour whose edge plus remaining distance is smallest (ties: lowest index).
        let (next, best) = (0..n)
            .filter(|&m| m != i && weights.get(i, m) < f32::INFINITY)
            .map(|m| (m, weights.get(i, m) + dist.get(m, to)))
            .fold((usize::MAX, f32::INFINITY), |acc, c| if c.1 < acc.1 { c } else { acc });
        // Rounding: accept the best neighbour if it is within a relative 1e-5 of the target.
        if next == usize::MAX || best > target * (1.0 + 1e-5) + 1e-6 || path.len() > n {
            return None;
        }
        path.push(next);
        i = next;
    }
    Some(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Dijkstra from one source on the dense weights, O(n²).
    fn dijkstra(w: &DistanceMatrix, s: usize) -> Vec<f32> {
        let n = w.len();
        let mut dist = vec![f32::INFINITY; n];
        let mut done = vec![false; n];
        dist[s] = 0.0;
        for _ in 0..n {
            let Some(u) = (0..n)
                .filter(|&u| !done[u] && dist[u] < f32::INFINITY)
                .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
            else {
                break;
            };
            done[u] = true;
            for v in 0..n {
                let c = dist[u] + w.get(u, v);
                if c < dist[v] {
                    dist[v] = c;
                }
            }
        }
        dist
    }

    /// A random directed graph: `density` of the edges present, weights U(0.1, 5), and the nodes
    /// split into `parts` groups with no edge between groups (disconnected components).
    fn random_graph(n: usize, density: f64, parts: usize, seed: u64) -> DistanceMatrix {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = (0..n * n)
            .map(|idx| {
                let (i, j) = (idx / n, idx % n);
                if i % parts == j % parts && rng.random_bool(density) {
                    rng.random_range(0.1..5.0)
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        DistanceMatrix::from_weights(n, w).unwrap()
    }

    #[test]
    fn equals_repeated_dijkstra_on_random_graphs() {
        for (n, density, parts, seed) in [
            (0, 0.5, 1, 0),
            (1, 0.5, 1, 1),
            (7, 0.3, 1, 2),
            (65, 0.05, 1, 3),
            (130, 0.1, 3, 4),
            (200, 0.02, 2, 5),
            (150, 1.0, 1, 6),
        ] {
            let w = random_graph(n, density, parts, seed);
            let mut d = w.clone();
            d.floyd_warshall();
            for s in 0..n {
                let reference = dijkstra(&w, s);
                for (t, &b) in reference.iter().enumerate() {
                    let a = d.get(s, t);
                    assert!(
                        a == b || (a - b).abs() <= 1e-4 * b.max(1.0),
                        "n {n}: d({s},{t}) = {a}, Dijkstra {b}"
                    );
                }
            }
            if parts > 1 && n > 1 {
                assert_eq!(d.get(0, 1), f32::INFINITY, "different components stay disconnected");
            }
        }
    }

    #[test]
    fn paths_are_reconstructed_and_have_the_shortest_length() {
        let w = random_graph(90, 0.08, 1, 9);
        let mut d = w.clone();
        d.floyd_warshall();
        let mut found = 0;
        for (s, t) in [(0, 89), (5, 40), (17, 3), (60, 61)] {
            if let Some(p) = shortest_path(&w, &d, s, t) {
                assert_eq!((p[0], *p.last().unwrap()), (s, t));
                let len: f32 = p.windows(2).map(|e| w.get(e[0], e[1])).sum();
                assert!(
                    (len - d.get(s, t)).abs() < 1e-3,
                    "{s}->{t}: path {len} vs {}",
                    d.get(s, t)
                );
                found += 1;
            } else {
                assert_eq!(d.get(s, t), f32::INFINITY);
            }
        }
        assert!(found > 0);
        // A known graph: 0 -> 1 -> 2 -> 3 is shorter than the direct 0 -> 3.
        let inf = f32::INFINITY;
        #[rustfmt::skip]
        let w = DistanceMatrix::from_weights(4, vec![
            0.0, 1.0, inf, 5.0,
            inf, 0.0, 1.0, inf,
            inf, inf, 0.0, 1.0,
            inf, inf, inf, 0.0,
        ]).unwrap();
        let mut d = w.clone();
        d.floyd_warshall();
        assert_eq!(d.get(0, 3), 3.0);
        assert_eq!(shortest_path(&w, &d, 0, 3), Some(vec![0, 1, 2, 3]));
        assert_eq!(shortest_path(&w, &d, 3, 0), None);
    }

    #[test]
    fn the_simd_and_portable_kernels_agree() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let row_k: Vec<f32> = (0..1003)
            .map(|i| if i % 7 == 0 { f32::INFINITY } else { rng.random_range(0.0..2.0) })
            .collect();
        let row: Vec<f32> = (0..1003)
            .map(|i| if i % 5 == 0 { f32::INFINITY } else { rng.random_range(0.0..3.0) })
            .collect();
        let (mut a, mut b) = (row.clone(), row);
        relax(&mut a, 0.7, &row_k);
        relax_portable(&mut b, 0.7, &row_k);
        assert_eq!(a, b);
        assert!(a.iter().zip(&row_k).all(|(x, y)| *x <= 0.7 + y));
    }

    #[test]
    fn bad_weights_are_refused() {
        assert!(
            DistanceMatrix::from_weights(2, vec![0.0; 3])
                .unwrap_err()
                .to_string()
                .contains("2 × 2")
        );
        assert!(
            DistanceMatrix::from_weights(2, vec![0.0, -1.0, 0.0, 0.0])
                .unwrap_err()
                .to_string()
                .contains("(0, 1)")
        );
        assert!(
            DistanceMatrix::from_weights(1, vec![f32::NAN])
                .unwrap_err()
                .to_string()
                .contains("(0, 0)")
        );
    }
}
