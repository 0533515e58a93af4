import numpy as np

from servo.smoothing import JointSmoother, MotionLimits


def test_setpoints_respect_limits_for_random_references():
    limits = MotionLimits()
    rng = np.random.default_rng(5)
    lo = np.asarray(limits.lower) + limits.margin
    hi = np.asarray(limits.upper) - limits.margin
    s = JointSmoother(limits, 0.004, np.array([15.0, 0.0, 0.3]))
    prev_p, prev_v = s.position.copy(), s.velocity.copy()
    for k in range(4000):
        if k % 100 == 0:  # jumps far beyond the range
            reference = rng.uniform(np.asarray(limits.lower) - 10, np.asarray(limits.upper) + 10)
        p = s.step(reference)
        v = s.velocity
        assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)
        assert np.all(np.abs(v) <= np.asarray(limits.max_velocity) + 1e-6)
        a = (v - prev_v) / 0.004
        assert np.all(np.abs(a) <= np.asarray(limits.max_acceleration) * 1.01 + 1e-6)
        assert np.all(np.abs(p - prev_p) <= np.asarray(limits.max_velocity) * 0.004 + 1e-9)
        prev_p, prev_v = p.copy(), v.copy()


def test_a_moving_reference_is_followed_with_its_velocity():
    lags = []
    for velocity in (np.array([5.0, 0.0, 0.0]), None):
        s = JointSmoother(MotionLimits(), 0.004, np.array([15.0, 0.0, 0.3]))
        for k in range(1, 500):
            ref = np.array([15.0 + 0.02 * k, 0.0, 0.3])
            s.step(ref, velocity)
        lags.append(ref[0] - s.position[0])
    assert 0 <= lags[0] < 0.03  # about one cycle of motion (0.02 mm)
    assert lags[1] > 5 * lags[0]  # planning to stop at every reference trails far more


def test_a_broken_reference_holds():
    s = JointSmoother(MotionLimits(), 0.004, np.array([15.0, 0.0, 0.3]))
    for _ in range(50):
        p = s.step(np.array([np.nan, 0.0, 0.3]))
    np.testing.assert_allclose(p, [15.0, 0.0, 0.3], atol=1e-9)
