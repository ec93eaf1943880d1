//! Trial schedulers: asynchronous successive halving (ASHA; Li et al., MLSys 2020), the median
//! stopping rule (Golovin et al., KDD 2017, Google Vizier) and population-based training (PBT;
//! Jaderberg et al., 2017). Each decision is a pure function of the results reported so far, so
//! the journal's results are the schedulers' whole state.
//!
//! Results are (trial, step, value) with step the trial's training steps when it reported; the
//! value's direction is the objective's [`Mode`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Mode, Param, Point, search};
use crate::dag::ConfigError;

/// One intermediate result.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The trial.
    pub trial: usize,
    /// Its training steps when it reported.
    pub step: u64,
    /// The objective's value.
    pub value: f64,
}

/// What a trial does after a report.
#[derive(Clone, Debug, PartialEq)]
pub enum Decision {
    /// Go on.
    Continue,
    /// Stop now (its best checkpoint is kept).
    Stop,
    /// PBT: continue from `source`'s latest checkpoint with the perturbed `point`.
    Exploit {
        /// The trial whose checkpoint is cloned.
        source: usize,
        /// The new hyperparameters.
        point: Point,
    },
}

/// `[sweep.scheduler]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "algorithm", rename_all = "snake_case", deny_unknown_fields)]
pub enum SchedulerConfig {
    /// Every trial runs to the end.
    #[default]
    None,
    /// Asynchronous successive halving.
    Asha {
        /// Steps before the first rung.
        #[serde(default = "default_grace")]
        grace_period: u64,
        /// η: rungs at grace · η^k; a trial continues past a rung if in its top 1/η.
        #[serde(default = "default_reduction")]
        reduction_factor: u64,
        /// No rung at or beyond this step (a trial's full budget).
        max_t: u64,
    },
    /// Stop a trial whose best result is worse than the median of the others' running means.
    Median {
        /// Steps before any stop.
        #[serde(default = "default_grace")]
        grace_period: u64,
        /// Other trials needed at a step before comparing.
        #[serde(default = "default_min_samples")]
        min_samples: usize,
    },
    /// Population-based training.
    Pbt {
        /// Steps between exploit decisions.
        interval: u64,
        /// Bottom fraction that exploits, top fraction that is cloned.
        #[serde(default = "default_quantile")]
        quantile: f64,
        /// Probability of resampling a parameter instead of perturbing it.
        #[serde(default = "default_resample")]
        resample_prob: f64,
        /// The factors a float or integer is multiplied by (one drawn).
        #[serde(default = "default_factors")]
        factors: [f64; 2],
        /// Seed of the choices.
        #[serde(default)]
        seed: u64,
    },
}

fn default_grace() -> u64 {
    1
}
fn default_reduction() -> u64 {
    3
}
fn default_min_samples() -> usize {
    3
}
fn default_quantile() -> f64 {
    0.25
}
fn default_resample() -> f64 {
    0.25
}
fn default_factors() -> [f64; 2] {
    [0.8, 1.2]
}

impl SchedulerConfig {
    /// Whether this is population-based training (trials continue from others' checkpoints).
    pub fn is_pbt(&self) -> bool {
        matches!(self, Self::Pbt { .. })
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |f: &str, m: &str| {
            Err(ConfigError { field: format!("sweep.scheduler.{f}"), message: m.into() })
        };
        match *self {
            Self::Asha { grace_period, reduction_factor, max_t } => {
                if grace_period == 0 {
                    return bad("grace_period", "must be at least 1");
                }
                if reduction_factor < 2 {
                    return bad("reduction_factor", "must be at least 2");
                }
                if max_t <= grace_period {
                    return bad("max_t", "must be larger than grace_period");
                }
            }
            Self::Median { min_samples: 0, .. } => {
                return bad("min_samples", "must be at least 1");
            }
            Self::Pbt { interval, quantile, resample_prob, factors, .. } => {
                if interval == 0 {
                    return bad("interval", "must be at least 1");
                }
                if !(quantile > 0.0 && quantile <= 0.5) {
                    return bad("quantile", "must be in (0, 0.5]");
                }
                if !(0.0..=1.0).contains(&resample_prob) {
                    return bad("resample_prob", "must be in [0, 1]");
                }
                if factors.iter().any(|f| !(*f > 0.0 && f.is_finite())) {
                    return bad("factors", "must be positive");
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// The ASHA rungs: grace · η^k below max_t.
    fn rungs(grace: u64, eta: u64, max_t: u64) -> Vec<u64> {
        std::iter::successors(Some(grace), |r| r.checked_mul(eta))
            .take_while(|r| *r < max_t)
            .collect()
    }

    /// The decision for `new`, given every earlier report (all trials), the trials' current
    /// points (PBT) and the space (PBT's resampling).
    pub fn decide(
        &self,
        mode: Mode,
        earlier: &[Report],
        new: Report,
        points: &std::collections::BTreeMap<usize, Point>,
        space: &std::collections::BTreeMap<String, Param>,
    ) -> Decision {
        let better = |a: f64, b: f64| mode.loss(a) < mode.loss(b);
        match *self {
            Self::None => Decision::Continue,
            Self::Asha { grace_period, reduction_factor, max_t } => {
                let mine = |r: &&Report| r.trial == new.trial;
                let mine_before: Vec<&Report> = earlier.iter().filter(mine).collect();
                // The highest rung this report is the trial's first to reach.
                let rungs = Self::rungs(grace_period, reduction_factor, max_t);
                let Some(&rung) = rungs
                    .iter()
                    .rev()
                    .find(|&&r| new.step >= r && mine_before.iter().all(|m| m.step < r))
                else {
                    return Decision::Continue;
                };
                // Each other trial's result at the rung: its first report at or past it.
                let mut at_rung: Vec<f64> = vec![new.value];
                let mut trials: Vec<usize> = earlier.iter().map(|r| r.trial).collect();
                trials.sort_unstable();
                trials.dedup();
                for t in trials.into_iter().filter(|&t| t != new.trial) {
                    if let Some(r) = earlier.iter().find(|r| r.trial == t && r.step >= rung) {
                        at_rung.push(r.value);
                    }
                }
                if at_rung.len() < 2 {
                    return Decision::Continue;
                }
                // Continue only in the top 1/η (at least one trial continues).
                at_rung.sort_by(|a, b| mode.loss(*a).total_cmp(&mode.loss(*b)));
                let keep = (at_rung.len() / reduction_factor as usize).max(1);
                let cutoff = at_rung[keep - 1];
                if better(cutoff, new.value) { Decision::Stop } else { Decision::Continue }
            }
            Self::Median { grace_period, min_samples } => {
                if new.step < grace_period {
                    return Decision::Continue;
                }
                let best = earlier
                    .iter()
                    .filter(|r| r.trial == new.trial)
                    .map(|r| r.value)
                    .chain([new.value])
                    .fold(new.value, |a, b| if better(b, a) { b } else { a });
                let mut others: std::collections::BTreeMap<usize, (f64, usize)> =
                    Default::default();
                for r in earlier.iter().filter(|r| r.trial != new.trial && r.step <= new.step) {
                    let e = others.entry(r.trial).or_insert((0.0, 0));
                    e.0 += r.value;
                    e.1 += 1;
                }
                if others.len() < min_samples {
                    return Decision::Continue;
                }
                let mut means: Vec<f64> = others.values().map(|(s, n)| s / *n as f64).collect();
                means.sort_by(|a, b| a.total_cmp(b));
                let mid = means.len() / 2;
                let median = if means.len() % 2 == 1 {
                    means[mid]
                } else {
                    0.5 * (means[mid - 1] + means[mid])
                };
                if better(median, best) { Decision::Stop } else { Decision::Continue }
            }
            Self::Pbt { interval, quantile, resample_prob, factors, seed } => {
                // Decide when the trial's steps cross an interval boundary going forward from its
                // previous report (after an exploit it goes on from its source's step: no
                // decision until it has trained another boundary's worth).
                let previous = earlier.iter().rev().find(|r| r.trial == new.trial).map(|r| r.step);
                if previous.is_some_and(|s| s / interval >= new.step / interval)
                    || new.step < interval
                {
                    return Decision::Continue;
                }
                // Every trial's latest result in report order (a trial that exploited goes on
                // from its source's step, which may be lower), this one's the new one.
                let mut latest: std::collections::BTreeMap<usize, (u64, f64)> = Default::default();
                for r in earlier.iter().chain([&new]) {
                    latest.insert(r.trial, (r.step, r.value));
                }
                let mut ranked: Vec<(usize, f64)> =
                    latest.iter().map(|(t, (_, v))| (*t, *v)).collect();
                ranked
                    .sort_by(|a, b| mode.loss(a.1).total_cmp(&mode.loss(b.1)).then(a.0.cmp(&b.0)));
                let n = ranked.len();
                let k = ((n as f64 * quantile).floor() as usize).max(usize::from(n >= 2));
                if k == 0 {
                    return Decision::Continue;
                }
                let bottom = &ranked[n - k..];
                if !bottom.iter().any(|(t, _)| *t == new.trial) {
                    return Decision::Continue;
                }
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(((new.trial as u64) << 32) ^ new.step);
                let source = ranked[rng.random_range(0..k)].0;
                let Some(from) = points.get(&source) else { return Decision::Continue };
                let point = explore(from, space, resample_prob, factors, &mut rng);
                Decision::Exploit { source, point }
            }
        }
    }
}

/// PBT's explore step: each parameter resampled with probability `resample_prob`, else a float
/// or integer multiplied by one of `factors` (clipped to its range), a choice moved to a
/// neighbouring value.
pub fn explore(
    from: &Point,
    space: &std::collections::BTreeMap<String, Param>,
    resample_prob: f64,
    factors: [f64; 2],
    rng: &mut ChaCha8Rng,
) -> Point {
    space
        .iter()
        .map(|(k, p)| {
            let current = from.get(k).cloned().unwrap_or_else(|| search::sample(p, rng));
            if rng.random_bool(resample_prob) {
                return (k.clone(), search::sample(p, rng));
            }
            let f = factors[rng.random_range(0..2)];
            let v = match p {
                Param::Uniform([lo, hi]) | Param::LogUniform([lo, hi]) => {
                    toml::Value::Float((current.as_float().unwrap_or(*lo) * f).clamp(*lo, *hi))
                }
                Param::Int([lo, hi]) => {
                    let x = current.as_integer().unwrap_or(*lo) as f64 * f;
                    toml::Value::Integer((x.round() as i64).clamp(*lo, *hi))
                }
                Param::Grid(vals) | Param::Choice(vals) => {
                    let i = vals.iter().position(|v| *v == current).unwrap_or(0);
                    let j = if f < 1.0 { i.saturating_sub(1) } else { (i + 1).min(vals.len() - 1) };
                    vals[j].clone()
                }
            };
            (k.clone(), v)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    /// Feeds `curves` (trial → values at steps 1, 2, 3, …) to `s` round-robin, as trials running
    /// side by side report, and returns the step at which each trial was stopped (None: ran out).
    fn run(s: &SchedulerConfig, curves: &[Vec<f64>]) -> Vec<Option<u64>> {
        let mut reports: Vec<Report> = Vec::new();
        let mut stopped: Vec<Option<u64>> = vec![None; curves.len()];
        let longest = curves.iter().map(Vec::len).max().unwrap_or(0);
        for step in 1..=longest as u64 {
            for (trial, curve) in curves.iter().enumerate() {
                if stopped[trial].is_some() || step as usize > curve.len() {
                    continue;
                }
                let new = Report { trial, step, value: curve[step as usize - 1] };
                if s.decide(Mode::Max, &reports, new, &BTreeMap::new(), &BTreeMap::new())
                    == Decision::Stop
                {
                    stopped[trial] = Some(step);
                }
                reports.push(new);
            }
        }
        stopped
    }

    #[test]
    fn asha_halves_at_each_rung() {
        let asha = SchedulerConfig::Asha { grace_period: 1, reduction_factor: 3, max_t: 10 };
        assert_eq!(SchedulerConfig::rungs(1, 3, 10), [1, 3, 9]);
        // Nine trials, trial i's score i + step/10, reporting side by side in trial order.
        let curves: Vec<Vec<f64>> =
            (0..9).map(|i| (1..=10).map(|s| i as f64 + s as f64 / 10.0).collect()).collect();
        // Asynchronous: a trial is judged against those already at the rung. Each arrives better
        // than all before it, so none is stopped.
        assert_eq!(run(&asha, &curves), [None; 9]);
        // Best first: every later trial is outside the top third of those at rung 1.
        let reversed: Vec<Vec<f64>> = curves.iter().rev().cloned().collect();
        let mut expected = [Some(1); 9];
        expected[0] = None;
        assert_eq!(run(&asha, &reversed), expected);
        // Ascending until step 2, then reversed from step 3: all pass rung 1, and at rung 3
        // trial 0 (now the best) arrives first and the rest are stopped there.
        let crossing: Vec<Vec<f64>> = (0..9)
            .map(|i| (1..=10).map(|s| if s < 3 { i as f64 } else { 10.0 - i as f64 }).collect())
            .collect();
        let mut expected = [Some(3); 9];
        expected[0] = None;
        assert_eq!(run(&asha, &crossing), expected);
        // Trials stopped at rung 3 went on past rung 1: the decisions are per rung.
    }

    #[test]
    fn median_stopping_stops_trials_below_the_running_median() {
        let median = SchedulerConfig::Median { grace_period: 3, min_samples: 3 };
        let flat = |v: f64| vec![v; 8];
        // Four good trials, one that is always worse, one that starts worse and overtakes at 3.
        let late: Vec<f64> = (1..=8).map(|s| if s < 3 { 0.0 } else { 5.0 }).collect();
        let curves = vec![flat(2.0), flat(2.1), flat(1.9), flat(2.2), flat(0.5), late];
        let stopped = run(&median, &curves);
        // Step 3 (the grace period): 1.9 is below the median of the others' running means
        // (0, 0.5, 2.0, 2.1, 2.2 → 2.0), and so is 0.5; the late trial's best, 5, is not.
        // Step 5: the late trial's running mean has reached 2.5, the median of trial 0's others
        // (0.5, 1.9, 2.1, 2.2, 2.5) is 2.1 > 2.0, and trial 0 stops as well.
        assert_eq!(stopped, [Some(5), None, Some(3), None, Some(3), None]);
        // With min_samples above the trial count nobody is compared.
        let lenient = SchedulerConfig::Median { grace_period: 3, min_samples: 9 };
        assert!(run(&lenient, &curves).iter().all(Option::is_none));
    }

    #[test]
    fn pbt_clones_a_top_trial_and_perturbs_its_point() {
        let pbt = SchedulerConfig::Pbt {
            interval: 4,
            quantile: 0.25,
            resample_prob: 0.0,
            factors: [0.8, 1.2],
            seed: 1,
        };
        let space = BTreeMap::from([
            ("lr".to_owned(), Param::LogUniform([1e-5, 1.0])),
            ("n".to_owned(), Param::Int([1, 100])),
            ("k".to_owned(), Param::Choice(vec!["a".into(), "b".into(), "c".into()])),
        ]);
        let point = |lr: f64, n: i64, k: &str| -> Point {
            [("lr".to_owned(), lr.into()), ("n".to_owned(), n.into()), ("k".to_owned(), k.into())]
                .into()
        };
        let points: BTreeMap<usize, Point> =
            (0..4).map(|t| (t, point(0.01 * (t + 1) as f64, 10 * (t as i64 + 1), "b"))).collect();
        // At step 4 trials 0..3 have scores 0, 1, 2, 3: trial 0 is the bottom quarter.
        let earlier: Vec<Report> =
            (1..4).map(|t| Report { trial: t, step: 4, value: t as f64 }).collect();
        let d = pbt.decide(
            Mode::Max,
            &earlier,
            Report { trial: 0, step: 4, value: 0.0 },
            &points,
            &space,
        );
        let Decision::Exploit { source, point: p } = d else {
            panic!("expected an exploit, got {d:?}")
        };
        assert_eq!(source, 3, "the top quarter is trial 3");
        let lr = p["lr"].as_float().unwrap();
        assert!((lr - 0.04 * 0.8).abs() < 1e-12 || (lr - 0.04 * 1.2).abs() < 1e-12, "lr {lr}");
        assert!([32, 48].contains(&p["n"].as_integer().unwrap()), "n {:?}", p["n"]);
        assert!(["a", "c"].contains(&p["k"].as_str().unwrap()), "k moves to a neighbour");
        // The top trial continues; a bottom trial reporting again inside the same interval too.
        let top = pbt.decide(
            Mode::Max,
            &earlier[..2],
            Report { trial: 3, step: 4, value: 3.0 },
            &points,
            &space,
        );
        assert_eq!(top, Decision::Continue);
        let mut again = earlier.clone();
        again.push(Report { trial: 0, step: 4, value: 0.0 });
        let inside = pbt.decide(
            Mode::Max,
            &again,
            Report { trial: 0, step: 5, value: 0.0 },
            &points,
            &space,
        );
        assert_eq!(inside, Decision::Continue);
        // After an exploit the trial goes on from its source's step (here 4 after 8): its first
        // readings below or at the next boundary decide nothing; crossing it does.
        let mut after = earlier.clone();
        after.push(Report { trial: 0, step: 8, value: 0.0 });
        let mut decide_after = |step: u64| {
            let d = pbt.decide(
                Mode::Max,
                &after,
                Report { trial: 0, step, value: 0.0 },
                &points,
                &space,
            );
            after.push(Report { trial: 0, step, value: 0.0 });
            d
        };
        assert_eq!(decide_after(4), Decision::Continue);
        assert_eq!(decide_after(7), Decision::Continue);
        assert!(matches!(decide_after(8), Decision::Exploit { .. }));
        // Replaying the history gives the same decision.
        assert_eq!(
            pbt.decide(
                Mode::Max,
                &earlier,
                Report { trial: 0, step: 4, value: 0.0 },
                &points,
                &space
            ),
            Decision::Exploit { source, point: p }
        );
    }
}
