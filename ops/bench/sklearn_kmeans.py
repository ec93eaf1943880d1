#!/usr/bin/env python3
"""Baseline for the clustering benchmark: scikit-learn MiniBatchKMeans (k = 50, batch 1024,
max_iter 200, other settings default, as the paper) on DIR/points.f32 (100k x 8 little-endian f32);
median wall time and inertia over 5 seeds, and a BENCH_JSON line."""
import json
import statistics
import sys
import time

import numpy as np
from sklearn.cluster import MiniBatchKMeans

x = np.fromfile(f"{sys.argv[1]}/points.f32", dtype="<f4").reshape(-1, 8)
secs, inertias = [], []
for seed in range(5):
    t = time.perf_counter()
    km = MiniBatchKMeans(n_clusters=50, batch_size=1024, max_iter=200, random_state=seed).fit(x)
    secs.append(time.perf_counter() - t)
    inertias.append(float(((x - km.cluster_centers_[km.predict(x)]) ** 2).sum()))
s, i = statistics.median(secs), statistics.median(inertias)
print(f"scikit-learn MiniBatchKMeans, {x.shape[0]} x {x.shape[1]}, k = 50: {s:.3f} s, inertia {i:.0f} (medians of 5 seeds)")
print("BENCH_JSON " + json.dumps({"secs": s, "inertia": i}))
