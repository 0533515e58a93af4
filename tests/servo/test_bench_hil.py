"""``bench hil``: a soak row is measured from the run's own report."""

from servo.bench.hil import Soak, soak
from servo.config import load_config
from tests.conftest import SIM_TOML


def test_a_soak_row_reports_faults_overruns_timing_and_the_camera(no_gc_pauses):
    row = soak(load_config(SIM_TOML), Soak("udp_multicast", True, 250.0), duration_s=2.0)
    assert row["exit"] in (0, 3), row  # a fault would be the machine's to explain, not a crash
    assert row["cycles"] == 500
    assert row["compute_median_us"] > 0 and row["jitter_p99_us"] >= 0
    assert row["camera_frames"] is not None and row["camera_frames"] > 10
