//! The hierarchical dataset on disk: `hierarchy.safetensors` (the arrays) and `manifest.json`
//! (source dataset hash, config, seed, per-cluster statistics, stage times, and the arrays' file
//! hash). Both are written to temporary names and renamed into place.
//!
//! Arrays (f32 unless noted; S = state size, A = action size):
//! - `goal_sequences` (G, N, S): τ_g, from the initial state through the subgoals to the terminal
//!   state, padded to N by repeating the terminal state; `goal_lengths` (G,) i64 real lengths;
//!   `goal_returns` (G,) the return label y ∈ [0, 1]; `goal_sources` (G,) i64: the cluster (SoRB)
//!   or the episode (baselines) it came from;
//! - `segments` (P, M, S): τ_s, each ending at its subgoal; `segment_goal` (P,) i64 the goal
//!   sequence it belongs to; `segment_index` (P,) i64 which subgoal it ends at (1-based position in
//!   the goal sequence); `segment_actions` (P, M − 1, A): the dataset's action at the raw state
//!   each of a segment's first M − 1 states was interpolated from, so that the inverse dynamics
//!   can learn F(τ_s[j], τ_s[j + 1]) → a at the trajectory diffuser's own resolution;
//!   `segment_steps` (P,) i64: the env steps the segment spans before it was brought to M states
//!   (its consecutive states are `segment_steps / (M − 1)` env steps apart);
//! - `transitions_states`, `transitions_actions`, `transitions_next_states` (R, S | A | S): the
//!   within-episode (s_t, a_t, s_{t+1}) triples for the inverse dynamics.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdmi_shared::fs::Staging;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::{Error, Result};
use crate::train::data::file_sha256;

/// The arrays file.
pub const ARRAYS_FILE: &str = "hierarchy.safetensors";
/// The manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The manifest format this code writes and reads.
pub const FORMAT: u32 = 3;

/// What one cluster (or, for the baselines, all episodes together) gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterStats {
    /// Cluster index.
    pub cluster: usize,
    /// Trajectories in it.
    pub trajectories: usize,
    /// Subgoals between its initial and terminal states (mean over its sequences for baselines).
    pub subgoals: f64,
    /// Search-buffer nodes (0 for baselines).
    pub nodes: usize,
    /// Edges below MaxDist (0 for baselines).
    pub edges: usize,
    /// Strongly connected components of the graph (0 for baselines).
    pub components: usize,
    /// Return label y.
    pub return_label: f32,
    /// The normalized returns of its trajectories, which share its sequence: min, mean, max
    /// (absent in datasets extracted before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub member_returns: Option<[f32; 3]>,
    /// Raw segment lengths in env steps, before resampling: min, mean, max.
    pub segment_steps: [f64; 3],
    /// The MaxDist its subgoals were searched at, when the graph cut at `search.max_dist` had no
    /// route to its terminal state and the search widened it (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub widened_max_dist: Option<f32>,
}

/// `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: u32,
    /// The source dataset file.
    pub source: PathBuf,
    /// Its sha256.
    pub source_sha256: String,
    /// The resolved extraction config.
    pub config: serde_json::Value,
    /// The seed.
    pub seed: u64,
    /// Per cluster.
    pub clusters: Vec<ClusterStats>,
    /// Wall time per stage, seconds.
    pub stage_seconds: BTreeMap<String, f64>,
    /// sha256 of [`ARRAYS_FILE`].
    pub arrays_sha256: String,
}

/// The arrays, in memory.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Arrays {
    /// State size S.
    pub state_dim: usize,
    /// Action size A.
    pub action_dim: usize,
    /// Padded length N of the goal sequences.
    pub goal_len: usize,
    /// States per segment M.
    pub segment_len: usize,
    /// (G, N, S).
    pub goal_sequences: Vec<f32>,
    /// (G,).
    pub goal_lengths: Vec<i64>,
    /// (G,).
    pub goal_returns: Vec<f32>,
    /// (G,).
    pub goal_sources: Vec<i64>,
    /// (P, M, S).
    pub segments: Vec<f32>,
    /// (P, M − 1, A).
    pub segment_actions: Vec<f32>,
    /// (P,).
    pub segment_goal: Vec<i64>,
    /// (P,).
    pub segment_index: Vec<i64>,
    /// (P,).
    pub segment_steps: Vec<i64>,
    /// (R, S).
    pub transitions_states: Vec<f32>,
    /// (R, A).
    pub transitions_actions: Vec<f32>,
    /// (R, S).
    pub transitions_next_states: Vec<f32>,
}

impl Arrays {
    /// Goal sequences G.
    pub fn goals(&self) -> usize {
        self.goal_lengths.len()
    }

    /// Segments P.
    pub fn segment_count(&self) -> usize {
        self.segment_goal.len()
    }

    /// Goal sequence `g`: (N, S) values.
    pub fn goal_sequence(&self, g: usize) -> &[f32] {
        let w = self.goal_len * self.state_dim;
        &self.goal_sequences[g * w..(g + 1) * w]
    }

    /// The goal sequence with the highest return label, its real length only (no padding); none
    /// when there is no sequence.
    pub fn best_goal_sequence(&self) -> Option<&[f32]> {
        let best = (0..self.goals())
            .max_by(|&a, &b| self.goal_returns[a].total_cmp(&self.goal_returns[b]))?;
        let len = (self.goal_lengths[best].max(0) as usize).min(self.goal_len);
        Some(&self.goal_sequence(best)[..len * self.state_dim])
    }

    /// Segment `p`: (M, S) values.
    pub fn segment(&self, p: usize) -> &[f32] {
        let w = self.segment_len * self.state_dim;
        &self.segments[p * w..(p + 1) * w]
    }

    /// Env steps between consecutive states of segment `p` (its raw length over M − 1).
    pub fn segment_stride(&self, p: usize) -> f32 {
        self.segment_steps[p] as f32 / (self.segment_len.max(2) - 1) as f32
    }

    /// Segment `p`'s actions: (M − 1, A) values.
    pub fn segment_actions_of(&self, p: usize) -> &[f32] {
        let w = (self.segment_len - 1) * self.action_dim;
        &self.segment_actions[p * w..(p + 1) * w]
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io { path: path.to_owned(), reason: e.to_string() }
}

fn bad(dir: &Path, problem: String) -> Error {
    Error::Io {
        path: dir.to_owned(),
        reason: format!("not a usable hierarchical dataset: {problem}"),
    }
}

/// Writes the arrays and the manifest into `dir` (the manifest's `arrays_sha256` is filled in).
pub fn write(dir: &Path, arrays: &Arrays, mut manifest: Manifest) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let (s, a) = (arrays.state_dim as i64, arrays.action_dim as i64);
    let f = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).view(shape);
    let i = |v: &[i64]| Tensor::from_slice(v);
    let (g, p) = (arrays.goals() as i64, arrays.segment_count() as i64);
    let r = (arrays.transitions_states.len() / arrays.state_dim.max(1)) as i64;
    let tensors = [
        ("goal_sequences", f(&arrays.goal_sequences, &[g, arrays.goal_len as i64, s])),
        ("goal_lengths", i(&arrays.goal_lengths)),
        ("goal_returns", f(&arrays.goal_returns, &[g])),
        ("goal_sources", i(&arrays.goal_sources)),
        ("segments", f(&arrays.segments, &[p, arrays.segment_len as i64, s])),
        ("segment_actions", f(&arrays.segment_actions, &[p, arrays.segment_len as i64 - 1, a])),
        ("segment_goal", i(&arrays.segment_goal)),
        ("segment_index", i(&arrays.segment_index)),
        ("segment_steps", i(&arrays.segment_steps)),
        ("transitions_states", f(&arrays.transitions_states, &[r, s])),
        ("transitions_actions", f(&arrays.transitions_actions, &[r, a])),
        ("transitions_next_states", f(&arrays.transitions_next_states, &[r, s])),
    ];
    let tmp = Staging::new(dir.join(format!(".{ARRAYS_FILE}.tmp")));
    Tensor::write_safetensors(&tensors, tmp.path())?;
    manifest.arrays_sha256 = file_sha256(tmp.path()).map_err(io(tmp.path()))?;
    tmp.commit(&dir.join(ARRAYS_FILE)).map_err(io(dir))?;
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| bad(dir, e.to_string()))?;
    hdmi_shared::fs::write_atomic(&dir.join(MANIFEST_FILE), (text + "\n").as_bytes())
        .map_err(io(dir))
}

/// Reads the manifest of the dataset in `dir`.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| bad(dir, format!("cannot read {MANIFEST_FILE}: {e}")))?;
    let m: Manifest =
        serde_json::from_str(&text).map_err(|e| bad(dir, format!("{MANIFEST_FILE}: {e}")))?;
    if m.format != FORMAT {
        return Err(bad(dir, format!("manifest format {} (this hdmi reads {FORMAT})", m.format)));
    }
    Ok(m)
}

/// Reads the dataset in `dir`, verifying the arrays' hash, their shapes, and (when given) that it
/// was extracted from the dataset whose sha256 is `source_sha256`.
pub fn read(dir: &Path, source_sha256: Option<&str>) -> Result<(Arrays, Manifest)> {
    let m = read_manifest(dir)?;
    if let Some(sha) = source_sha256
        && sha != m.source_sha256
    {
        return Err(bad(
            dir,
            format!(
                "it was extracted from a dataset with sha256 {}, not this one ({sha})",
                m.source_sha256
            ),
        ));
    }
    let path = dir.join(ARRAYS_FILE);
    let actual =
        file_sha256(&path).map_err(|e| bad(dir, format!("cannot read {ARRAYS_FILE}: {e}")))?;
    if actual != m.arrays_sha256 {
        return Err(bad(
            dir,
            format!("{ARRAYS_FILE} has sha256 {actual}, the manifest says {}", m.arrays_sha256),
        ));
    }
    let tensors: BTreeMap<String, Tensor> = Tensor::read_safetensors(&path)
        .map_err(|e| bad(dir, format!("{ARRAYS_FILE}: {e}")))?
        .into_iter()
        .collect();
    let get = |name: &str, dims: usize| {
        let t =
            tensors.get(name).ok_or_else(|| bad(dir, format!("{ARRAYS_FILE} has no `{name}`")))?;
        if t.dim() != dims {
            return Err(bad(dir, format!("`{name}` has {} axes, not {dims}", t.dim())));
        }
        Ok(t.shallow_clone())
    };
    let floats = |t: &Tensor| Vec::<f32>::try_from(&t.to_kind(Kind::Float).flatten(0, -1));
    let ints = |t: &Tensor| Vec::<i64>::try_from(&t.to_kind(Kind::Int64).flatten(0, -1));
    let goals = get("goal_sequences", 3)?;
    let segments = get("segments", 3)?;
    let actions = get("transitions_actions", 2)?;
    let [_, n, s] = goals.size()[..] else { unreachable!("checked: 3 axes") };
    let m_len = segments.size()[1];
    let arrays = Arrays {
        state_dim: s as usize,
        action_dim: actions.size()[1] as usize,
        goal_len: n as usize,
        segment_len: m_len as usize,
        goal_sequences: floats(&goals)?,
        goal_lengths: ints(&get("goal_lengths", 1)?)?,
        goal_returns: floats(&get("goal_returns", 1)?)?,
        goal_sources: ints(&get("goal_sources", 1)?)?,
        segments: floats(&segments)?,
        segment_actions: floats(&get("segment_actions", 3)?)?,
        segment_goal: ints(&get("segment_goal", 1)?)?,
        segment_index: ints(&get("segment_index", 1)?)?,
        segment_steps: ints(&get("segment_steps", 1)?)?,
        transitions_states: floats(&get("transitions_states", 2)?)?,
        transitions_actions: floats(&actions)?,
        transitions_next_states: floats(&get("transitions_next_states", 2)?)?,
    };
    if arrays.goal_lengths.len() * arrays.goal_len * arrays.state_dim != arrays.goal_sequences.len()
        || arrays.segment_goal.len() != arrays.segment_index.len()
        || arrays.segment_goal.len() != arrays.segment_steps.len()
        || arrays.segment_steps.iter().any(|&n| n < 1)
        || arrays.segment_actions.len()
            != arrays.segment_count() * arrays.segment_len.saturating_sub(1) * arrays.action_dim
        || arrays.segment_goal.iter().any(|&g| g < 0 || g as usize >= arrays.goals())
    {
        return Err(bad(dir, "the arrays' sizes disagree with each other".into()));
    }
    Ok((arrays, m))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_goal_sequence_has_the_highest_label_and_its_real_length() {
        // Three sequences of N = 3 one-value states: lengths 3, 2, 3; labels 0.2, 0.9, 0.5.
        let a = Arrays {
            state_dim: 1,
            goal_len: 3,
            goal_sequences: vec![1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 7.0, 8.0, 9.0],
            goal_lengths: vec![3, 2, 3],
            goal_returns: vec![0.2, 0.9, 0.5],
            ..Arrays::default()
        };
        assert_eq!(a.best_goal_sequence(), Some(&[4.0, 5.0][..]));
        assert_eq!(Arrays::default().best_goal_sequence(), None);
    }
}
