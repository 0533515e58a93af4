"""The simulated world's camera: off its calibration by the configured amounts, drawn per
seed, and only the renderer sees it."""

import dataclasses
import math

import numpy as np

from drivers.sim.camera_error import CameraMismatch, true_intrinsics
from servo.app.images import make_renderer, true_camera


def test_the_true_camera_is_off_by_the_configured_amounts_in_a_direction_of_the_seed(config):
    m = CameraMismatch(focal_error=0.01, centre_error_px=2.0)
    c = config.camera
    signs, directions = set(), set()
    for seed in range(12):
        t = true_intrinsics(c, m, seed)
        scale = t.fx_px / c.fx_px
        assert math.isclose(abs(scale - 1.0), 0.01, rel_tol=1e-9)
        assert math.isclose(t.fy_px / c.fy_px, scale, rel_tol=1e-12)
        d = np.array([t.cx_px - c.cx_px, t.cy_px - c.cy_px])
        assert math.isclose(float(np.linalg.norm(d)), 2.0, rel_tol=1e-9)
        assert t.distortion == c.distortion and t.model == c.model
        assert true_intrinsics(c, m, seed) == t  # the seed's own, every time
        signs.add(scale > 1.0)
        directions.add(round(math.degrees(math.atan2(d[1], d[0])) // 90))
    assert signs == {True, False} and len(directions) >= 3  # drawn, not fixed
    assert true_intrinsics(c, CameraMismatch(), 5) is c


def test_the_renderer_draws_through_the_true_camera_and_the_ideal_world_is_exact(
        config, ideal_config):
    assert config.camera_error == CameraMismatch(0.01, 2.0)  # configs/sim.toml's world
    assert ideal_config.camera_error == CameraMismatch()
    assert true_camera(ideal_config, 3) == ideal_config.camera
    world = make_renderer(config, 3).camera
    t = true_camera(config, 3)
    assert (world.fx, world.cx) == (t.fx_px, t.cx_px) != (config.camera.fx_px,
                                                          config.camera.cx_px)
    # the same point lands elsewhere than the calibrated camera would put it
    calibrated = make_renderer(dataclasses.replace(config, camera_error=CameraMismatch()),
                               3).camera
    P = np.array([[3.0, -2.0, 40.0]])
    shift = np.linalg.norm(world.project(P)[0] - calibrated.project(P)[0])
    assert 0.5 < shift < 10.0
