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
