//! Mini-batch k-means on 100k points in 8-D with k = 50 and batch 1024 (`ops/bench/cluster.sh` runs
//! scikit-learn's `MiniBatchKMeans` on the same points): wall time (median of 5 seeds) and the
//! inertia reached. The points (50 Gaussian blobs, std 1, centres U(−10, 10)) are written as
//! little-endian f32 to `HDMI_BENCH_OUT/points.f32` when that is set.

use std::time::Instant;

use hdmi_workers::cluster::{KMeans, KMeansConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn main() {
    let (n, dim, k) = (100_000, 8, 50);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let centres: Vec<f32> = (0..k * dim).map(|_| rng.random_range(-10.0..10.0)).collect();
    let noise = Normal::new(0.0f32, 1.0).expect("positive std");
    let mut data = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let c = rng.random_range(0..k);
        data.extend((0..dim).map(|j| centres[c * dim + j] + noise.sample(&mut rng)));
    }
    let mut runs: Vec<(f64, f64, usize)> = (0..5)
        .map(|seed| {
            let t = Instant::now();
            let km = KMeans::fit(&data, dim, &KMeansConfig::paper(k, seed)).expect("valid data");
            let secs = t.elapsed().as_secs_f64();
            (secs, km.inertia(&data), km.steps)
        })
        .collect();
    runs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (secs, _, _) = runs[2];
    let mut inertias: Vec<f64> = runs.iter().map(|r| r.1).collect();
    inertias.sort_by(f64::total_cmp);
    let inertia = inertias[2];
    println!(
        "hdmi mini-batch k-means, {n} x {dim}, k = {k}: {secs:.3} s, inertia {inertia:.0} (medians of 5 seeds; steps {:?})",
        runs.iter().map(|r| r.2).collect::<Vec<_>>()
    );
    if let Ok(dir) = std::env::var("HDMI_BENCH_OUT") {
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(format!("{dir}/points.f32"), bytes).expect("writable bench folder");
    }
    println!("BENCH_JSON {{\"secs\":{secs:.4},\"inertia\":{inertia:.1}}}");
}
