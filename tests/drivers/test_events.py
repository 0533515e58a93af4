"""The hard events drawn over rendered frames (`drivers.sim.events`)."""

import numpy as np

from drivers.sim.camera import InstrumentTruth
from drivers.sim.events import PERIOD_FRAMES, SCHEDULE, HardEvents

COLOURS = [(60, 200, 60), (200, 120, 40), (40, 210, 230)]
SIZE = (576, 720)


def _truth(pixels):
    pixels = np.asarray(pixels, float)
    return InstrumentTruth("left", np.zeros(3), np.zeros((3, 3)), pixels, np.ones(3, bool))


def test_the_schedule_repeats_and_shakes_a_few_other_frames():
    ev = HardEvents(2 * PERIOD_FRAMES, 0, COLOURS, SIZE)
    for name, start, n in SCHEDULE:
        assert name in ev.active(start) and name in ev.active(start + n - 1)
        assert name in ev.active(start + PERIOD_FRAMES)
    quiet = [k for k in range(2 * PERIOD_FRAMES) if not any(
        s <= k % PERIOD_FRAMES < s + n for _, s, n in SCHEDULE)]
    shaken = sum("shake" in ev.active(k) for k in quiet)
    assert 0 < shaken < 0.1 * len(quiet)


def test_events_draw_over_the_frame_and_hide_what_they_cover():
    ev = HardEvents(PERIOD_FRAMES, 1, COLOURS, SIZE)
    image = np.full(SIZE + (3,), (60, 70, 170), np.uint8)
    quiet = next(k for k in range(PERIOD_FRAMES) if not ev.active(k))
    same, truths = ev.apply(image, [_truth([[300, 280], [360, 300], [400, 320]])], quiet)
    assert same is image and truths[0].visible.all()
    # the flap over band B at its widest: B hidden, the image changed there
    k = next(s for n, s, _ in SCHEDULE if n == "flap") + 20
    out, truths = ev.apply(image, [_truth([[100, 100], [360, 300], [650, 520]])], k)
    assert truths[0].visible.tolist() == [True, False, True]
    # the crossing instrument: grey and the bands' colours where there was tissue only
    k = next(s for n, s, _ in SCHEDULE if n == "crossing") + 30
    out, _ = ev.apply(image, [], k)
    colours = {tuple(int(x) for x in c) for c in np.unique(out.reshape(-1, 3), axis=0)}
    assert any(abs(int(b) - int(g)) < 8 and abs(int(g) - int(r)) < 8 and b > 80
               for b, g, r in colours)  # a grey tube
    assert sum(tuple(c) in colours for c in COLOURS) >= 2  # with bands of our colours
    # the shake: a blurred frame (its edges smeared)
    k = next(s for n, s, _ in SCHEDULE if n == "shake")
    edge = image.copy()
    edge[:, 360:] = 255
    shaken, _ = ev.apply(edge, [], k)
    assert len(np.unique(shaken[288])) > len(np.unique(edge[288])) + 5


def test_out_of_view_takes_one_instrument_s_tip_out_of_the_image_and_back(config):
    """Period by period, one instrument (the first, then the next) is pulled back and bent
    until its tip lies beyond the image's edge, held there, and brought back: the other
    frames, the other instrument and the encoders' error from the truth stay as they
    were."""
    from estimator import InstrumentModel, make_camera
    from servo.app.images import make_sequence

    camera = make_camera(config.camera)
    models = [InstrumentModel(g) for g in config.instruments]
    seq = make_sequence(config, 2 * PERIOD_FRAMES, 0)
    ev = HardEvents(2 * PERIOD_FRAMES, 0, COLOURS, SIZE)
    q_true, q_enc = ev.steer(seq.q_true, seq.q_encoder, models, camera)
    start, n = next((s, n) for e, s, n in SCHEDULE if e == "out_of_view")
    h, w = SIZE
    steered = {(p % len(models), k) for p in range(2)
               for k in range(start + p * PERIOD_FRAMES, start + p * PERIOD_FRAMES + n)}
    for i in range(len(models)):
        for k in range(2 * PERIOD_FRAMES):
            assert np.allclose(q_enc[i][k] - q_true[i][k],
                               seq.q_encoder[i][k] - seq.q_true[i][k])
            if (i, k) not in steered:
                assert np.array_equal(q_true[i][k], seq.q_true[i][k])
    for period in range(2):
        moved = period % len(models)
        first = start + period * PERIOD_FRAMES
        held = q_true[moved][first + n // 2]
        assert np.all(held >= models[moved].limits.lower)
        assert np.all(held <= models[moved].limits.upper)
        uv, ok = camera.project(models[moved].points(held))
        u, v = uv[2]
        assert not (ok[2] and 0 <= u < w and 0 <= v < h)  # the tip out of the image
        uv, _ = camera.project(models[moved].points(seq.q_true[moved][first + n // 2]))
        assert 0 <= uv[2][0] < w and 0 <= uv[2][1] < h  # where it would have been: in view
        # smoothly: no joint jumps between frames
        step = np.abs(np.diff(q_true[moved][first - 1:first + n + 1], axis=0))
        assert step.max(axis=0)[0] < 0.5 and step.max(axis=0)[1:].max() < 0.2


def test_out_of_view_moves_nothing_where_the_camera_sees_the_whole_workspace(config):
    """A fisheye so wide that no pose within the limits takes the tip out of its image:
    there is no such pose, and the event leaves the motion as it was."""
    import dataclasses

    from drivers.sim.events import out_of_view_pose
    from estimator import InstrumentModel, make_camera
    from servo.app.images import make_sequence

    wide = make_camera(dataclasses.replace(config.camera, fx_px=150.0, fy_px=150.0))
    models = [InstrumentModel(g) for g in config.instruments]
    assert all(out_of_view_pose(m, wide) is None for m in models)
    seq = make_sequence(config, PERIOD_FRAMES, 0)
    q_true, q_enc = HardEvents(PERIOD_FRAMES, 0, COLOURS, SIZE).steer(
        seq.q_true, seq.q_encoder, models, wide)
    assert all(np.array_equal(a, b) for a, b in zip(q_true, seq.q_true, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(q_enc, seq.q_encoder, strict=True))


def test_out_of_view_turns_the_roll_within_its_limits(config):
    """On the way to the pose and back the roll turns within [-pi, pi], never the shorter
    way round across the limit: bench images seed 3 took it to -4.57 rad, where the tracker
    sat at the limit 24 mm from the truth."""
    from estimator import InstrumentModel, make_camera
    from servo.app.images import make_sequence

    camera = make_camera(config.camera)
    models = [InstrumentModel(g) for g in config.instruments]
    for seed in range(6):
        seq = make_sequence(config, 2 * PERIOD_FRAMES, seed)
        q_true, q_enc = HardEvents(2 * PERIOD_FRAMES, seed, COLOURS, SIZE).steer(
            seq.q_true, seq.q_encoder, models, camera)
        for m, q in zip(models, q_true, strict=True):
            lo, hi = np.asarray(m.limits.lower), np.asarray(m.limits.upper)
            assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9), seed
