#!/usr/bin/env python3
"""What this CPU's own libraries do with the full-size model's two largest kernels, to set the
engine's kernel figures against (`tile_sweep`, `bench --profile`): the heads' GEMM
(8192 x 256 @ 256 x 8192) through numpy's BLAS and PyTorch, and the stage-1 self-attention
(8192 queries and keys, 8 heads of 32) through PyTorch's scaled_dot_product_attention. Median
of 3 after a warm-up, on 2 threads unless --threads says otherwise; needs numpy and torch
(tools/requirements-peers.txt).

    python3 tools/cpu_reference.py [--threads N]
"""
import argparse
import os
import pathlib
import sys

RUNS = 3


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    # BLAS reads its thread count when it loads.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    import numpy as np
    import torch

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from bench_peers import median_time

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    m, k, n = 8192, 256, 8192
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    gemm_flops = 2 * m * n * k
    s = median_time(lambda: a @ b, RUNS)
    print(f"numpy {np.__version__} matmul {m}x{k} @ {k}x{n}: {s * 1e3:.0f} ms, "
          f"{gemm_flops / s / 1e9:.1f} GFLOP/s")
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    s = median_time(lambda: ta @ tb, RUNS)
    print(f"torch {torch.__version__} matmul {m}x{k} @ {k}x{n}: {s * 1e3:.0f} ms, "
          f"{gemm_flops / s / 1e9:.1f} GFLOP/s")
    queries, heads, head_dim = 8192, 8, 32
    q = torch.from_numpy(rng.standard_normal((1, heads, queries, head_dim), dtype=np.float32))
    attention_flops = 4 * queries * queries * heads * head_dim
    with torch.no_grad():
        s = median_time(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q), RUNS)
    print(f"torch scaled_dot_product_attention {queries}^2 x {heads} heads of {head_dim}: "
          f"{s * 1e3:.0f} ms, {attention_flops / s / 1e9:.1f} GFLOP/s")
    print(f"threads: {args.threads}")


if __name__ == "__main__":
    main()
