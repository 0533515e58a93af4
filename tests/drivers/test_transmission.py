import math

import numpy as np

from drivers.sim.motor import Motor, MotorParams
from drivers.sim.transmission import JointTransmission, TransmissionState, default_transmissions


def test_backlash_is_a_dead_band():
    t = TransmissionState(JointTransmission(backlash=1.0), initial=0.0)
    assert t.update(0.4, 0.004) == 0.0  # inside the band: nothing moves
    assert t.update(2.0, 0.004) == 1.5  # pushed by one side of the band
    assert t.update(1.2, 0.004) == 1.5  # reversal: the play is taken up first
    assert t.update(0.0, 0.004) == 0.5  # then dragged by the other side


def test_backlash_defaults():
    insertion, roll, bending = default_transmissions()
    assert insertion.backlash == 1.0
    assert math.isclose(roll.backlash, math.radians(6))
    assert math.isclose(bending.backlash, math.radians(8))


def test_bending_lags_and_sticks():
    p = JointTransmission(backlash=0.0, time_constant_s=0.06, friction=0.01)
    t = TransmissionState(p, initial=0.0)
    q = [t.update(0.5, 0.004) for _ in range(int(0.06 / 0.004))]
    # one time constant after a step: 63 % of the way, less the friction band
    assert math.isclose(q[-1], (0.5 - 0.01) * (1 - math.exp(-1)), rel_tol=1e-9)
    for _ in range(500):
        t.update(0.5, 0.004)
    assert math.isclose(t.q, 0.49, rel_tol=1e-6)  # friction holds it short of the motor
    before = t.q
    assert t.update(0.495, 0.004) == before  # inside the friction band: stuck


def test_drift():
    t = TransmissionState(JointTransmission(backlash=0.0, drift_per_s=0.01), initial=0.0)
    for _ in range(250):
        t.update(0.0, 0.004)
    assert math.isclose(t.q, 0.01, rel_tol=1e-9)


def test_motor_respects_speed_and_current_limits():
    m = Motor(MotorParams(max_speed_counts_s=1000.0, max_accel_counts_s2=1e5, substeps=4))
    velocities = []
    for _ in range(100):
        m.follow(1e6, 1e6, 0.004)  # an unreachable target far away
        velocities.append(m.velocity)
    assert max(velocities) <= 1000.0 + 1e-9
    assert velocities[0] <= 1e5 * 0.004 + 1e-9  # accelerating at the current limit
    assert m.encoder == math.floor(m.position + 0.5)


def test_motor_tracks_a_ramp_with_feed_forward():
    m = Motor(MotorParams(bandwidth_hz=40.0), position_counts=0.0)
    v = 10_000.0  # counts/s
    for k in range(500):
        m.follow(v * k * 0.004, v * (k + 1) * 0.004, 0.004)
    assert abs(m.position - v * 500 * 0.004) < 1.0
    assert abs(m.velocity - v) < 1.0


def test_quick_stop_decelerates_at_the_ramp():
    m = Motor(MotorParams())
    m.velocity = 40_000.0
    steps = 0
    while m.velocity != 0.0:
        m.decelerate(1e6, 0.004)
        steps += 1
    assert steps == math.ceil(40_000 / (1e6 * 0.004))
    np.testing.assert_allclose(m.position, 40_000**2 / (2 * 1e6), rtol=0.05)
