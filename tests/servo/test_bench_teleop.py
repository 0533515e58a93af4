"""``bench teleop``: one master's path over UDP and over ROS 2, taken and tracked alike."""

import numpy as np

from servo.bench import teleop


def test_the_path_starts_at_home_and_turns_once_per_period():
    home = np.array([1.0, -2.0, 40.0])
    np.testing.assert_allclose(teleop._path(home, 0.0), home)
    np.testing.assert_allclose(teleop._path(home, teleop.TURN_S), home, atol=1e-12)
    half = teleop._path(home, teleop.TURN_S / 2)
    np.testing.assert_allclose(half - home, [2 * teleop.RADIUS_MM, 0.0, 0.0], atol=1e-12)


def test_the_same_master_over_udp_and_ros2_moves_both_tips(tmp_path, monkeypatch,
                                                           ideal_config):
    """(The exact world: the transports are compared here, not the estimator's bias.)"""
    monkeypatch.setattr(teleop, "DURATION_S", 5.0)
    config = ideal_config
    tracking = {}
    for transport in ("udp", "ros2"):
        rep = teleop.one(config, transport, tmp_path)
        # much of what the master sent was taken: the master starts when the run listens,
        # and what it sends while the run's camera and drives still come up (seconds on a
        # loaded machine) waits in the socket and is cut as a flood at the first poll
        assert rep["teleop"]["accepted"] >= 0.3 * rep["master_sent"], (transport, rep["teleop"])
        tracking[transport] = [e["tracking_rms_mm"]["3d"] for e in rep["instruments"]]
        # the tips followed the 2 mm circle: far better than standing still would
        assert all(0 < r < teleop.RADIUS_MM / 2 for r in tracking[transport]), tracking
    ratio = np.array(tracking["ros2"]) / np.array(tracking["udp"])
    assert np.all((ratio > 0.5) & (ratio < 2.0)), tracking
