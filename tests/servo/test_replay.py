"""``endoservo replay``: the estimator re-run on a recording agrees with what it recorded."""

import dataclasses

import pytest

from servo.app.cli import main
from servo.app.replay import ReplayError, recorded_config, replay
from servo.record.telemetry import read_messages


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    assert main(["sim", "--duration-s", "4", "--no-baseline", "--out", str(out)]) == 0
    return out / "telemetry.mcap"


def test_replay_agrees_with_the_recorded_estimates(recording, capsys):
    r = replay(recording)
    assert r["complete"] and r["replayed"] >= r["frames"] - 3 and r["frames"] >= 115
    for name, v in r["instruments"].items():
        assert v["validity_agreement"] >= 0.95, name
        assert v["both_valid"] >= 0.9 * r["replayed"]
        # JPEG on the way into the file: small, not zero
        assert 0 < max(v["tip_difference_rms_mm"].values()) < 0.3, v
    assert main(["replay", str(recording)]) == 0
    assert "validity agrees" in capsys.readouterr().out


def test_replay_shows_a_changed_calibration(recording):
    config = recorded_config(recording)
    off = dataclasses.replace(config.camera, fx_px=config.camera.fx_px * 1.05,
                              fy_px=config.camera.fy_px * 1.05)
    r = replay(recording, dataclasses.replace(config, camera=off))
    worst = max(max(v["tip_difference_rms_mm"].values()) for v in r["instruments"].values())
    assert worst > 0.5


def test_replay_reads_a_recording_cut_short(recording, tmp_path):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(0.6 * len(data))])
    r = replay(cut)
    assert not r["complete"] and 20 < r["replayed"] < 0.8 * replay(recording)["replayed"]


def test_a_recording_cut_anywhere_reads_up_to_the_cut(recording, tmp_path):
    """Wherever a crash cuts the file (in a chunk, a message index, the summary), what came
    before the cut is read and the file is said to be incomplete."""
    data = recording.read_bytes()
    whole, complete = read_messages(recording)
    assert complete
    cut = tmp_path / "cut.mcap"
    counts = []
    for k in range(1, 200):
        cut.write_bytes(data[: k * len(data) // 200])
        messages, complete = read_messages(cut)
        assert not complete
        assert messages == whole[:len(messages)]
        counts.append(len(messages))
    assert counts == sorted(counts) and counts[-1] > 0.5 * len(whole)
    cut.write_bytes(data[: len(data) // 2])  # the command on a file cut in half: what it reads
    assert main(["replay", str(cut)]) == 0


def test_replay_refuses_what_it_cannot_use(tmp_path, capsys):
    points = tmp_path / "points"
    assert main(["sim", "--camera", "points", "--duration-s", "1", "--no-baseline", "--out",
                 str(points)]) == 0
    capsys.readouterr()
    with pytest.raises(ReplayError, match="no camera frames recorded"):
        replay(points / "telemetry.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert main(["replay", str(junk)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an MCAP file" in err[0]
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
