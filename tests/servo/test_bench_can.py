import json
import subprocess
import sys

import numpy as np
import pytest

from drivers.can.load import bus_load_percent, frame_bits


def test_worst_case_frame_lengths():
    # 8 data bytes: 135 bits with interframe space, the textbook worst case (55 + 10 n)
    assert frame_bits(8) == 135
    assert frame_bits(0) == 55
    assert [frame_bits(n) for n in range(9)] == [47 + 8 * n + (33 + 8 * n) // 4
                                                 for n in range(9)]


def test_bus_load_of_the_default_configuration(rig, config):
    rig.group.start()
    # per cycle: SYNC 55 + 6 RPDOs of 6 bytes (115) + 6 TPDOs of 7 bytes (125) = 1495 bits;
    # heartbeats: 6 nodes x 65 bits x 20 per second
    expected = 100 * (1495 * 250 + 6 * 65 * 20) / 1_000_000
    assert abs(bus_load_percent(rig.group, 250, 50, 1_000_000) - expected) < 1e-9
    assert bus_load_percent(rig.group, 1000, 50, 1_000_000) > 100  # 6 drives at 1 kHz: no


def test_bench_can_json_has_the_promised_figures():
    proc = subprocess.run([sys.executable, "-m", "servo.app.cli", "bench", "can", "--json"],
                          capture_output=True, text=True, timeout=300, check=True)
    r = json.loads(proc.stdout)
    assert r["default_rate_hz"] == 250.0
    assert set(r["bus_load_percent"]) == {"250", "500", "1000"}
    for where in ("virtual", "remote", "udp_multicast", "direct"):
        c = r["cycle_us"][where]
        assert 0 < c["median"] <= c["p99"]
        assert r["round_trip_us"][where]["median"] >= c["median"]
    assert r["codec_us"]["canopen_pdo_map"] > 0 and r["codec_us"]["struct"] > 0
    assert all(v > 0 for v in r["reference_us"].values())
    assert r["virtual_over_reference"] == pytest.approx(
        r["cycle_us"]["virtual"]["median"] / np.mean(list(r["reference_us"].values())))


def test_bench_servo_reports_the_cycle_cost(config):
    from servo.bench import servo as bench_servo

    r = bench_servo.run(config, cycles=300, paced_cycles=100)
    for key in ("cycle_compute_us", "control_us", "can_client_us", "can_round_trip_us",
                "recording_in_cycle_us"):
        assert 0 < r[key]["median"] <= r[key]["p99"]
    for key in ("cycle_compute_us", "can_client_us", "can_round_trip_us"):
        assert 0 < r["virtual_bus"][key]["median"] <= r["virtual_bus"][key]["p99"]
    assert r["instruments"] == 2 and r["rate_hz"] == 250.0
    assert r["recording_writer_us_per_cycle"] > 0
    assert all(v > 0 for v in r["reference_us"].values())
    assert r["cycle_over_reference"] == pytest.approx(
        r["cycle_compute_us"]["median"] / np.mean(list(r["reference_us"].values())))
    assert r["recording_share_of_budget"] == pytest.approx(
        r["recording_in_cycle_us"]["mean"] / 250.0)
