"""A marker-less start from one frame without encoders (`estimator.silhouette`)."""

import cv2
import numpy as np
import pytest

from estimator import InstrumentModel, make_camera
from estimator.markerless import MarkerlessDetector
from estimator.markerless_start import MarkerlessStart, start_together
from estimator.silhouette import SilhouetteSearch

TISSUE_BGR = (40, 40, 200)  # saturated red
METAL_BGR = (170, 170, 170)


@pytest.fixture(scope="module")
def rig(ideal_config):
    camera = make_camera(ideal_config.camera)
    models = [InstrumentModel(g) for g in ideal_config.instruments]
    detector = MarkerlessDetector(camera, models)
    starts = [MarkerlessStart(detector, i, ideal_config.tracker) for i in range(len(models))]
    return camera, models, detector, starts


def _draw(rig, poses, image=None):
    """A red frame with each instrument ``i`` of ``poses`` (index -> q) drawn grey, the
    farther first (as the renderer's depth order)."""
    camera, models, detector, _ = rig
    if image is None:
        image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
        image[:] = TISSUE_BGR
    far_first = sorted(poses, key=lambda i: -models[i].tip(poses[i])[2])
    for i in far_first:
        q, model = poses[i], models[i]
        s = np.linspace(0.0, model.total_length_mm(q), 160)
        P = model.centreline(q, s)[0]
        uv, ok = camera.project(P)
        half = detector._radius_px(P, 0.5 * model.geometry.diameter_mm)
        for a, b, r, good in zip(uv[:-1], uv[1:], half[:-1], ok[:-1] & ok[1:], strict=True):
            if good:
                cv2.line(image, tuple(int(round(x)) for x in a),
                         tuple(int(round(x)) for x in b), METAL_BGR,
                         max(int(round(2 * r)), 1), cv2.LINE_AA)
    return image


def _mask(rig, image):
    _, _, detector, starts = rig
    masks = detector.masks(image)
    return masks, starts[0].search.mask(image, masks[0].look, detector.settings.value_min)


LEFT = np.array([14.0, 0.5, 0.9])
RIGHT = np.array([12.0, -0.6, -1.0])


@pytest.mark.parametrize("q", [LEFT, np.array([11.1, -1.47, 0.8]), np.array([26.6, 2.08, -0.7])])
def test_the_silhouette_alone_gives_a_start_at_the_tip(rig, q):
    camera, models, detector, starts = rig
    image = _draw(rig, {0: q})
    masks, mask = _mask(rig, image)
    found = starts[0].search.search(mask)
    assert found and all(f.agrees(starts[0].search.settings) for f in found)
    assert [f.score for f in found] == sorted((f.score for f in found), reverse=True)
    start = next(s for f in found if (s := starts[0].fit(
        masks, mask, f.q, [f.q, np.full(3, np.nan)])) is not None)
    # the feature points of a silhouette the model draws pin the tip down (either branch;
    # the drawn end is rounded, the model's flat)
    assert start.estimate.valid and start.silhouette.end_seen
    assert np.linalg.norm(start.estimate.p_cam_tip - models[0].tip(q)) < 0.5


def test_a_pose_off_the_silhouette_does_not_agree(rig):
    _, models, _, starts = rig
    search = starts[0].search
    _, mask = _mask(rig, _draw(rig, {0: LEFT}))
    assert search.agreement(mask, LEFT).agrees(search.settings)
    for dq in ([6.0, 0.0, 0.0], [0.0, 0.6, 0.0], [0.0, 0.0, -0.5]):
        off = search.agreement(mask, LEFT + np.array(dq))
        assert not off.agrees(search.settings)
        assert off.score < search.agreement(mask, LEFT).score - 0.1


def test_beside_another_instrument_counts_neither_way(rig):
    # the other instrument's silhouette beside this one's edge: with its footprint taken
    # out, this one agrees again (it may lie beside or behind that one)
    _, models, _, starts = rig
    search = starts[0].search
    poses = {0: np.array([10.0, 0.8, 1.0]), 1: np.array([8.0, -1.0, -1.0])}
    _, mask = _mask(rig, _draw(rig, poses))
    alone = search.agreement(mask, poses[0])
    claimed = starts[1].search.footprint(poses[1], mask.shape)
    assert claimed.dtype == np.uint8 and claimed.max() == 1
    shared = search.agreement(mask, poses[0], claimed)
    assert shared.outside < alone.outside
    assert shared.agrees(search.settings) and shared.end_seen


def test_a_pose_along_another_instrument_is_not_scored(rig):
    # this instrument's bend and tip on the other's footprint: it lies on the frame's
    # silhouette whatever its pose there, so it cannot be told
    _, models, _, starts = rig
    search = starts[0].search
    _, mask = _mask(rig, _draw(rig, {0: LEFT, 1: RIGHT}))
    claimed = starts[1].search.footprint(RIGHT, mask.shape)
    on_it = search.agreement(mask, LEFT, claimed)
    assert np.isnan(on_it.inside) and not on_it.agrees(search.settings)
    assert search.agreement(mask, LEFT).inside > 0.9  # without the claim: on the mask


def test_crossing_instruments_are_started_together(rig):
    # each lies beside the other's edge where they cross, both ends against tissue
    camera, models, detector, starts = rig
    poses = {0: np.array([10.0, 0.8, 1.0]), 1: np.array([8.0, -1.0, -1.0])}
    image = _draw(rig, poses)
    masks, mask = _mask(rig, image)
    found = start_together(starts, [0, 1], masks, mask, [np.full(3, np.nan)] * 2,
                           np.zeros(mask.shape, np.uint8))
    assert sorted(found) == [0, 1]
    for i, start in found.items():
        assert np.linalg.norm(start.estimate.p_cam_tip - models[i].tip(poses[i])) < 1.0
        assert start.silhouette.agrees(starts[i].search.settings)


@pytest.mark.parametrize("fill", [None, (128, 128, 128), (0, 0, 0)])
def test_no_start_without_an_instrument(rig, fill):
    camera, _, _, starts = rig
    image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
    image[:] = TISSUE_BGR if fill is None else fill
    masks, mask = _mask(rig, image)
    assert starts[0].search.search(mask) == []
    assert start_together(starts, [0, 1], masks, mask, [np.full(3, np.nan)] * 2,
                          np.zeros(mask.shape, np.uint8)) == {}


def test_the_table_is_scored_in_one_batch_as_pose_by_pose(rig):
    # the search's batch of poses gives each pose's own agreement
    _, _, _, starts = rig
    search: SilhouetteSearch = starts[0].search
    _, mask = _mask(rig, _draw(rig, {0: LEFT}))
    qs = np.array([LEFT, LEFT + [3.0, 0.2, -0.2], [30.0, -2.0, 1.5]])
    inside, outside, end = search._score(mask, *search._samples(qs), None)
    for k, q in enumerate(qs):
        one = search.agreement(mask, q)
        assert inside[k] == pytest.approx(one.inside) and outside[k] == pytest.approx(one.outside)
        assert end[k] == one.end_seen
    assert end[0] and inside[0] > inside[2]


def test_ends_hidden_in_the_other_instrument_give_no_start(rig):
    # each distal end inside the other's silhouette: a pose inside the two's joint
    # silhouette agrees as well as the true one (one such start lay 19 mm off); without an
    # end seen against tissue there is no start
    poses = {0: np.array([18.0, 0.3, 1.2]), 1: np.array([16.0, -0.4, -1.3])}
    _, _, _, starts = rig
    masks, mask = _mask(rig, _draw(rig, poses))
    assert start_together(starts, [0, 1], masks, mask, [np.full(3, np.nan)] * 2,
                          np.zeros(mask.shape, np.uint8)) == {}


def test_beyond_the_instruments_searched_together_one_at_a_time(rig, monkeypatch):
    # more instruments than `MAX_TOGETHER`: each searched alone, those started taken out
    # of the next one's search
    import estimator.markerless_start as ms

    camera, models, detector, starts = rig
    masks, mask = _mask(rig, _draw(rig, {0: LEFT}))
    monkeypatch.setattr(ms, "MAX_TOGETHER", 1)
    found = start_together(starts, [0, 1], masks, mask, [np.full(3, np.nan)] * 2,
                           np.zeros(mask.shape, np.uint8))
    assert sorted(found) == [0]
    assert np.linalg.norm(found[0].estimate.p_cam_tip - models[0].tip(LEFT)) < 0.5
    union = ms.footprints(starts, {0: LEFT, 1: np.full(3, np.nan)}, mask.shape)
    np.testing.assert_array_equal(union, starts[0].search.footprint(LEFT, mask.shape))
