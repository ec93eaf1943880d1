//! Clustering the dataset's trajectories by their (initial state, terminal state) pairs (paper
//! §3.1, appendix H.2.1): k is chosen so that clusters hold about `target_size` trajectories
//! (paper: about 1000), and mini-batch k-means groups the episodes.
//!
//! On the long-horizon maps the paper first splices trajectories together "to increase the
//! horizon" (§4.1, appendix F, Fig. 7). [`splice_episodes`] does that for a continuous stream like
//! the Maze2D generator's: runs of consecutive episodes where each one starts on the row after the
//! last one's timeout (no reset between them) become one trajectory, so no state needs to be
//! filled in between.

use hdmi_shared::{D4rlDataset, Episode, EpisodeEnd, Segmentation};

use super::kmeans::{KMeans, KMeansConfig};
use crate::error::{Result, invalid};

/// The clusters of a dataset's episodes.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeClusters {
    /// The episodes, as cut by the dataset's flags.
    pub episodes: Vec<Episode>,
    /// The cluster of each episode.
    pub labels: Vec<usize>,
    /// The fitted centres, over [initial state ‖ terminal state].
    pub kmeans: KMeans,
}

impl EpisodeClusters {
    /// Number of clusters.
    pub fn k(&self) -> usize {
        self.kmeans.k()
    }

    /// The episodes of cluster `c`.
    pub fn members(&self, c: usize) -> impl Iterator<Item = &Episode> {
        self.episodes.iter().zip(&self.labels).filter(move |(_, l)| **l == c).map(|(e, _)| e)
    }
}

/// k for `episodes` trajectories and clusters of about `target_size`: ⌈episodes / target_size⌉.
pub fn cluster_count(episodes: usize, target_size: usize) -> usize {
    episodes.div_ceil(target_size.max(1)).max(1)
}

/// Joins runs of `count` consecutive episodes into one trajectory. A run is cut early where an
/// episode ended in a terminal state (the env was reset after it) or where the next episode does
/// not start on the following row; `count` 1 returns the episodes as they are.
pub fn splice_episodes(episodes: &[Episode], count: usize) -> Vec<Episode> {
    let mut spliced: Vec<Episode> = Vec::with_capacity(episodes.len() / count.max(1) + 1);
    let mut joined = 0;
    for e in episodes {
        match spliced.last_mut() {
            Some(last)
                if joined < count
                    && last.ended_by == EpisodeEnd::Timeout
                    && last.end == e.start =>
            {
                last.end = e.end;
                last.ended_by = e.ended_by;
                joined += 1;
            }
            _ => {
                spliced.push(*e);
                joined = 1;
            }
        }
    }
    spliced
}

/// Clusters the trajectories of `data` — its episodes, spliced `splice` at a time by
/// [`splice_episodes`], of at least `min_len` rows each — by [first observation ‖ last
/// observation], with k from [`cluster_count`] and the paper's mini-batch settings.
pub fn cluster_episodes(
    data: &D4rlDataset,
    target_size: usize,
    splice: usize,
    min_len: usize,
    seed: u64,
) -> Result<EpisodeClusters> {
    let episodes: Vec<Episode> = splice_episodes(&data.episodes(Segmentation::Flags), splice)
        .into_iter()
        .filter(|e| e.len() >= min_len.max(1))
        .collect();
    if episodes.is_empty() {
        let why = format!("the dataset has no episode of at least {min_len} rows to cluster");
        return Err(invalid("min_episode_len", why));
    }
    let s = data.observations.width;
    let features: Vec<f32> = episodes
        .iter()
        .flat_map(|e| {
            data.observations.row(e.start).iter().chain(data.observations.row(e.end - 1)).copied()
        })
        .collect();
    let k = cluster_count(episodes.len(), target_size);
    let kmeans = KMeans::fit(&features, 2 * s, &KMeansConfig::paper(k, seed))?;
    let labels = kmeans.predict(&features);
    Ok(EpisodeClusters { episodes, labels, kmeans })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdmi_shared::Rows;

    /// Episodes of 10 rows walking from one of four corners to the opposite one.
    fn corner_walks(n: usize) -> D4rlDataset {
        let corners = [(0.0, 0.0), (8.0, 0.0), (0.0, 8.0), (8.0, 8.0)];
        let mut d = D4rlDataset {
            observations: Rows::new(2),
            actions: Rows::new(1),
            timeouts: Some(Vec::new()),
            ..Default::default()
        };
        for e in 0..n {
            let (a, b) = (corners[e % 4], corners[3 - e % 4]);
            for t in 0..10 {
                let f = t as f32 / 9.0;
                d.observations
                    .push(&[a.0 + f * (b.0 - a.0) + 0.01 * (e % 7) as f32, a.1 + f * (b.1 - a.1)]);
                d.actions.push(&[0.0]);
                d.rewards.push(0.0);
                d.terminals.push(false);
                d.timeouts.as_mut().unwrap().push(t == 9);
            }
        }
        d
    }

    #[test]
    fn episodes_with_the_same_endpoints_share_a_cluster() {
        let data = corner_walks(400);
        let c = cluster_episodes(&data, 100, 1, 2, 0).unwrap();
        assert_eq!(c.k(), 4);
        assert_eq!(c.episodes.len(), 400);
        for e in 0..400 {
            assert_eq!(c.labels[e], c.labels[e % 4], "episode {e}");
        }
        let sizes: Vec<usize> = (0..4).map(|k| c.members(k).count()).collect();
        assert_eq!(sizes, vec![100; 4]);
    }

    #[test]
    fn splicing_joins_consecutive_episodes_but_not_across_a_reset() {
        let ep = |start, end, ended_by| Episode { start, end, ended_by };
        let t = EpisodeEnd::Timeout;
        let episodes = [
            ep(0, 3, t),
            ep(3, 5, t),
            ep(5, 9, t),
            ep(9, 10, EpisodeEnd::Terminal),
            ep(10, 12, t),
            ep(14, 15, t),
            ep(15, 20, EpisodeEnd::EndOfData),
        ];
        assert_eq!(splice_episodes(&episodes, 1), episodes.to_vec());
        assert_eq!(
            splice_episodes(&episodes, 2),
            vec![
                ep(0, 5, t),
                ep(5, 10, EpisodeEnd::Terminal),
                ep(10, 12, t),
                ep(14, 20, EpisodeEnd::EndOfData)
            ]
        );
        assert_eq!(
            splice_episodes(&episodes, 3),
            vec![
                ep(0, 9, t),
                ep(9, 10, EpisodeEnd::Terminal),
                ep(10, 12, t),
                ep(14, 20, EpisodeEnd::EndOfData)
            ]
        );
    }

    #[test]
    fn spliced_walks_cluster_by_their_new_endpoints() {
        // Walk e goes from corner e % 4 to corner 3 - e % 4. Spliced in pairs, trajectory i runs
        // from corner 0 to corner 2 (i even) or from corner 2 to corner 0 (i odd): two endpoint
        // pairs, none of them the pair of a single walk.
        let data = corner_walks(400);
        let c = cluster_episodes(&data, 100, 2, 2, 0).unwrap();
        assert_eq!(c.episodes.len(), 200);
        assert!(c.episodes.iter().all(|e| e.len() == 20));
        assert_eq!(c.k(), 2);
        assert_ne!(c.labels[0], c.labels[1]);
        for i in 0..200 {
            assert_eq!(c.labels[i], c.labels[i % 2], "trajectory {i}");
        }
    }

    #[test]
    fn k_follows_the_target_size() {
        assert_eq!(cluster_count(12_459, 1000), 13);
        assert_eq!(cluster_count(10, 1000), 1);
        assert_eq!(cluster_count(0, 1000), 1);
        let err = cluster_episodes(&corner_walks(4), 100, 1, 50, 0).unwrap_err();
        assert!(err.to_string().contains("at least 50 rows"), "{err}");
    }
}
