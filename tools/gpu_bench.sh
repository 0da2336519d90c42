#!/usr/bin/env bash
# Full-size benchmark and per-stage profile on a real GPU through Vulkan.
#
#   tools/gpu_bench.sh [resnet34 | vov | vit | WEIGHTS.safetensors]
#
# With a backbone name (default resnet34) the random-weight full-size model of that backbone
# (R34 and V2-99: 512x2048 input; ViT-L: 256x1024; 8192 vocabulary, top-256) is written by
# tools/make_golden.py --full, which needs python3 with torch and numpy. Prints the
# adapter, frame time and FPS at batch 1, the stage table, and frames/s at batch 4 and 8, for
# f32 weights, f16 weights and f16 arithmetic, then the kernel benchmarks (each kernel's GFLOP/s
# and, with DSUP_PEAK_GFLOPS set to the GPU's f32 peak, its share of it; the stage tables get
# the same share). It prints the engine's tuning (`info`): on a GPU, the workgroup-memory GEMMs. Fails if only a software adapter is found. On a machine without network
# or Rust, set DSUP_WGPU_BIN to a prebuilt binary (target/release/dsup-wgpu from a machine like
# it) and pass a weight file.
set -euo pipefail
cd "$(dirname "$0")/.."

choice="${1:-resnet34}"
case "$choice" in
    resnet34 | vov | vit)
        weights="target/${choice}_full.safetensors"
        if [[ ! -f "$weights" ]]; then
            python3 tools/make_golden.py --backbone "$choice" --full "$weights"
        fi
        ;;
    *) weights="$choice" ;;
esac
if [[ -n "${DSUP_WGPU_BIN:-}" ]]; then
    bin="$DSUP_WGPU_BIN"
else
    cargo build --release --locked ${CARGO_OFFLINE:+--offline}
    bin=target/release/dsup-wgpu
fi

if ! "$bin" info --backend vulkan | tee /dev/stderr | grep -qE "DiscreteGpu|IntegratedGpu"; then
    echo "gpu_bench: no hardware Vulkan adapter; refusing to report software numbers" >&2
    exit 1
fi

for precision in f32 f16 f16-arithmetic; do
    echo "== batch 1, $precision weights"
    "$bin" bench --backend vulkan --weights "$weights" --precision "$precision" --frames 30 --profile \
        ${DSUP_PEAK_GFLOPS:+--peak-gflops "$DSUP_PEAK_GFLOPS"}
    for batch in 4 8; do
        echo "== batch $batch, $precision weights"
        "$bin" bench --backend vulkan --weights "$weights" --precision "$precision" --batch "$batch" --frames 10
    done
done

if [[ -z "${DSUP_WGPU_BIN:-}" ]]; then
    echo "== kernel benchmarks (register and workgroup-memory GEMMs, conv, attention, top-k)"
    WGPU_BACKEND=vulkan cargo bench --locked ${CARGO_OFFLINE:+--offline} --bench kernels 2>&1 \
        | grep -E "^(adapter|[a-z0-9_]+/[a-z0-9_]+: first run)"
fi
