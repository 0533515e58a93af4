import math

import numpy as np
import pytest

from estimator import (
    EstimateReason,
    InstrumentGeometry,
    InstrumentModel,
    PointStatus,
    Tracker,
    TrackerSettings,
)
from estimator.bounds import tip_covariance_bound
from estimator.se3 import transform
from estimator.sym3 import inverse_psd as _inverse_psd
from tests.conftest import random_q

PRIOR = np.array(TrackerSettings().prior_std)


def _frame(model, camera, q, rng=None, sigma=0.5):
    uv, valid = camera.project(model.points(q))
    assert valid.all()
    return uv if rng is None else uv + rng.normal(0, sigma, uv.shape)


def test_noise_free_frames_are_recovered_exactly(model, fisheye):
    rng = np.random.default_rng(11)
    tracker = Tracker(model, fisheye)
    for q in random_q(rng, model, 100):
        q_enc = model.limits.clip(q + rng.normal(0, PRIOR))
        tracker.reset()
        uv = _frame(model, fisheye, q)
        est = tracker.update(uv, 0.5, q_enc)
        assert est.valid and est.reason is EstimateReason.OK
        assert est.points_used == "ABC"
        # the prior's pull is the only bias, well inside the posterior spread
        assert np.linalg.norm(est.p_cam_tip - model.tip(q)) < 3 * math.sqrt(est.cov_tip.trace())
        # without the prior, warm-started from that estimate: exact to the step tolerance
        est = tracker.update(uv, 0.5)
        assert est.valid
        np.testing.assert_allclose(est.p_cam_tip, model.tip(q), atol=1e-4)
        assert est.residual_px < 1e-3


def test_covariance_is_consistent_with_the_errors(model, fisheye):
    # normalised estimation error squared of q over independent frames ~ chi2(3): mean 3
    rng = np.random.default_rng(12)
    tracker = Tracker(model, fisheye)
    nees, nees_tip = [], []
    lo, hi = np.asarray(model.limits.lower), np.asarray(model.limits.upper)
    for _ in range(1000):
        q = rng.uniform(lo + [3, 0.5, 0], hi - [3, 0.5, 0])
        q[2] = rng.choice([-1, 1]) * rng.uniform(0.3, 1.4)
        q_enc = q + rng.normal(0, PRIOR)
        tracker.reset()
        est = tracker.update(_frame(model, fisheye, q, rng), 0.5, q_enc)
        assert est.valid
        e = est.q - q
        nees.append(e @ np.linalg.solve(est.cov_q, e))
        e = est.p_cam_tip - model.tip(q)
        nees_tip.append(e @ np.linalg.solve(est.cov_tip, e))
    # the mean of 1000 chi2(3) samples has a standard deviation of 0.077
    assert 2.7 < np.mean(nees) < 3.3
    assert 2.7 < np.mean(nees_tip) < 3.3


def test_tracker_covariance_equals_the_cramer_rao_bound_at_the_truth(model, fisheye):
    q = np.array([20.0, 0.6, 0.7])
    tracker = Tracker(model, fisheye)
    est = tracker.update(_frame(model, fisheye, q), 0.5, q)
    info = np.diag(1.0 / PRIOR**2)
    bound = tip_covariance_bound(model, fisheye, q, np.full(3, 0.5), np.ones(3, bool), info)
    np.testing.assert_allclose(est.cov_tip, bound, rtol=1e-4, atol=1e-10)


@pytest.mark.parametrize("bad", [(np.nan, 300.0), (np.inf, 10.0), (np.nan, np.nan)])
def test_non_finite_pixels_are_rejected_and_reported(model, fisheye, bad):
    q = np.array([18.0, -0.4, 0.9])
    uv = _frame(model, fisheye, q)
    tracker = Tracker(model, fisheye)
    reference = tracker.update(np.where([[0], [1], [1]], uv, np.nan), 0.5, q)
    uv[0] = bad
    tracker.reset()
    est = tracker.update(uv, 0.5, q)
    assert est.point_status[0] is PointStatus.NOT_FINITE
    assert est.points_used == "BC" and est.valid
    assert np.all(np.isfinite(est.q)) and np.all(np.isfinite(est.cov_q))
    np.testing.assert_allclose(est.q, reference.q, atol=1e-12)


def test_bad_sigma_rejects_only_that_point(model, fisheye):
    q = np.array([18.0, -0.4, 0.9])
    est = Tracker(model, fisheye).update(_frame(model, fisheye, q), [0.5, -1.0, np.nan], q)
    assert [s.name for s in est.point_status] == ["USED", "NOT_FINITE", "NOT_FINITE"]
    assert est.valid


def test_pixels_without_a_preimage_are_rejected(model, pinhole):
    q = np.array([18.0, -0.4, 0.9])
    uv = _frame(model, pinhole, q)
    uv[2] = (5e4, 5e4)  # far outside the distortion's one-to-one domain
    est = Tracker(model, pinhole).update(uv, 0.5, q)
    assert est.point_status[2] is PointStatus.OUT_OF_DOMAIN and est.valid


def test_points_predicted_behind_the_camera_are_rejected(model, fisheye):
    g = model.geometry
    # an exit 30 mm behind the camera: A (mid-bend) is behind it at q1 = 10, C in front
    behind = InstrumentModel(InstrumentGeometry(
        "behind", g.bending_length_mm, g.distal_length_mm, g.tip_offset_mm, g.diameter_mm,
        transform(np.eye(3), np.array([0.0, 5.0, -30.0])), g.limits))
    q = np.array([10.0, 0.3, 0.4])
    P = behind.points(q)
    assert P[0, 2] < 0 < P[2, 2]
    uv = np.array([[360.0, 300.0], *fisheye.project(P[1:])[0]])
    est = Tracker(behind, fisheye).update(uv, 0.5, q)
    assert est.point_status[0] is PointStatus.BEHIND_CAMERA
    assert np.all(np.isfinite(est.q)) and est.points_used == "C"


def test_an_outlier_is_gated_and_does_not_move_the_estimate(model, fisheye):
    rng = np.random.default_rng(13)
    q = np.array([22.0, 1.0, -0.8])
    uv = _frame(model, fisheye, q, rng)
    tracker = Tracker(model, fisheye)
    clean = tracker.update(np.where([[1], [0], [1]], uv, np.nan), 0.5, q)
    uv[1] += (45.0, -30.0)  # a wrong blob taken for B
    tracker.reset()
    est = tracker.update(uv, 0.5, q)
    assert est.point_status[1] in (PointStatus.GATED, PointStatus.RESIDUAL)
    assert est.valid
    np.testing.assert_allclose(est.q, clean.q, atol=1e-9)


def test_moderate_outlier_is_caught_after_the_fit(model, fisheye):
    rng = np.random.default_rng(14)
    q = np.array([22.0, 1.0, -0.8])
    uv = _frame(model, fisheye, q, rng)
    uv[0] += (9.0, 0.0)  # inside the prior-widened gate, inconsistent with B and C
    est = Tracker(model, fisheye).update(uv, 0.5, q)
    assert est.point_status[0] is PointStatus.RESIDUAL and est.valid
    assert np.linalg.norm(est.p_cam_tip - model.tip(q)) < 0.5


def test_of_three_points_the_one_whose_removal_fits_best_is_the_outlier(config):
    """A recorded frame (`bench images`, realistic scene, seed 1, frame 298, left
    instrument): B is off, and pulls the fit so that C is left with the largest residual.
    Rejecting C gave a valid tip 3.1 mm from the truth; trying each point finds B."""
    from estimator import make_camera
    from estimator.camera import CameraIntrinsics

    cam = make_camera(CameraIntrinsics("fisheye", 720, 576, 404.0, 404.0, 361.5, 285.5,
                                       (-0.02, 0.003, 0.0, 0.0)))
    model = InstrumentModel(config.instruments[0])
    pixels = np.array([[271.66013, 352.06607], [365.02799, 371.66698], [415.24955, 427.99193]])
    sigma = np.array([1.90207, 1.60507, 2.41242])
    encoders = np.array([5.08575, 0.87930, 0.80651])
    truth = np.array([4.11346, 9.99915, 27.20799])
    est = Tracker(model, cam, config.tracker).update(pixels, sigma, encoders)
    assert [s.name for s in est.point_status] == ["USED", "RESIDUAL", "USED"]
    assert est.valid and np.linalg.norm(est.p_cam_tip - truth) < 1.0


# A, mid-bend, carries most of the bend's information; B is nearly redundant with C
@pytest.mark.parametrize("hidden, growth", [(0, 1.5), (1, 1.01), (2, 1.15)])
def test_one_marker_hidden_for_30_frames(model, fisheye, hidden, growth):
    rng = np.random.default_rng(15)
    t = np.arange(200) / 30.0
    qs = np.stack([20 + 5 * np.sin(0.5 * t), 0.8 + 0.6 * np.sin(0.3 * t),
                   0.7 * np.cos(0.4 * t) + 0.1], axis=1)
    tracker = Tracker(model, fisheye)
    std, err = [], []
    for k, q in enumerate(qs):
        uv = _frame(model, fisheye, q, rng)
        if 80 <= k < 110:
            uv[hidden] = np.nan
        est = tracker.update(uv, 0.5, q + 0.5 * PRIOR * np.sin(0.2 * k + np.arange(3)))
        assert est.valid, (k, est.reason)
        assert abs(est.q[1] - q[1]) < 0.5, "jumped branch"
        std.append(math.sqrt(est.cov_tip.trace()))
        err.append(np.linalg.norm(est.p_cam_tip - model.tip(q)))
    std, err = np.array(std), np.array(err)
    # uncertain while hidden: the tip's spread grows in every hidden frame
    assert np.all(std[80:110] > growth * std[79])
    assert np.all(err[80:110] < 5 * std[80:110])  # and the uncertainty covers the error
    assert np.median(err[115:145]) < 1.5 * np.median(err[50:80])  # recovered
    assert np.all(std[110:140] < 1.0 / growth * std[109])


def test_one_point_with_the_encoder_prior_is_bounded(model, fisheye):
    q = np.array([20.0, 0.5, 0.9])
    uv = _frame(model, fisheye, q)
    uv[:2] = np.nan
    est = Tracker(model, fisheye).update(uv, 0.5, q + [0.3, 0.05, -0.04])
    assert est.valid and est.points_used == "C"
    assert np.all(np.linalg.eigvalsh(est.cov_q) < PRIOR.max() ** 2 + 1e-12)


def test_one_point_without_encoders_is_too_few(model, fisheye):
    q = np.array([20.0, 0.5, 0.9])
    uv = _frame(model, fisheye, q)
    uv[1:] = np.nan
    est = Tracker(model, fisheye).update(uv, 0.5)
    assert not est.valid and est.reason is EstimateReason.TOO_FEW_POINTS


def test_one_point_without_encoders_has_a_bounded_covariance(model, fisheye):
    # one point pins two of three directions: the third gets the joint range's variance,
    # not the inverse of a rounding error (an information of rank 2 has a determinant of
    # some 1e-16 of its scale, which passed for regular before)
    tracker = Tracker(model, fisheye)
    range_variance = np.square(0.5 * (np.asarray(model.limits.upper)
                                      - np.asarray(model.limits.lower)))
    for q, seen in (([20.0, 0.5, 0.9], 1), ([12.0, -0.4, 0.6], 2), ([25.0, 1.0, -0.7], 1)):
        uv = _frame(model, fisheye, np.array(q))
        uv[[i for i in range(3) if i != seen]] = np.nan
        est = tracker.update(uv, 0.5)
        assert est.reason is EstimateReason.TOO_FEW_POINTS
        assert np.isfinite(est.cov_q).all()
        assert np.linalg.eigvalsh(est.cov_q).max() <= 1.01 * range_variance.max()


def test_covariance_by_cofactors_is_the_inverse():
    rng = np.random.default_rng(3)
    for _ in range(200):
        M = rng.normal(size=(3, 3)) * rng.uniform(0.01, 100.0, 3)
        A = M.T @ M + np.diag(rng.uniform(1e-3, 1.0, 3))
        upper = (A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2])
        np.testing.assert_allclose(_inverse_psd(upper, np.ones(3)), np.linalg.inv(A),
                                   rtol=1e-9, atol=1e-12 * np.abs(np.linalg.inv(A)).max())


def test_no_points_is_an_invalid_estimate_at_the_encoders(model, fisheye):
    q = np.array([20.0, 0.5, 0.9])
    est = Tracker(model, fisheye).update(np.full((3, 2), np.nan), 0.5, q)
    assert not est.valid and est.reason is EstimateReason.NO_POINTS
    np.testing.assert_allclose(est.q, q)


def test_broken_encoder_reading_is_ignored(model, fisheye):
    q = np.array([20.0, 0.5, 0.9])
    tracker = Tracker(model, fisheye)
    tracker.update(_frame(model, fisheye, q), 0.5, q)
    est = tracker.update(_frame(model, fisheye, q), 0.5, [np.nan, 0.5, 0.9])
    assert est.valid and np.all(np.isfinite(est.q))
    np.testing.assert_allclose(est.p_cam_tip, model.tip(q), atol=1e-4)


def test_an_encoder_reading_beyond_the_joint_limits_is_broken(model, fisheye):
    """A roll read at -4.57 rad (the pose of 1.71 rad, turned the other way round), a joint
    limited to [-pi, pi]: the fit, held within the limits, sat at -pi against that prior
    (`bench images` seed 3's hard scene: a marker-less tip 24 mm from the truth, reported
    valid at 0.3 mm). Such a reading is broken, as a NaN is: the tracker does what it does
    without one, frame for frame."""
    q = np.array([8.0, 1.71, 1.3])
    reading = [8.0, 1.71 - 2.0 * np.pi, 1.3]
    broken, without = Tracker(model, fisheye), Tracker(model, fisheye)
    only_c = _frame(model, fisheye, q)
    only_c[:2] = np.nan
    for uv in (_frame(model, fisheye, q), _frame(model, fisheye, q), only_c):
        a = broken.update(uv, 0.5, reading, time_s=0.0)
        b = without.update(uv, 0.5, None, time_s=0.0)
        assert (a.valid, a.reason) == (b.valid, b.reason)
        np.testing.assert_array_equal(a.q, b.q)
    assert b.reason is EstimateReason.TOO_FEW_POINTS  # the tip alone, no prior: not valid


def test_a_marker_less_fit_far_from_the_encoders_is_not_valid(model, fisheye):
    """Points measured across the tube only (marker-less) leave its length to the prior: a
    fit of them beyond the prior's 99.99 % bound slid along what they leave free (seed 4's
    hard scene: 5.6 mm from the truth, reported valid). Here the encoders read the bend
    0.6 rad short: the loose fit is not valid; marker points, which pin the pose, overrule
    the encoders (a slipped cable) and stay valid."""
    q = np.array([20.0, 0.5, 0.9])
    reading = q - np.array([0.0, 0.0, 0.6])
    uv = _frame(model, fisheye, q)
    along = np.gradient(uv, axis=0)  # the tube's direction in the image at A, B, C
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    across = along[:, ::-1] * [1.0, -1.0]
    cov = (0.5 ** 2 * across[:, :, None] * across[:, None, :]
           + 5.0 ** 2 * along[:, :, None] * along[:, None, :])
    est = Tracker(model, fisheye).update(uv, 0.5, reading, time_s=0.0, pixel_cov=cov)
    assert not est.valid and est.reason is EstimateReason.RESIDUAL, est.reason
    est = Tracker(model, fisheye).update(uv, 0.5, reading, time_s=0.0)
    assert est.valid and np.linalg.norm(est.p_cam_tip - model.tip(q)) < 0.05


def test_straight_instrument_keeps_roll_at_the_encoders(model, fisheye):
    rng = np.random.default_rng(16)
    q = np.array([20.0, 1.2, 0.0])
    tracker = Tracker(model, fisheye)
    for _ in range(20):
        q_enc = q + [0.2, 0.05, 0.02]
        est = tracker.update(_frame(model, fisheye, q, rng), 0.5, q_enc)
        assert est.valid
        assert abs(est.q[1] - q_enc[1]) < 0.5 * PRIOR[1]  # roll unobservable: prior holds it
        assert abs(est.q[2]) < 0.02
        assert np.all(np.isfinite(est.cov_q)) and np.all(np.isfinite(est.cov_tip))


def test_straight_instrument_without_encoders_has_honest_covariance(model, fisheye):
    q = np.array([20.0, 1.2, 0.0])
    tracker = Tracker(model, fisheye)
    tracker.update(_frame(model, fisheye, q), 0.5)  # cold start
    est = tracker.update(_frame(model, fisheye, q), 0.5)
    assert est.valid
    # roll is unobservable: its variance is the joint range's, not zero or infinite
    assert est.cov_q[1, 1] > 1.0 and np.isfinite(est.cov_q).all()
    assert math.sqrt(est.cov_tip.trace()) < 0.5


def test_the_branch_follows_the_encoders(model, fisheye):
    q = np.array([20.0, 0.4, 0.8])
    mirror = model.mirror(q)
    uv = _frame(model, fisheye, q)  # both branches give exactly these pixels
    for truth in (q, mirror):
        est = Tracker(model, fisheye).update(uv, 0.5, truth + [0.1, 0.05, 0.03])
        assert est.valid
        np.testing.assert_allclose(est.q, truth, atol=0.02)


def test_estimate_carries_the_capture_time(model, fisheye):
    q = np.array([20.0, 0.4, 0.8])
    est = Tracker(model, fisheye).update(_frame(model, fisheye, q), 0.5, q, time_s=12.25)
    assert est.time_s == 12.25


def test_full_pixel_covariance_matches_isotropic_sigma(model, fisheye):
    rng = np.random.default_rng(21)
    q = np.array([21.0, 0.7, 0.8])
    uv = _frame(model, fisheye, q, rng)
    a = Tracker(model, fisheye).update(uv, 0.7, q)
    b = Tracker(model, fisheye).update(uv, 0.7, q, pixel_cov=np.tile(0.49 * np.eye(2), (3, 1, 1)))
    np.testing.assert_allclose(b.q, a.q, atol=1e-10)
    np.testing.assert_allclose(b.cov_q, a.cov_q, rtol=1e-9)


def test_a_measurement_along_one_direction_only_constrains_that_direction(model, fisheye):
    q = np.array([21.0, 0.7, 0.8])
    uv = _frame(model, fisheye, q)
    t = np.array([1.0, 0.0])  # point A pinned in y only: free along x
    cov = np.tile(0.25 * np.eye(2), (3, 1, 1))
    cov[0] = 0.25 * np.outer([0, 1], [0, 1]) + 1e4 * np.outer(t, t)
    moved = uv.copy()
    moved[0] += 40.0 * t  # a large error along the unconstrained direction
    a = Tracker(model, fisheye).update(uv, 0.5, q, pixel_cov=cov)
    b = Tracker(model, fisheye).update(moved, 0.5, q, pixel_cov=cov)
    assert np.linalg.norm(b.p_cam_tip - a.p_cam_tip) < 0.05


def test_an_estimate_on_a_joint_limit_converges(model, fisheye):
    # the instrument pulled back to its insertion limit: the optimum sits on the bound
    lo = model.limits.lower[0]
    q = np.array([lo, 0.6, 0.9])
    rng = np.random.default_rng(31)
    tracker = Tracker(model, fisheye)
    for _ in range(20):
        est = tracker.update(_frame(model, fisheye, q, rng), 0.5, q + [-0.6, 0.02, -0.03])
        assert est.valid, est.reason
        assert est.q[0] >= lo and abs(est.q[0] - lo) < 0.3


def _across_only(uv: np.ndarray, along_sigma: float = 80.0, across_sigma: float = 0.7):
    """Pixel covariances that pin each point across the instrument's image only (as the
    marker-less detector gives them with the tip's end hidden): along A->B at A, B->C else."""
    cov = np.empty((3, 2, 2))
    for i, (a, b) in enumerate(((0, 1), (1, 2), (1, 2))):
        t = (uv[b] - uv[a]) / np.linalg.norm(uv[b] - uv[a])
        n = np.array([-t[1], t[0]])
        cov[i] = across_sigma**2 * np.outer(n, n) + along_sigma**2 * np.outer(t, t)
    return cov


def _carry_run(model, camera, settings, last_frame_s=0.5, hidden="", shifted=None,
               carry=True):
    """Full views of a slowly moving instrument whose encoders are off by a fixed offset,
    then one frame at ``last_frame_s`` that pins the points across the instrument only
    (``hidden``: points not seen there either; ``shifted``: q the pixels of that frame show
    instead of the truth; ``carry`` as `Tracker.update` takes it). Returns (the last
    estimate, the truth's tip)."""
    offset = np.array([0.45, 0.08, -0.07])  # encoders minus truth, within the prior
    tracker = Tracker(model, camera, settings)
    q_of = lambda t: np.array([20.0 + 2.0 * t, 0.7 + 0.1 * t, 0.8 - 0.1 * t])  # noqa: E731
    for k in range(15):
        t = k / 30.0
        est = tracker.update(_frame(model, camera, q_of(t)), 0.5, q_of(t) + offset, t)
        assert est.valid
    q = q_of(last_frame_s)
    uv = _frame(model, camera, q if shifted is None else shifted(q))
    cov = _across_only(uv)
    for name in hidden:
        uv["ABC".index(name)] = np.nan
    return (tracker.update(uv, 0.5, q + offset, last_frame_s, pixel_cov=cov, carry=carry),
            model.tip(q))


def test_a_frame_without_depth_keeps_the_offset_the_frames_before_measured(model, fisheye):
    plain, tip = _carry_run(model, fisheye, TrackerSettings())
    spread = math.sqrt(plain.cov_tip.trace())
    # with the plain prior this frame's depth is the encoders': too uncertain at 0.8 x
    limit = 0.8 * spread
    est, _ = _carry_run(model, fisheye, TrackerSettings(max_tip_std_mm=limit))
    assert est.reason is EstimateReason.UNCERTAIN
    carried, _ = _carry_run(model, fisheye, TrackerSettings(max_tip_std_mm=limit,
                                                            offset_correlation_s=1.0))
    assert carried.valid, carried.reason
    carried_spread = math.sqrt(carried.cov_tip.trace())
    assert carried_spread < 0.6 * spread
    # the encoders' offset, measured before, is taken out: the tip error shrinks with it
    error = np.linalg.norm(carried.p_cam_tip - tip)
    assert error < 0.5 * np.linalg.norm(plain.p_cam_tip - tip)
    assert error < 3.0 * carried_spread


def test_a_carried_offset_fades_to_the_plain_prior(model, fisheye):
    plain, _ = _carry_run(model, fisheye, TrackerSettings(), last_frame_s=6.0)
    limit = 0.8 * math.sqrt(plain.cov_tip.trace())
    settings = TrackerSettings(max_tip_std_mm=limit, offset_correlation_s=1.0)
    late, _ = _carry_run(model, fisheye, settings, last_frame_s=6.0)  # 5.5 correlation times
    assert late.reason is EstimateReason.UNCERTAIN
    assert math.sqrt(late.cov_tip.trace()) > 0.95 * math.sqrt(plain.cov_tip.trace())


@pytest.mark.parametrize("hidden, shifted, carry", [
    ("B", None, True),  # other points than the offset was measured with: no carrying over
    ("", lambda q: q + [0.0, 0.25, 0.0], True),  # the points disagree with what came before
    ("", None, False),  # the caller says no (a point predicted behind another instrument)
])
def test_a_carried_offset_is_not_used_where_it_does_not_apply(model, fisheye, hidden,
                                                               shifted, carry):
    plain, _ = _carry_run(model, fisheye, TrackerSettings(), hidden=hidden, shifted=shifted)
    limit = 0.8 * math.sqrt(plain.cov_tip.trace())
    est, _ = _carry_run(model, fisheye, TrackerSettings(max_tip_std_mm=limit,
                                                        offset_correlation_s=1.0),
                        hidden=hidden, shifted=shifted, carry=carry)
    assert est.reason is EstimateReason.UNCERTAIN
    np.testing.assert_allclose(est.q, plain.q, atol=1e-9)  # left as the plain fit


def test_without_encoders_the_motion_prior_tightens_without_lagging(model, fisheye):
    # a tip moving steadily (insertion at 6 mm/s, bending at 0.3 rad/s), 2 px noise,
    # no encoders: the constant-velocity prior narrows the spread over frames alone and
    # does not trail the motion (a position-only prior would, by several frames of it)
    rng = np.random.default_rng(21)
    alone = Tracker(model, fisheye, TrackerSettings(motion_acceleration=(0.0, 0.0, 0.0)))
    moving = Tracker(model, fisheye)
    q0, rate = np.array([12.0, 0.5, 0.6]), np.array([6.0, 0.0, 0.3])
    for tracker in (alone, moving):
        tracker.seed(q0)
    err = {id(alone): [], id(moving): []}
    spread = {id(alone): [], id(moving): []}
    nees = []
    for k in range(90):
        t = k / 30
        q = q0 + rate * t
        uv = _frame(model, fisheye, q, rng, sigma=2.0)
        for tracker in (alone, moving):
            est = tracker.update(uv, 2.0, None, t)
            assert est.reason in (EstimateReason.OK, EstimateReason.UNCERTAIN)
            if k >= 30:
                e = est.p_cam_tip - model.tip(q)
                err[id(tracker)].append(e)
                spread[id(tracker)].append(est.cov_tip.trace())
                if tracker is moving:
                    nees.append(e @ np.linalg.solve(est.cov_tip, e))
    rms = {k: math.sqrt(np.mean(np.sum(np.square(v), axis=1))) for k, v in err.items()}
    assert np.median(spread[id(moving)]) < 0.7 * np.median(spread[id(alone)])
    assert rms[id(moving)] < rms[id(alone)]
    # no lag: the mean error along the motion is small against the error itself
    bias = np.linalg.norm(np.mean(err[id(moving)], axis=0))
    assert bias < 0.5 * rms[id(moving)]
    assert 1.5 < np.mean(nees) < 4.5  # 60 correlated frames: loosely chi-square(3)


def test_the_motion_prior_is_dropped_with_the_encoders_and_on_reset(model, fisheye):
    rng = np.random.default_rng(22)
    q = np.array([15.0, 0.3, 0.8])
    tracker = Tracker(model, fisheye)
    tracker.seed(q)
    for k in range(5):
        tracker.update(_frame(model, fisheye, q, rng), 0.5, None, k / 30)
    assert tracker.tracking and tracker._motion.state is not None
    tracker.update(_frame(model, fisheye, q, rng), 0.5, q, 5 / 30)
    assert tracker._motion.state is None  # the encoders' frame: their prior, not the motion's
    tracker.update(_frame(model, fisheye, q, rng), 0.5, None, 6 / 30)
    tracker.reset()
    assert not tracker.tracking and tracker._motion.state is None
    # time running back: the frame is fitted alone
    tracker.seed(q)
    tracker.update(_frame(model, fisheye, q, rng), 0.5, None, 1.0)
    assert tracker._motion.prior(0.5) is None


def test_a_loose_point_does_not_outvote_a_tight_one(model, fisheye):
    # A's blob merged with another of its colour lies 12 px off with a spread that says
    # so; B and C are tight. The outlier is A: keeping it would let a loose point fit
    # anything (its low cost won before)
    q = np.array([12.0, 0.7, 0.9])
    uv = _frame(model, fisheye, q)
    uv[1] += [9.0, -8.0]  # B off, but reported as tight: the true outlier
    est = Tracker(model, fisheye).update(uv, np.array([0.5, 0.5, 0.5]), None)
    assert est.point_status[1] is PointStatus.RESIDUAL
    uv = _frame(model, fisheye, q)
    uv[0] += [10.0, 7.0]
    est = Tracker(model, fisheye).update(uv, np.array([6.0, 0.5, 0.5]), None)
    assert est.points_used in ("ABC", "BC")
    assert np.linalg.norm(est.p_cam_tip - model.tip(q)) < 0.5


@pytest.mark.parametrize("shifts", [[(20, 0), (0, 0), (-20, 0)], [(0, 30), (30, 0), (0, -30)]])
def test_points_no_pose_explains_are_never_a_valid_estimate(model, fisheye, shifts):
    # two of three points off in contradictory directions: dropping one leaves the other
    # two still beyond the residual test, with or without the encoders; reported as such
    q = np.array([12.0, 0.7, 0.9])
    uv = _frame(model, fisheye, q) + np.array(shifts, float)
    for q_enc in (None, q):
        est = Tracker(model, fisheye).update(uv, 0.5, q_enc)
        assert not est.valid and est.reason is EstimateReason.RESIDUAL
    # the same frame unshifted is valid
    assert Tracker(model, fisheye).update(_frame(model, fisheye, q), 0.5, None).valid


def test_without_encoders_the_models_share_of_the_spread_stays_with_the_frames(model, fisheye):
    # a motion prior is the earlier frames' fits, which the same model error moved the same
    # way: the model's share of the tip's covariance is a frame's own, however many frames
    # the prior has gathered
    from estimator.modelerror import ModelError

    rng = np.random.default_rng(23)
    error = ModelError(focal=0.01, centre_px=1.5, exit_deg=0.5, exit_mm=0.2, curvature=0.1)
    counted, exact = Tracker(model, fisheye, TrackerSettings(model_error=error)), \
        Tracker(model, fisheye)
    q = np.array([14.0, 0.4, 0.9])
    shares = []
    for tracker in (counted, exact):
        tracker.seed(q)
    for k in range(60):
        uv = _frame(model, fisheye, q, rng, sigma=0.5)
        a, b = (t.update(uv, 0.5, None, k / 30) for t in (counted, exact))
        np.testing.assert_allclose(a.q, b.q)  # the same fit: only its reported spread differs
        shares.append(np.trace(a.cov_tip - b.cov_tip))
    assert shares[-1] == pytest.approx(shares[0], rel=0.1) and shares[0] > 0.0
