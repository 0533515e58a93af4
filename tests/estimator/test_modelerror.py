"""The model's spread in the tip's covariance (`estimator.modelerror`): its first-order
effects are the ones a world with that parameter off produces, an exact model adds nothing,
and tips estimated in worlds drawn from the spread fall within it as often as they should."""

import dataclasses
import math

import numpy as np
import pytest

from estimator import InstrumentModel, Tracker, make_camera
from estimator.modelerror import PARAMETERS, ModelError, sensitivity
from estimator.observe import observations
from estimator.se3 import exp_twist
from servo.config import load_config
from tests.conftest import IDEAL_TOML

POSES = (np.array([15.0, 0.3, 0.5]), np.array([25.0, -1.0, 1.0]), np.array([10.0, 2.0, -0.7]))


@pytest.fixture(scope="module")
def setup():
    config = load_config(IDEAL_TOML)
    return config, config.instruments[0]


def _world(config, geometry, q, theta):
    """Pixels of A, B, C and the true tip in a world whose parameters are off by ``theta``
    (`PARAMETERS` order) from the calibrated model."""
    intr = config.camera
    intr = dataclasses.replace(intr, fx_px=intr.fx_px * (1 + theta[0]),
                               fy_px=intr.fy_px * (1 + theta[0]), cx_px=intr.cx_px + theta[1],
                               cy_px=intr.cy_px + theta[2])
    T = geometry.T_cam_exit @ exp_twist(np.asarray(theta[3:9], float))
    L = geometry.bending_length_mm
    a1, a2 = theta[9], theta[10]
    R, t = T[:3, :3], T[:3, 3]
    e0 = math.cos(q[1]) * R[:, 0] + math.sin(q[1]) * R[:, 1]
    e2 = R[:, 2]
    points = []
    for i, (u, offset) in enumerate(((L / 2, 0.0), (L, geometry.b_offset_mm),
                                     (L, geometry.tip_offset_mm))):
        s = np.linspace(0.0, u, 4001)
        x = 2 * s / L - 1
        th = q[2] / L * (s + a1 * (s * s / L - s) + a2 * 0.25 * L * (x ** 3 - x))
        X, Z = np.trapezoid(np.sin(th), s), np.trapezoid(np.cos(th), s)
        if i:
            X, Z = X + offset * math.sin(th[-1]), Z + offset * math.cos(th[-1])
        points.append(t + q[0] * e2 + X * e0 + Z * e2)
    points = np.array(points)
    uv, _ = make_camera(intr).project(points)
    return uv, points[2]


EXACT = ModelError()


def _fit(config, geometry, uv, q, error=EXACT):
    settings = dataclasses.replace(config.tracker, model_error=error)
    tracker = Tracker(InstrumentModel(geometry), make_camera(config.camera), settings)
    return tracker, tracker.update(uv, 0.5, q, 0.0)


@pytest.mark.parametrize("q", POSES, ids=["bent", "bent more", "bent back"])
def test_each_parameters_effect_is_what_a_world_with_it_off_does(setup, q):
    config, geometry = setup
    uv, _ = _world(config, geometry, q, np.zeros(11))
    tracker, e = _fit(config, geometry, uv, q)
    obs = observations(tracker.camera, uv.tolist(), (0.5,) * 3, [None] * 3,
                       tracker._pixel_whitening)
    G = np.array(sensitivity(tracker.model, tracker.camera, tracker._eval, obs, uv.tolist(),
                             tracker._pixel_whitening, e.cov_q))
    steps = (0.002, 0.5, 0.5, 0.002, 0.002, 0.002, 0.05, 0.05, 0.05, 0.05, 0.05)
    for k, (name, h) in enumerate(zip(PARAMETERS, steps, strict=True)):
        theta = np.zeros(11)
        theta[k] = h
        uv_k, tip_k = _world(config, geometry, q, theta)
        _, e_k = _fit(config, geometry, uv_k, q)
        moved = (e_k.p_cam_tip - tip_k) / h
        # first order, within 4 % (the centre's sign is the shift's convention; the
        # covariance takes its square)
        lin = -G[:, k] if name.startswith("centre") else G[:, k]
        np.testing.assert_allclose(lin, moved, atol=0.04 * max(1.0, np.abs(moved).max()),
                                   err_msg=name)


def test_an_exact_model_adds_nothing(setup):
    config, geometry = setup
    uv, _ = _world(config, geometry, POSES[0], np.zeros(11))
    _, plain = _fit(config, geometry, uv, POSES[0])
    _, zero = _fit(config, geometry, uv, POSES[0], ModelError(0.0, 0.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(plain.cov_tip, zero.cov_tip)
    _, spread = _fit(config, geometry, uv, POSES[0], ModelError(0.01, 1.5, 0.5, 0.2, 0.1))
    assert np.all(np.diag(spread.cov_tip) > np.diag(plain.cov_tip))
    np.testing.assert_array_equal(spread.p_cam_tip, plain.p_cam_tip)  # the estimate is kept
    assert spread.valid == plain.valid  # validity is the fit's: the points pin the pose


def test_tips_in_worlds_drawn_from_the_spread_fall_within_it(setup):
    """NEES over worlds drawn from the declared spread: consistent (3 on average), and each
    axis within 2 sigma about 95 % of the time."""
    config, geometry = setup
    error = ModelError(0.01, 1.5, 0.5, 0.2, 0.1)
    sd = np.sqrt(error.variances())
    rng = np.random.default_rng(5)
    nees, inside = [], []
    for draw in range(90):
        q = POSES[draw % 3]
        uv, tip = _world(config, geometry, q, rng.normal(size=11) * sd)
        _, e = _fit(config, geometry, uv, q, error)
        d = e.p_cam_tip - tip
        nees.append(float(d @ np.linalg.solve(e.cov_tip, d)))
        inside.append(np.abs(d) < 2 * np.sqrt(np.diag(e.cov_tip)))
    assert 2.2 < np.mean(nees) < 3.9, np.mean(nees)
    assert np.all(np.mean(inside, axis=0) > 0.88), np.mean(inside, axis=0)


def test_a_negative_or_infinite_spread_is_refused():
    with pytest.raises(ValueError, match="focal"):
        ModelError(focal=-0.01)
    with pytest.raises(ValueError, match="exit_mm"):
        ModelError(exit_mm=math.inf)


def test_a_point_the_model_spread_explains_is_kept_and_a_wrong_one_still_goes(setup):
    """A calibration a few sigma off leaves residuals of pixels: counted against the noise
    alone, a good point looks like an outlier and is dropped; within the model's spread it
    is kept. A point 25 px off is still dropped."""
    from estimator.estimate import PointStatus

    config, geometry = setup
    error = ModelError(0.01, 1.5, 0.5, 0.2, 0.1)
    theta = 2.5 * np.sqrt(error.variances()) * np.array([1, 1, -1, 1, -1, 0, 1, 1, 0, 1, 0])
    q = POSES[1]
    uv, tip = _world(config, geometry, q, theta)
    _, alone = _fit(config, geometry, uv, q)
    assert PointStatus.RESIDUAL in alone.point_status  # the noise alone cannot explain it
    _, told = _fit(config, geometry, uv, q, error)
    assert told.point_status == (PointStatus.USED,) * 3
    assert np.linalg.norm(told.p_cam_tip - tip) < np.linalg.norm(alone.p_cam_tip - tip)
    wrong = uv.copy()
    wrong[1] += (25.0, 0.0)
    _, e = _fit(config, geometry, wrong, q, error)
    assert e.point_status[1] is PointStatus.RESIDUAL
