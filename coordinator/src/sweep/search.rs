//! Searchers: grid, random, and the tree-structured Parzen estimator (TPE; Bergstra et al.,
//! NeurIPS 2011). Each proposal is a pure function of the space, the proposal's index and the
//! finished trials, with its randomness seeded by (seed, index): replaying a sweep's history
//! proposes the same points.
//!
//! TPE here is the independent (per-parameter) variant Optuna and Hyperopt default to: the
//! finished trials are split at the γ-quantile of the loss into good and bad; each side's values
//! of a parameter give a Parzen density (truncated Gaussians at the observations plus a wide prior
//! component, bandwidth from the neighbours' distances; categorical values get counts plus a prior
//! of one); `candidates` draws from the good density are scored by l(x) / g(x) and the best kept.
//! Floats are modelled in their own units, log-uniform ones in their logarithm, integers on the
//! real line and rounded.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Mode, Param, Point};
use crate::dag::ConfigError;

/// The search algorithm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// Every combination of the grid and choice values, in order.
    Grid,
    /// Independent uniform draws.
    #[default]
    Random,
    /// Tree-structured Parzen estimator.
    Tpe,
}

/// `[sweep.search]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// The algorithm.
    pub algorithm: Algorithm,
    /// Seed of the draws.
    pub seed: u64,
    /// TPE: random proposals before the model is used.
    pub startup: usize,
    /// TPE: draws from the good density scored per proposal.
    pub candidates: usize,
    /// TPE: the fraction of finished trials that count as good.
    pub gamma: f64,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self { algorithm: Algorithm::Random, seed: 0, startup: 8, candidates: 24, gamma: 0.25 }
    }
}

impl SearchConfig {
    /// Checks the TPE settings.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |f: &str, m: &str| {
            Err(ConfigError { field: format!("sweep.search.{f}"), message: m.into() })
        };
        if self.candidates == 0 {
            return bad("candidates", "must be at least 1");
        }
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return bad("gamma", "must be in (0, 1)");
        }
        Ok(())
    }
}

/// Points in the grid (the product of the discrete parameters' value counts), or `None` when a
/// parameter is continuous.
pub fn grid_size(space: &std::collections::BTreeMap<String, Param>) -> Option<u128> {
    space.values().try_fold(1u128, |n, p| p.values().map(|v| n.saturating_mul(v.len() as u128)))
}

/// Proposal number `index` (0-based), given the finished trials' points and objective values.
/// `None` when a grid is exhausted.
pub fn propose(
    space: &std::collections::BTreeMap<String, Param>,
    cfg: &SearchConfig,
    mode: Mode,
    index: usize,
    finished: &[(Point, f64)],
) -> Option<Point> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(index as u64);
    match cfg.algorithm {
        Algorithm::Grid => grid_point(space, index),
        Algorithm::Random => {
            Some(space.iter().map(|(k, p)| (k.clone(), sample(p, &mut rng))).collect())
        }
        Algorithm::Tpe => {
            let usable: Vec<&(Point, f64)> =
                finished.iter().filter(|(_, v)| v.is_finite()).collect();
            if usable.len() < cfg.startup.max(2) {
                return Some(space.iter().map(|(k, p)| (k.clone(), sample(p, &mut rng))).collect());
            }
            let mut sorted: Vec<(&Point, f64)> =
                usable.iter().map(|(p, v)| (p, mode.loss(*v))).collect();
            sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
            let n_good =
                ((cfg.gamma * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len() - 1);
            let (good, bad) = sorted.split_at(n_good);
            Some(
                space
                    .iter()
                    .map(|(k, p)| {
                        let values = |side: &[(&Point, f64)]| -> Vec<toml::Value> {
                            side.iter().filter_map(|(pt, _)| pt.get(k).cloned()).collect()
                        };
                        let v = tpe_one(p, &values(good), &values(bad), cfg.candidates, &mut rng)
                            .unwrap_or_else(|| sample(p, &mut rng));
                        (k.clone(), v)
                    })
                    .collect(),
            )
        }
    }
}

/// The `index`-th point of the grid, the last parameter varying fastest.
fn grid_point(space: &std::collections::BTreeMap<String, Param>, index: usize) -> Option<Point> {
    let mut rest = index;
    let mut point = Point::new();
    for (k, p) in space.iter().rev() {
        let v = p.values()?;
        point.insert(k.clone(), v[rest % v.len()].clone());
        rest /= v.len();
    }
    (rest == 0).then_some(point)
}

/// One uniform draw from a parameter's range.
pub fn sample(p: &Param, rng: &mut ChaCha8Rng) -> toml::Value {
    match p {
        Param::Grid(v) | Param::Choice(v) => v[rng.random_range(0..v.len())].clone(),
        Param::Uniform([lo, hi]) => toml::Value::Float(rng.random_range(*lo..=*hi)),
        Param::LogUniform([lo, hi]) => {
            toml::Value::Float(rng.random_range(lo.ln()..=hi.ln()).exp())
        }
        Param::Int([lo, hi]) => toml::Value::Integer(rng.random_range(*lo..=*hi)),
    }
}

/// A numeric parameter's model space: bounds and the map to and from it.
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    int: bool,
}

impl Axis {
    fn of(p: &Param) -> Option<Self> {
        match *p {
            Param::Uniform([lo, hi]) => Some(Self { lo, hi, log: false, int: false }),
            Param::LogUniform([lo, hi]) => {
                Some(Self { lo: lo.ln(), hi: hi.ln(), log: true, int: false })
            }
            Param::Int([lo, hi]) => {
                Some(Self { lo: lo as f64 - 0.5, hi: hi as f64 + 0.5, log: false, int: true })
            }
            _ => None,
        }
    }

    fn to_model(&self, v: &toml::Value) -> Option<f64> {
        let x = v.as_float().or_else(|| v.as_integer().map(|i| i as f64))?;
        Some(if self.log { x.ln() } else { x })
    }

    fn to_value(&self, u: f64) -> toml::Value {
        if self.int {
            let (lo, hi) = ((self.lo + 0.5) as i64, (self.hi - 0.5) as i64);
            toml::Value::Integer((u.round() as i64).clamp(lo, hi))
        } else if self.log {
            toml::Value::Float(u.exp())
        } else {
            toml::Value::Float(u)
        }
    }
}

/// A mixture of Gaussians truncated to [lo, hi], equally weighted.
struct Parzen {
    mus: Vec<f64>,
    sigmas: Vec<f64>,
    lo: f64,
    hi: f64,
}

impl Parzen {
    /// Components at `obs` and a prior at the centre with the range as its width; each
    /// observation's bandwidth is its larger gap to a neighbour (the bounds included), clipped to
    /// [range / min(100, n + 1), range].
    fn fit(obs: &[f64], lo: f64, hi: f64) -> Self {
        let range = hi - lo;
        let mut mus: Vec<f64> = obs.to_vec();
        mus.push(0.5 * (lo + hi));
        let mut order: Vec<usize> = (0..mus.len()).collect();
        order.sort_by(|&a, &b| mus[a].total_cmp(&mus[b]));
        let floor = range / (100.0f64).min(mus.len() as f64 + 1.0);
        let mut sigmas = vec![range; mus.len()];
        for (rank, &i) in order.iter().enumerate() {
            let left = if rank == 0 { lo } else { mus[order[rank - 1]] };
            let right = if rank + 1 == order.len() { hi } else { mus[order[rank + 1]] };
            sigmas[i] = (mus[i] - left).max(right - mus[i]).clamp(floor, range);
        }
        let prior = mus.len() - 1;
        sigmas[prior] = range;
        Self { mus, sigmas, lo, hi }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        let i = rng.random_range(0..self.mus.len());
        for _ in 0..64 {
            let z: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
            let x = self.mus[i] + self.sigmas[i] * z;
            if (self.lo..=self.hi).contains(&x) {
                return x;
            }
        }
        self.mus[i].clamp(self.lo, self.hi)
    }

    fn log_density(&self, x: f64) -> f64 {
        let n = self.mus.len() as f64;
        let p: f64 = self
            .mus
            .iter()
            .zip(&self.sigmas)
            .map(|(&mu, &s)| {
                let mass = normal_cdf((self.hi - mu) / s) - normal_cdf((self.lo - mu) / s);
                let z = (x - mu) / s;
                (-0.5 * z * z).exp() / (s * (2.0 * std::f64::consts::PI).sqrt() * mass.max(1e-12))
            })
            .sum::<f64>()
            / n;
        p.max(1e-300).ln()
    }
}

/// One parameter's TPE proposal; `None` when no finished trial has a value for it.
fn tpe_one(
    p: &Param,
    good: &[toml::Value],
    bad: &[toml::Value],
    candidates: usize,
    rng: &mut ChaCha8Rng,
) -> Option<toml::Value> {
    if let Some(values) = p.values() {
        let weights = |side: &[toml::Value]| -> Vec<f64> {
            let mut w: Vec<f64> = values
                .iter()
                .map(|v| 1.0 + side.iter().filter(|s| *s == v).count() as f64)
                .collect();
            let total: f64 = w.iter().sum();
            w.iter_mut().for_each(|x| *x /= total);
            w
        };
        let (l, g) = (weights(good), weights(bad));
        let mut best = (f64::NEG_INFINITY, 0);
        for _ in 0..candidates {
            let mut u = rng.random_range(0.0..1.0);
            let mut i = 0;
            while i + 1 < l.len() && u >= l[i] {
                u -= l[i];
                i += 1;
            }
            let score = l[i].ln() - g[i].ln();
            if score > best.0 {
                best = (score, i);
            }
        }
        return Some(values[best.1].clone());
    }
    let axis = Axis::of(p)?;
    let obs = |side: &[toml::Value]| -> Vec<f64> {
        side.iter().filter_map(|v| axis.to_model(v)).collect()
    };
    let (lg, bg) = (obs(good), obs(bad));
    if lg.is_empty() {
        return None;
    }
    let l = Parzen::fit(&lg, axis.lo, axis.hi);
    let g = Parzen::fit(&bg, axis.lo, axis.hi);
    let mut best = (f64::NEG_INFINITY, l.mus[0]);
    for _ in 0..candidates {
        let x = l.sample(rng);
        let score = l.log_density(x) - g.log_density(x);
        if score > best.0 {
            best = (score, x);
        }
    }
    Some(axis.to_value(best.1))
}

/// Φ(x), from erf by Abramowitz and Stegun 7.1.26 (absolute error below 1.5e-7).
fn normal_cdf(x: f64) -> f64 {
    let z = x / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    0.5 * (1.0 + if z >= 0.0 { erf } else { -erf })
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    fn space() -> BTreeMap<String, Param> {
        BTreeMap::from([
            ("a.x".to_owned(), Param::Uniform([-2.0, 2.0])),
            ("a.lr".to_owned(), Param::LogUniform([1e-5, 1e-1])),
            ("b.n".to_owned(), Param::Int([1, 8])),
            ("b.kind".to_owned(), Param::Choice(vec!["p".into(), "q".into(), "r".into()])),
        ])
    }

    fn inside(space: &BTreeMap<String, Param>, point: &Point) -> bool {
        point.len() == space.len()
            && space.iter().all(|(k, p)| {
                let v = &point[k];
                match p {
                    Param::Grid(vals) | Param::Choice(vals) => vals.contains(v),
                    Param::Uniform([lo, hi]) | Param::LogUniform([lo, hi]) => {
                        v.as_float().is_some_and(|x| (*lo..=*hi).contains(&x))
                    }
                    Param::Int([lo, hi]) => {
                        v.as_integer().is_some_and(|x| (*lo..=*hi).contains(&x))
                    }
                }
            })
    }

    /// A known function of the space, smallest (0) at x = 0.7, lr = 1e-3, n = 6, kind = q.
    fn loss(p: &Point) -> f64 {
        let x = p["a.x"].as_float().unwrap_or(f64::NAN);
        let lr = p["a.lr"].as_float().unwrap_or(f64::NAN);
        let n = p["b.n"].as_integer().unwrap_or(0) as f64;
        let kind = if p["b.kind"].as_str() == Some("q") { 0.0 } else { 0.5 };
        (x - 0.7).powi(2) + 0.25 * (lr.log10() + 3.0).powi(2) + 0.05 * (n - 6.0).powi(2) + kind
    }

    #[test]
    fn the_grid_enumerates_every_combination_once_then_stops() {
        let space = BTreeMap::from([
            ("a".to_owned(), Param::Grid(vec![1.into(), 2.into()])),
            ("b".to_owned(), Param::Choice(vec!["x".into(), "y".into(), "z".into()])),
        ]);
        assert_eq!(grid_size(&space), Some(6));
        let cfg = SearchConfig { algorithm: Algorithm::Grid, ..SearchConfig::default() };
        let points: Vec<Point> =
            (0..6).map(|i| propose(&space, &cfg, Mode::Max, i, &[]).unwrap()).collect();
        assert_eq!(points[0]["a"], 1.into());
        assert_eq!(points[0]["b"], "x".into());
        assert_eq!(points[1]["b"], "y".into(), "the last parameter varies fastest");
        assert_eq!(points[5]["a"], 2.into());
        assert_eq!(points[5]["b"], "z".into());
        let distinct: std::collections::BTreeSet<String> =
            points.iter().map(|p| format!("{p:?}")).collect();
        assert_eq!(distinct.len(), 6);
        assert_eq!(propose(&space, &cfg, Mode::Max, 6, &[]), None);
        assert_eq!(grid_size(&self::space()), None, "a continuous parameter has no grid");
    }

    #[test]
    fn random_and_tpe_propose_valid_points_and_replay_identically() {
        let space = space();
        for algorithm in [Algorithm::Random, Algorithm::Tpe] {
            let cfg = SearchConfig { algorithm, seed: 3, startup: 4, ..SearchConfig::default() };
            let mut finished = Vec::new();
            for i in 0..20 {
                let p = propose(&space, &cfg, Mode::Min, i, &finished).unwrap();
                assert!(inside(&space, &p), "{algorithm:?} proposal {i} out of range: {p:?}");
                assert_eq!(Some(&p), propose(&space, &cfg, Mode::Min, i, &finished).as_ref());
                finished.push((p.clone(), loss(&p)));
            }
        }
    }

    /// The best loss found in `budget` trials.
    fn best_after(algorithm: Algorithm, seed: u64, budget: usize) -> f64 {
        let space = space();
        let cfg = SearchConfig { algorithm, seed, ..SearchConfig::default() };
        let mut finished: Vec<(Point, f64)> = Vec::new();
        for i in 0..budget {
            let p = propose(&space, &cfg, Mode::Max, i, &finished).unwrap_or_default();
            // Mode::Max on the negated loss: the searcher maximizes.
            finished.push((p.clone(), -loss(&p)));
        }
        finished.iter().map(|(_, v)| -v).fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn tpe_beats_random_search_on_a_known_function() {
        let (seeds, budget) = (20, 40);
        let mean = |a| (0..seeds).map(|s| best_after(a, s, budget)).sum::<f64>() / seeds as f64;
        let (random, tpe) = (mean(Algorithm::Random), mean(Algorithm::Tpe));
        eprintln!(
            "mean best loss after {budget} trials, {seeds} seeds: TPE {tpe:.4}, random {random:.4}"
        );
        // The stated margin: TPE's mean best loss is under 60% of random search's.
        assert!(
            tpe < 0.6 * random,
            "mean best loss over {seeds} seeds: TPE {tpe:.4}, random {random:.4}"
        );
    }

    #[test]
    fn the_normal_cdf_matches_known_values() {
        for (x, want) in
            [(0.0, 0.5), (1.0, 0.841_344_746), (-1.96, 0.024_997_895), (3.0, 0.998_650_102)]
        {
            assert!((normal_cdf(x) - want).abs() < 2e-7, "Φ({x}) = {}, want {want}", normal_cdf(x));
        }
    }
}
