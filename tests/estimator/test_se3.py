import numpy as np
import pytest
from scipy.linalg import expm

from estimator.se3 import (
    adjoint,
    exp_twist,
    hat,
    invert,
    is_rotation,
    rot_y,
    rotation_from_euler_xyz,
    transform,
)


def _twist_matrix(xi):
    M = np.zeros((4, 4))
    M[:3, :3] = hat(xi[:3])
    M[:3, 3] = xi[3:]
    return M


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e-7, 0.0])
def test_exp_twist_matches_matrix_exponential(scale):
    rng = np.random.default_rng(4)
    for _ in range(50):
        xi = np.concatenate([rng.normal(size=3) * scale, rng.normal(size=3) * 10])
        np.testing.assert_allclose(exp_twist(xi), expm(_twist_matrix(xi)), atol=1e-12)


def test_adjoint_maps_twists_between_frames():
    rng = np.random.default_rng(5)
    for _ in range(20):
        T = transform(rotation_from_euler_xyz(rng.uniform(-3, 3, 3)), rng.normal(size=3) * 20)
        xi = rng.normal(size=6)
        # the twist in a is T [xi]^ T^-1, in matrix form
        expected = T @ _twist_matrix(xi) @ invert(T)
        np.testing.assert_allclose(_twist_matrix(adjoint(T) @ xi), expected, atol=1e-12)


def test_invert_and_rotation_check():
    T = transform(rot_y(0.3), np.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-15)
    assert is_rotation(rot_y(1.0))
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))  # a reflection
    assert not is_rotation(np.eye(3) * 1.001)
    assert not is_rotation(np.full((3, 3), np.nan))
