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


def test_hil_tracking_pairs_each_frames_truth_with_the_target_held_at_its_capture(tmp_path):
    import json

    import numpy as np

    from servo.bench.tracking import hil_tracking
    from servo.record.recording import RunRecording

    config = load_config(SIM_TOML)
    run = tmp_path / "run"
    rec = RunRecording(run, ["left", "right"], "", {}, 0.0)
    period, origin = 0.004, 5000.0  # the loop's t = 0 on the monotonic clock
    for k in range(2500):  # 10 s: the target moves 1 mm/s in x, held a cycle at a time
        t = k * period
        rec.mcap.cycle(t, np.zeros((2, 3)), np.zeros((2, 3)),
                       [np.array([t, 0.0, 30.0]), np.array([-t, 0.0, 30.0])])
    rec.close()
    (run / "report.json").write_text(json.dumps({"loop": {"origin_monotonic_s": origin}}))
    truth = tmp_path / "truth.csv"
    with open(truth, "w") as f:
        f.write("frame,capture_s,instrument,tip_x_mm,tip_y_mm,tip_z_mm\n")
        for k in range(290):  # 30 fps, captured 1 ms after a cycle began
            t = k / 30 + 0.001
            # left: 0.3 mm off in z from the target it had; right: 0.1 mm off in y
            f.write(f"{k},{origin + t:.6f},left,{period * (t // period)},0.0,30.3\n")
            f.write(f"{k},{origin + t:.6f},right,{-period * (t // period)},0.1,30.0\n")
    got = hil_tracking(run, truth, config)
    # the script's steady part only (after its hold and a second), where the loop had targets
    assert abs(got["left"] - 0.3) < 1e-6 and abs(got["right"] - 0.1) < 1e-6, got
