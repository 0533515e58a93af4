import math

import cv2
import numpy as np
import pytest

from estimator import InstrumentModel, make_camera
from estimator.detect import MarkerDetector
from servo.app.images import make_renderer, make_sequence


def _scene(config):
    seq = make_sequence(config, 90, seed=2)
    renderer = make_renderer(config, seed=2)
    frames = [renderer.render([q[k] for q in seq.q_true], k) for k in range(0, 90, 3)]
    models = [InstrumentModel(g) for g in config.instruments]
    return seq, frames, models


@pytest.fixture(scope="module")
def scene(config):
    return _scene(config)


@pytest.fixture(scope="module")
def ideal_scene(ideal_config):
    """The scene in the exact world: the model's predictions are where the bands are."""
    return _scene(ideal_config)


def _detector(config, models):
    return MarkerDetector(make_camera(config.camera), models, list(config.markers))


def test_markers_are_found_near_the_truth(config, scene):
    _, frames, models = scene
    det = _detector(config, models)
    errors = []
    for image, truth in frames:
        found = det.detect(image, [tr.q for tr in truth])
        for d, tr in zip(found, truth, strict=True):
            for m in range(3):
                if tr.visible[m]:
                    errors.append(np.hypot(*(d.pixels[m] - tr.pixels[m])))
    errors = np.array(errors)
    assert len(errors) > 60
    found = np.isfinite(errors)
    # this seed crosses the instruments constantly: partly hidden and ambiguous bands are
    # given up rather than guessed (measured: 47 % found, median error 0.7 px)
    assert found.mean() > 0.4
    assert np.median(errors[found]) < 1.5  # px, the visible-side bias removed


def _with_corrections(det, frames):
    """(detection, truth, visible-side correction) per instrument and frame, detected and
    predicted at the true joints."""
    for image, truth in frames:
        found = det.detect(image, [tr.q for tr in truth])
        predicted = det._predict([tr.q for tr in truth])
        for d, tr, (_, bias, *_) in zip(found, truth, predicted, strict=True):
            yield d, tr, bias


def test_visible_side_bias_correction_helps(config, scene):
    _, frames, models = scene
    det = _detector(config, models)
    with_fix, without = [], []
    for d, tr, bias in _with_corrections(det, frames):
        for m in range(3):
            if tr.visible[m] and np.isfinite(d.pixels[m, 0]):
                with_fix.append(np.hypot(*(d.pixels[m] - tr.pixels[m])))
                without.append(np.hypot(*(d.pixels[m] + bias[m] - tr.pixels[m])))
    assert np.median(with_fix) < 0.5 * np.median(without)


def test_spurious_blobs_are_rejected(config, scene):
    _, frames, models = scene
    image, truth = frames[5]
    det = _detector(config, models)
    reference = det.detect(image, [tr.q for tr in truth])
    noisy = image.copy()
    green = tuple(int(v) for v in config.markers[0].markers[0].color_bgr)
    cv2.circle(noisy, (40, 40), 6, green, -1)  # far from every prediction
    cv2.circle(noisy, (680, 530), 40, green, -1)  # and a big patch of the same colour
    det = _detector(config, models)
    found = det.detect(noisy, [tr.q for tr in truth])
    for a, b in zip(found, reference, strict=True):
        np.testing.assert_array_equal(a.pixels, b.pixels)


def test_full_frame_reacquisition_after_a_loss(config, scene):
    _, frames, models = scene
    image, truth = frames[8]
    det = _detector(config, models)
    det.detect(image, [tr.q for tr in truth])
    blank = np.full_like(image, 90)
    for _ in range(3):  # markers gone (smoke, a wipe): the windows find nothing
        lost = det.detect(blank, [tr.q for tr in truth])
        assert all(np.isnan(d.pixels).all() for d in lost)
    # a poor prediction (the encoders off by 3 mm of insertion) is not a problem then
    offset = [tr.q + np.array([3.0, 0.0, 0.0]) for tr in truth]
    found = det.detect(image, offset)
    assert all(d.full_frame for d in found)
    assert sum(np.isfinite(d.pixels[:, 0]).sum() for d in found) >= 3


def test_a_band_behind_the_other_instrument_is_predicted_hidden(config):
    """Both instruments are drawn into one predicted view: where the left one's distal
    bands pass behind the right one's tube (a pose of the default scenario, rendered: the
    truth has them hidden), they are not searched for, so no covered crescent is taken for
    the band; alone in the view they would be."""
    models = [InstrumentModel(g) for g in config.instruments]
    qs = [np.array([12.5, 0.45, 0.61]), np.array([9.15, -1.313, -0.268])]
    _, truths = make_renderer(config, seed=0).render(qs, 0)
    assert list(truths[0].visible) == [True, False, False]
    both = _detector(config, models)._predict(qs)
    alone = MarkerDetector(make_camera(config.camera), models[:1],
                           list(config.markers)[:1])._predict(qs[:1])
    assert np.all(np.isnan(both[0][0][1:])) and np.all(np.isfinite(both[0][0][0]))
    assert np.all(np.isfinite(alone[0][0]))


def test_a_band_half_under_the_other_instrument_is_flagged_with_its_coverer(ideal_config):
    """The left instrument's tip band half out from under the right one's tube (the truth
    has it hidden, less than half in view): the prediction names the right instrument as
    what cuts it; its middle band, in the clear, is cut by nothing. (The exact world: the
    pose is chosen for where the model puts the bands.)"""
    config = ideal_config
    models = [InstrumentModel(g) for g in config.instruments]
    qs = [np.array([5.0, 0.5207, 0.9437]), np.array([5.0, 2.4974, 0.9182])]
    _, truths = make_renderer(config, seed=0).render(qs, 0)
    assert not truths[0].visible[2]
    pred = _detector(config, models)._predict(qs)
    assert np.all(np.isfinite(pred[0][0][2])) and pred[0][3][2] > 0.25  # still searched
    assert pred[0][5][2] == [1] and pred[0][5][0] == []


def test_a_cut_band_is_dropped_when_the_instrument_cutting_it_is_off_its_prediction(config):
    det = _detector(config, [InstrumentModel(g) for g in config.instruments])
    uv = np.array([[100.0, 100.0], [150.0, 120.0], [200.0, 140.0]])
    predictions = [(uv, np.zeros((3, 2)), np.ones(3)), (uv + 300, np.zeros((3, 2)),
                                                        np.ones(3))]
    covering = [[[], [], [1]], [[], [], []]]
    limit = det.settings.cut_band_miss_px

    def claims(miss_px):
        c = {(0, 0): (uv[0], 50.0), (0, 2): (uv[2] + 4.0, 20.0)}
        if miss_px is not None:
            c[(1, 0)] = (uv[0] + 300 + (miss_px, 0.0), 50.0)
            c[(1, 1)] = (uv[1] + 300, 50.0)
        return c

    for miss, kept in ((0.5 * limit, True), (2.0 * limit, False), (None, False)):
        c = claims(miss)
        det._drop_cut_bands(predictions, c, covering)
        assert ((0, 2) in c) is kept, miss
        assert (0, 0) in c and (miss is None or (1, 0) in c)  # nothing else is touched


def test_the_reported_noise_grows_with_the_visible_side_correction(config, scene):
    _, frames, models = scene
    det = _detector(config, models)
    pairs = []
    for d, _, bias in _with_corrections(det, frames):
        for m in range(3):
            if np.isfinite(d.sigma_px[m]):
                pairs.append((np.hypot(*bias[m]), d.sigma_px[m]))
    pairs = np.array(pairs)
    floor = det.settings.bias_uncertainty * pairs[:, 0]
    assert np.all(pairs[:, 1] >= floor - 1e-9)
    big = pairs[:, 0] > np.median(pairs[:, 0])
    assert np.median(pairs[big, 1]) > np.median(pairs[~big, 1])


def test_a_blob_larger_than_the_band_can_show_is_reported_less_certain(ideal_config,
                                                                       ideal_scene):
    """Something of the band's colour joined to its blob (another instrument's band where
    they cross): the centroid moves, and the reported noise grows to cover the move. (The
    exact world: the patch is placed from the model's prediction.)"""
    config = ideal_config
    _, frames, models = ideal_scene
    det = _detector(config, models)
    assert det._excess(100.0, 100.0, 10.0) == 0.0
    assert det._excess(det.settings.area_tolerance * 100.0, 100.0, 10.0) == 0.0
    assert det._excess(260.0, 100.0, 10.0) == pytest.approx((260 - 130) / 260 * 10)
    image, truth = frames[5]
    reference = det.detect(image, [tr.q for tr in truth])[0]
    m = next(m for m in range(3) if truth[0].visible[m] and np.isfinite(reference.sigma_px[m]))
    size = math.sqrt(reference.area_px[m])
    spec = config.markers[0].markers[m]
    blob = reference.pixels[m] + det._predict([tr.q for tr in truth])[0][1][m]
    patched = image.copy()
    centre = np.round(blob + (0.75 * size, 0.0)).astype(int)
    cv2.circle(patched, (int(centre[0]), int(centre[1])), int(0.4 * size),
               tuple(int(v) for v in spec.color_bgr), -1)
    found = _detector(config, models).detect(patched, [tr.q for tr in truth])[0]
    assert found.area_px[m] > det.settings.area_tolerance * reference.area_px[m]
    moved = float(np.hypot(*(found.pixels[m] - reference.pixels[m])))
    assert moved > 2.0 * reference.sigma_px[m]  # the join moved it well beyond its noise
    assert found.sigma_px[m] > moved / 2.0  # and the noise now reported covers the move


def test_a_blob_smaller_than_the_band_can_show_is_reported_less_certain(ideal_config,
                                                                        ideal_scene):
    """Half of a band covered by something the prediction does not know of (an instrument
    not in the config, a tissue flap): the centroid moves to the half that shows, and the
    reported noise grows to cover the move. Before, the noise grew with the square root of
    the lost area only (the hard scene's crossing: 15 frames of seed 0 valid beyond their
    covariance's 99 % bound, 5 since)."""
    config = ideal_config
    _, frames, models = ideal_scene
    det = _detector(config, models)
    tol = det.settings.area_tolerance
    assert det._deficit(100.0, 100.0, 10.0) == 0.0
    assert det._deficit(100.0 / tol, 100.0, 10.0) == 0.0
    assert det._deficit(25.0, 100.0, 10.0) == pytest.approx(0.5 * (100 / tol - 25)
                                                            / (100 / tol) * 10)
    image, truth = frames[5]
    reference = det.detect(image, [tr.q for tr in truth])[0]
    m = next(m for m in range(3) if truth[0].visible[m] and np.isfinite(reference.sigma_px[m]))
    blob = reference.pixels[m] + det._predict([tr.q for tr in truth])[0][1][m]
    size = math.sqrt(reference.area_px[m])
    covered = image.copy()  # a grey patch over one side of the band
    cv2.rectangle(covered, (int(blob[0]), int(blob[1] - 2 * size)),
                  (int(blob[0] + 2 * size), int(blob[1] + 2 * size)), (120, 120, 120), -1)
    found = _detector(config, models).detect(covered, [tr.q for tr in truth])[0]
    assert found.area_px[m] < reference.area_px[m] / tol
    moved = float(np.hypot(*(found.pixels[m] - reference.pixels[m])))
    assert moved > 2.0 * reference.sigma_px[m]  # the cut moved it well beyond its noise
    assert found.sigma_px[m] > moved / 2.0  # and the noise now reported covers the move


def test_sixteen_bit_labels_hold_the_most_components_a_window_can_have():
    """The blob labelling uses 16-bit labels where ceil(h / 2) ceil(w / 2) < 65535: one
    pixel in every 2 x 2 block, the most 8-connected components there can be, still fits."""
    h, w = 509, 511
    assert ((h + 1) // 2) * ((w + 1) // 2) < 65535
    mask = np.zeros((h, w), np.uint8)
    mask[::2, ::2] = 255
    n16, _, stats16, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                          ltype=cv2.CV_16U)
    n32, _, stats32, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                          ltype=cv2.CV_32S)
    assert n16 == n32 == 1 + ((h + 1) // 2) * ((w + 1) // 2)
    np.testing.assert_array_equal(stats16, stats32)


def test_a_band_touching_the_other_instruments_band_of_its_colour_keeps_its_own_centroid(
        ideal_config):
    """Seed 1's crossing: the right instrument's A (blue) touches the left one's B (blue,
    predicted mostly hidden, so not searched for) and they form one blob. The pixels the
    predicted view gives to the left's band are taken out: A lies within 2 px of its axis
    point (it lay 13 px off, at a reported 1.8 px). Detected at the true joints."""
    seq = make_sequence(ideal_config, 150, seed=1)
    renderer = make_renderer(ideal_config, seed=1)
    models = [InstrumentModel(g) for g in ideal_config.instruments]
    det = _detector(ideal_config, models)
    errors = []
    for k in range(0, 150):
        image, truth = renderer.render([q[k] for q in seq.q_true], k)
        if k >= 20:  # the first frame searches the whole image
            found = det.detect(image, [tr.q for tr in truth])
            if k >= 30 and k % 10 == 0:
                errors.append(found[1].pixels[0] - truth[1].pixels[0])
    errors = np.array(errors)
    assert np.isfinite(errors).all()
    assert np.hypot(*errors.mean(axis=0)) < 2.0, errors
    assert np.max(np.hypot(errors[:, 0], errors[:, 1])) < 4.0, errors
