import numpy as np
import pytest

from drivers.sim.shape import ShapeMismatch, TrueShape
from estimator import InstrumentModel
from servo.app.images import make_renderer, make_sequence


def test_true_shape_equals_the_model_without_mismatch(config):
    g = config.instruments[0]
    shape = TrueShape(g, ShapeMismatch(), np.random.default_rng(0))
    model = InstrumentModel(g)
    rng = np.random.default_rng(1)
    for q in rng.uniform(g.limits.lower, g.limits.upper, (50, 3)):
        s = np.linspace(0, model.total_length_mm(q), 40)
        np.testing.assert_allclose(shape.centreline(q, s)[0], model.centreline(q, s)[0],
                                   atol=1e-9)
        np.testing.assert_allclose(shape.points(q), model.points(q), atol=1e-9)


def test_points_in_scalars_are_the_centreline_at_the_markers(config):
    g = config.instruments[0]
    shape = TrueShape(g, ShapeMismatch(exit_play_deg=0.8, exit_play_mm=0.3),
                      np.random.default_rng(2))
    rng = np.random.default_rng(3)
    qs = list(rng.uniform(g.limits.lower, g.limits.upper, (50, 3))) + [
        np.array([10.0, 0.4, 0.0]), np.array([10.0, 0.4, -1e-12])]  # straight
    for q in qs:
        along = shape.centreline(q, shape.marker_arc_lengths(q), frames=False)[0]
        np.testing.assert_allclose(shape.points(q), along, rtol=0, atol=1e-12)
        np.testing.assert_allclose(shape.tip(q), along[2], rtol=0, atol=1e-12)


def test_curvature_variation_keeps_the_bending_angle(config):
    g = config.instruments[0]
    shape = TrueShape(g, ShapeMismatch(curvature_variation=0.15), np.random.default_rng(0))
    model = InstrumentModel(g)
    q = np.array([20.0, 0.3, 1.2])
    end = q[0] + g.bending_length_mm
    R_true = shape.centreline(q, np.array([end]))[1][0]
    R_model = model.centreline(q, np.array([end]))[1][0]
    np.testing.assert_allclose(R_true, R_model, atol=1e-12)  # same total angle q3
    mid = shape.points(q)[0] - model.points(q)[0]
    assert 0.05 < np.linalg.norm(mid) < 2.0  # but a different shape on the way


def test_exit_play_is_bounded(config):
    g = config.instruments[0]
    shape = TrueShape(g, ShapeMismatch(exit_play_deg=0.8, exit_play_mm=0.3),
                      np.random.default_rng(3))
    dT = np.linalg.inv(g.T_cam_exit) @ shape.T_cam_exit
    angle = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
    assert 0.0 < angle <= 0.8 and 0.0 < np.linalg.norm(dT[:3, 3]) <= 0.3 + 1e-12


def test_frames_are_deterministic_per_seed_and_carry_their_truth(config):
    seq = make_sequence(config, 5, seed=4)
    a = make_renderer(config, seed=4)
    b = make_renderer(config, seed=4)
    c = make_renderer(config, seed=5)
    qs = [q[3] for q in seq.q_true]
    image_a, truth = a.render(qs, 3)
    image_b, _ = b.render(qs, 3)
    image_c, _ = c.render(qs, 3)
    assert image_a.shape == (576, 720, 3) and image_a.dtype == np.uint8
    np.testing.assert_array_equal(image_a, image_b)
    assert np.abs(image_a.astype(int) - image_c).mean() > 1.0
    for tr, shape in zip(truth, a.shapes, strict=True):
        np.testing.assert_allclose(tr.p_cam_points, shape.points(tr.q))
        uv, _ = a.camera.project(tr.p_cam_points)
        np.testing.assert_allclose(tr.pixels, uv)


def test_a_frame_without_the_visibility_test_is_the_same_frame(config):
    seq = make_sequence(config, 12, seed=2)
    a, b = make_renderer(config, seed=2), make_renderer(config, seed=2)
    for k in range(12):  # a run of frames: the motion blur follows the tips between them
        qs = [q[k] for q in seq.q_true]
        image_a, truth_a = a.render(qs, k)
        image_b, truth_b = b.render(qs, k, visibility=False)
        np.testing.assert_array_equal(image_a, image_b)
        for ta, tb in zip(truth_a, truth_b, strict=True):
            assert ta.visible is not None and tb.visible is None
            np.testing.assert_array_equal(ta.p_cam_points, tb.p_cam_points)
            np.testing.assert_array_equal(ta.pixels, tb.pixels)


def test_a_marker_hidden_behind_the_other_instrument_is_not_visible(config):
    seq = make_sequence(config, 300, seed=0)
    renderer = make_renderer(config, seed=0)
    hidden = 0
    for k in range(0, 300, 5):
        _, truth = renderer.render([q[k] for q in seq.q_true], k)
        label = renderer._label
        for i, tr in enumerate(truth):
            for m in range(3):
                u, v = np.round(tr.pixels[m]).astype(int)
                if tr.visible[m] or not (0 <= u < 720 and 0 <= v < 576):
                    continue
                if label[v, u] not in (0, i + 1):
                    hidden += 1  # the other instrument is drawn over this marker
    assert hidden > 0


@pytest.mark.parametrize("mismatch", [ShapeMismatch(), ShapeMismatch(exit_play_deg=0.8,
                                                                    exit_play_mm=0.3),
                                      ShapeMismatch(curvature_variation=0.15)])
def test_the_tip_shortcut_is_the_centreline_tip(config, mismatch):
    g = config.instruments[0]
    shape = TrueShape(g, mismatch, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    qs = rng.uniform(g.limits.lower, g.limits.upper, size=(200, 3))
    qs[:5, 2] = [0.0, 1e-12, -1e-10, 1e-7, -1e-7]  # straight and nearly straight
    for q in qs:
        np.testing.assert_allclose(shape.tip(q), shape.points(q)[2], atol=1e-9)
