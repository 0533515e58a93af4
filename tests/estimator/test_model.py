import math

import numpy as np
import pytest

from estimator import GeometryError, InstrumentGeometry, InstrumentModel, JointLimits
from tests.conftest import random_q


def _central_difference(model, q, h=1e-5):
    J = np.empty((9, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        J[:, j] = ((model.points(q + d) - model.points(q - d)) / (2 * h)).ravel()
    return J


def _test_qs(model, n=1000):
    rng = np.random.default_rng(20261212)
    q = random_q(rng, model, n)
    q[:10, 2] = 0.0  # exactly straight
    q[10:30, 2] = rng.uniform(-1e-6, 1e-6, 20)  # nearly straight, both signs
    q[30:35, 2] = [1e-300, -1e-300, 5e-324, 1e-12, -1e-9]
    return q


def test_jacobian_matches_central_differences_everywhere(model):
    worst = 0.0
    for q in _test_qs(model):
        J = model.jacobian(q)
        Jn = _central_difference(model, q)
        worst = max(worst, float(np.max(np.abs(J - Jn)) / np.max(np.abs(J))))
    # central differences with h = 1e-5 are accurate to ~1e-9 here
    assert worst < 1e-6


def test_jacobian_of_the_right_instrument_too(right_model):
    for q in _test_qs(right_model, 200):
        J = right_model.jacobian(q)
        assert np.max(np.abs(J - _central_difference(right_model, q))) < 1e-6 * np.max(
            np.abs(J))


def test_straight_instrument_roll_moves_nothing(model):
    for q1 in (5.0, 20.0, 35.0):
        J = model.jacobian(np.array([q1, 0.7, 0.0]))
        np.testing.assert_allclose(J[:, 1], 0.0, atol=1e-12)  # the singularity
        assert np.linalg.matrix_rank(J, tol=1e-9) == 2


def test_branch_symmetry_gives_the_same_shape(model):
    rng = np.random.default_rng(1)
    for q in random_q(rng, model, 200):
        m = model.mirror(q)
        if m is None:
            continue
        np.testing.assert_allclose(model.points(m), model.points(q), atol=1e-10)
        s = np.linspace(0, model.total_length_mm(q), 50)
        np.testing.assert_allclose(model.centreline(m, s)[0], model.centreline(q, s)[0],
                                   atol=1e-10)


def test_mirror_stays_inside_roll_limits(model):
    m = model.mirror(np.array([10.0, 3.0, 0.5]))
    assert m is not None and math.isclose(m[1], 3.0 - math.pi) and m[2] == -0.5


def test_centreline_passes_through_a_b_c_and_is_continuous(model):
    g = model.geometry
    L = g.bending_length_mm
    rng = np.random.default_rng(2)
    for q in list(random_q(rng, model, 100)) + [np.array([12.0, 1.0, 0.0])]:
        s = np.array([q[0] + L / 2, q[0] + L + g.b_offset_mm, q[0] + L + g.tip_offset_mm])
        p, R = model.centreline(q, s)
        np.testing.assert_allclose(p, model.points(q), atol=1e-10)
        frames = model.frames(q)
        np.testing.assert_allclose(R[0], frames["T_cam_c3"][:3, :3], atol=1e-12)
        np.testing.assert_allclose(R[1], frames["T_cam_c4"][:3, :3], atol=1e-12)
        # arc length: consecutive samples 0.01 mm apart are 0.01 mm apart in space
        dense = np.linspace(0, model.total_length_mm(q), 5001)
        steps = np.linalg.norm(np.diff(model.centreline(q, dense)[0], axis=0), axis=1)
        np.testing.assert_allclose(steps, dense[1] - dense[0], rtol=1e-6)
        # the tangent is the derivative of position: chord direction vs mid-chord tangent
        pc = model.centreline(q, dense)[0]
        mid = model.centreline(q, 0.5 * (dense[1:] + dense[:-1]))[1][:, :, 2]
        # chords straddling the shaft-arc junction deviate by O(curvature * ds) ~ 1e-5
        np.testing.assert_allclose(np.diff(pc, axis=0) / (dense[1] - dense[0]), mid, atol=1e-4)


def test_centreline_starts_at_the_exit_along_its_axis(model):
    T = model.geometry.T_cam_exit
    p, R = model.centreline(np.array([10.0, 0.2, 0.9]), np.array([0.0, 4.0]))
    np.testing.assert_allclose(p[0], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(p[1], T[:3, 3] + 4.0 * T[:3, 2], atol=1e-12)


def test_bending_direction_is_plus_x_of_c2(model):
    # q2 = 0, positive bend: the tip moves toward +x of the exit frame
    T = model.geometry.T_cam_exit
    tip = T[:3, :3].T @ (model.tip(np.array([10.0, 0.0, 0.5])) - T[:3, 3])
    assert tip[0] > 1.0 and abs(tip[1]) < 1e-12


@pytest.mark.parametrize("change, message", [
    (dict(bending_length_mm=0.0), "bending length"),
    (dict(tip_offset_mm=9.0), "tip offset"),
    (dict(T_cam_exit=np.diag([1.0, 1.0, -1.0, 1.0])), "rigid transform"),
])
def test_geometry_rejects_nonsense(model, change, message):
    g = model.geometry
    fields = dict(name="x", bending_length_mm=g.bending_length_mm,
                  distal_length_mm=g.distal_length_mm, tip_offset_mm=g.tip_offset_mm,
                  diameter_mm=g.diameter_mm, T_cam_exit=g.T_cam_exit, limits=g.limits)
    fields.update(change)
    with pytest.raises(GeometryError, match=message):
        InstrumentGeometry(**fields)


def test_limits_reject_min_above_max():
    with pytest.raises(GeometryError, match="lower < upper"):
        JointLimits((5.0, -1.0, 1.0), (35.0, 1.0, -1.0))


def test_points_are_written_into_preallocated_buffers(model):
    P, J = np.empty((3, 3)), np.empty((9, 3))
    out = model.points_and_jacobian(np.array([20.0, 0.3, 0.4]), P, J)
    assert out[0] is P and out[1] is J
    np.testing.assert_allclose(P, model.points(np.array([20.0, 0.3, 0.4])))


def test_model_is_usable_without_config(model):
    m = InstrumentModel(model.geometry)
    assert np.allclose(m.tip(np.array([10.0, 0.0, 0.0])),
                       model.geometry.T_cam_exit[:3, 3] + (10.0 + 20.0 + 6.0)
                       * model.geometry.T_cam_exit[:3, 2])
