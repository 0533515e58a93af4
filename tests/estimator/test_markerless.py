import cv2
import numpy as np
import pytest

from estimator import InstrumentModel, make_camera
from estimator.markerless import MarkerlessDetector
from estimator.segment import Segmented

Q = np.array([10.0, 0.4, 0.6])


def _silhouette(config, length_cut_mm: float):
    """A red image with instrument 0 drawn grey at Q, its distal end cut short, and the
    detector: the silhouette's end lies ``length_cut_mm`` before the model's."""
    camera = make_camera(config.camera)
    model = InstrumentModel(config.instruments[0])
    detector = MarkerlessDetector(camera, [model])
    end = model.total_length_mm(Q) - length_cut_mm
    s = np.linspace(0.0, end, 200)
    uv, ok = camera.project(model.centreline(Q, s)[0])
    half = detector._radius_px(model.centreline(Q, np.array([end]))[0],
                               0.5 * model.geometry.diameter_mm)[0]
    image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
    image[:] = (40, 40, 200)  # saturated red tissue
    pts = np.round(uv[ok] * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(image, [pts], False, (170, 170, 170), int(round(2 * half)), cv2.LINE_AA, 4)
    return detector, model, image, uv[ok][-1], half


def _tip_measured(detection, detector) -> bool:
    """Whether C was measured along the instrument (its along-variance the tip's)."""
    cov = detection.pixel_cov[2]
    along = np.sqrt(np.max(np.linalg.eigvalsh(cov)))
    assert np.all(np.isfinite(detection.pixels[2]))  # measured across either way
    measured = abs(along - detector.settings.sigma_tip_px) < 1e-6
    assert detection.tip_end == measured  # and the detection says so
    return measured


def _end_direction(detector, model, end_uv):
    """The distal part's unit direction in the image at the silhouette's end, and its
    normal."""
    t = end_uv - detector.camera.project(model.centreline(Q, np.array([
        model.total_length_mm(Q) - 3.0]))[0])[0][0]
    t /= np.linalg.norm(t)
    return t, np.array([-t[1], t[0]])


def test_the_tip_end_is_measured_along_the_instrument(config):
    detector, model, image, end_uv, _ = _silhouette(config, 1.0)
    mask = detector.segment(image)
    found = detector._instrument(mask, model, Q, [])
    assert _tip_measured(found, detector)
    # the silhouette ends 1 mm short: C moves back toward the exit, by a few pixels
    predicted = detector.camera.project(model.points(Q)[2:3])[0][0]
    exit_uv = detector.camera.project(model.centreline(Q, np.array([0.0]))[0])[0][0]
    assert np.linalg.norm(found.pixels[2] - exit_uv) < np.linalg.norm(predicted - exit_uv) - 2


def test_a_tip_end_near_the_image_border_is_measured_and_the_border_is_not_an_end(config):
    """The search past the end runs out of the image: the end inside is still found, where
    the whole image finds it; a silhouette cut by the border has no end."""
    detector, model, image, end_uv, half = _silhouette(config, 1.0)
    mask = detector.segment(image)
    whole = detector._instrument(mask, model, Q, [])
    t, _ = _end_direction(detector, model, end_uv)
    assert t[0] > 3 * abs(t[1])  # the distal part points right: crop the right side
    # the border 6 px past the silhouette's end (its round cap), within the search's reach
    width = int(end_uv[0] + half + 6)
    assert width + 6 < end_uv[0] + half + detector.settings.search_px < mask.shape[1]
    near = detector._instrument(mask[:, :width], model, Q, [])
    assert _tip_measured(whole, detector) and _tip_measured(near, detector)
    np.testing.assert_allclose(near.pixels, whole.pixels, atol=1e-9)
    cut = detector._instrument(mask[:, :int(end_uv[0])], model, Q, [])
    assert not _tip_measured(cut, detector)


def test_a_tip_end_against_the_other_instrument_is_not_taken_as_the_end(config):
    """Where the silhouette ends at another instrument's predicted silhouette, that one may
    hide the tip (or merge with it): C is then pinned across the instrument only."""
    detector, model, image, end_uv, half = _silhouette(config, 1.0)
    mask = detector.segment(image)
    t, normal = _end_direction(detector, model, end_uv)
    # the other instrument's predicted centre line crossing just beyond the end
    centre = end_uv + (half + 3.0) * t
    line = centre + np.linspace(-60, 60, 40)[:, None] * normal
    nearer = np.full(len(line), 1.0)  # mm from the camera: in front of this one
    across = [(line, np.full(len(line), half), nearer)]
    found = detector._instrument(mask, model, Q, across)
    assert not _tip_measured(found, detector)
    # the same instrument far away changes nothing
    far = [(line + 200 * t, np.full(len(line), half), nearer)]
    assert _tip_measured(detector._instrument(mask, model, Q, far), detector)


def test_an_end_just_past_a_covering_instrument_s_predicted_edge_is_not_taken(config):
    """The other instrument covers the tip, its edge a few pixels past where its pose
    predicts it: the silhouette ends at that instrument's real edge, just beyond the
    predicted one. The tube's last diameter before the end lies on the other's predicted
    silhouette: not this instrument's end (the hard scene's tip out of the view, seed 0:
    two frames 2.7 mm off at a reported 0.3 mm took such an end)."""
    detector, model, image, end_uv, half = _silhouette(config, 1.0)
    mask = detector.segment(image)
    t, normal = _end_direction(detector, model, end_uv)
    seen_end = end_uv + half * t  # the round cap's extreme
    margin = detector.settings.end_margin_px
    for beyond, taken in ((margin + 3.0, False), (3.0 * half, True)):
        # the other's predicted far edge ``beyond`` px short of the silhouette's end
        centre = seen_end - (half + beyond) * t
        line = centre + np.linspace(-60, 60, 40)[:, None] * normal
        other = [(line, np.full(len(line), half), np.full(len(line), 1.0))]
        found = detector._instrument(mask, model, Q, other)
        assert _tip_measured(found, detector) == taken


def test_a_point_under_a_nearer_instrument_is_flagged_behind_it(config):
    """Another instrument's predicted silhouette over C: C is flagged as predicted behind it
    when that instrument is nearer the camera, not when it is farther (it is then hidden by
    this one). It is measured all the same."""
    detector, model, image, end_uv, half = _silhouette(config, 0.0)
    mask = detector.segment(image)
    P = model.points(Q)
    c_uv = detector.camera.project(P[2:3])[0][0]
    t = c_uv - detector.camera.project(P[1:2])[0][0]
    t /= np.linalg.norm(t)
    line = c_uv + np.linspace(-60, 60, 40)[:, None] * np.array([-t[1], t[0]])
    distance = float(np.linalg.norm(P[2]))
    for factor, behind in ((0.5, True), (2.0, False)):
        other = [(line, np.full(len(line), half), np.full(len(line), factor * distance))]
        found = detector._instrument(mask, model, Q, other)
        assert found.behind == (False, False, behind)
        assert np.all(np.isfinite(found.pixels[2]))
    alone = detector._instrument(mask, model, Q, [])
    assert alone.behind == (False, False, False)


def test_the_tip_is_sought_where_the_centre_line_was_found_at_b(config):
    """The instrument rolled 0.15 rad from the prediction: its distal part lies 11 px
    across from where it was predicted at B and 15 px at C, beyond C's own search. C is
    sought from B's centre line, found, and placed on the drawn one."""
    camera = make_camera(config.camera)
    model = InstrumentModel(config.instruments[0])
    detector = MarkerlessDetector(camera, [model])
    drawn = Q + np.array([0.0, 0.15, 0.0])
    s = np.linspace(0.0, model.total_length_mm(drawn), 300)
    uv, ok = camera.project(model.centreline(drawn, s)[0])
    half = detector._radius_px(model.points(drawn), 0.5 * model.geometry.diameter_mm)
    image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
    image[:] = (40, 40, 200)
    pts = np.round(uv[ok] * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(image, [pts], False, (170, 170, 170), int(round(2 * half[2])), cv2.LINE_AA,
                  4)
    found = detector._instrument(detector.segment(image), model, Q, [])
    predicted = camera.project(model.points(Q))[0]
    truth = camera.project(model.points(drawn))[0]
    t = predicted[2] - predicted[1]
    n = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    assert (truth[2] - predicted[2]) @ n > detector.settings.search_px  # beyond its search
    assert np.all(np.isfinite(found.pixels))
    assert abs((found.pixels[2] - truth[2]) @ n) < 1.5


def test_the_segmentation_around_a_profile_is_the_whole_images(config):
    """`detect` segments only the patches its profiles look at: sampled there, the
    segmentation is the whole image's, to the image's border and beyond it (to rounding:
    OpenCV's remap may differ in the last bit between its vectorised and scalar paths,
    which depend on where a sample falls in the array)."""
    detector, model, image, _, _ = _silhouette(config, 1.0)
    rng = np.random.default_rng(3)
    image = np.clip(image.astype(int) + rng.integers(-40, 40, image.shape), 0, 255).astype(
        np.uint8)  # grain, so every pixel matters
    whole = detector.segment(image)
    patches = Segmented(image, detector.settings)
    h, w = whole.shape
    ts = np.arange(-30.0, 30.5, 0.5)
    for _ in range(200):
        origin = rng.uniform([-20.0, -20.0], [w + 20.0, h + 20.0])
        angle = rng.uniform(0.0, 2.0 * np.pi)
        direction = np.array([np.cos(angle), np.sin(angle)])
        np.testing.assert_allclose(detector._profile(patches, origin, direction, ts),
                                   detector._profile(whole, origin, direction, ts),
                                   rtol=0, atol=1e-6)
    # a degenerate direction (the tube seen end-on) samples nothing, in both
    for direction in (np.array([np.nan, np.nan]), np.array([np.nan, 1.0])):
        got = detector._profile(patches, np.array([300.0, 200.0]), direction, ts)
        np.testing.assert_array_equal(got, detector._profile(whole, np.array([300.0, 200.0]),
                                                             direction, ts))
        assert np.isnan(got).all()


def test_an_instrument_beyond_the_search_is_found_by_the_wider_look_with_both_edges(config):
    """A silhouette 18 px across from the prediction, beyond the first search (12 px past
    each predicted edge): the second, wider look finds it by both its edges. A lone edge
    that far off (the other edge merged into something) is not taken from it."""
    detector = MarkerlessDetector(make_camera(config.camera), [])
    st = detector.settings
    half, shift = 20.0, 18.0
    assert st.search_px < shift < st.wide_search_px
    mask = np.zeros((200, 300), np.float32)
    origin = np.array([150.0, 100.0])
    x = np.arange(300)
    band = np.abs(x - (origin[0] + shift)) <= half
    mask[:, band] = 1.0
    normal = np.array([1.0, 0.0])
    assert detector._centre_offset(mask, origin, normal, half, st.search_px) is None
    centre, sigma, level = detector._centre_offset(mask, origin, normal, half,
                                                   st.wide_search_px, lone_edge=False)
    assert level == 0.5  # halfway between the silhouette (1) and the tissue (0)
    assert abs(centre - shift) < 1.0 and sigma == st.sigma_across_px
    merged = mask.copy()
    merged[:, x > origin[0] + shift] = 1.0  # the far edge runs on into something else
    assert detector._centre_offset(merged, origin, normal, half, st.wide_search_px,
                                   lone_edge=False) is None
    found = detector._centre_offset(merged, origin, normal, half, st.wide_search_px)
    assert found is not None  # where a lone edge is allowed, it would have been taken


def test_a_tip_predicted_past_the_silhouettes_end_is_found_by_walking_from_b(config):
    """The silhouette ends 5 mm short of the prediction: C, predicted 2 mm before the
    model's end, lies past it (and its round cap), and neither look across finds it. B was
    found: the walk from B along the distal part finds the end, and C is placed and
    measured the predicted 2 mm before it, on the drawn centre line (the predicted distal
    part slid back along its axis). With another instrument predicted across that walk,
    nothing is taken."""
    detector, model, image, end_uv, half = _silhouette(config, 5.0)
    mask = detector.segment(image)
    camera = detector.camera
    predicted = camera.project(model.points(Q))[0]
    origin = predicted[2]
    t = predicted[2] - predicted[1]
    t /= np.linalg.norm(t)
    n = np.array([-t[1], t[0]])
    assert detector._centre_offset(mask, origin, n, half, detector.settings.wide_search_px,
                                   lone_edge=False) is None  # not found where predicted
    found = detector._instrument(mask, model, Q, [])
    assert _tip_measured(found, detector)
    end = model.total_length_mm(Q)
    g = model.geometry
    drawn_c = camera.project(model.centreline(
        Q, np.array([end - 5.0 - (g.distal_length_mm - g.tip_offset_mm)]))[0])[0][0]
    # (the drawn line's round cap reaches a whole radius past its end, a tube's end ring
    # seen at this angle less: the walk's end lies some 3 px further than the model's; the
    # sharp segmentation's edge, three tissue spreads below the tissue's saturation, lies
    # nearer the tissue than halfway, some 0.4 px more)
    assert np.linalg.norm(found.pixels[2] - drawn_c) < 4.5
    assert np.linalg.norm(found.pixels[2] - predicted[2]) > 20.0
    # another instrument predicted across the distal part, between B and the end
    middle = 0.5 * (predicted[1] + end_uv)
    line = middle[None, :] + np.linspace(-20.0, 20.0, 9)[:, None] * n[None, :]
    blocked = [(line, np.full(9, 3.0), np.full(9, 10.0))]
    crossed = detector._instrument(mask, model, Q, blocked)
    assert not crossed.tip_end and not np.isfinite(crossed.pixels[2, 0])


def _tinted(tissue_bgr, metal_bgr, share):
    """A colour ``share`` of the way from the tissue's chromaticity to the metal's, at the
    metal's brightness: metal in the shade, lit by the tissue around it."""
    t = np.log1p(np.asarray(tissue_bgr, float))
    m = np.log1p(np.asarray(metal_bgr, float))
    c = m + (1.0 - share) * ((t - t[1]) - (m - m[1]))  # the chromaticity moved, G kept
    return tuple(int(x) for x in np.clip(np.expm1(c), 0, 255))


@pytest.mark.parametrize("tissue", [(40, 40, 200), (60, 90, 170), (90, 70, 150)])
def test_a_shaded_tinted_tip_on_another_palette_is_found(config, tissue):
    """The distal part drawn dark and tinted 55 % of the way toward the tissue's colour (as
    another renderer's metal in the shade is), on tissues of other palettes, with noise: the
    profiles take their own level and find all three points and the tip's end."""
    camera = make_camera(config.camera)
    model = InstrumentModel(config.instruments[0])
    detector = MarkerlessDetector(camera, [model])
    s = np.linspace(0.0, model.total_length_mm(Q) - 1.0, 300)
    uv, ok = camera.project(model.centreline(Q, s)[0])
    half = detector._radius_px(model.points(Q), 0.5 * model.geometry.diameter_mm)
    image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
    image[:] = tissue
    pts = np.round(uv[ok] * 16).astype(np.int32).reshape(-1, 1, 2)
    width = int(round(2 * half[2]))
    cv2.polylines(image, [pts], False, (170, 170, 170), width, cv2.LINE_AA, 4)
    distal = s > float(Q[0]) + 0.3 * model.geometry.bending_length_mm
    cv2.polylines(image, [pts[distal[ok]]], False, _tinted(tissue, (70, 70, 70), 0.45), width,
                  cv2.LINE_AA, 4)
    rng = np.random.default_rng(5)
    image = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    (found,) = detector.detect(image, [Q])
    assert np.all(np.isfinite(found.pixels)) and found.tip_end
    predicted = camera.project(model.points(Q))[0]
    assert np.linalg.norm(found.pixels[:2] - predicted[:2], axis=1).max() < 80  # along: free
    # across the instrument, each point lies on the drawn centre line
    for m in range(3):
        d = np.min(np.linalg.norm(uv[ok] - found.pixels[m], axis=1))
        assert d < 1.5


@pytest.mark.parametrize("fill", [0, 255])
def test_a_black_or_saturated_frame_finds_nothing(config, fill):
    camera = make_camera(config.camera)
    model = InstrumentModel(config.instruments[0])
    detector = MarkerlessDetector(camera, [model])
    image = np.full((camera.height_px, camera.width_px, 3), fill, np.uint8)
    assert not detector.look(image).usable
    (found,) = detector.detect(image, [Q])
    assert np.isnan(found.pixels).all() and not found.tip_end
