//! Per-dimension normalizers fitted on a dataset and saved with a checkpoint: Diffuser's limits
//! normalizer (min/max → [−1, 1]; un-normalizing clips to [−1, 1] first) and the z-score.

use serde::{Deserialize, Serialize};

/// A fitted per-dimension normalizer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Normalizer {
    /// x' = 2 (x − min) / (max − min) − 1.
    Limits {
        /// Per-dimension minimum.
        min: Vec<f32>,
        /// Per-dimension maximum.
        max: Vec<f32>,
    },
    /// x' = (x − mean) / std.
    ZScore {
        /// Per-dimension mean.
        mean: Vec<f32>,
        /// Per-dimension standard deviation.
        std: Vec<f32>,
    },
}

/// Which normalizer to fit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalizerKind {
    /// [`Normalizer::Limits`] (the default).
    #[default]
    Limits,
    /// [`Normalizer::ZScore`].
    ZScore,
}

/// Constant dimensions keep this spread, so normalizing never divides by zero.
const MIN_SPREAD: f32 = 1e-6;

impl Normalizer {
    /// Fits `kind` on row-major `data` with `width` values per row.
    pub fn fit(kind: NormalizerKind, data: &[f32], width: usize) -> Self {
        let rows = data.len() / width.max(1);
        let column = |j: usize| data.iter().skip(j).step_by(width).copied();
        match kind {
            NormalizerKind::Limits => Self::Limits {
                min: (0..width).map(|j| column(j).fold(f32::INFINITY, f32::min)).collect(),
                max: (0..width).map(|j| column(j).fold(f32::NEG_INFINITY, f32::max)).collect(),
            },
            NormalizerKind::ZScore => {
                let mean: Vec<f32> = (0..width)
                    .map(|j| (column(j).map(f64::from).sum::<f64>() / rows.max(1) as f64) as f32)
                    .collect();
                let std = (0..width)
                    .map(|j| {
                        let m = f64::from(mean[j]);
                        let var = column(j).map(|x| (f64::from(x) - m).powi(2)).sum::<f64>()
                            / rows.max(1) as f64;
                        (var.sqrt() as f32).max(MIN_SPREAD)
                    })
                    .collect();
                Self::ZScore { mean, std }
            }
        }
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        match self {
            Self::Limits { min, .. } => min.len(),
            Self::ZScore { mean, .. } => mean.len(),
        }
    }

    /// Normalizes row-major `data` in place.
    pub fn normalize(&self, data: &mut [f32]) {
        let w = self.width();
        for (i, x) in data.iter_mut().enumerate() {
            let j = i % w;
            *x = match self {
                Self::Limits { min, max } => {
                    2.0 * (*x - min[j]) / (max[j] - min[j]).max(MIN_SPREAD) - 1.0
                }
                Self::ZScore { mean, std } => (*x - mean[j]) / std[j],
            };
        }
    }

    /// Inverts [`Normalizer::normalize`] in place (the limits normalizer clips to [−1, 1] first).
    pub fn unnormalize(&self, data: &mut [f32]) {
        let w = self.width();
        for (i, x) in data.iter_mut().enumerate() {
            let j = i % w;
            *x = match self {
                Self::Limits { min, max } => {
                    (x.clamp(-1.0, 1.0) + 1.0) / 2.0 * (max[j] - min[j]).max(MIN_SPREAD) + min[j]
                }
                Self::ZScore { mean, std } => *x * std[j] + mean[j],
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_map_onto_minus_one_one_and_back() {
        let data = vec![0.0, 10.0, 2.0, 30.0, 4.0, 20.0];
        let n = Normalizer::fit(NormalizerKind::Limits, &data, 2);
        let mut x = data.clone();
        n.normalize(&mut x);
        assert_eq!(x, vec![-1.0, -1.0, 0.0, 1.0, 1.0, 0.0]);
        n.unnormalize(&mut x);
        assert_eq!(x, data);
        let mut outside = vec![3.0, 40.0];
        n.normalize(&mut outside);
        n.unnormalize(&mut outside);
        assert_eq!(outside, vec![3.0, 30.0], "un-normalizing clips to the fitted range");
    }

    #[test]
    fn zscore_has_zero_mean_unit_std_and_constant_columns_survive() {
        let data: Vec<f32> = (0..1000).flat_map(|i| [i as f32, 5.0]).collect();
        let n = Normalizer::fit(NormalizerKind::ZScore, &data, 2);
        let mut x = data.clone();
        n.normalize(&mut x);
        let col0: Vec<f32> = x.iter().step_by(2).copied().collect();
        let mean = col0.iter().sum::<f32>() / 1000.0;
        let var = col0.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 1000.0;
        assert!(mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3);
        assert!(x.iter().skip(1).step_by(2).all(|v| *v == 0.0));
        n.unnormalize(&mut x);
        assert!(x.iter().zip(&data).all(|(a, b)| (a - b).abs() < 1e-3));
        let json = serde_json::to_string(&n).unwrap();
        assert_eq!(serde_json::from_str::<Normalizer>(&json).unwrap(), n);
    }
}
