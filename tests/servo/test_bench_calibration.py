import numpy as np
import pytest


def test_calibration_ratio_pairs_the_estimates_both_arms_gave():
    from servo.bench.calibration import paired_rms

    a = np.full((4, 2, 3), np.nan)
    b = np.full((4, 2, 3), np.nan)
    a[0, 0], b[0, 0] = (1.0, 2.0, 3.0), (2.0, 2.0, 6.0)
    a[1, 1], b[1, 1] = (3.0, 2.0, 1.0), (2.0, 4.0, 2.0)
    a[2, 0] = (100.0, 100.0, 100.0)  # only one arm valid: left out of both
    b[3, 1] = (50.0, 50.0, 50.0)
    ra, rb = paired_rms(a, b)
    assert ra == pytest.approx({"x": np.sqrt(5.0), "y": 2.0, "z": np.sqrt(5.0)})
    assert rb == pytest.approx({"x": 2.0, "y": np.sqrt(10.0), "z": np.sqrt(20.0)})
    none = paired_rms(a[:1, 1:], b[:1, 1:])
    assert all(np.isnan(v) for r in none for v in r.values())
