//! The extraction pipeline: dataset → clusters → critic → per-cluster graph search → segments →
//! the hierarchical dataset (see the module above for the method and its choices).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use hdmi_shared::{D4rlDataset, Episode};
use petgraph::graph::DiGraph;
use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;

use super::store::{self, Arrays, ClusterStats, Manifest};
use super::{ExtractConfig, Extractor, baselines, critic_place};
use crate::cluster::{EpisodeClusters, cluster_episodes};
use crate::critic::{Critic, DistanceCritic, GoalSampling, GoalTransitions};
use crate::error::{Error, Result, invalid};
use crate::graph::segments::{
    Anchoring, ShortSegments, anchor_subgoals, segment_positions, segments,
};
use crate::graph::subgoals::{Widened, widening_search};
use crate::train::{Place, Trainer, checkpoint};

/// Reports progress: a stage starts with a number of units, units get done.
pub trait Progress {
    /// Stage `name` begins, with `total` units of work.
    fn stage(&mut self, name: &str, total: u64);
    /// `done` units of the current stage are finished.
    fn advance(&mut self, done: u64);
}

/// What [`extract`] did.
#[derive(Clone, Debug)]
pub struct Summary {
    /// The manifest written.
    pub manifest: Manifest,
    /// Goal sequences written.
    pub goal_sequences: usize,
    /// Segments written.
    pub segments: usize,
    /// Time to write (and verify) the dataset, seconds.
    pub write_seconds: f64,
}

/// One cluster's graph search result.
pub struct ClusterPlan {
    /// Subgoal states, rows of S values, between the initial and terminal states.
    pub subgoals: Vec<f32>,
    /// Search-buffer nodes.
    pub nodes: usize,
    /// Edges below MaxDist.
    pub edges: usize,
    /// Strongly connected components.
    pub components: usize,
    /// The MaxDist the sequence was found at: `search.max_dist`, or a multiple of it when the
    /// graph cut at `search.max_dist` had no route to the terminal state.
    pub max_dist: f32,
}

/// How many times a cluster's search doubles MaxDist before it gives up (see [`plan_cluster`]).
const WIDENINGS: usize = 4;

/// Runs the whole extraction of `cfg` on `data` (the file `place.data`, whose sha256 is
/// `sha256`) in this process, writing the hierarchical dataset into `place.out`: the stages
/// below, one after the other, exactly as the distributed job runs them as separate tasks.
pub fn extract(
    cfg: &ExtractConfig,
    place: &Place,
    data: &D4rlDataset,
    sha256: &str,
    progress: &mut dyn Progress,
) -> Result<Summary> {
    cfg.validate()?;
    place.validate()?;
    crate::set_threads(place.threads);
    let mut times = BTreeMap::new();

    let clock = Instant::now();
    progress.stage("cluster", 1);
    let clusters = cluster_stage(cfg, data)?;
    progress.advance(1);
    times.insert("cluster".to_owned(), clock.elapsed().as_secs_f64());

    let critic = if cfg.extractor == Extractor::Sorb {
        let clock = Instant::now();
        let critic = critic_stage(cfg, data, sha256, &critic_place(place), progress)?;
        times.insert("critic".to_owned(), clock.elapsed().as_secs_f64());
        Some(critic)
    } else {
        None
    };

    let clock = Instant::now();
    let part = subgoal_stage(cfg, data, &clusters, critic.as_ref(), Shard::ALL, progress)?;
    times.insert("subgoals".to_owned(), clock.elapsed().as_secs_f64());
    assemble(cfg, place, sha256, vec![part], times, progress)
}

/// Stage 1: clusters the episodes (deterministic given the config's seed).
pub fn cluster_stage(cfg: &ExtractConfig, data: &D4rlDataset) -> Result<EpisodeClusters> {
    let c = &cfg.cluster;
    cluster_episodes(data, c.target_size, c.splice, c.min_episode_len, cfg.run.seed)
        .map_err(|e| invalid("cluster", e.to_string()))
}

/// The clusters file of a cluster task's output folder.
pub const CLUSTERS_FILE: &str = "clusters.json";

/// Writes clusters into `dir/clusters.json` (atomically).
pub fn save_clusters(dir: &Path, clusters: &EpisodeClusters) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| invalid(&dir.display().to_string(), e.to_string()))?;
    let text = serde_json::to_vec(clusters).map_err(|e| invalid("clusters", e.to_string()))?;
    let path = dir.join(CLUSTERS_FILE);
    hdmi_shared::fs::write_atomic(&path, &text)
        .map_err(|e| invalid(&path.display().to_string(), e.to_string()))
}

/// Reads `dir/clusters.json`, checking it against the dataset it indexes.
pub fn load_clusters(dir: &Path, data: &D4rlDataset) -> Result<EpisodeClusters> {
    let path = dir.join(CLUSTERS_FILE);
    let name = path.display().to_string();
    let text = std::fs::read(&path).map_err(|e| invalid(&name, e.to_string()))?;
    let c: EpisodeClusters =
        serde_json::from_slice(&text).map_err(|e| invalid(&name, e.to_string()))?;
    let rows = data.observations.len();
    if c.labels.len() != c.episodes.len()
        || c.episodes.iter().any(|e| e.start >= e.end || e.end > rows)
        || c.labels.iter().any(|&l| l >= c.k())
    {
        return Err(invalid(&name, format!("does not index this dataset of {rows} rows")));
    }
    Ok(c)
}

/// Stage 2 (SoRB only): trains the distance critic in `place`, or resumes it there (a finished
/// one is reused).
pub fn critic_stage(
    cfg: &ExtractConfig,
    data: &D4rlDataset,
    sha256: &str,
    place: &Place,
    progress: &mut dyn Progress,
) -> Result<DistanceCritic> {
    let ccfg = cfg.critic_config();
    let sampling = GoalSampling {
        stride: ccfg.data.stride,
        bins: ccfg.critic.bins as usize,
        future_goal_prob: ccfg.data.future_goal_prob,
    };
    let discrete = ccfg.critic.algorithm == crate::critic::Algorithm::Iqn;
    let transitions = GoalTransitions::new(
        data,
        hdmi_shared::Segmentation::Flags,
        ccfg.data.goal_dims,
        discrete,
        sampling,
        sha256.to_owned(),
    )?;
    let steps = ccfg.train.steps;
    let learner = Critic::new(ccfg, transitions)?;
    let mut trainer = match checkpoint::latest_intact(&place.out) {
        Some(dir) => Trainer::resume(learner, place, &dir)?,
        None => Trainer::new(learner, place)?,
    };
    progress.stage("critic", steps);
    progress.advance(trainer.step());
    let last = trainer.run(|l| progress.advance(l.step))?;
    drop(trainer);
    DistanceCritic::load(&last, None)
}

/// Which clusters a subgoal task plans: those with `cluster % count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This shard.
    pub index: usize,
    /// Shards in all.
    pub count: usize,
}

impl Shard {
    /// Every cluster.
    pub const ALL: Self = Self { index: 0, count: 1 };

    fn has(self, cluster: usize) -> bool {
        cluster % self.count.max(1) == self.index
    }
}

/// What a subgoal task produces: its clusters' goal sequences (indexed locally), segments and
/// inverse-dynamics triples, and their statistics.
#[derive(Clone, Debug)]
pub struct Part {
    /// The arrays (goal sequences padded to this part's longest).
    pub arrays: Arrays,
    /// Per planned cluster.
    pub stats: Vec<ClusterStats>,
}

/// Stage 3: Alg. 1 (or a baseline rule) on the clusters of `shard`.
pub fn subgoal_stage(
    cfg: &ExtractConfig,
    data: &D4rlDataset,
    clusters: &EpisodeClusters,
    critic: Option<&DistanceCritic>,
    shard: Shard,
    progress: &mut dyn Progress,
) -> Result<Part> {
    let s = data.observations.width;
    let returns = normalized_returns(data, &clusters.episodes);
    let k = clusters.k();
    let mine: Vec<usize> = (0..k).filter(|&c| shard.has(c)).collect();
    progress.stage("subgoals", mine.len() as u64);
    let mut arrays = Arrays {
        state_dim: s,
        action_dim: data.actions.width,
        segment_len: cfg.segments.states,
        ..Default::default()
    };
    let mut sequences: Vec<(Vec<f32>, f32, i64)> = Vec::new();
    let mut stats = Vec::new();
    for (done, &c) in mine.iter().enumerate() {
        let members: Vec<usize> =
            (0..clusters.episodes.len()).filter(|&e| clusters.labels[e] == c).collect();
        progress.advance(done as u64);
        if members.is_empty() {
            continue;
        }
        let episodes: Vec<Episode> = members.iter().map(|&e| clusters.episodes[e]).collect();
        let label = members.iter().map(|&e| returns[e]).fold(0.0f32, f32::max);
        let lowest = members.iter().map(|&e| returns[e]).fold(f32::INFINITY, f32::min);
        let mean = members.iter().map(|&e| returns[e]).sum::<f32>() / members.len() as f32;
        let mut seg_steps = Vec::new();
        let subgoal_count;
        let mut plan_stats = (0, 0, 0);
        let mut widened_max_dist = None;
        if let Some(critic) = critic {
            let rep = representative(data, clusters, &members);
            let (start, terminal) = (
                data.observations.row(rep.start).to_vec(),
                data.observations.row(rep.end - 1).to_vec(),
            );
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.run.seed);
            rng.set_stream(c as u64 + 1);
            let plan = plan_cluster(critic, data, &episodes, &start, &terminal, cfg, &mut rng)
                .map_err(|e| invalid(&format!("cluster {c}"), e.to_string()))?;
            plan_stats = (plan.nodes, plan.edges, plan.components);
            widened_max_dist = (plan.max_dist != cfg.search.max_dist).then_some(plan.max_dist);
            subgoal_count = (plan.subgoals.len() / s) as f64;
            let g = sequences.len() as i64;
            let mut seq = start.clone();
            seq.extend_from_slice(&plan.subgoals);
            seq.extend_from_slice(&terminal);
            sequences.push((seq, label, c as i64));
            for e in &episodes {
                add_segments(
                    &mut arrays,
                    data,
                    e,
                    &plan.subgoals,
                    (g, cfg.segments.short, cfg.anchoring(s)),
                    &mut seg_steps,
                );
            }
        } else {
            let interval = (cfg.search.max_dist * cfg.data.stride as f32).max(1.0) as usize;
            let mut total = 0usize;
            for (&m, e) in members.iter().zip(&episodes) {
                let traj = &data.observations.data[e.start * s..e.end * s];
                let k = e.len().div_ceil(interval).max(1);
                let idx = match cfg.extractor {
                    Extractor::Time => baselines::time_sample(e.len(), k),
                    Extractor::Route => baselines::route_sample(traj, s, cfg.data.goal_dims, k),
                    _ => baselines::value_sample(&data.rewards[e.start..e.end - 1], interval),
                };
                total += idx.len();
                let subgoals: Vec<f32> =
                    idx.iter().flat_map(|&t| traj[t * s..(t + 1) * s].to_vec()).collect();
                let g = sequences.len() as i64;
                let mut seq = traj[..s].to_vec();
                seq.extend_from_slice(&subgoals);
                seq.extend_from_slice(&traj[traj.len() - s..]);
                sequences.push((seq, returns[m], m as i64));
                add_segments(
                    &mut arrays,
                    data,
                    e,
                    &subgoals,
                    (g, cfg.segments.short, cfg.anchoring(s)),
                    &mut seg_steps,
                );
            }
            subgoal_count = total as f64 / members.len() as f64;
        }
        for e in &episodes {
            for t in e.start..e.end - 1 {
                arrays.transitions_states.extend_from_slice(data.observations.row(t));
                arrays.transitions_actions.extend_from_slice(data.actions.row(t));
                arrays.transitions_next_states.extend_from_slice(data.observations.row(t + 1));
            }
        }
        let mean_steps = seg_steps.iter().sum::<usize>() as f64 / seg_steps.len().max(1) as f64;
        stats.push(ClusterStats {
            cluster: c,
            trajectories: members.len(),
            subgoals: subgoal_count,
            nodes: plan_stats.0,
            edges: plan_stats.1,
            components: plan_stats.2,
            return_label: label,
            member_returns: Some([lowest, mean, label]),
            segment_steps: [
                seg_steps.iter().copied().min().unwrap_or(0) as f64,
                mean_steps,
                seg_steps.iter().copied().max().unwrap_or(0) as f64,
            ],
            widened_max_dist,
        });
        if let Some(d) = widened_max_dist {
            let at = cfg.search.max_dist;
            tracing::warn!("cluster {c}: no route with legs under MaxDist {at}; searched at {d}");
        }
    }
    progress.advance(mine.len() as u64);
    arrays.goal_len = sequences.iter().map(|(q, _, _)| q.len() / s).max().unwrap_or(2);
    for (seq, label, source) in &sequences {
        push_goal_sequence(&mut arrays, seq, *label, *source);
    }
    Ok(Part { arrays, stats })
}

/// Appends one goal sequence, padded to `arrays.goal_len` by repeating its last state.
fn push_goal_sequence(arrays: &mut Arrays, seq: &[f32], label: f32, source: i64) {
    let s = arrays.state_dim;
    let len = seq.len() / s;
    arrays.goal_sequences.extend_from_slice(seq);
    for _ in len..arrays.goal_len {
        arrays.goal_sequences.extend_from_slice(&seq[seq.len() - s..]);
    }
    arrays.goal_lengths.push(len as i64);
    arrays.goal_returns.push(label);
    arrays.goal_sources.push(source);
}

/// Stage 4: merges the parts into one hierarchical dataset in `out` (goal sequences re-padded to
/// the longest, segment indices shifted), with the merged statistics and stage times.
pub fn assemble(
    cfg: &ExtractConfig,
    place: &Place,
    sha256: &str,
    parts: Vec<Part>,
    times: BTreeMap<String, f64>,
    progress: &mut dyn Progress,
) -> Result<Summary> {
    let out = &place.out;
    let clock = Instant::now();
    progress.stage("write", 1);
    let first = parts.first().ok_or_else(|| invalid("assemble", "no part to assemble"))?;
    let s = first.arrays.state_dim;
    let mut arrays = Arrays {
        state_dim: s,
        action_dim: first.arrays.action_dim,
        segment_len: first.arrays.segment_len,
        goal_len: parts.iter().map(|p| p.arrays.goal_len).max().unwrap_or(2),
        ..Default::default()
    };
    let mut stats = Vec::new();
    for part in parts {
        let a = part.arrays;
        if (a.state_dim, a.action_dim, a.segment_len) != (s, arrays.action_dim, arrays.segment_len)
        {
            return Err(invalid(
                "assemble",
                "the parts have different state, action or segment sizes",
            ));
        }
        let offset = arrays.goals() as i64;
        for g in 0..a.goals() {
            let len = a.goal_lengths[g] as usize;
            push_goal_sequence(
                &mut arrays,
                &a.goal_sequence(g)[..len * s],
                a.goal_returns[g],
                a.goal_sources[g],
            );
        }
        arrays.segments.extend_from_slice(&a.segments);
        arrays.segment_actions.extend_from_slice(&a.segment_actions);
        arrays.segment_goal.extend(a.segment_goal.iter().map(|g| g + offset));
        arrays.segment_index.extend_from_slice(&a.segment_index);
        arrays.segment_steps.extend_from_slice(&a.segment_steps);
        arrays.transitions_states.extend_from_slice(&a.transitions_states);
        arrays.transitions_actions.extend_from_slice(&a.transitions_actions);
        arrays.transitions_next_states.extend_from_slice(&a.transitions_next_states);
        stats.extend(part.stats);
    }
    stats.sort_by_key(|c| c.cluster);
    let manifest = Manifest {
        format: store::FORMAT,
        source: place.data.clone(),
        source_sha256: sha256.to_owned(),
        config: serde_json::to_value(cfg).map_err(|e| invalid("config", e.to_string()))?,
        seed: cfg.run.seed,
        clusters: stats,
        stage_seconds: times,
        arrays_sha256: String::new(),
    };
    store::write(out, &arrays, manifest)?;
    progress.advance(1);
    let (_, manifest) = store::read(out, Some(sha256))?;
    Ok(Summary {
        goal_sequences: arrays.goals(),
        segments: arrays.segment_count(),
        manifest,
        write_seconds: clock.elapsed().as_secs_f64(),
    })
}

/// Writes a part into `place.out` (a hierarchical dataset of its own clusters, from the file
/// `place.data`).
pub fn save_part(cfg: &ExtractConfig, place: &Place, sha256: &str, part: &Part) -> Result<()> {
    let manifest = Manifest {
        format: store::FORMAT,
        source: place.data.clone(),
        source_sha256: sha256.to_owned(),
        config: serde_json::to_value(cfg).map_err(|e| invalid("config", e.to_string()))?,
        seed: cfg.run.seed,
        clusters: part.stats.clone(),
        stage_seconds: BTreeMap::new(),
        arrays_sha256: String::new(),
    };
    store::write(&place.out, &part.arrays, manifest)
}

/// Reads a part written by [`save_part`], verifying its hashes.
pub fn load_part(dir: &Path, sha256: &str) -> Result<Part> {
    let (arrays, manifest) = store::read(dir, Some(sha256))?;
    Ok(Part { arrays, stats: manifest.clusters })
}

/// Episode returns, min-max normalized to [0, 1] over `episodes`.
fn normalized_returns(data: &D4rlDataset, episodes: &[Episode]) -> Vec<f32> {
    let raw: Vec<f64> = episodes
        .iter()
        .map(|e| data.rewards[e.start..e.end].iter().map(|&r| f64::from(r)).sum())
        .collect();
    let lo = raw.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = raw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    raw.iter().map(|r| if hi > lo { ((r - lo) / (hi - lo)) as f32 } else { 1.0 }).collect()
}

/// The member whose (first ‖ last) state is nearest the cluster's centroid.
fn representative(data: &D4rlDataset, clusters: &EpisodeClusters, members: &[usize]) -> Episode {
    let dim = clusters.kmeans.dim;
    let c = clusters.labels[members[0]];
    let centre = &clusters.kmeans.centers[c * dim..(c + 1) * dim];
    let dist = |e: &Episode| {
        let f = data.observations.row(e.start).iter().chain(data.observations.row(e.end - 1));
        f.zip(centre).map(|(a, b)| (a - b).powi(2)).sum::<f32>()
    };
    members
        .iter()
        .map(|&m| clusters.episodes[m])
        .min_by(|a, b| dist(a).total_cmp(&dist(b)))
        .expect("members is not empty")
}

/// Alg. 1 on one cluster: the search buffer, its distance graph (legs ≥ MaxDist cut), all-pairs
/// shortest paths, and the subgoal sequence from `start` to `terminal`.
///
/// Choice (the paper is silent): if no route of legs under MaxDist reaches the terminal state
/// (the buffer's samples leave a gap, as on the tiled maps where a cluster's trajectories are
/// few), the search runs again on the graph cut at twice MaxDist, up to [`WIDENINGS`] times. The
/// cluster then gets sparser subgoals rather than failing the extraction; the MaxDist used is in
/// its stats.
pub fn plan_cluster(
    critic: &DistanceCritic,
    data: &D4rlDataset,
    episodes: &[Episode],
    start: &[f32],
    terminal: &[f32],
    cfg: &ExtractConfig,
    rng: &mut ChaCha8Rng,
) -> Result<ClusterPlan> {
    let s = data.observations.width;
    let rows: Vec<usize> = episodes.iter().flat_map(|e| e.start..e.end).collect();
    if rows.is_empty() {
        return Err(Error::Search("the cluster is empty: it has no trajectory to search".into()));
    }
    let n = cfg.search.buffer_size.min(rows.len());
    let mut picked: Vec<usize> = sample(rng, rows.len(), n).into_iter().map(|i| rows[i]).collect();
    picked.sort_unstable();
    let buffer: Vec<f32> = picked.iter().flat_map(|&r| data.observations.row(r).to_vec()).collect();
    let pairwise = critic.pairwise(&buffer, &buffer);
    let from_start = critic.pairwise(start, &buffer);
    let to_terminal = critic.pairwise(&buffer, terminal);
    let direct = critic.pairwise(start, terminal)[0];
    let Widened { sequence, graph: w, max_dist } = widening_search(
        &pairwise,
        &from_start,
        &to_terminal,
        direct,
        cfg.search.max_dist,
        cfg.search.max_subgoals,
        WIDENINGS,
    )?;
    let mut graph = DiGraph::<usize, f32>::with_capacity(n, 0);
    let nodes: Vec<_> = (0..n).map(|i| graph.add_node(i)).collect();
    for i in 0..n {
        for (j, &d) in w.row(i).iter().enumerate() {
            if i != j && d.is_finite() {
                graph.add_edge(nodes[i], nodes[j], d);
            }
        }
    }
    let components = petgraph::algo::kosaraju_scc(&graph).len();
    let subgoals = sequence.iter().flat_map(|&u| buffer[u * s..(u + 1) * s].to_vec()).collect();
    Ok(ClusterPlan { subgoals, nodes: n, edges: graph.edge_count(), components, max_dist })
}

/// Adds episode `e`'s segments toward `subgoals` (those `how` takes) and then its own last state,
/// for goal sequence `g`, recording each raw segment length in env steps. A segment's index is
/// its subgoal's 1-based position in the sequence, so a subgoal not taken leaves a gap. A segment
/// of no steps (a subgoal that anchors where the previous one did, because the trajectory never
/// passes near it) is left out: resampled, it would be M copies of one state. Each segment's
/// M − 1 actions are the dataset's actions at the raw rows its states 0..M−1 were interpolated
/// from.
fn add_segments(
    arrays: &mut Arrays,
    data: &D4rlDataset,
    e: &Episode,
    subgoals: &[f32],
    (g, short, how): (i64, ShortSegments, Anchoring),
    raw_steps: &mut Vec<usize>,
) {
    let s = data.observations.width;
    let traj = &data.observations.data[e.start * s..e.end * s];
    let mut targets = subgoals.to_vec();
    targets.extend_from_slice(&traj[traj.len() - s..]);
    let mut taken = Vec::new();
    let mut anchors = Vec::new();
    for (i, a) in anchor_subgoals(traj, &targets, s, how).into_iter().enumerate() {
        // The last target is the trajectory's own last state: always taken.
        let a = a.or((i == targets.len() / s - 1).then_some(traj.len() / s - 1));
        if let Some(a) = a {
            taken.push(i);
            anchors.push(a);
        }
    }
    let taken_targets: Vec<f32> =
        taken.iter().flat_map(|&i| targets[i * s..(i + 1) * s].to_vec()).collect();
    let mut prev = 0;
    let steps: Vec<usize> = anchors
        .iter()
        .map(|&a| {
            let n = a.saturating_sub(prev);
            prev = a;
            n
        })
        .collect();
    let m = arrays.segment_len;
    let segs = segments(traj, &taken_targets, &anchors, s, m, short);
    for (k, seg) in segs.into_iter().enumerate() {
        if steps[k] == 0 {
            continue;
        }
        raw_steps.push(steps[k]);
        let first = if k == 0 { 0 } else { anchors[k - 1] };
        let positions = segment_positions(steps[k] + 1, m, short);
        for &(lo, _) in &positions[..m.saturating_sub(1)] {
            if lo < steps[k] {
                arrays.segment_actions.extend_from_slice(data.actions.row(e.start + first + lo));
            } else {
                // Holding the subgoal (a padded segment): no push.
                arrays.segment_actions.extend(std::iter::repeat_n(0.0, data.actions.width));
            }
        }
        arrays.segments.extend_from_slice(&seg);
        arrays.segment_goal.push(g);
        arrays.segment_index.push(taken[k] as i64 + 1);
        arrays.segment_steps.push(steps[k] as i64);
    }
}

#[cfg(test)]
mod tests {
    use hdmi_shared::{EpisodeEnd, Rows};

    use super::*;

    /// A walk along x, state t = (t, 0), whose action at t is (t, −1): an action names its row.
    fn walk(t_len: usize) -> (D4rlDataset, Episode) {
        let mut d =
            D4rlDataset { observations: Rows::new(2), actions: Rows::new(2), ..Default::default() };
        for t in 0..t_len {
            d.observations.push(&[t as f32, 0.0]);
            d.actions.push(&[t as f32, -1.0]);
        }
        (d, Episode { start: 0, end: t_len, ended_by: EpisodeEnd::Timeout })
    }

    #[test]
    fn segment_actions_are_those_of_the_rows_the_states_were_interpolated_from() {
        let (data, e) = walk(31);
        let m = 6;
        let mut arrays =
            Arrays { state_dim: 2, action_dim: 2, segment_len: m, ..Arrays::default() };
        let mut steps = Vec::new();
        // Subgoals beside rows 10 and 25; the episode's last state (row 30) ends the third segment.
        add_segments(
            &mut arrays,
            &data,
            &e,
            &[10.0, 0.5, 25.0, 0.5],
            (0, ShortSegments::Stretch, Anchoring::every(2)),
            &mut steps,
        );
        assert_eq!(steps, [10, 15, 5]);
        assert_eq!(arrays.segment_count(), 3);
        assert_eq!(arrays.segment_actions.len(), 3 * (m - 1) * 2);
        let rows = |p: usize| -> Vec<f32> {
            arrays.segment_actions_of(p).chunks_exact(2).map(|a| a[0]).collect()
        };
        // Rows 0..=10 resampled to 6 states lie at rows 0, 2, 4, 6, 8 (and 10).
        assert_eq!(rows(0), [0.0, 2.0, 4.0, 6.0, 8.0]);
        // Rows 10..=25: positions 10, 13, 16, 19, 22.
        assert_eq!(rows(1), [10.0, 13.0, 16.0, 19.0, 22.0]);
        // Rows 25..=30, upsampled: positions 25, 26, 27, 28, 29.
        assert_eq!(rows(2), [25.0, 26.0, 27.0, 28.0, 29.0]);
        for p in 0..3 {
            // Every state's x lies on or after its action's row and before the next one.
            for (j, a) in arrays.segment_actions_of(p).chunks_exact(2).enumerate() {
                let x = arrays.segment(p)[j * 2];
                assert!(a[0] <= x && x < a[0] + 1.0, "segment {p} state {j}: x {x}, row {}", a[0]);
                assert_eq!(a[1], -1.0);
            }
        }
        // Padded: a 3-row stretch keeps its two steps' actions, then holds (no push).
        let mut padded =
            Arrays { state_dim: 2, action_dim: 2, segment_len: m, ..Arrays::default() };
        add_segments(
            &mut padded,
            &data,
            &e,
            &[2.0, 0.5],
            (0, ShortSegments::Pad, Anchoring::every(2)),
            &mut steps,
        );
        assert_eq!(
            padded.segment_actions_of(0),
            [0.0, -1.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
    }

    #[test]
    fn a_subgoal_the_trajectory_does_not_pass_within_the_radius_is_run_past() {
        let (data, e) = walk(31);
        let m = 6;
        // Subgoals beside rows 10 and 20, and one 3 units off the walk beside row 15.
        let subgoals = [10.0, 0.2, 15.0, 3.0, 20.0, 0.2];
        let build = |how| {
            let mut arrays =
                Arrays { state_dim: 2, action_dim: 2, segment_len: m, ..Arrays::default() };
            add_segments(
                &mut arrays,
                &data,
                &e,
                &subgoals,
                (0, ShortSegments::Stretch, how),
                &mut Vec::new(),
            );
            arrays
        };
        let within = build(Anchoring::within(2, 0.5));
        // Rows 0..=10, 10..=20 (past the far subgoal), 20..=30; indices keep their positions.
        assert_eq!(within.segment_steps, [10, 10, 10]);
        assert_eq!(within.segment_index, [1, 3, 4]);
        let ys: Vec<f32> = within.segment(1).chunks_exact(2).map(|s| s[1]).collect();
        assert!(ys[1..m - 1].iter().all(|&y| y == 0.0), "the walk's own states: {ys:?}");
        // The paper's rule puts the far subgoal in, and the segments jump 3 units to it.
        let every = build(Anchoring::every(2));
        assert_eq!(every.segment_index, [1, 2, 3, 4]);
        assert_eq!(&every.segment(1)[(m - 1) * 2..], &[15.0, 3.0]);
    }
}
