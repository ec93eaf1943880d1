//! The single-trajectory subgoal extractors of appendix I.2, as alternatives to the planning-based
//! one. Each returns time indices into one trajectory (increasing, the last one excluded: the
//! trajectory's end closes the sequence anyway).
//!
//! - Time-sample (TS): every T/k steps.
//! - Route-sample (RS): every Γ/k of route length, Γ = Σ δ_t with δ_t the distance moved at step t
//!   (over the leading `dims` values: a Maze2D position).
//! - Value-sample (VS): from the current index t, the next subgoal is the t' > t maximizing
//!   W(t') = Σ_{k=t+1}^{t'} r_k / (t' − t) (the mean reward on the way), among t' within `window`
//!   steps; ties go to the farthest t', and iteration continues from it.

/// TS: k − 1 evenly spaced indices strictly inside 0..len (k segments).
pub fn time_sample(len: usize, k: usize) -> Vec<usize> {
    if len < 2 || k < 2 {
        return Vec::new();
    }
    let mut out: Vec<usize> =
        (1..k).map(|i| (i * (len - 1)) / k).filter(|&t| t > 0 && t < len - 1).collect();
    out.dedup();
    out
}

/// RS: the first index at which the route travelled reaches each multiple of Γ/k.
pub fn route_sample(traj: &[f32], dim: usize, dims: usize, k: usize) -> Vec<usize> {
    let len = traj.len() / dim;
    if len < 2 || k < 2 {
        return Vec::new();
    }
    let step = |t: usize| {
        let (a, b) = (&traj[t * dim..t * dim + dims], &traj[(t + 1) * dim..(t + 1) * dim + dims]);
        a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt()
    };
    let mut travelled = vec![0.0f32; len];
    for t in 1..len {
        travelled[t] = travelled[t - 1] + step(t - 1);
    }
    let total = travelled[len - 1];
    if total <= 0.0 {
        return time_sample(len, k);
    }
    let mut out = Vec::new();
    for i in 1..k {
        let mark = total * i as f32 / k as f32;
        if let Some(t) = (1..len - 1).find(|&t| travelled[t] >= mark)
            && out.last() != Some(&t)
        {
            out.push(t);
        }
    }
    out
}

/// VS over per-step rewards (`rewards[t]` is received on reaching row t + 1).
pub fn value_sample(rewards: &[f32], window: usize) -> Vec<usize> {
    let len = rewards.len() + 1;
    let mut out = Vec::new();
    let mut t = 0;
    while t + window < len - 1 {
        let mut sum = 0.0f64;
        let mut best = (f64::NEG_INFINITY, t + 1);
        for tp in t + 1..=(t + window).min(len - 2) {
            sum += f64::from(rewards[tp - 1]);
            let w = sum / (tp - t) as f64;
            if w >= best.0 {
                best = (w, tp);
            }
        }
        out.push(best.1);
        t = best.1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_sample_is_even() {
        assert_eq!(time_sample(101, 4), vec![25, 50, 75]);
        assert_eq!(time_sample(1, 4), Vec::<usize>::new());
        assert_eq!(time_sample(10, 1), Vec::<usize>::new());
    }

    #[test]
    fn route_sample_follows_distance_not_time() {
        // 1-D: ten slow steps of 0.1, then ten fast steps of 1.0; Γ = 11, marks at 5.5.
        let mut x = vec![0.0f32];
        for t in 0..20 {
            x.push(x[t] + if t < 10 { 0.1 } else { 1.0 });
        }
        assert_eq!(route_sample(&x, 1, 1, 2), vec![15]);
        assert_eq!(time_sample(21, 2), vec![10]);
    }

    #[test]
    fn value_sample_moves_to_the_best_mean_reward() {
        // Rewards peak on reaching rows 3 and 7.
        let r = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        assert_eq!(value_sample(&r, 4), vec![3, 7]);
    }
}
