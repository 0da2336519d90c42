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
# the same share). It prints the engine's tuning (`info`): on a GPU, the workgroup-memory GEMMs.
# Fails if only a software adapter is found; a configuration that fails is reported and the
# others still run (the exit status is then 1).
#
# On a machine without network or Rust, run tools/pack_for_gpu.sh where both are and copy the
# checkout with its .gpu/ folder: without cargo this script takes .gpu/dsup-wgpu (or
# DSUP_WGPU_BIN), and where no Vulkan loader is installed it unpacks the packed one into
# .gpu/root and puts it on LD_LIBRARY_PATH. A driver's ICD file outside the loader's search
# path (NVIDIA's under /usr/local/nvidia in some containers) is used when nothing else is found.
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
prebuilt=""
if [[ -n "${DSUP_WGPU_BIN:-}" ]]; then
    prebuilt="$DSUP_WGPU_BIN"
elif ! command -v cargo >/dev/null && [[ -x .gpu/dsup-wgpu ]]; then
    prebuilt=.gpu/dsup-wgpu
fi
if [[ -n "$prebuilt" ]]; then
    bin="$prebuilt"
else
    cargo build --release --locked ${CARGO_OFFLINE:+--offline}
    bin=target/release/dsup-wgpu
fi

# Whole outputs are read before matching: grep -q stopping early would fail a pipe under
# pipefail.
prepend_library_path() {
    export LD_LIBRARY_PATH="$1${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
}
if ! ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null && compgen -G '.gpu/debs/*.deb' >/dev/null; then
    for deb in .gpu/debs/*.deb; do
        dpkg-deb -x "$deb" .gpu/root
    done
    prepend_library_path "$PWD/.gpu/root/usr/lib/x86_64-linux-gnu"
fi

hardware_adapter() {
    local report
    report="$("$bin" info --backend vulkan 2>&1)" || true
    echo "$report" >&2
    grep -qE "DiscreteGpu|IntegratedGpu" <<<"$report"
}
# NVIDIA's ICD where some containers mount the driver, tried only when the user chose no ICD.
nvidia_icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
try_nvidia_icd() {
    [[ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" && -f "$nvidia_icd" ]] || return 1
    echo "gpu_bench: trying the driver's ICD $nvidia_icd" >&2
    export VK_DRIVER_FILES="$nvidia_icd"
    for lib in /usr/local/nvidia/lib64 /usr/local/nvidia/lib; do
        if [[ -d "$lib" ]]; then
            prepend_library_path "$lib"
        fi
    done
    hardware_adapter
}
if ! hardware_adapter && ! try_nvidia_icd; then
    echo "gpu_bench: no hardware Vulkan adapter; refusing to report software numbers" >&2
    exit 1
fi

failed=0
run() {
    echo "== $1"
    shift
    if ! "$bin" "$@"; then
        echo "gpu_bench: FAILED: $bin $*" >&2
        failed=1
    fi
}
# The built-in tile rules first, then the tuner's measurements (the table it prints), which
# every run after it reuses.
run "batch 1, f32 weights, built-in tiles" bench --backend vulkan --weights "$weights" \
    --autotune off --frames 30 --profile
run "tile tuner, every shape measured afresh" tune --backend vulkan --weights "$weights" --fresh
for precision in f32 f16 f16-arithmetic; do
    run "batch 1, $precision weights" bench --backend vulkan --weights "$weights" \
        --precision "$precision" --frames 30 --profile \
        ${DSUP_PEAK_GFLOPS:+--peak-gflops "$DSUP_PEAK_GFLOPS"}
    for batch in 4 8; do
        run "batch $batch, $precision weights" bench --backend vulkan --weights "$weights" \
            --precision "$precision" --batch "$batch" --frames 10
    done
done

if [[ -z "$prebuilt" ]]; then
    echo "== kernel benchmarks (register and workgroup-memory GEMMs, conv, attention, top-k)"
    WGPU_BACKEND=vulkan cargo bench --locked ${CARGO_OFFLINE:+--offline} --bench kernels 2>&1 \
        | grep -E "^(adapter|[a-z0-9_]+/[a-z0-9_]+: first run)"
fi
exit "$failed"
