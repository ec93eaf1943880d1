#!/usr/bin/env python3
"""Baseline for the graph benchmark: scipy.sparse.csgraph.floyd_warshall on the matrix the Rust
benchmark wrote (DIR/weights.f32, 1000 x 1000 little-endian f32); checks that scipy's answer matches
hdmi's (DIR/ours.f32) and prints the median of 5 runs and a BENCH_JSON line."""
import json
import statistics
import sys
import time

import numpy as np
from scipy.sparse.csgraph import floyd_warshall

d = sys.argv[1]
w = np.fromfile(f"{d}/weights.f32", dtype="<f4")
n = int(round(len(w) ** 0.5))
w = w.reshape(n, n).astype(np.float64)
np.fill_diagonal(w, 0.0)
ours = np.fromfile(f"{d}/ours.f32", dtype="<f4").reshape(n, n)
times = []
for _ in range(5):
    t = time.perf_counter()
    dist = floyd_warshall(w, directed=True)
    times.append(time.perf_counter() - t)
err = float(np.abs(dist - ours).max())
assert err < 1e-4, f"scipy and hdmi disagree by {err}"
med = statistics.median(times)
print(f"scipy floyd_warshall, {n} nodes: {med:.3f} s (max |scipy - hdmi| = {err:.2e})")
print("BENCH_JSON " + json.dumps({"scipy": med}))
