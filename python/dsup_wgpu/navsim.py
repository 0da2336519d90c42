"""A NAVSIM agent planning with dsup_wgpu.

``DsupWgpuAgent`` subclasses NAVSIM's ``AbstractAgent`` and is only built when first asked
for, so ``dsup_wgpu`` works without navsim installed. Register it in a NAVSIM evaluation the
way any agent is registered: an agent config (e.g. ``navsim/planning/script/config/common/
agent/dsup_wgpu_agent.yaml``) holding

    _target_: dsup_wgpu.navsim.DsupWgpuAgent
    _convert_: all
    weights: /path/to/drivesuprim_r34.safetensors

and ``agent=dsup_wgpu_agent`` on the ``run_pdm_score`` command line.
"""

from __future__ import annotations

from typing import Any, Dict, List

import numpy as np

#: The history frame NAVSIM puts last: the current one (4 frames of history).
CURRENT_FRAME = 3
#: The planned horizon, as NAVSIM's ``TrajectorySampling`` takes it.
TIME_HORIZON_S = 4.0
INTERVAL_S = 0.1


def frame_from_agent_input(agent_input: Any) -> Dict[str, Any]:
    """The cameras and status of the current frame of a NAVSIM ``AgentInput``.

    Reads ``agent_input.cameras[-1].cam_l0 / cam_f0 / cam_r0 .image`` (uint8, 1080x1920x3 RGB)
    and ``agent_input.ego_statuses[-1]`` (``driving_command`` one-hot of 4, ``ego_velocity`` and
    ``ego_acceleration`` of 2, in the ego frame). Returns ``{"cameras": {...}, "status":
    {...}}`` for :meth:`dsup_wgpu.Planner.plan`.
    """
    cameras = agent_input.cameras[-1]
    status = agent_input.ego_statuses[-1]
    return {
        "cameras": {
            "CAM_L0": np.asarray(cameras.cam_l0.image),
            "CAM_F0": np.asarray(cameras.cam_f0.image),
            "CAM_R0": np.asarray(cameras.cam_r0.image),
        },
        "status": {
            "driving_command": np.asarray(status.driving_command, dtype=np.float64),
            "velocity": np.asarray(status.ego_velocity, dtype=np.float64),
            "acceleration": np.asarray(status.ego_acceleration, dtype=np.float64),
        },
    }


def _build_agent_class():
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig, Trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from . import Planner

    sampling = TrajectorySampling(time_horizon=TIME_HORIZON_S, interval_length=INTERVAL_S)

    class DsupWgpuAgent(AbstractAgent):
        """DriveSuprim through dsup_wgpu: the three front cameras of the current frame and
        the ego status in, a 4 s trajectory at 0.1 s out."""

        def __init__(self, weights: str = None, backend: str = "auto", precision: str = "f32"):
            try:
                super().__init__(trajectory_sampling=sampling, requires_scene=False)
            except TypeError:  # navsim v1: no trajectory_sampling argument
                super().__init__(requires_scene=False)
            self._options = {"weights": weights, "backend": backend, "precision": precision}
            self._planner = None

        def name(self) -> str:
            return "dsup_wgpu"

        def initialize(self) -> None:
            o = self._options
            self._planner = Planner(o["weights"], backend=o["backend"], precision=o["precision"])

        def get_sensor_config(self) -> SensorConfig:
            frame: List[int] = [CURRENT_FRAME]
            return SensorConfig(
                cam_f0=frame,
                cam_l0=frame,
                cam_l1=False,
                cam_l2=False,
                cam_r0=frame,
                cam_r1=False,
                cam_r2=False,
                cam_b0=False,
                lidar_pc=False,
            )

        def compute_trajectory(self, agent_input) -> Trajectory:
            if self._planner is None:
                self.initialize()
            frame = frame_from_agent_input(agent_input)
            plan = self._planner.plan(frame["cameras"], frame["status"])
            return Trajectory(plan["trajectory"].astype(np.float32), sampling)

    return DsupWgpuAgent


def __getattr__(name: str):
    if name == "DsupWgpuAgent":
        cls = _build_agent_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
