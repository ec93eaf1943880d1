//! D4RL's normalized score: one formula for the evaluation, the report and `hdmi env`.

use serde::{Deserialize, Serialize};

/// The two returns that normalize a return (D4RL's REF_MIN and REF_MAX).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefScores {
    /// REF_MIN: the random policy's mean return (score 0).
    pub min: f64,
    /// REF_MAX: the expert's mean return (score 100).
    pub max: f64,
}

impl RefScores {
    /// D4RL's normalized score of `episode_return`: 100 · (return − min) / (max − min).
    pub fn normalize(&self, episode_return: f64) -> f64 {
        100.0 * (episode_return - self.min) / (self.max - self.min)
    }

    /// A spread of returns (a standard error, a standard deviation) on the score's scale.
    pub fn normalize_spread(&self, spread: f64) -> f64 {
        100.0 * spread / (self.max - self.min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_random_policy_scores_0_and_the_expert_100() {
        // D4RL's maze2d-umaze-v1 (d4rl/infos.py): REF_MIN 23.85, REF_MAX 161.86.
        let r = RefScores { min: 23.85, max: 161.86 };
        assert_eq!(r.normalize(23.85), 0.0);
        assert!((r.normalize(161.86) - 100.0).abs() < 1e-12);
        assert!((r.normalize(92.855) - 50.0).abs() < 1e-12);
        assert!((r.normalize_spread(13.801) - 10.0).abs() < 1e-12);
    }
}
