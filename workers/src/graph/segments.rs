//! From a cluster's shared subgoal sequence to training segments for the trajectory diffuser
//! (paper §3.1 end, §3.2): in each trajectory of the cluster, the state nearest each subgoal is
//! replaced by that subgoal, which cuts the trajectory into segments that end at subgoals; each
//! segment is then brought to the diffuser's M states.
//!
//! Anchors: subgoal i is matched to the nearest state at or after the anchor of subgoal i − 1 (and
//! strictly after it, when there is room), so the segments follow the subgoals' order in time.
//!
//! The paper is silent on a trajectory that never passes near one of its cluster's subgoals: as
//! written, its closest state is replaced all the same, and the segment ending there jumps to a
//! subgoal that may lie cells away, through walls. [`Anchoring::within`] takes only the subgoals a
//! trajectory passes within a radius of, closeness measured over the goal dims (a Maze2D subgoal
//! is a place; its velocity is the data's), and the trajectory's own path runs past the others.
//!
//! The M-state rule (the paper leaves it open): **resample in time** — state j of the M is the
//! linear interpolation of the segment at fractional index j (L − 1) / (M − 1), so the first state is
//! the segment's start and the last is exactly the subgoal, for short and long segments alike.
//! Holding the subgoal to pad short segments would teach the diffuser stationary tails with non-zero
//! recorded velocities; resampling keeps every state on the recorded path.

/// How a trajectory's states are matched to its cluster's subgoals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchoring {
    /// Closeness is the squared distance over the first `dims` values of a state.
    pub dims: usize,
    /// A subgoal whose closest state lies farther than this (over `dims`) is not taken.
    pub radius: Option<f32>,
}

impl Anchoring {
    /// The paper's rule as written: every subgoal, closeness over the whole state of `dim` values.
    pub fn every(dim: usize) -> Self {
        Self { dims: dim, radius: None }
    }

    /// Only the subgoals passed within `radius`, closeness over the first `dims` values.
    pub fn within(dims: usize, radius: f32) -> Self {
        Self { dims, radius: Some(radius) }
    }
}

/// Where the subgoals (rows of `subgoals`, `dim` values) land in `traj` (rows of `dim`): for each
/// subgoal, the time index of its closest state, non-decreasing over the subgoals, or `None` for
/// a subgoal that `how` does not take (it does not move where the next one is searched for).
pub fn anchor_subgoals(
    traj: &[f32],
    subgoals: &[f32],
    dim: usize,
    how: Anchoring,
) -> Vec<Option<usize>> {
    let t_len = traj.len() / dim;
    let mut anchors = Vec::with_capacity(subgoals.len() / dim);
    let mut from = 0usize;
    for g in subgoals.chunks_exact(dim) {
        let d2 = |t: usize| {
            let state = &traj[t * dim..t * dim + how.dims];
            state.iter().zip(&g[..how.dims]).map(|(a, b)| (a - b).powi(2)).sum::<f32>()
        };
        let t = (from..t_len)
            .min_by(|&a, &b| d2(a).total_cmp(&d2(b)))
            .unwrap_or(t_len.saturating_sub(1));
        if how.radius.is_some_and(|r| d2(t) > r * r) {
            anchors.push(None);
            continue;
        }
        anchors.push(Some(t));
        from = (t + 1).min(t_len.saturating_sub(1));
    }
    anchors
}

/// How a stretch of raw states shorter than a segment becomes one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShortSegments {
    /// Interpolate it in time to M states, like the longer stretches are subsampled.
    #[default]
    Stretch,
    /// Keep its states one env step apart and hold the subgoal for the rest: the plan's next
    /// state is then the next env step, which is what Diffuser's tracking rule and a one-step
    /// inverse dynamics assume. Measured worse on maze2d-umaze (single-task 32.0 against 61-73
    /// stretched; Multi2D 113 against 111): agents stall beside the corner goal.
    Pad,
}

impl ShortSegments {
    /// Whether this is the default (left out of serialized configs, so that configs written
    /// before the option existed keep their content addresses).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Where each of the `m` states of a segment made from `len` raw rows comes from: (row, fraction
/// of the way to the next row). Longer stretches are subsampled evenly in time; shorter ones are
/// stretched or padded with their last row, as `short` says.
pub fn segment_positions(len: usize, m: usize, short: ShortSegments) -> Vec<(usize, f32)> {
    if short == ShortSegments::Pad && len <= m {
        (0..m).map(|j| (j.min(len - 1), 0.0)).collect()
    } else {
        (0..m).map(|j| resample_position(j, len, m)).collect()
    }
}

/// The trajectory with the anchored states replaced by their subgoals, cut into one segment per
/// subgoal (from the previous anchor, or the start, to this anchor), each made into `m` states
/// ([`segment_positions`]). `anchors` are the subgoals' time indices ([`anchor_subgoals`], the
/// subgoals not taken left out of both). Returns `subgoals.len() / dim` segments of `m × dim`
/// values.
pub fn segments(
    traj: &[f32],
    subgoals: &[f32],
    anchors: &[usize],
    dim: usize,
    m: usize,
    short: ShortSegments,
) -> Vec<Vec<f32>> {
    let mut states = traj.to_vec();
    for (g, &t) in subgoals.chunks_exact(dim).zip(anchors) {
        states[t * dim..(t + 1) * dim].copy_from_slice(g);
    }
    let mut start = 0;
    anchors
        .iter()
        .map(|&end| {
            let seg = place(&states[start * dim..(end + 1) * dim], dim, m, short);
            start = end;
            seg
        })
        .collect()
}

/// Where resampled state `j` of `m` lies among `len` raw rows: the row it starts from and the
/// fraction of the way to the next one.
pub fn resample_position(j: usize, len: usize, m: usize) -> (usize, f32) {
    let pos = if m == 1 || len == 1 {
        (len - 1) as f64
    } else {
        j as f64 * (len - 1) as f64 / (m - 1) as f64
    };
    (pos.floor() as usize, (pos - pos.floor()) as f32)
}

/// `m` states linearly interpolated in time over the rows of `seg` (first and last kept exactly).
pub fn resample(seg: &[f32], dim: usize, m: usize) -> Vec<f32> {
    place(seg, dim, m, ShortSegments::Stretch)
}

/// The `m` states of [`segment_positions`] over the rows of `seg`.
fn place(seg: &[f32], dim: usize, m: usize, short: ShortSegments) -> Vec<f32> {
    let len = seg.len() / dim;
    let mut out = Vec::with_capacity(m * dim);
    for (lo, frac) in segment_positions(len, m, short) {
        let hi = (lo + 1).min(len - 1);
        for k in 0..dim {
            let (a, b) = (seg[lo * dim + k], seg[hi * dim + k]);
            out.push(if frac == 0.0 { a } else { a + frac * (b - a) });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-D path walking along x: state t = (t, 0).
    fn walk(t_len: usize) -> Vec<f32> {
        (0..t_len).flat_map(|t| [t as f32, 0.0]).collect()
    }

    #[test]
    fn subgoals_anchor_in_order_at_their_nearest_states() {
        let traj = walk(30);
        let every = Anchoring::every(2);
        let anchors = anchor_subgoals(&traj, &[9.8, 0.3, 20.2, -0.1, 29.0, 0.0], 2, every);
        assert_eq!(anchors, vec![Some(10), Some(20), Some(29)]);
        // A subgoal nearest to an earlier state still anchors after the previous one.
        assert_eq!(
            anchor_subgoals(&traj, &[15.0, 0.0, 3.0, 0.0], 2, every),
            vec![Some(15), Some(16)]
        );
    }

    /// State t = (t, 0, v): a walk along x whose third value (a velocity) is `v` throughout.
    fn walk_at(t_len: usize, v: f32) -> Vec<f32> {
        (0..t_len).flat_map(|t| [t as f32, 0.0, v]).collect()
    }

    #[test]
    fn within_a_radius_only_the_subgoals_passed_are_taken_by_their_position() {
        let traj = walk_at(30, 1.0);
        // Subgoal 0 lies beside x = 10; subgoal 1 two units off the path beside x = 15; subgoal
        // 2 beside x = 20 with another velocity (-1, not the path's 1).
        let subgoals = [10.0, 0.3, 1.0, 15.0, 2.0, 1.0, 20.2, 0.0, -1.0];
        let within = Anchoring::within(2, 0.5);
        assert_eq!(anchor_subgoals(&traj, &subgoals, 3, within), vec![Some(10), None, Some(20)]);
        // The paper's rule takes every one, the second two units away.
        let every = anchor_subgoals(&traj, &subgoals, 3, Anchoring::every(3));
        assert_eq!(every, vec![Some(10), Some(15), Some(20)]);
        // A subgoal not taken leaves the search where it was: with subgoal 1 nearest late in
        // the walk (x = 28), subgoal 2 still anchors at x = 20, not after 28.
        let late = [10.0, 0.3, 1.0, 28.0, 3.0, 1.0, 20.2, 0.0, 1.0];
        assert_eq!(anchor_subgoals(&traj, &late, 3, within), vec![Some(10), None, Some(20)]);
        assert_eq!(anchor_subgoals(&traj, &late, 3, Anchoring::every(3))[2], Some(29));
    }

    #[test]
    fn segments_end_exactly_at_their_subgoals_and_have_m_states() {
        let traj = walk(31);
        let subgoals = [10.2, 0.5, 30.0, 0.1];
        let segs = segments(&traj, &subgoals, &[10, 30], 2, 6, ShortSegments::Pad);
        assert_eq!(segs.len(), 2);
        for (seg, g) in segs.iter().zip(subgoals.chunks_exact(2)) {
            assert_eq!(seg.len(), 6 * 2);
            assert_eq!(&seg[10..], g, "the last state is the subgoal itself");
        }
        // The first segment starts at the trajectory's start, the second at the first subgoal.
        assert_eq!(&segs[0][..2], &[0.0, 0.0]);
        assert_eq!(&segs[1][..2], &subgoals[..2]);
        // Long segments are subsampled evenly in time: 0, 2, 4, 6, 8 then the subgoal.
        let xs: Vec<f32> = segs[0].chunks_exact(2).map(|s| s[0]).collect();
        assert_eq!(&xs[..5], &[0.0, 2.0, 4.0, 6.0, 8.0]);
    }

    #[test]
    fn short_segments_keep_env_steps_and_hold_their_subgoal_when_padded() {
        let traj = walk(4);
        let segs = segments(&traj, &[3.0, 0.2], &[3], 2, 6, ShortSegments::Pad);
        let xs: Vec<f32> = segs[0].chunks_exact(2).map(|s| s[0]).collect();
        assert_eq!(xs, [0.0, 1.0, 2.0, 3.0, 3.0, 3.0]);
        assert_eq!(&segs[0][10..], &[3.0, 0.2], "the held state is the subgoal itself");
        let stretched = segments(&traj, &[3.0, 0.2], &[3], 2, 6, ShortSegments::Stretch);
        let xs: Vec<f32> = stretched[0].chunks_exact(2).map(|s| s[0]).collect();
        assert_eq!(xs, [0.0, 0.6, 1.2, 1.8, 2.4, 3.0]);
    }

    #[test]
    fn resampling_interpolates_short_stretches() {
        let seg = [0.0, 0.0, 1.0, 10.0, 2.0, 20.0];
        let out = resample(&seg, 2, 5);
        let expected = [0.0, 0.0, 0.5, 5.0, 1.0, 10.0, 1.5, 15.0, 2.0, 20.0];
        assert_eq!(out, expected);
        assert_eq!(
            resample(&[3.0, 4.0], 2, 3),
            vec![3.0, 4.0, 3.0, 4.0, 3.0, 4.0],
            "a one-state segment holds"
        );
    }
}
