"""The station is the control cycle: what sim and run send to the drives is what the station
makes of their inputs, bit for bit, and nothing of their own."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.can.drive import DriveGroup
from servo.app import run, sim
from servo.config import ConfigError, parse_config
from servo.errors import InputError, StationError
from servo.law import LawKind
from servo.station import Station
from servo.supervisor import ServoState
from tests.conftest import SIM_TOML
from tests.drivers.test_hil import hil  # noqa: F401  (the server + drives-sim fixture)


def _snapshot(fb):
    """What the station reads of a feedback, copied: the group reuses nothing, but a tap
    must not depend on it."""
    return SimpleNamespace(positions=np.array(fb.positions, copy=True), faults=tuple(fb.faults))


class _Tap:
    """Every call a driver makes on any station, in order, with the setpoints it got."""

    def __init__(self, monkeypatch) -> None:
        self.calls: list[tuple] = []
        start, frame, step, feedback = (Station.start, Station.on_frame, Station.step,
                                        Station.on_feedback)

        def t_start(s, fb, t=0.0):
            self.calls.append(("start", s.law.feedback, s.law.kind, _snapshot(fb), t))
            return start(s, fb, t)

        def t_frame(s, estimates, pixels, sigmas=None):
            self.calls.append(("frame", list(estimates), [np.array(p) for p in pixels],
                               None if sigmas is None else [np.array(g) for g in sigmas]))
            return frame(s, estimates, pixels, sigmas)

        def t_step(s, t, samples, fb, true_tips=None):
            cycle = step(s, t, samples, fb, true_tips)
            self.calls.append(("step", t, dict(samples), _snapshot(fb),
                               cycle.setpoints.copy()))
            return cycle

        def t_feedback(s, t, fb):
            self.calls.append(("feedback", t, _snapshot(fb)))
            return feedback(s, t, fb)

        for name, f in (("start", t_start), ("on_frame", t_frame), ("step", t_step),
                        ("on_feedback", t_feedback)):
            monkeypatch.setattr(Station, name, f)
        self.sent: list[np.ndarray] = []  # what went to the drives, cycle by cycle
        send = DriveGroup.send  # (`cycle` sends through it)

        def t_send(group, targets):
            self.sent.append(np.array(targets, copy=True))
            return send(group, targets)

        monkeypatch.setattr(DriveGroup, "send", t_send)

    def check_sent(self) -> None:
        """The drives got the station's setpoints, as they were, every cycle."""
        made = [c[4] for c in self.calls if c[0] == "step"]
        assert len(made) == len(self.sent)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(made, self.sent, strict=True))

    def runs(self) -> list[list[tuple]]:
        """The calls split at each start: one list per station run."""
        out: list[list[tuple]] = []
        for call in self.calls:
            if call[0] == "start":
                out.append([])
            out[-1].append(call)
        return out


def _replay(config, calls, monkeypatch) -> tuple[int, int]:
    """The same inputs into a fresh station, unpatched: its setpoints must be the driver's,
    bit for bit. Returns (cycles, frames) replayed."""
    monkeypatch.undo()
    _, feedback, kind, fb0, t0 = calls[0]
    station = Station(config, feedback, law=kind)
    station.start(fb0, t0)
    cycles = frames = 0
    for call in calls[1:]:
        if call[0] == "frame":
            station.on_frame(*call[1:])
            frames += 1
        elif call[0] == "step":
            _, t, samples, fb, expected = call
            got = station.step(t, samples, fb).setpoints
            assert got.tobytes() == expected.tobytes(), (t, got, expected)
            cycles += 1
        else:
            station.on_feedback(call[1], call[2])
    return cycles, frames


def test_the_sims_setpoints_are_the_stations_bit_for_bit(config, monkeypatch):
    tap = _Tap(monkeypatch)
    opts = sim.SimOptions(duration_s=3.0, camera="points", seed=4, camera_process=False)
    closed = sim.run_once(config, opts, feedback=True)
    (calls,) = tap.runs()
    tap.check_sent()
    cycles, frames = _replay(config, calls, monkeypatch)
    assert cycles == closed.stats.cycles == 750
    assert frames >= 80  # 30 fps, 1-2 frames late: the camera's corrections are replayed too
    # and the run did servo: the setpoints moved with the script and the corrections
    assert np.ptp(closed.log.setpoint[:, 0, 0]) > 0.5
    assert (closed.log.state == list(ServoState).index(ServoState.SERVOING)).any()


def test_the_runs_setpoints_are_the_stations_bit_for_bit(hil, tmp_path, monkeypatch):  # noqa: F811
    """``run`` in real time against drives-sim in another process: whatever the bus's
    timing did to the feedback, the setpoints are the station's of that feedback."""
    config, _group, _proc = hil
    tap = _Tap(monkeypatch)
    assert run.main(config, 1.0, None) == 0
    (calls,) = tap.runs()
    tap.check_sent()
    assert calls[0][1] is False  # no camera: the law on the encoders alone
    cycles, frames = _replay(config, calls, monkeypatch)
    assert cycles == 250 and frames == 0


def test_a_station_maps_each_instruments_joints_onto_its_drives(config):
    station = Station(config, feedback=False)
    # the drives in the config's order; each instrument's three joints are three of them
    flat = sorted(k for o in station.order for k in o)
    assert flat == list(range(len(config.drives)))
    fb = SimpleNamespace(positions=np.array([d.node_id * 1.0 for d in config.drives]),
                         faults=())
    station.start(fb)
    for n, o in zip(station.names, station.order, strict=True):
        assert [config.drives[k].instrument for k in o] == [n, n, n]
        assert [config.drives[k].joint.index for k in o] == [0, 1, 2]
    # nothing heard: every instrument holds where its motors are, in the drives' order
    cycle = station.step(0.0, {}, fb)
    assert cycle.setpoints.shape == (len(config.drives),)
    for o, demand in zip(station.order, cycle.demand, strict=True):
        np.testing.assert_array_equal(cycle.setpoints[o], demand)
    assert all(np.isnan(t).all() for t in cycle.targets)
    assert set(station.states.values()) == {ServoState.HOLD}


def test_a_fault_trips_every_instrument_and_is_kept(config):
    station = Station(config, feedback=False)
    fb = SimpleNamespace(positions=np.zeros(len(config.drives)), faults=())
    station.start(fb)
    faulted = SimpleNamespace(positions=fb.positions, faults=("node 2: heartbeat lost",))
    assert station.on_feedback(0.5, faulted) == ("node 2: heartbeat lost",)
    assert set(station.states.values()) == {ServoState.FAULT}
    assert station.faults == ["node 2: heartbeat lost"]
    assert all(c.supervisor.fault == "node 2: heartbeat lost" for c in station.controllers)


def test_a_station_refuses_drives_that_do_not_cover_the_joints(config):
    with pytest.raises(StationError, match=r"without a drive: \[\('right', 2\)\]") as err:
        Station(dataclasses.replace(config, drives=config.drives[:-1]), feedback=False)
    assert isinstance(err.value, InputError)  # bad input: exit code 2


def test_the_control_rate_is_the_servos_and_the_drive_groups_period_follows():
    import tomllib

    data = tomllib.loads(SIM_TOML.read_text(encoding="utf-8"))
    assert parse_config(data).servo.rate_hz == 250.0
    data["servo"]["rate_hz"] = 500.0
    config = parse_config(data)
    assert config.period_s == config.can.period_s == 1.0 / 500.0
    assert Station(config, feedback=False).period_s == 0.002
    data["servo"]["law"] = LawKind.TIP.value
    assert Station(parse_config(data), feedback=True).law.kind is LawKind.TIP


def test_the_old_can_rate_key_is_refused_with_the_new_ones_name():
    import tomllib

    data = tomllib.loads(SIM_TOML.read_text(encoding="utf-8"))
    data["can"]["cycle_rate_hz"] = 500.0
    with pytest.raises(ConfigError) as err:
        parse_config(data, "my.toml")
    assert err.value.errors == ["my.toml: can.cycle_rate_hz = 500.0: moved: the control rate "
                                "is [servo] rate_hz"]
