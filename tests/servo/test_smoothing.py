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


def test_a_state_ruckig_cannot_plan_brakes_that_cycle_and_is_counted():
    # ruckig 0.19 raises "error in step 1" on this state (roll decelerating, its target a
    # tenth of a milliradian ahead); found by the random-target safety test
    import ruckig

    limits = MotionLimits()
    state = ([5.5, -0.01928581527690279, 1.55], [0.0, 0.02367737407493623, 0.0],
             [0.0, -3.077348374957873, 0.0])
    target = [5.5, -0.01916435358225111, 1.55]
    otg, inp, out = ruckig.Ruckig(3, 0.004), ruckig.InputParameter(3), \
        ruckig.OutputParameter(3)
    inp.current_position, inp.current_velocity, inp.current_acceleration = state
    inp.target_position = target
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (
        list(limits.max_velocity), list(limits.max_acceleration), list(limits.max_jerk))
    inp.synchronization = ruckig.Synchronization.No
    try:
        otg.update(inp, out)
        ruckig_fails = False
    except ruckig.RuckigError:
        ruckig_fails = True

    s = JointSmoother(limits, 0.004, np.array(state[0]))
    s._in.current_position, s._in.current_velocity, s._in.current_acceleration = state
    s._p, s._v = list(state[0]), list(state[1])
    p = s.step(np.array(target))
    assert s.failures == (1 if ruckig_fails else 0)
    # the braking cycle: within the acceleration limit, slower, no jump
    dv = abs(s.velocity[1] - state[1][1])
    assert dv <= limits.max_acceleration[1] * 0.004 + 1e-12
    assert abs(s.velocity[1]) <= abs(state[1][1])
    assert abs(p[1] - state[0][1]) < 1e-3
    for _ in range(500):  # and it goes on to the target
        p = s.step(np.array(target))
    assert np.allclose(p, target, atol=1e-9)
