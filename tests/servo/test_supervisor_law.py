import dataclasses
import math

import numpy as np
import pytest

from estimator import Tracker, make_camera
from servo.law import LawKind, LawSettings, ServoLaw
from servo.supervisor import HoldReason, ServoState, Supervisor, roll_scale

PERIOD_S = 0.004  # 250 Hz, the shipped control rate


def _law(model, camera, settings, q0):
    return ServoLaw(model, camera, settings, q0, PERIOD_S)


def _servoing(t=0.0):
    s = Supervisor()
    s.enable(t)
    s.drives_enabled(t)
    s.update(t, t, t, True)
    return s


def test_state_sequence_and_hold_reasons():
    s = Supervisor()
    assert s.state is ServoState.DISABLED
    s.update(0.0, 0.0, 0.0, True)
    assert s.state is ServoState.DISABLED  # nothing moves before enabling
    s.enable(0.0)
    assert s.state is ServoState.ENABLING
    s.drives_enabled(0.1)
    assert s.state is ServoState.HOLD
    assert s.update(0.2, math.nan, 0.2, True) is ServoState.HOLD
    assert s.reason is HoldReason.NO_ESTIMATE
    assert s.update(0.3, 0.25, 0.3, True) is ServoState.SERVOING
    assert s.update(0.5, 0.34, 0.5, True) is ServoState.HOLD  # estimate 160 ms old
    assert s.reason is HoldReason.ESTIMATE_STALE
    assert s.update(0.6, 0.55, 0.49, True) is ServoState.HOLD  # teleop 110 ms old
    assert s.reason is HoldReason.TELEOP_STALE
    assert s.update(0.7, 0.65, 0.7, False) is ServoState.HOLD
    assert s.reason is HoldReason.DEADMAN
    assert s.update(0.8, 0.75, 0.8, True) is ServoState.SERVOING


def test_fault_from_anywhere_and_reset_only_on_request():
    for setup in (Supervisor, _servoing):
        s = setup()
        s.trip(1.0, "node 3: EMCY 0x2310")
        assert s.state is ServoState.FAULT and "0x2310" in s.fault
        s.update(1.1, 1.1, 1.1, True)
        s.enable(1.1)
        s.drives_enabled(1.1)
        assert s.state is ServoState.FAULT  # nothing but a reset leaves FAULT
        s.reset(2.0)
        assert s.state is ServoState.DISABLED


def test_roll_is_scaled_then_halted_near_straight(model):
    L = model.geometry.bending_length_mm
    scales = [roll_scale(model.tip_jacobian(np.array([20.0, 0.3, q3])), 25.0, 80.0, L)
              for q3 in (0.5, 0.05, 0.03, 0.02, 0.0)]
    assert scales[0] == 1.0 and scales[-1] == 0.0
    assert all(a >= b for a, b in zip(scales, scales[1:], strict=False))
    assert 0.0 < min(s for s in scales if s > 0) < 1.0


@pytest.mark.parametrize("drift", [(0.05, 0.005, 0.005), (0.0, 0.0, 0.0)])
def test_the_correction_converges_to_the_true_offset(model, fisheye, drift):
    # the plant: true joints = motors + a fixed offset (backlash taken up one way)
    offset = np.array([0.5, 0.06, -0.08])
    q_motor = np.array([18.0, 0.5, 0.8])
    for kind in LawKind:
        law = _law(model, fisheye, LawSettings(kind=kind, gain=0.5, offset_drift=drift),
                       q_motor)
        tracker = Tracker(model, fisheye)
        for _ in range(25):
            engaged = law.advance(q_motor)
            q_true = q_motor + offset
            uv, _ = fisheye.project(model.points(q_true))
            # the encoder prediction of the true joints: motors plus the offset known so far
            est = tracker.update(uv, 0.5, q_motor + law.offset, time_s=0.0)
            assert est.valid
            law.correct(est, uv, law.band.copy(), engaged)
        np.testing.assert_allclose(law.offset, offset, atol=2e-3, err_msg=kind.value)


def test_the_kalman_step_in_information_form_is_the_gain_form(model, fisheye):
    rng = np.random.default_rng(8)
    drift = (0.05, 0.005, 0.005)
    law = _law(model, fisheye, LawSettings(offset_drift=drift), np.array([18.0, 0.5, 0.8]))
    Q = np.diag(np.square(drift))
    for m in (1, 2, 4, 6):  # features: a tip law's 3 and an image law's 2 per point alike
        M = rng.normal(size=(3, 3))
        P = M @ M.T + 0.01 * np.eye(3)
        law._P = (P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2])
        J = rng.normal(size=(m, 3)) * [30.0, 5.0, 80.0]
        R = np.diag(rng.uniform(0.1, 2.0, m))
        e = rng.normal(size=m)
        W = np.linalg.inv(R)
        step = law._kalman_step(tuple((J.T @ W @ J)[np.triu_indices(3)]), (J.T @ W @ e))
        # the textbook gain form, through the features' own m x m matrix
        Pm = P + Q
        K = Pm @ J.T @ np.linalg.inv(J @ Pm @ J.T + R)
        np.testing.assert_allclose(step, K @ e, rtol=1e-8, atol=1e-12)
        P_new = (np.eye(3) - K @ J) @ Pm
        # (the gain form's (I - K J) P is the one that loses digits, to rounding)
        np.testing.assert_allclose(np.array(law._P), P_new[np.triu_indices(3)], rtol=1e-6,
                                   atol=1e-8 * np.abs(P_new).max())


def test_a_covariance_that_lost_its_definiteness_is_an_error_that_says_so(model, fisheye):
    law = _law(model, fisheye, LawSettings(offset_drift=(0.05, 0.005, 0.005)),
                   np.array([18.0, 0.5, 0.8]))
    law._P = (1.0, 2.0, 0.0, 1.0, 0.0, 1.0)  # eigenvalues -1, 1, 3: no covariance
    with pytest.raises(FloatingPointError, match="lost its definiteness"):
        law._kalman_step((1.0, 0.0, 0.0, 1.0, 0.0, 1.0), (0.1, 0.0, 0.0))


def test_open_loop_law_ignores_the_camera(model, fisheye):
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(feedback=False), q)
    tracker = Tracker(model, fisheye)
    uv, _ = fisheye.project(model.points(q + 0.2))
    law.correct(tracker.update(uv, 0.5, q), uv, q, np.zeros(3))
    np.testing.assert_array_equal(law.offset, 0.0)


def test_backlash_is_learnt_online_and_inverted(model, fisheye):
    """A plant with a dead band on every joint, driven back and forth by the law: the band
    width is estimated from the estimates, and inverting it shrinks the tracking error."""
    from drivers.sim.transmission import JointTransmission, TransmissionState

    b_true = np.array([1.0, 0.1, 0.14])
    q0 = np.array([18.0, 0.6, 0.8])
    results = {}
    for compensate in (False, True):
        law = _law(model, fisheye, LawSettings(backlash_compensation=compensate), q0)
        plant = [TransmissionState(JointTransmission(backlash=b), q0[j])
                 for j, b in enumerate(b_true)]
        tracker = Tracker(model, fisheye)
        motor = q0.copy()
        errors = []
        for k in range(3000):  # 12 s at 250 Hz, a camera frame every 8 cycles
            t = k * 0.004
            q_star = q0 + np.array([2.0, 0.25, 0.25]) * np.sin(2 * np.pi * 0.25 * t)
            law.q_star = q_star
            motor = law.reference()  # an ideal drive: the motor is where it is told
            engaged = law.advance(motor)
            q_true = np.array([p.update(m, 0.004) for p, m in zip(plant, motor, strict=True)])
            if k % 8 == 0:
                uv, _ = fisheye.project(model.points(q_true))
                est = tracker.update(uv, 0.3, motor + law.offset, time_s=t)
                law.correct(est, uv, law.band.copy(), engaged)
            if k > 1500:
                errors.append(np.linalg.norm(model.tip(q_true) - model.tip(q_star)))
        results[compensate] = (np.sqrt(np.mean(np.square(errors))), law.backlash)
    rms_plain, b_plain = results[False]
    rms_play, b_play = results[True]
    np.testing.assert_array_equal(b_plain, 0.0)
    np.testing.assert_allclose(b_play, b_true, rtol=0.2)
    assert rms_play < 0.5 * rms_plain


def test_target_joints_feed_forward_the_ik(model, fisheye):
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(), q)
    goal = model.tip(q + np.array([1.0, 0.05, -0.05]))
    np.testing.assert_allclose(model.tip(law.target_joints(goal)), goal, atol=1e-3)
    unreachable = model.tip(q) + np.array([0.0, 0.0, 500.0])
    law.target_joints(unreachable)
    assert law.unreachable == 1


def test_fisheye_fixture_is_the_config_camera(config, fisheye):
    assert make_camera(config.camera).intrinsics == fisheye.intrinsics


def _hold_behind_a_tendon(model, fisheye, settings, q0, q_goal, seconds=8.0):
    """The law holding one target through a plant with backlash on every joint and a
    lagging, sticking tendon on bending (the sim's defaults), an ideal drive, a camera frame
    every 8 cycles seen 2 cycles late. Returns the tip error over the last half and the
    number of bending reversals of the motor there."""
    from drivers.sim.transmission import JointTransmission, TransmissionState

    plant = [TransmissionState(JointTransmission(backlash=1.0), q0[0]),
             TransmissionState(JointTransmission(backlash=math.radians(6.0)), q0[1]),
             TransmissionState(JointTransmission(backlash=math.radians(8.0),
                                                 time_constant_s=0.06,
                                                 friction=math.radians(0.5)), q0[2])]
    law = _law(model, fisheye, settings, q0)
    tracker = Tracker(model, fisheye)
    pending = []
    errors, motors = [], []
    n = int(seconds / 0.004)
    for k in range(n):
        t = k * 0.004
        law.q_star = q_goal
        motor = law.reference()
        engaged = law.advance(motor)
        q_true = np.array([p.update(m, 0.004) for p, m in zip(plant, motor, strict=True)])
        if k % 8 == 0:
            pending.append((k + 2, t, q_true.copy(), motor + law.offset, law.output.copy(),
                            engaged))
        while pending and pending[0][0] <= k:
            _, tc, qc, prior, out, eng = pending.pop(0)
            uv, _ = fisheye.project(model.points(qc))
            law.correct(tracker.update(uv, 0.3, prior, time_s=tc), uv, out, eng)
        if k >= n // 2:
            errors.append(np.linalg.norm(model.tip(q_true) - model.tip(q_goal)))
            motors.append(motor[2])
    steps = np.diff(motors)
    steps = steps[np.abs(steps) > 1e-6]
    reversals = int(np.sum(np.diff(np.sign(steps)) != 0))
    return float(np.sqrt(np.mean(np.square(errors)))), reversals


def test_the_tendon_model_stops_the_motors_hunting_at_rest(model, fisheye):
    """Without the tendon's lag and friction in its model, the law takes the lag it sees for
    an offset, overshoots, reverses across the band and hunts; with them it settles."""
    q0 = np.array([18.0, 0.6, 0.8])
    q_goal = q0 + np.array([1.5, -0.15, -0.2])  # every joint reverses on the way
    base = LawSettings(backlash=(1.0, math.radians(6.0), math.radians(8.0)))
    plain = _hold_behind_a_tendon(model, fisheye, base, q0, q_goal)
    tendon = _hold_behind_a_tendon(
        model, fisheye, dataclasses.replace(base, lag_s=(0.0, 0.0, 0.06),
                                            friction=(0.0, 0.0, math.radians(0.5))),
        q0, q_goal)
    assert tendon[1] <= 2, tendon  # at rest: the motor stays put
    assert plain[1] >= 3 * max(tendon[1], 1), (plain, tendon)
    assert tendon[0] < 0.1 and tendon[0] < 0.5 * plain[0], (plain, tendon)


def test_the_open_loop_baseline_has_no_transmission_model(model, fisheye):
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(feedback=False, backlash=(1.0, 0.1, 0.1),
                                               lag_s=(0.0, 0.0, 0.06)), q)
    law.q_star = q + 0.05
    np.testing.assert_array_equal(law.backlash, 0.0)
    np.testing.assert_allclose(law.reference(np.ones(3)), q + 0.05)  # the IK, nothing else


def test_one_seen_point_confirms_the_model_only_where_it_is_predicted(model, fisheye):
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(), q)
    uv, _ = fisheye.project(model.points(q))
    one = np.full((3, 2), np.nan)
    one[2] = uv[2] + 1.0  # 1.4 px off, the noise 0.7 px: 2 sigma
    assert law.confirms(one, q)
    one[2] = uv[2] + 5.0  # 10 sigma
    assert not law.confirms(one, q)
    assert law.confirms(one, q, sigma_px=np.full(3, 3.0))  # a noisier band: within it
    assert not law.confirms(np.full((3, 2), np.nan), q)  # nothing seen confirms nothing


def test_the_image_law_takes_the_tip_across_the_view_from_the_pixels(model, fisheye):
    """An estimate whose tip is 0.5 mm off across the line of sight (a model error the fit
    spread over the joints): the tip law servos to it, the image law takes the tip's
    direction from C's pixel and only its range from the estimate, so its offset is the
    true one."""
    offset = np.array([0.5, 0.06, -0.08])
    q_motor = np.array([18.0, 0.5, 0.8])
    found = {}
    for kind in (LawKind.IMAGE, LawKind.TIP):
        law = _law(model, fisheye, LawSettings(kind=kind, offset_drift=(0.0, 0.0, 0.0)),
                   q_motor)
        tracker = Tracker(model, fisheye)
        for _ in range(40):
            engaged = law.advance(q_motor)
            uv, _ = fisheye.project(model.points(q_motor + offset))
            est = tracker.update(uv, 0.5, q_motor + law.offset, time_s=0.0)
            tip = est.p_cam_tip
            across = np.cross(tip, [0.0, 1.0, 0.0])
            biased = dataclasses.replace(est, p_cam_tip=tip + 0.5 * across
                                         / np.linalg.norm(across))
            law.correct(biased, uv, law.band.copy(), engaged)
        found[kind] = np.linalg.norm(model.tip(q_motor + law.offset)
                                     - model.tip(q_motor + offset))
    assert found[LawKind.IMAGE] < 0.02, found
    assert found[LawKind.TIP] > 0.3, found


def test_the_image_law_confirms_a_lone_band_against_where_it_has_seen_it(model, fisheye):
    """The image law's offset puts C's pixel where it is seen, so A keeps the model's
    error: here A is always seen 6 px from the model's projection (its noise 0.7 px). With
    only A in view, the check asks whether A lies where the valid frames have seen it
    against the model, not where the model alone puts it: before, such a frame failed,
    the instrument held, and held there it failed for good (a realistic seed's left
    instrument, tested with other spreads)."""
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(kind=LawKind.IMAGE), q)
    fresh = _law(model, fisheye, LawSettings(kind=LawKind.IMAGE), q)
    tracker = Tracker(model, fisheye)
    shift = np.array([6.0, 0.0])
    # A off by the model's error; C where the model puts it
    assert all(e.valid for e in _feed_image_law(law, tracker, fisheye, q, 0, shift, 30))
    lone = np.full((3, 2), np.nan)
    seen = fisheye.project(model.points(q))[0][0] + shift
    lone[0] = seen + 0.5  # where it has been seen, 1 sigma beside
    sigma = np.full(3, 0.7)
    assert law.confirms(lone, law.band.copy(), sigma_px=sigma)
    assert not fresh.confirms(lone, fresh.band.copy(), sigma_px=sigma)
    lone[0] = seen - 2 * shift  # on the other side: 12 px from where it has been seen
    assert not law.confirms(lone, law.band.copy(), sigma_px=sigma)


def test_the_image_law_holds_its_offset_when_the_tip_is_hidden(model, fisheye):
    """The image law's offset puts C's pixel where it is seen, so A and B keep the model's
    error (here B 5 px off the model's projection). When C is hidden and the law goes on
    A and B, it compares them with where it has seen them against the model: the offset
    C's frames settled stays where it is. Compared with the model alone, A and B pulled it
    away frame after frame (seed 0's right instrument in `endoservo sim`: its insertion
    walked 0.6 mm in 2 s behind the other instrument, the tip 0.7 mm off its target)."""
    q = np.array([18.0, 0.5, 0.8])
    law = _law(model, fisheye, LawSettings(kind=LawKind.IMAGE), q)
    tracker = Tracker(model, fisheye)
    shift = np.array([0.0, 5.0])  # B off by the model's error; A and C where it puts them
    _feed_image_law(law, tracker, fisheye, q, 1, shift, 30)
    settled = law.d0.copy()
    _feed_image_law(law, tracker, fisheye, q, 1, shift, 60, hidden=2)  # the tip hidden
    np.testing.assert_allclose(law.d0, settled, atol=0.02)


def _feed_image_law(law, tracker, fisheye, q, point, shift, frames, hidden=None) -> list:
    """``frames`` frames at ``q`` through ``tracker`` into the image ``law``: ``point``
    seen ``shift`` px off the model's projection, ``hidden`` not seen; their estimates."""
    model, out = law.model, []
    for _ in range(frames):
        engaged = law.advance(q)
        uv, _ = fisheye.project(model.points(q))
        uv[point] += shift
        if hidden is not None:
            uv[hidden] = np.nan
        out.append(tracker.update(uv, 0.7, q + law.offset, time_s=0.0))
        law.correct(out[-1], uv, law.band.copy(), engaged)
    return out
