#!/usr/bin/env bash
# The Python half of the test suite (after `cargo test --release`, whose build of the CLI the
# tests compare against): the package built from this checkout into a virtual environment, and
# its tests (the CLI comparison, NAVSIM adapter, Ray path). Needs cargo, python3 with venv, and
# network access to PyPI for the Python test dependencies the first time.
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${DSUP_PYTHON_VENV:-target/python-venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q --upgrade pip
"$venv/bin/pip" install -q maturin pytest numpy pillow "ray[data]" hydra-core
# The workspace's target folder: the dependencies `cargo test --release` built are reused.
"$venv/bin/pip" install -q ./python
"$venv/bin/python" -m pytest -q python/tests
