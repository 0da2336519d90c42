from types import SimpleNamespace

import numpy as np
import pytest

import dsup_wgpu
from dsup_wgpu import navsim
from conftest import FRAMES
from test_planner import load_cameras


def agent_input_like(cams, ego):
    """An object shaped like NAVSIM's AgentInput: 4 history frames, the current one last."""
    camera = lambda a: SimpleNamespace(image=a)
    current = SimpleNamespace(
        cam_l0=camera(cams["CAM_L0"]), cam_f0=camera(cams["CAM_F0"]), cam_r0=camera(cams["CAM_R0"])
    )
    status = SimpleNamespace(
        ego_pose=np.zeros(3),
        ego_velocity=np.asarray(ego["velocity"], np.float32),
        ego_acceleration=np.asarray(ego["acceleration"], np.float32),
        driving_command=np.asarray(ego["driving_command"], np.int64),
    )
    stale = SimpleNamespace(cam_l0=None, cam_f0=None, cam_r0=None)
    return SimpleNamespace(cameras=[stale] * 3 + [current], ego_statuses=[None] * 3 + [status])


def test_agent_input_converts_to_the_plan_of_the_same_frame(planner):
    cams, ego = load_cameras(FRAMES / "0001")
    frame = navsim.frame_from_agent_input(agent_input_like(cams, ego))
    assert set(frame["cameras"]) == set(dsup_wgpu.CAMERAS)
    assert frame["cameras"]["CAM_F0"].shape == (1080, 1920, 3)
    plan = planner.plan(frame["cameras"], frame["status"])
    assert plan["vocab_index"] == planner.plan(cams, ego)["vocab_index"]
    assert navsim.TIME_HORIZON_S / navsim.INTERVAL_S == plan["trajectory"].shape[0]


def test_the_agent_class_needs_navsim_only_when_asked_for():
    try:
        import navsim as _  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError):
            navsim.DsupWgpuAgent
    else:
        assert navsim.DsupWgpuAgent.__name__ == "DsupWgpuAgent"
