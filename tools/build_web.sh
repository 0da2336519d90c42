#!/usr/bin/env bash
# Builds the browser page: the planner for wasm32 (web/, release), its JavaScript bindings by
# wasm-bindgen into web/pkg/, and a copy of the sample frame (examples/frames/0002, a left
# curve) into web/pkg/sample/. Serve web/ with any static server, e.g.
#     python3 -m http.server -d web 8000     # then open http://localhost:8000/
# Needs the wasm32-unknown-unknown target (rustup target add wasm32-unknown-unknown) and the
# wasm-bindgen CLI at the version web/Cargo.toml pins (cargo install wasm-bindgen-cli
# --version 0.2.130).
set -euo pipefail
cd "$(dirname "$0")/.."

pinned=$(sed -n 's/^wasm-bindgen = "=\(.*\)"/\1/p' web/Cargo.toml)
have=$(wasm-bindgen --version 2>/dev/null | awk '{print $2}')
if [ "$have" != "$pinned" ]; then
    echo "tools/build_web.sh: needs wasm-bindgen $pinned (found '${have:-none}'): cargo install wasm-bindgen-cli --version $pinned" >&2
    exit 1
fi
# The workspace's target folder; the wasm-release profile leaves out debug information.
(cd web && cargo build --profile wasm-release --target wasm32-unknown-unknown --lib)
rm -rf web/pkg
wasm-bindgen --target web --no-typescript --out-dir web/pkg \
    target/wasm32-unknown-unknown/wasm-release/dsup_wgpu_web.wasm
mkdir -p web/pkg/sample
cp examples/frames/0002/CAM_L0.jpg examples/frames/0002/CAM_F0.jpg \
    examples/frames/0002/CAM_R0.jpg examples/frames/0002/ego.json web/pkg/sample/
echo "built web/pkg ($(du -sh web/pkg/dsup_wgpu_web_bg.wasm | cut -f1) of wasm); serve with: python3 -m http.server -d web 8000"
