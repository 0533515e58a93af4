import math

import numpy as np

from estimator import solve_tip, track_tip
from tests.conftest import random_q


def test_round_trips_from_nearby_seeds(model):
    rng = np.random.default_rng(7)
    for q in random_q(rng, model, 500):
        seed = model.limits.clip(q + rng.normal(0, [2.0, 0.3, 0.2]))
        r = solve_tip(model, model.tip(q), seed)
        assert r.converged, r.message
        assert model.limits.contains(r.q)
        assert np.linalg.norm(model.tip(r.q) - model.tip(q)) < 1e-4
        mirror = model.mirror(q)
        # the branch of the truth (the seed is near it), not the mirror
        if abs(q[2]) > 0.05 and mirror is not None:
            assert abs(r.q[1] - q[1]) < abs(r.q[1] - mirror[1])


def test_round_trips_from_far_seeds(model):
    rng = np.random.default_rng(8)
    for q in random_q(rng, model, 200):
        seed = random_q(rng, model, 1)[0]
        r = solve_tip(model, model.tip(q), seed)
        assert r.converged, r.message
        assert np.linalg.norm(model.tip(r.q) - model.tip(q)) < 1e-4


def test_picks_the_branch_nearest_the_seed(model):
    q = np.array([20.0, 0.4, 0.8])
    mirror = model.mirror(q)
    r = solve_tip(model, model.tip(q), mirror + np.array([0.5, 0.1, -0.05]))
    assert r.converged
    np.testing.assert_allclose(r.q, mirror, atol=1e-4)


def test_straight_target_keeps_the_seed_roll(model):
    q = np.array([20.0, 1.1, 0.0])
    r = solve_tip(model, model.tip(q), np.array([18.0, 1.1, 0.0]))
    assert r.converged
    assert abs(r.q[1] - 1.1) < 1e-6 and abs(r.q[2]) < 1e-3


def test_unreachable_target_is_a_clear_failure(model):
    for target in ([0.0, 0.0, 200.0], [0.0, 0.0, -5.0], [80.0, 0.0, 20.0]):
        r = solve_tip(model, np.array(target), np.array([20.0, 0.0, 0.3]))
        assert not r.converged
        assert "out of reach" in r.message and r.residual_mm > 1.0
        assert model.limits.contains(r.q)
        # the closest point: no start does better
        assert r.residual_mm <= np.linalg.norm(model.tip(np.array([20.0, 0.0, 0.3]))
                                               - target) + 1e-9


def test_non_finite_target_is_refused(model):
    r = solve_tip(model, np.array([np.nan, 0.0, 30.0]), np.array([20.0, 0.0, 0.3]))
    assert not r.converged and "finite" in r.message


def test_same_branch_never_jumps(model):
    # a target the seed's branch cannot reach (insertion limit), its mirror branch can
    q = np.array([6.0, 0.7, 0.9])
    target = model.tip(q) + np.array([0.0, 0.0, -4.0])
    free = solve_tip(model, target, q)
    kept = solve_tip(model, target, q, same_branch=True)
    assert abs(kept.q[1] - q[1]) < 0.5 and np.sign(kept.q[2]) == np.sign(q[2])
    assert np.linalg.norm(model.tip(kept.q) - target) >= np.linalg.norm(
        model.tip(free.q) - target) - 1e-9


def test_scalar_3x3_solve_matches_numpy():
    from estimator.ik import _solve3

    rng = np.random.default_rng(9)
    for _ in range(200):
        M = rng.normal(size=(3, 3))
        a = M @ M.T + 0.1 * np.eye(3)
        g = rng.normal(size=3)
        np.testing.assert_allclose(_solve3(a.tolist(), g.tolist()), np.linalg.solve(a, g),
                                   rtol=1e-9, atol=1e-9)


def test_tracking_in_floats_is_the_same_branch_solve(model):
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(model.limits.lower), np.asarray(model.limits.upper)
    cache: dict = {}
    seed = tuple(((lo + hi) / 2).tolist())
    for _ in range(200):
        target = model.tip(rng.uniform(lo, hi)) + rng.normal(0.0, 0.5, 3)  # some unreachable
        ref = solve_tip(model, target, np.array(seed), max_iterations=20, same_branch=True)
        q, err = track_tip(model, tuple(target.tolist()), seed, max_iterations=20,
                           cache=cache)
        np.testing.assert_array_equal(q, ref.q)
        assert err == ref.residual_mm and (err < 1e-4) == ref.converged
        seed = q  # the next call starts where this one ended, its kinematics cached
    q, err = track_tip(model, (np.nan, 0.0, 30.0), (1e9, np.nan, 0.0))
    assert err == math.inf and np.array_equal(q, model.limits.clip(np.array([1e9, 0.0, 0.0])))
