//! Alg. 1 (next-subgoal search on the sub-graph), repeated from a cluster's initial state to its
//! terminal state to give the cluster's shared subgoal sequence.
//!
//! Inputs are distances predicted by the critic: `w` between the cluster's sampled states (the
//! graph's nodes), `from_start` from the initial state to each node, `to_terminal` from each node to
//! the terminal state, and `direct` from the initial state to the terminal state. Every leg at or
//! above `max_dist` (Δ_g, eq. 3) is cut. Each step picks the node u minimizing
//! d(s_g, u) + min_v [D(u, v) + d(v, s_T)] (Alg. 1, with D the all-pairs shortest paths) and moves
//! the current goal to it, until the terminal state is within `max_dist` of the current goal.
//!
//! Choice: among nodes that tie on that total (common when distances are additive, e.g. along a
//! corridor), the one farthest from the current goal wins, so subgoals are as sparse as Δ_g allows.

use super::floyd_warshall::DistanceMatrix;
use crate::error::{Error, Result};

/// Relative tolerance when comparing path totals.
const TIE: f32 = 1e-5;

/// The cluster's subgoal sequence as node indices (at most `cap` of them).
pub fn subgoal_sequence(
    w: &DistanceMatrix,
    apsp: &DistanceMatrix,
    from_start: &[f32],
    to_terminal: &[f32],
    direct: f32,
    max_dist: f32,
    cap: usize,
) -> Result<Vec<usize>> {
    let n = w.len();
    if apsp.len() != n || from_start.len() != n || to_terminal.len() != n {
        return Err(Error::Shape(format!(
            "sizes disagree: {n} nodes, {} shortest paths, {} start and {} terminal distances",
            apsp.len(),
            from_start.len(),
            to_terminal.len()
        )));
    }
    let cut = |d: f32| if d < max_dist { d } else { f32::INFINITY };
    // h[u] = min_v D(u, v) + d(v, s_T): the rest of the way from node u (cached for the cluster).
    let to: Vec<f32> = to_terminal.iter().map(|&d| cut(d)).collect();
    let h: Vec<f32> = (0..n)
        .map(|u| apsp.row(u).iter().zip(&to).map(|(a, b)| a + b).fold(f32::INFINITY, f32::min))
        .collect();

    let mut sequence = Vec::new();
    let mut from: Vec<f32> = from_start.iter().map(|&d| cut(d)).collect();
    let mut remaining = direct;
    while remaining >= max_dist && sequence.len() < cap {
        // Nodes already used are not candidates (the current goal would tie with its successor).
        let total = |u: usize| if sequence.contains(&u) { f32::INFINITY } else { from[u] + h[u] };
        let best = (0..n).map(total).fold(f32::INFINITY, f32::min);
        if best == f32::INFINITY {
            return Err(Error::Search(format!(
                "no path to the terminal state through the graph (every route has a leg ≥ MaxDist = {max_dist}) after {} subgoals",
                sequence.len()
            )));
        }
        let u = (0..n)
            .filter(|&u| total(u) <= best * (1.0 + TIE) + TIE)
            .max_by(|&a, &b| from[a].total_cmp(&from[b]).then(b.cmp(&a)))
            .expect("the minimum is attained");
        sequence.push(u);
        from = w.row(u).iter().map(|&d| cut(d)).collect();
        remaining = to_terminal[u];
    }
    Ok(sequence)
}

/// A widened search's result: the subgoal sequence (node indices), the graph it was found on
/// (legs at or above `max_dist` cut) and that `max_dist`.
pub struct Widened {
    /// The subgoals, as node indices.
    pub sequence: Vec<usize>,
    /// The cut graph the sequence was found on.
    pub graph: DistanceMatrix,
    /// The cut: the given MaxDist, or a doubling of it.
    pub max_dist: f32,
}

/// [`subgoal_sequence`] on the critic's uncut distances `pairwise` (n × n, row-major) cut at
/// `max_dist`; if no route reaches the terminal state, again with `max_dist` doubled, up to
/// `widenings` times (the paper is silent on clusters whose sampled graph has a gap; a
/// sparser subgoal sequence is kept rather than no sequence).
pub fn widening_search(
    pairwise: &[f32],
    from_start: &[f32],
    to_terminal: &[f32],
    direct: f32,
    max_dist: f32,
    cap: usize,
    widenings: usize,
) -> Result<Widened> {
    let n = from_start.len();
    let mut max_dist = max_dist;
    for attempt in 0..=widenings {
        let cut: Vec<f32> = (0..n * n)
            .map(|k| match pairwise[k] {
                _ if k / n == k % n => 0.0,
                d if d >= max_dist => f32::INFINITY,
                d => d,
            })
            .collect();
        let graph = DistanceMatrix::from_weights(n, cut)?;
        let mut apsp = graph.clone();
        apsp.floyd_warshall();
        match subgoal_sequence(&graph, &apsp, from_start, to_terminal, direct, max_dist, cap) {
            Ok(sequence) => return Ok(Widened { sequence, graph, max_dist }),
            Err(Error::Search(e)) if attempt == widenings => {
                return Err(Error::Search(format!(
                    "{e}; also with MaxDist doubled {widenings} times"
                )));
            }
            Err(Error::Search(_)) => max_dist *= 2.0,
            Err(other) => return Err(other),
        }
    }
    unreachable!("the last attempt returns")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nodes at positions 0..n on a line; the critic predicts |x − y|.
    fn line(n: usize, max_dist: f32) -> (DistanceMatrix, DistanceMatrix) {
        let w: Vec<f32> = (0..n * n)
            .map(|i| {
                let d = (i / n).abs_diff(i % n) as f32;
                if d < max_dist { d } else { f32::INFINITY }
            })
            .collect();
        let w = DistanceMatrix::from_weights(n, w).unwrap();
        let mut apsp = w.clone();
        apsp.floyd_warshall();
        (w, apsp)
    }

    fn run(n: usize, max_dist: f32, start: f32, terminal: f32) -> Result<Vec<usize>> {
        let (w, apsp) = line(n, max_dist);
        let from: Vec<f32> = (0..n).map(|i| (i as f32 - start).abs()).collect();
        let to: Vec<f32> = (0..n).map(|i| (terminal - i as f32).abs()).collect();
        subgoal_sequence(&w, &apsp, &from, &to, (terminal - start).abs(), max_dist, 100)
    }

    #[test]
    fn follows_the_known_shortest_path() {
        // Neighbour-only edges: every node of the corridor is a subgoal.
        assert_eq!(run(11, 1.5, -1.0, 11.0).unwrap(), (0..=10).collect::<Vec<_>>());
        // Legs up to 2: every other node, as far as Δ_g allows.
        assert_eq!(run(11, 2.5, -1.0, 11.0).unwrap(), vec![1, 3, 5, 7, 9]);
        // The terminal state already within reach: no subgoal needed.
        assert_eq!(run(11, 2.5, 4.0, 5.0).unwrap(), Vec::<usize>::new());
    }

    #[test]
    fn a_detour_is_found_through_the_graph() {
        // Four nodes on a square around a wall: 0 (0,0), 1 (0,2), 2 (2,2), 3 (2,0); the start sits
        // left of node 0 and the terminal right of node 3, with the wall between 0 and 3 (no edge).
        let inf = f32::INFINITY;
        #[rustfmt::skip]
        let w = DistanceMatrix::from_weights(4, vec![
            0.0, 2.0, inf, inf,
            2.0, 0.0, 2.0, inf,
            inf, 2.0, 0.0, 2.0,
            inf, inf, 2.0, 0.0,
        ]).unwrap();
        let mut apsp = w.clone();
        apsp.floyd_warshall();
        let from = [1.0, inf, inf, inf];
        let to = [inf, inf, inf, 1.0];
        assert_eq!(
            subgoal_sequence(&w, &apsp, &from, &to, inf, 2.5, 10).unwrap(),
            vec![0, 1, 2, 3]
        );
    }

    #[test]
    fn a_gap_in_the_graph_widens_max_dist_until_a_route_exists() {
        // Nodes at 0, 1, 2 and 6, 7, 8 on a line: a gap of 4 between 2 and 6. Start at −1,
        // terminal at 9; the critic predicts |x − y|.
        let x = [0.0f32, 1.0, 2.0, 6.0, 7.0, 8.0];
        let pairwise: Vec<f32> = (0..36).map(|k| (x[k / 6] - x[k % 6]).abs()).collect();
        let from: Vec<f32> = x.iter().map(|v| v + 1.0).collect();
        let to: Vec<f32> = x.iter().map(|v| 9.0 - v).collect();
        // At MaxDist 1.5 the gap cuts every route: one doubling (3) still does, two (6) do not.
        let w = widening_search(&pairwise, &from, &to, 10.0, 1.5, 10, 4).unwrap();
        assert_eq!(w.max_dist, 6.0);
        // Legs under 6, as far as each allows: −1 → 2 (3) → 7 (5) → 9 (2).
        assert_eq!(w.sequence, vec![2, 4]);
        assert!(w.graph.row(0)[5].is_infinite(), "the leg 0 → 8 is 8, above the widened cut");
        // Without the gap the first cut is kept.
        let w = widening_search(&pairwise, &from, &to, 10.0, 6.5, 10, 4).unwrap();
        assert_eq!(w.max_dist, 6.5);
        // Too few doublings: the error says so.
        let e = widening_search(&pairwise, &from, &to, 10.0, 1.5, 10, 1).err().unwrap();
        assert!(
            e.to_string().contains("no path") && e.to_string().contains("doubled 1 times"),
            "{e}"
        );
    }

    #[test]
    fn an_all_infinite_graph_is_an_error() {
        let w = DistanceMatrix::from_weights(3, vec![f32::INFINITY; 9]).unwrap();
        let err = subgoal_sequence(&w, &w, &[9.0; 3], &[9.0; 3], 20.0, 5.0, 10).unwrap_err();
        assert!(
            err.to_string().contains("no path") && err.to_string().contains("MaxDist = 5"),
            "{err}"
        );
        assert!(
            subgoal_sequence(&w, &w, &[1.0; 2], &[1.0; 3], 20.0, 5.0, 10)
                .unwrap_err()
                .to_string()
                .contains("sizes disagree")
        );
    }
}
