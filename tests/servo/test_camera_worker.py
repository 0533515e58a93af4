"""The loop-to-worker prior ring in shared memory."""

import numpy as np

from servo.app.camera_worker import RING_ROWS, PriorRing


def test_the_ring_gives_the_latest_prior_at_a_capture_time():
    ring = PriorRing(2)
    reader = PriorRing(2, ring.name)  # as the worker process attaches to it
    try:
        assert reader.at(0.0) is None
        for k in range(RING_ROWS + 100):  # wraps around
            t = 0.004 * k
            ring.write(t, [np.array([k, 0.0, 0.0]), np.array([-k, 1.0, 2.0])],
                       [np.array([1.0, 2.0, 3.0]), None])
        k_last = RING_ROWS + 99
        q = reader.at(0.004 * k_last - 0.0041)  # between two cycles: the earlier one
        assert q[0][0] == k_last - 2 and list(q[1]) == [-(k_last - 2), 1.0, 2.0]
        assert reader.at(1e9)[0][0] == k_last
        oldest = reader.at(-1.0)  # before everything kept: the oldest row still there
        assert oldest[0][0] == k_last - RING_ROWS + 1
        targets = reader.targets_at(1e9)
        assert list(targets[0]) == [1.0, 2.0, 3.0] and targets[1] is None
    finally:
        reader.close()
        ring.close()
