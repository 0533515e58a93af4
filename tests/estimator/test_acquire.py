"""A start from one frame without encoders (`estimator.acquire`)."""

import numpy as np
import pytest

from estimator import InstrumentModel, make_camera
from estimator.acquire import MISSING, Acquirer
from estimator.detect import MarkerDetector


@pytest.fixture(scope="module")
def rig(ideal_config):
    camera = make_camera(ideal_config.camera)
    model = InstrumentModel(ideal_config.instruments[0])
    markers = ideal_config.markers[0]
    alone = MarkerDetector(camera, [model], [markers])
    acquirer = Acquirer(model, camera, markers.width_mm,
                        lambda q: alone.expected_bands([q])[0])
    return model, acquirer, alone


def _blobs(alone, q):
    """Each band's blob as the detector would see it at q: its visible centroid and area,
    one colour per band."""
    axis, bias, area = alone.expected_bands([q])[0]
    assert np.all(np.isfinite(axis))
    return [[(axis[m] + bias[m], float(area[m]))] for m in range(3)]


@pytest.mark.parametrize("q", [[24.11, -1.45, -1.47], [5.5, 1.97, 1.32], [8.73, 1.07, 0.47],
                               [22.41, -1.26, 0.55], [10.99, 2.78, -0.43]])
def test_the_bands_alone_give_the_pose(rig, q):
    model, acquirer, alone = rig
    q = np.array(q)
    (best, *_) = acquirer.hypotheses(_blobs(alone, q), (0, 1, 2))
    assert best.blobs == (0, 0, 0)
    # the same shape (either branch): the same tip, near enough to start the tracker from
    # (the visible-side offsets are the detector's coarse view, taken at the start's pose)
    assert np.linalg.norm(model.tip(best.q) - model.tip(q)) < 0.5


Q_SEEN = np.array([8.16, 0.81, 1.37])


def _hypotheses_with(rig, band: int, edit):
    """The hypotheses at `Q_SEEN` after ``edit(blobs_of_band, centroid, area)`` changed
    one band's blobs."""
    _, acquirer, alone = rig
    blobs = _blobs(alone, Q_SEEN)
    c, area = blobs[band][0]
    edit(blobs[band], c, area)
    return acquirer.hypotheses(blobs, (0, 1, 2))


def test_a_distractor_of_a_band_colour_is_not_taken(rig):
    model, q = rig[0], Q_SEEN
    # glare of the tip's colour
    (best, *_) = _hypotheses_with(rig, 2, lambda b, c, a: b.insert(0, (c + [45.0, -30.0],
                                                                         a * 1.1)))
    assert best.blobs == (0, 0, 1)
    assert np.linalg.norm(model.tip(best.q) - model.tip(q)) < 0.5


def test_two_bands_when_the_third_is_merged(rig):
    model, q = rig[0], Q_SEEN

    def merge(b, c, a):  # merged with another instrument's band
        b[0] = (c + [20.0, 25.0], a * 2.5)
    hyps = _hypotheses_with(rig, 1, merge)
    assert hyps and hyps[0].blobs == (0, MISSING, 0)
    assert np.linalg.norm(model.tip(hyps[0].q) - model.tip(q)) < 1.0


def test_nothing_to_start_from(rig):
    _, acquirer, alone = rig
    assert acquirer.hypotheses([[], [], []], (0, 1, 2)) == []
    blobs = _blobs(alone, Q_SEEN)
    taken = {(0, 0), (1, 0), (2, 0)}  # another instrument has them
    assert acquirer.hypotheses(blobs, (0, 1, 2), taken) == []
    # three blobs no pose of the instrument explains
    rng = np.random.default_rng(3)
    scattered = [[(rng.uniform([0, 0], [720, 576]), 400.0)] for _ in range(3)]
    assert acquirer.hypotheses(scattered, (0, 1, 2)) == []
