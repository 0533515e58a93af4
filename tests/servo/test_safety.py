"""The supervisor's reactions, in the controller and in the closed loop."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from servo.app import sim
from servo.controller import InstrumentController
from servo.law import LawSettings
from servo.smoothing import MotionLimits
from servo.supervisor import ServoState, SupervisorSettings

PERIOD = 0.004


# the sim's transmission model and the backlash crossing split off, faster (configs/sim.toml)
SPLIT_LAW = LawSettings(backlash=(1.0, 0.105, 0.14), lag_s=(0.0, 0.0, 0.06),
                        friction=(0.0, 0.0, 0.0087))
SPLIT = {"crossing_velocity": (0.0, 7.5, 7.5), "crossing_acceleration": (0.0, 200.0, 200.0),
         "crossing_jerk": (0.0, 10000.0, 10000.0)}


def _controller(model, fisheye, q0=(20.0, 0.6, 0.8), law=None, split=False):
    g = model.geometry
    c = InstrumentController(model, fisheye, law or LawSettings(),
                             MotionLimits(lower=g.limits.lower, upper=g.limits.upper,
                                          **(SPLIT if split else {})),
                             SupervisorSettings(), PERIOD, np.array(q0))
    c.supervisor.enable(0.0)
    c.supervisor.drives_enabled(0.0)
    return c


def _run(c, model, t0, cycles, target_at, estimate_fresh=lambda t: True, teleop_fresh=None):
    """Drive the controller against a perfect plant (motors = setpoints); fresh estimates
    are faked by stamping the estimate time. Returns signed joint velocities and states."""
    velocities, states = [], []
    q = c.smoother.position.copy()
    for k in range(cycles):
        t = t0 + k * PERIOD
        if estimate_fresh(t):
            c.estimate_time_s = t
        teleop_t = t if teleop_fresh is None or teleop_fresh(t) else -1.0
        new = c.step(t, target_at(t), teleop_t, True, q)
        velocities.append((new - q) / PERIOD)
        states.append(c.supervisor.state)
        q = new
    return np.array(velocities), states


def test_teleop_silent_holds_and_stops(model, fisheye):
    c = _controller(model, fisheye)
    home = model.tip(c.smoother.position)
    moving = lambda t: home + np.array([3.0 * math.sin(t), 0.0, 0.0])  # noqa: E731
    _run(c, model, 0.0, 250, moving)
    assert c.supervisor.state is ServoState.SERVOING
    velocities, states = _run(c, model, 1.0, 250, moving, teleop_fresh=lambda t: t < 1.1)
    speeds = np.abs(velocities)
    hold_at = next(k for k, s in enumerate(states) if s is ServoState.HOLD)
    assert hold_at * PERIOD <= 0.100 + PERIOD + 1e-9  # teleop older than 100 ms
    assert np.all(speeds[hold_at + 40:] < 1e-6)  # at rest within 160 ms of holding


def test_markers_occluded_for_1_s_stop_motion_within_150_ms_then_resume(model, fisheye):
    c = _controller(model, fisheye)
    home = model.tip(c.smoother.position)
    moving = lambda t: home + np.array([3.0 * math.sin(2 * t), 2.0 * math.sin(t), 0.0])  # noqa: E731
    _run(c, model, 0.0, 250, moving)
    seen = lambda t: not (1.5 <= t < 2.5)  # noqa: E731
    velocities, states = _run(c, model, 1.0, 500, moving, estimate_fresh=seen)
    speeds = np.abs(velocities)
    t = 1.0 + np.arange(500) * PERIOD
    hold = [k for k, s in enumerate(states) if s is ServoState.HOLD]
    assert hold and abs(t[hold[0]] - 1.5 - 0.150) <= PERIOD + 1e-9  # estimate 150 ms old
    stop = hold[0] + 50  # ruckig brakes within 200 ms
    assert np.all(speeds[stop:np.searchsorted(t, 2.5)] < 1e-6)
    # braking, not reversing: no joint's velocity changes sign during the stop
    braking = velocities[hold[0]:stop]
    assert np.abs(braking).max() > 0.5  # it was moving when the hold began
    for j in range(3):
        moving_j = braking[np.abs(braking[:, j]) > 1e-9, j]
        if moving_j.size:
            assert np.all(np.sign(moving_j) == np.sign(moving_j[0])), j
    assert states[-1] is ServoState.SERVOING  # resumed once estimates return
    assert np.any(speeds[np.searchsorted(t, 2.6):].max(axis=1) > 1e-3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-20, 120)),
                min_size=3, max_size=12))
def test_random_targets_never_take_a_joint_past_its_limit(model, fisheye, targets):
    _never_past_a_limit(_controller(model, fisheye), model, targets)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-20, 120)),
                min_size=3, max_size=12))
def test_nor_with_the_backlash_crossing_split_off(model, fisheye, targets):
    _never_past_a_limit(_controller(model, fisheye, law=SPLIT_LAW, split=True), model, targets)


def _never_past_a_limit(c, model, targets):
    lo, hi = np.asarray(model.limits.lower), np.asarray(model.limits.upper)
    q = c.smoother.position.copy()
    k = 0
    for target in targets:
        for _ in range(60):
            q = c.step(k * PERIOD, np.array(target), k * PERIOD, True, q)
            c.estimate_time_s = k * PERIOD
            k += 1
            assert np.all(q >= lo) and np.all(q <= hi), (target, q)


def test_straight_instrument_roll_is_halted(model, fisheye):
    c = _controller(model, fisheye, q0=(20.0, 0.0, 0.0005))  # nearly straight
    home = model.tip(c.smoother.position)
    # a target that would need roll to reach sideways and a little further
    target = lambda t: home + np.array([0.0, 0.0, 0.5 * min(t, 1.0)])  # noqa: E731
    _run(c, model, 0.0, 300, target)
    assert c.roll_scaled > 0
    assert abs(c.smoother.position[1]) < 0.05  # roll stays put where it moves nothing


def test_emcy_mid_motion_faults_quick_stops_and_nothing_moves_until_reset(config):
    def events(k, t, rig, controllers):
        if k == 750:  # 3 s in, in the middle of the figure-eight
            rig.bank.drive(2).inject_fault(0x2310)

    r = sim.run_once(config, sim.SimOptions(duration_s=5.0, camera="points"), True,
                     events=events)
    t = r.log.t
    assert r.faults and "0x2310" in str(r.faults[0])
    assert all(c.supervisor.state is ServoState.FAULT for c in r.controllers)
    after = t > 3.3  # the quick stop has brought every motor to rest
    motor = r.log.motor[after]
    assert np.abs(np.diff(motor, axis=0)).max() < 1e-6


def test_an_estimate_before_the_first_cycle_is_ignored(model, fisheye):
    from estimator import Tracker

    c = _controller(model, fisheye)
    q = c.smoother.position.copy()
    uv, _ = fisheye.project(model.points(q + 0.3))
    c.on_estimate(Tracker(model, fisheye).update(uv, 0.5, q, 0.0), uv)
    np.testing.assert_array_equal(c.law.d0, 0.0)
    assert math.isnan(c.estimate_time_s)


def _estimate(q, statuses, valid, reason, t):
    from estimator import PoseEstimate

    return PoseEstimate(q=np.asarray(q, float), cov_q=np.eye(3), p_cam_tip=np.zeros(3),
                        cov_tip=np.eye(3) * (0.01 if valid else 4.0), residual_px=0.5,
                        point_status=tuple(statuses), valid=valid, reason=reason,
                        iterations=3, time_s=t)


def test_uncertain_frames_feed_the_image_law_only_with_two_points(model, fisheye):
    """A frame whose tip estimate is too uncertain (bands behind the other instrument)
    corrects the law with two points used; one point only keeps the feedback fresh when it
    lies where the model predicts it; points the tracker rejected never reach the law."""
    from estimator import EstimateReason, PointStatus

    used, gone = PointStatus.USED, PointStatus.NOT_FINITE
    q0 = np.array([20.0, 0.6, 0.8])
    c = _controller(model, fisheye, q0)
    c.step(0.0, model.tip(q0), 0.0, True, q0)
    uv, _ = fisheye.project(model.points(q0 + np.array([0.3, 0.02, 0.03])))
    c.on_estimate(_estimate(q0, (gone, gone, used), False, EstimateReason.UNCERTAIN, 0.0),
                  uv)
    assert math.isnan(c.estimate_time_s)  # one point, away from the model's prediction
    np.testing.assert_array_equal(c.law.d0, 0.0)  # nothing learnt from one point
    # one point where the model predicts it confirms the model: fresh, nothing corrected
    c1 = _controller(model, fisheye, q0)
    c1.step(0.0, model.tip(q0), 0.0, True, q0)
    right, _ = fisheye.project(model.points(q0))
    c1.on_estimate(_estimate(q0, (gone, gone, used), False, EstimateReason.UNCERTAIN, 0.0),
                   right + 0.3)
    assert c1.estimate_time_s == 0.0 and c1.confirmed_only == 1
    np.testing.assert_array_equal(c1.law.d0, 0.0)
    c.on_estimate(_estimate(q0, (used, gone, used), False, EstimateReason.UNCERTAIN, 0.0),
                  uv)
    assert c.estimate_time_s == 0.0 and np.any(c.law.d0 != 0.0)
    # a point the tracker gated out is not used, whatever its pixels say
    c2 = _controller(model, fisheye, q0)
    c2.step(0.0, model.tip(q0), 0.0, True, q0)
    bad = uv.copy()
    bad[1] += 40.0
    gated = (used, PointStatus.GATED, used)
    c2.on_estimate(_estimate(q0, gated, False, EstimateReason.UNCERTAIN, 0.0), bad)
    np.testing.assert_allclose(c2.law.d0, c.law.d0)
    c3 = _controller(model, fisheye, q0)
    c3.step(0.0, model.tip(q0), 0.0, True, q0)
    c3.on_estimate(_estimate(q0, (used, gone, gone), False, EstimateReason.NO_POINTS, 0.0),
                   uv)
    assert math.isnan(c3.estimate_time_s)


def test_the_split_crossing_reverses_faster_and_ends_in_the_same_place(model, fisheye):
    """A reversal with the sim's bands: split off with the motor's limits, the motor crosses
    the 8 deg band (and the friction, both sides) in under 0.12 s, where the joint's own
    acceleration limit (10 rad/s^2) needs 2 sqrt(d / a) = 0.25 s at the least; either way
    the motor ends in the same place."""
    q0 = np.array([20.0, 0.6, 0.8])
    runs, flips = {}, {}
    for split in (False, True):
        c = _controller(model, fisheye, q0, law=SPLIT_LAW, split=split)
        q = c.smoother.position.copy()
        k, crossing = 0, []
        for goal in (q0 + [0.0, 0.0, 0.2], q0 + [0.0, 0.0, 0.1]):  # up, then back down
            target = model.tip(goal)
            for _ in range(250):
                c.estimate_time_s = k * PERIOD
                q = c.step(k * PERIOD, target, k * PERIOD, True, q)
                crossing.append((k * PERIOD, c.law._aim[2], c.crossing.position[2]))
                k += 1
        runs[split], flips[split] = c, crossing
    slow, fast = runs[False], runs[True]
    np.testing.assert_allclose(slow.smoother.position + slow.crossing.position,
                               fast.smoother.position + fast.crossing.position, atol=1e-6)
    np.testing.assert_array_equal(slow.crossing.position, 0.0)
    reach = 0.5 * 0.14 + 0.0087
    t_flip = next(t for t, aim, _ in flips[True] if t > 0.5 and aim < 0)
    t_done = next(t for t, _, x in flips[True] if t > t_flip and x <= -reach + 1e-6)
    assert t_done - t_flip < 0.12 < 0.6 * 2 * math.sqrt(2 * reach / 10.0)


def test_an_estimate_stamped_ahead_of_the_loop_or_long_ago_is_never_applied(model, fisheye):
    """A camera whose stamps are off (1e6 s ahead, or before the kept cycles) must not keep
    the feedback fresh: rejected and counted, and the silent camera holds within the
    estimate timeout."""
    from estimator import Tracker

    c = _controller(model, fisheye)
    home = model.tip(c.smoother.position)
    _run(c, model, 0.0, 250, lambda t: home)  # 1 s of cycles in the history, servoing
    assert c.supervisor.state is ServoState.SERVOING
    q = c.smoother.position.copy()
    uv, _ = fisheye.project(model.points(q + 0.3))
    for stamp in (1e6, 1.0 + 0.5, -50.0):  # ahead, ahead by more than the tolerance, ago
        c.on_estimate(Tracker(model, fisheye).update(uv, 0.5, q, stamp), uv)
    np.testing.assert_array_equal(c.law.d0, 0.0)  # nothing applied
    assert c.rejected_stamps == 3
    # a valid one of the last cycle is taken
    c.on_estimate(Tracker(model, fisheye).update(uv, 0.5, q, 0.996), uv)
    assert c.rejected_stamps == 3 and np.any(c.law.d0 != 0.0)
    # the camera falls silent: the hold comes within the timeout of the last estimate
    states, t = [], 1.0
    for _ in range(60):
        c.step(t, home, t, True, c.smoother.position.copy())
        states.append((t, c.supervisor.state))
        t += PERIOD
    held = [t for t, s in states if s is ServoState.HOLD]
    assert held and held[0] - 0.996 <= SupervisorSettings().estimate_timeout_s + PERIOD + 1e-9


def test_the_supervisor_holds_on_a_stamp_from_the_future():
    from servo.supervisor import HoldReason, Supervisor

    s = Supervisor(SupervisorSettings())
    s.enable(0.0)
    s.drives_enabled(0.0)
    assert s.update(1.0, 1.0, 1.0, True) is ServoState.SERVOING
    assert s.update(1.004, 1e6, 1.004, True) is ServoState.HOLD
    assert s.reason is HoldReason.ESTIMATE_FUTURE
