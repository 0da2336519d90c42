#!/usr/bin/env python3
"""The CPU's practical f32 peak: numpy (OpenBLAS) sgemm at 2048^3, median of 5, on the threads
numpy is given (OPENBLAS_NUM_THREADS). Prints GFLOP/s; the kernel benches take it as
DSUP_CPU_PEAK_GFLOPS to report each kernel's share.

    DSUP_CPU_PEAK_GFLOPS=$(python3 tools/cpu_peak.py) cargo bench --bench kernels
"""
import statistics
import time

import numpy as np

n = 2048
a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
a @ b
times = []
for _ in range(5):
    t = time.perf_counter()
    a @ b
    times.append(time.perf_counter() - t)
print(f"{2 * n**3 / statistics.median(times) / 1e9:.1f}")
