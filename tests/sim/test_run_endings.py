"""A simulated run ends as a fault, with what ran logged, when the controller's internal
model leaves the camera's projection domain; a marker the camera cannot see is a lost
detection, not an error (both seen as 'failed' runs of the robustness campaign)."""

from __future__ import annotations

import numpy as np

from flatvpc.control.controllers import make_controller
from flatvpc.control.vpc import ModelLeftImageError
from flatvpc.sim.closed_loop import run_closed_loop
from flatvpc.sim.plant import PlantModel
from flatvpc.sim.process import Process
from flatvpc.sim.scenario import load_shipped

SC = load_shipped("exp1")


class LeavesAt:
    """The exp1 controller, whose step raises ModelLeftImageError from step ``k``."""

    def __init__(self, k: int) -> None:
        self.inner = make_controller(SC.config, SC.model_camera, SC.model_x0_m_rad)
        self.config, self.camera, self.k, self.calls = SC.config, SC.model_camera, k, 0

    def step(self, *args, **kwargs):
        self.calls += 1
        if self.calls > self.k:
            raise ModelLeftImageError("the internal model left the camera's projection domain")
        return self.inner.step(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_the_internal_model_leaving_the_view_ends_the_run_as_a_fault() -> None:
    log = run_closed_loop(LeavesAt(3), SC.true_camera, SC.x0_m_rad, SC.reference, 20)
    assert len(log.t_s) == 3
    assert log.ended_early is not None
    assert log.ended_early.startswith("the controller stopped at t = 0.30 s (step 3): the "
                                      "internal model left")


def test_a_marker_behind_the_cameras_plane_is_not_detected() -> None:
    camera = SC.true_camera
    process = Process(camera, SC.x0_m_rad, 0.1, plant=PlantModel(marker_height_m=0.5))
    # a floor point whose point 0.5 m up is behind the camera's plane (the camera is at
    # 1.5 m, looking down and forwards): far behind the camera's foot
    process.x = np.array([0.0, -30.0, 0.0])
    rng = np.random.default_rng(0)
    before = np.random.default_rng(0)
    y = process.observe(np.array([320.0, 240.0]), rng)
    assert np.all(np.isnan(y))
    before.standard_normal(2), before.random(3)  # the same variates as a measurement draws
    assert rng.random() == before.random()
