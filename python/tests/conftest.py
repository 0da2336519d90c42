import os
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
FRAMES = ROOT / "examples" / "frames"


def dsup_binary() -> str:
    """The CLI built by `cargo build --release` (or $DSUP_WGPU_BIN)."""
    path = os.environ.get("DSUP_WGPU_BIN") or str(ROOT / "target" / "release" / "dsup-wgpu")
    if not os.path.exists(path):
        pytest.fail(f"{path} is missing: run `cargo build --release` first")
    return path


@pytest.fixture(scope="session")
def infer_lines():
    """`dsup-wgpu infer examples/frames` JSON lines, by frame id."""
    out = subprocess.run(
        [dsup_binary(), "infer", str(FRAMES)], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout
    return out.splitlines()


@pytest.fixture(scope="session")
def planner():
    import dsup_wgpu

    return dsup_wgpu.Planner()


@pytest.fixture()
def frames_copy(tmp_path):
    dst = tmp_path / "frames"
    shutil.copytree(FRAMES, dst)
    return dst
