//! All-pairs shortest paths at 1000 nodes (a cluster's search buffer): ours against petgraph's
//! `floyd_warshall` on the same complete graph (`cargo bench -p hdmi-workers --bench
//! floyd_warshall`; `ops/bench/graph.sh` adds scipy). Weights U(0, 1) seeded; medians of 5 runs
//! (petgraph: of 3). Writes the input matrix and our result as little-endian f32 to the folder in
//! `HDMI_BENCH_OUT` (if set) so the scipy side solves the same matrix and checks the answer.

use std::time::Instant;

use hdmi_workers::graph::DistanceMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() {
    let n = 1000;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let weights: Vec<f32> = (0..n * n).map(|_| rng.random_range(0.0..1.0)).collect();
    let input = DistanceMatrix::from_weights(n, weights).expect("valid weights");

    let mut ours = input.clone();
    let secs = median(
        (0..5)
            .map(|_| {
                let mut d = input.clone();
                let t = Instant::now();
                d.floyd_warshall();
                let s = t.elapsed().as_secs_f64();
                ours = d;
                s
            })
            .collect(),
    );
    println!(
        "hdmi blocked Floyd–Warshall, {n} nodes, {} threads: {:.3} s",
        rayon::current_num_threads(),
        secs
    );

    let mut graph = petgraph::graph::DiGraph::<(), f32>::with_capacity(n, n * n);
    let nodes: Vec<_> = (0..n).map(|_| graph.add_node(())).collect();
    for i in 0..n {
        for j in 0..n {
            if i != j {
                graph.add_edge(nodes[i], nodes[j], input.get(i, j));
            }
        }
    }
    let pg = median(
        (0..3)
            .map(|_| {
                let t = Instant::now();
                let d = petgraph::algo::floyd_warshall(&graph, |e| *e.weight())
                    .expect("no negative cycle");
                let s = t.elapsed().as_secs_f64();
                let (i, j) = (nodes[3], nodes[777]);
                assert!((d[&(i, j)] - ours.get(3, 777)).abs() < 1e-5, "petgraph and ours disagree");
                s
            })
            .collect(),
    );
    println!("petgraph floyd_warshall, {n} nodes: {pg:.3} s   (ours {:.1}x faster)", pg / secs);

    if let Ok(dir) = std::env::var("HDMI_BENCH_OUT") {
        let bytes = |m: &DistanceMatrix| {
            m.as_slice().iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()
        };
        std::fs::write(format!("{dir}/weights.f32"), bytes(&input)).expect("writable bench folder");
        std::fs::write(format!("{dir}/ours.f32"), bytes(&ours)).expect("writable bench folder");
    }
    println!("BENCH_JSON {{\"ours\":{secs:.4},\"petgraph\":{pg:.4}}}");
}
