//! Mini-batch k-means (Sculley 2010) with greedy k-means++ seeding, as scikit-learn's
//! `MiniBatchKMeans` that the paper uses (appendix H.2.1: max_iter 200, batch 1024, other settings
//! default):
//! - seeding: greedy k-means++ (2 + ⌊ln k⌋ candidates per centre) on a random subsample of
//!   3 × batch points;
//! - updates: each step assigns a random batch to its nearest centres and moves each centre to the
//!   running mean of every point it has been given (per-centre learning rate 1 / count);
//! - stopping: after `max_iter` passes over the data, or when the smoothed batch inertia has not
//!   improved for 10 steps (scikit-learn's `max_no_improvement`).
//!
//! Not reproduced: scikit-learn's random reassignment of nearly empty centres (`reassignment_ratio`).
//! Assignment of the full data (`predict`, `inertia`) runs over rayon.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, invalid};

/// Settings of [`KMeans::fit`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KMeansConfig {
    /// Number of clusters.
    pub k: usize,
    /// Passes over the data at most (paper / scikit-learn setting: 200).
    #[serde(default = "default_max_iter")]
    pub max_iter: usize,
    /// Points per mini-batch (1024).
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Steps without improvement of the smoothed batch inertia before stopping (10).
    #[serde(default = "default_patience")]
    pub max_no_improvement: usize,
    /// Seed of the seeding and the batches.
    #[serde(default)]
    pub seed: u64,
}

fn default_max_iter() -> usize {
    200
}

fn default_batch() -> usize {
    1024
}

fn default_patience() -> usize {
    10
}

impl KMeansConfig {
    /// The paper's settings for `k` clusters.
    pub fn paper(k: usize, seed: u64) -> Self {
        Self { k, max_iter: 200, batch_size: 1024, max_no_improvement: 10, seed }
    }
}

/// Fitted centres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KMeans {
    /// (k, d) row-major centres.
    pub centers: Vec<f32>,
    /// Dimension d.
    pub dim: usize,
    /// Mini-batch steps taken.
    pub steps: usize,
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Index and squared distance of the centre nearest to `x`.
fn nearest(centers: &[f32], dim: usize, x: &[f32]) -> (usize, f32) {
    centers
        .chunks_exact(dim)
        .enumerate()
        .map(|(c, center)| (c, sq_dist(center, x)))
        .fold((0, f32::INFINITY), |best, c| if c.1 < best.1 { c } else { best })
}

impl KMeans {
    /// Clusters `data` (n rows of `dim` values). Fails if there are fewer rows than clusters.
    pub fn fit(data: &[f32], dim: usize, cfg: &KMeansConfig) -> Result<Self> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(Error::Shape(format!("{} values do not make rows of {dim}", data.len())));
        }
        let n = data.len() / dim;
        if cfg.k == 0 || cfg.k > n {
            return Err(invalid("k", format!("cannot make {} clusters of {n} points", cfg.k)));
        }
        if cfg.batch_size == 0 || cfg.max_iter == 0 {
            return Err(invalid("batch_size", "batch_size and max_iter must be at least 1"));
        }
        let row = |i: usize| &data[i * dim..(i + 1) * dim];
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);

        // Seeding on a subsample (scikit-learn: init_size = 3 × batch_size).
        let init_size = (3 * cfg.batch_size).max(cfg.k).min(n);
        let sample: Vec<usize> = if init_size == n {
            (0..n).collect()
        } else {
            (0..init_size).map(|_| rng.random_range(0..n)).collect()
        };
        let mut centers = plus_plus(
            &sample.iter().flat_map(|&i| row(i).iter().copied()).collect::<Vec<_>>(),
            dim,
            cfg.k,
            &mut rng,
        );

        let mut counts = vec![0u64; cfg.k];
        let batch = cfg.batch_size.min(n);
        let max_steps = (cfg.max_iter * n).div_ceil(batch);
        let (mut ewa, mut best, mut since_best) = (None::<f64>, f64::INFINITY, 0usize);
        let alpha = (2.0 * batch as f64 / (n + 1) as f64).min(1.0);
        let mut steps = 0;
        let mut picks = vec![0usize; batch];
        let mut assigned = vec![(0usize, 0f32); batch];
        while steps < max_steps {
            steps += 1;
            for p in picks.iter_mut() {
                *p = rng.random_range(0..n);
            }
            assigned
                .par_iter_mut()
                .zip(picks.par_iter())
                .for_each(|(a, &i)| *a = nearest(&centers, dim, row(i)));
            let inertia: f64 = assigned.iter().map(|a| f64::from(a.1)).sum::<f64>() / batch as f64;
            for (&i, &(c, _)) in picks.iter().zip(&assigned) {
                counts[c] += 1;
                let lr = 1.0 / counts[c] as f32;
                for (m, x) in centers[c * dim..(c + 1) * dim].iter_mut().zip(row(i)) {
                    *m += lr * (x - *m);
                }
            }
            // Early stopping on the exponentially smoothed batch inertia (scikit-learn's rule).
            let smoothed = match ewa {
                None => inertia,
                Some(prev) => prev * (1.0 - alpha) + inertia * alpha,
            };
            ewa = Some(smoothed);
            if smoothed < best {
                best = smoothed;
                since_best = 0;
            } else {
                since_best += 1;
                if since_best >= cfg.max_no_improvement {
                    break;
                }
            }
        }
        Ok(Self { centers, dim, steps })
    }

    /// Number of clusters.
    pub fn k(&self) -> usize {
        self.centers.len() / self.dim
    }

    /// The nearest centre of every row of `data`.
    pub fn predict(&self, data: &[f32]) -> Vec<usize> {
        data.par_chunks_exact(self.dim).map(|x| nearest(&self.centers, self.dim, x).0).collect()
    }

    /// Sum of squared distances of the rows of `data` to their nearest centres.
    pub fn inertia(&self, data: &[f32]) -> f64 {
        data.par_chunks_exact(self.dim)
            .map(|x| f64::from(nearest(&self.centers, self.dim, x).1))
            .sum()
    }
}

/// Greedy k-means++: each new centre is the best (lowest potential) of 2 + ⌊ln k⌋ candidates drawn
/// with probability proportional to the squared distance to the nearest chosen centre.
fn plus_plus(points: &[f32], dim: usize, k: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = points.len() / dim;
    let p = |i: usize| &points[i * dim..(i + 1) * dim];
    let trials = 2 + (k as f64).ln().floor() as usize;
    let mut centers = Vec::with_capacity(k * dim);
    centers.extend_from_slice(p(rng.random_range(0..n)));
    let mut closest: Vec<f32> = (0..n).map(|i| sq_dist(p(i), &centers[..dim])).collect();
    for _ in 1..k {
        let total: f64 = closest.iter().map(|&d| f64::from(d)).sum();
        let mut best: Option<(f64, usize, Vec<f32>)> = None;
        for _ in 0..trials {
            let cand = if total > 0.0 {
                let mut r = rng.random::<f64>() * total;
                let mut chosen = n - 1;
                for (i, &d) in closest.iter().enumerate() {
                    r -= f64::from(d);
                    if r <= 0.0 {
                        chosen = i;
                        break;
                    }
                }
                chosen
            } else {
                rng.random_range(0..n)
            };
            let updated: Vec<f32> = closest
                .par_iter()
                .enumerate()
                .map(|(i, &d)| d.min(sq_dist(p(i), p(cand))))
                .collect();
            let potential: f64 = updated.iter().map(|&d| f64::from(d)).sum();
            if best.as_ref().is_none_or(|b| potential < b.0) {
                best = Some((potential, cand, updated));
            }
        }
        let (_, cand, updated) = best.expect("at least two trials");
        centers.extend_from_slice(p(cand));
        closest = updated;
    }
    centers
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, Normal};

    /// `k` Gaussian blobs (std 0.3) with centres 10 apart along a diagonal in `dim` dimensions.
    fn blobs(k: usize, per: usize, dim: usize, seed: u64) -> (Vec<f32>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, 0.3).unwrap();
        let mut data = Vec::new();
        let mut labels = Vec::new();
        for i in 0..per * k {
            let c = i % k;
            for j in 0..dim {
                let centre = if j % 2 == 0 { 10.0 * c as f32 } else { -7.0 * ((c * 3) % k) as f32 };
                data.push(centre + noise.sample(&mut rng));
            }
            labels.push(c);
        }
        (data, labels)
    }

    /// Plain Lloyd iterations from the same seeding, for the full-batch reference inertia.
    fn lloyd(data: &[f32], dim: usize, k: usize, seed: u64) -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut km = KMeans { centers: plus_plus(data, dim, k, &mut rng), dim, steps: 0 };
        for _ in 0..100 {
            let labels = km.predict(data);
            let mut sums = vec![0.0f64; k * dim];
            let mut counts = vec![0usize; k];
            for (x, &c) in data.chunks_exact(dim).zip(&labels) {
                counts[c] += 1;
                for (s, v) in sums[c * dim..(c + 1) * dim].iter_mut().zip(x) {
                    *s += f64::from(*v);
                }
            }
            for c in 0..k {
                if counts[c] > 0 {
                    for j in 0..dim {
                        km.centers[c * dim + j] = (sums[c * dim + j] / counts[c] as f64) as f32;
                    }
                }
            }
        }
        km.inertia(data)
    }

    #[test]
    fn recovers_planted_clusters() {
        let (data, truth) = blobs(6, 2000, 8, 1);
        let km = KMeans::fit(&data, 8, &KMeansConfig::paper(6, 2)).unwrap();
        let found = km.predict(&data);
        // Every planted cluster maps onto exactly one found cluster, and vice versa.
        let mut table = vec![vec![0usize; 6]; 6];
        for (&t, &f) in truth.iter().zip(&found) {
            table[t][f] += 1;
        }
        for (t, row) in table.iter().enumerate() {
            let best = *row.iter().max().unwrap();
            assert!(best as f64 >= 0.99 * 2000.0, "planted cluster {t} is split: {row:?}");
        }
        let mapped: std::collections::BTreeSet<usize> =
            (0..6).map(|t| (0..6).max_by_key(|&f| table[t][f]).unwrap()).collect();
        assert_eq!(mapped.len(), 6);
    }

    #[test]
    fn mini_batch_inertia_is_close_to_full_batch() {
        // Overlapping structure (k larger than the planted blobs) so that the optimum is not trivial.
        let (data, _) = blobs(5, 4000, 4, 3);
        let mini = KMeans::fit(&data, 4, &KMeansConfig::paper(12, 4)).unwrap().inertia(&data);
        let full = lloyd(&data, 4, 12, 4);
        assert!(mini <= 1.05 * full, "mini-batch inertia {mini} vs full batch {full}");
    }

    #[test]
    fn bad_inputs_are_refused() {
        assert!(
            KMeans::fit(&[0.0; 6], 4, &KMeansConfig::paper(1, 0))
                .unwrap_err()
                .to_string()
                .contains("rows of 4")
        );
        assert!(
            KMeans::fit(&[0.0; 8], 4, &KMeansConfig::paper(3, 0))
                .unwrap_err()
                .to_string()
                .contains("3 clusters of 2")
        );
        let same = vec![1.0f32; 40];
        let km = KMeans::fit(&same, 2, &KMeansConfig::paper(3, 0)).unwrap();
        assert_eq!(km.k(), 3);
        assert_eq!(km.inertia(&same), 0.0);
    }
}
