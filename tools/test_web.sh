#!/usr/bin/env bash
# The browser tests, after the native ones: builds web/ (tools/build_web.sh), runs the
# wasm-bindgen tests of web/tests in headless Chromium (kernels against CPU references, the
# demo model's plans against the native build's) and the page-level test
# (tools/web_page_test.py). Needs the wasm32-unknown-unknown target, wasm-bindgen-cli at the
# pinned version, chromium and chromedriver (.ci/run installs them). Where one is missing, it
# says so in one loud line and exits 0: the native tests decide then.
set -euo pipefail
cd "$(dirname "$0")/.."

not_run() {
    echo "!!! BROWSER TESTS DID NOT RUN: $1 !!!"
    exit 0
}
rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown ||
    not_run "the wasm32-unknown-unknown target is not installed (rustup target add wasm32-unknown-unknown)"
pinned=$(sed -n 's/^wasm-bindgen = "=\(.*\)"/\1/p' web/Cargo.toml)
[ -n "$pinned" ] || not_run "web/Cargo.toml pins no wasm-bindgen version"
[ "$(wasm-bindgen-test-runner --version 2>/dev/null | awk '{print $2}')" = "$pinned" ] ||
    not_run "wasm-bindgen-test-runner $pinned is not installed (cargo install wasm-bindgen-cli --version $pinned)"
command -v chromium >/dev/null || not_run "chromium is not installed (apt-get install chromium)"
chromedriver=$(command -v chromedriver || true)
[ -n "$chromedriver" ] || not_run "chromedriver is not installed (apt-get install chromium-driver)"

tools/build_web.sh
# The runner reads web/webdriver.json (Chromium's flags: headless, WebGPU on) from the
# working directory.
(cd web && CHROMEDRIVER="$chromedriver" WASM_BINDGEN_TEST_TIMEOUT=900 \
    cargo test --profile wasm-release --target wasm32-unknown-unknown)
python3 tools/web_page_test.py --chromedriver "$chromedriver"
