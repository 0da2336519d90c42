#!/usr/bin/env bash
# Packs what tools/gpu_bench.sh needs on a GPU machine that has neither network nor Rust, only
# python3 with torch, numpy and safetensors (to write the random full-size weights) and the GPU
# driver: a stripped release binary and the Vulkan loader's Debian packages (the loader, and
# the GL dispatch libraries NVIDIA's Vulkan driver links against), under .gpu/, which this
# script adds to the checkout's .git/info/exclude.
#
#   tools/pack_for_gpu.sh
#
# Copy the checkout with .gpu/ to the GPU machine (about 30 MB with the sources) and run
# tools/gpu_bench.sh there from the repository root: it takes .gpu/dsup-wgpu where there is no
# cargo, and unpacks the loader into .gpu/root (no system folder is touched) where the machine
# has none. The binary needs only glibc and libgcc_s from the machine.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --locked --bin dsup-wgpu
mkdir -p .gpu/debs
strip -o .gpu/dsup-wgpu.tmp target/release/dsup-wgpu
mv .gpu/dsup-wgpu.tmp .gpu/dsup-wgpu

exclude="$(git rev-parse --git-path info/exclude)"
mkdir -p "$(dirname "$exclude")"
grep -qxF '/.gpu/' "$exclude" 2>/dev/null || echo '/.gpu/' >>"$exclude"

# Package lists of their own, so the host's apt state is neither needed nor changed.
lists="$(mktemp -d)"
trap 'rm -rf "$lists"' EXIT
mkdir -p "$lists/partial"
apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 "-oDir::State::Lists=$lists")
apt-get "${apt_opts[@]}" -qq update
(cd .gpu/debs && apt-get "${apt_opts[@]}" -qq download \
    libvulkan1 libglvnd0 libglx0 libgl1 libegl1 libopengl0 libgles2)

echo "packed:"
ls -l .gpu/dsup-wgpu .gpu/debs
du -sh .gpu
