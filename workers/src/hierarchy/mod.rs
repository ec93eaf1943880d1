//! Planning-based subgoal extraction and the hierarchical dataset (paper §3.1, Fig. 3, Alg. 1,
//! eq. 3, appendix H.2.1; baselines of appendix I.2), as stages that are pure functions of their
//! inputs and a seed:
//!
//! 1. cluster the episodes by (initial, terminal) state ([`crate::cluster`]), after splicing
//!    `cluster.splice` consecutive ones into each trajectory on the long-horizon maps;
//! 2. train the distance critic on the whole dataset ([`crate::critic`]);
//! 3. per cluster: sample the search buffer, predict the pairwise distances, cut legs ≥ MaxDist,
//!    Floyd–Warshall, Alg. 1 from the cluster's initial to its terminal state ([`crate::graph`]);
//!    where the cut graph has no route, the search is repeated with MaxDist doubled, up to four
//!    times (a choice: the paper is silent), and the cluster's stats say so;
//! 4. cut every trajectory of the cluster into segments ending at the subgoals, resampled to M
//!    states (`segments.short = "pad"` pads shorter stretches instead), and write the dataset
//!    ([`store`]).
//!
//! The cluster's initial and terminal states are those of its member nearest the centroid (real
//! states: a mean of positions could lie inside a wall). The return label y of a cluster is the
//! largest normalized return of its trajectories, returns min-max normalized over all episodes.
//!
//! With a baseline extractor (TS, RS, VS) there is no critic and no graph: each trajectory gets its
//! own subgoals, spaced like the planner's (every MaxDist strides of `stride` steps), and its own
//! goal sequence.

pub mod baselines;
pub mod extract;
pub mod store;

use hdmi_shared::serde_defaults::is_one;
use serde::{Deserialize, Serialize};

use crate::critic::{CriticConfig, CriticDataConfig, CriticLoopConfig, CriticModelConfig};
use crate::error::{Result, invalid};
use crate::graph::segments::Anchoring;
use crate::train::{Place, RunConfig};

/// Which extractor makes the subgoals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Extractor {
    /// Critic + graph search per cluster (the paper's method).
    Sorb,
    /// Time-sample.
    Time,
    /// Route-sample.
    Route,
    /// Value-sample.
    Value,
}

/// `hdmi subgoals extract --config FILE.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtractConfig {
    /// Seed and device.
    #[serde(default)]
    pub run: RunConfig,
    /// The dataset, and the critic's distance unit and goal relabelling.
    pub data: CriticDataConfig,
    /// The extractor.
    #[serde(default = "default_extractor")]
    pub extractor: Extractor,
    /// Clustering.
    #[serde(default)]
    pub cluster: ClusterConfig,
    /// The critic's networks.
    #[serde(default)]
    pub critic: CriticModelConfig,
    /// The critic's optimization loop.
    #[serde(default)]
    pub critic_train: CriticLoopConfig,
    /// Graph search.
    #[serde(default)]
    pub search: SearchConfig,
    /// Segments for the trajectory diffuser.
    #[serde(default)]
    pub segments: SegmentConfig,
}

fn default_extractor() -> Extractor {
    Extractor::Sorb
}

/// Clustering settings (H.2.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Trajectories per cluster, about (paper: 1000); k = ⌈trajectories / this⌉.
    pub target_size: usize,
    /// Consecutive episodes spliced into one trajectory before clustering (1: none), as the paper
    /// does on its long-horizon maps ([`crate::cluster::splice_episodes`]). Only the subgoal
    /// extraction sees the spliced trajectories; the critic and the flat model read the dataset's
    /// own episodes.
    #[serde(skip_serializing_if = "is_one")]
    pub splice: usize,
    /// Trajectories shorter than this are left out.
    pub min_episode_len: usize,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        Self { target_size: 1000, splice: 1, min_episode_len: 10 }
    }
}

/// Graph-search settings (Table 7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// Nodes sampled from each cluster (1000).
    pub buffer_size: usize,
    /// Δ_g: legs at or above this many strides are cut (5).
    pub max_dist: f32,
    /// At most this many subgoals per sequence.
    pub max_subgoals: usize,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self { buffer_size: 1000, max_dist: 5.0, max_subgoals: 32 }
    }
}

/// Segment settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmentConfig {
    /// States per segment M (the trajectory diffuser's horizon).
    pub states: usize,
    /// Stretches of fewer than M raw states: stretched in time (default) or padded with their
    /// subgoal. Left out of the serialized config at its default, so that extraction configs from
    /// before this option keep their content addresses (and their cached artifacts).
    #[serde(skip_serializing_if = "crate::graph::segments::ShortSegments::is_default")]
    pub short: crate::graph::segments::ShortSegments,
    /// Which of its cluster's subgoals a trajectory takes (the paper is silent on one it never
    /// passes near; [`crate::graph::segments`]). Unset: every one, its closest state over the
    /// whole state replaced by it, as the paper writes. A radius: only those whose closest state,
    /// over the goal dims (`data.goal_dims`), lies within it; the trajectory's own path runs past
    /// the others. Left out of the serialized config when unset (content addresses as before).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub anchor_radius: Option<f32>,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self { states: 20, short: Default::default(), anchor_radius: None }
    }
}

impl ExtractConfig {
    /// Parses a `hdmi subgoals extract` config file into the config and its place (the output
    /// folder, the dataset); `origin` names the file in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<(Self, Place)> {
        let (cfg, place): (Self, Place) = Place::split_toml(text, origin)?;
        cfg.validate()?;
        Ok((cfg, place))
    }

    /// Checks every field; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        self.critic_config().validate().map_err(|e| match e {
            crate::Error::InvalidConfig { field, problem } => {
                let field = field
                    .strip_prefix("train.")
                    .map_or(field.clone(), |f| format!("critic_train.{f}"));
                invalid(&field, problem)
            }
            other => other,
        })?;
        if self.cluster.target_size < 1 {
            return Err(invalid("cluster.target_size", "must be at least 1"));
        }
        if self.cluster.splice < 1 {
            return Err(invalid("cluster.splice", "must be at least 1 (1: no splicing)"));
        }
        if self.search.buffer_size < 2 {
            return Err(invalid("search.buffer_size", "must be at least 2"));
        }
        if !(self.search.max_dist > 0.0 && self.search.max_dist.is_finite()) {
            return Err(invalid("search.max_dist", "must be a positive number of strides"));
        }
        if self.search.max_dist >= self.critic.bins as f32 {
            return Err(invalid(
                "search.max_dist",
                format!("must be below the critic's cap critic.bins = {}", self.critic.bins),
            ));
        }
        if self.segments.states < 2 {
            return Err(invalid("segments.states", "must be at least 2"));
        }
        if self.segments.anchor_radius.is_some_and(|r| !(r > 0.0 && r.is_finite())) {
            return Err(invalid("segments.anchor_radius", "must be a positive distance"));
        }
        Ok(())
    }

    /// How a trajectory's states are matched to its cluster's subgoals (`segments.anchor_radius`),
    /// for states of `dim` values.
    pub fn anchoring(&self, dim: usize) -> Anchoring {
        match self.segments.anchor_radius {
            Some(r) => Anchoring::within(self.data.goal_dims.min(dim), r),
            None => Anchoring::every(dim),
        }
    }

    /// The critic's own run (in `critic/` of the extraction's folder: [`critic_place`]).
    pub fn critic_config(&self) -> CriticConfig {
        CriticConfig {
            run: self.run.clone(),
            data: self.data.clone(),
            critic: self.critic.clone(),
            train: self.critic_train.clone(),
        }
    }
}

/// Where a whole extraction in `place` trains its critic: `critic/` of its folder.
pub fn critic_place(place: &Place) -> Place {
    place.with_out(place.out.join("critic"))
}
