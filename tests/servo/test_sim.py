import dataclasses
import json
import math
import time

import numpy as np
import pytest

from drivers.teleop.scripted import ScriptedTeleop, default_script
from servo.app import sim
from servo.app.cli import main
from servo.supervisor import ServoState


def test_default_script_speed_steps_and_workspace():
    teleop = ScriptedTeleop(default_script({"left": np.array([-5.0, 5.0, 35.0]),
                                            "right": np.array([5.0, 5.0, 35.0])}), 0.004)
    s = teleop.scripts["left"]
    path = np.array([teleop.poll(t)["left"].tip_mm for t in np.arange(s.hold_s + 0.01,
                                                                      s.hold_s + s.eight_s, 0.004)])
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.004
    assert abs(np.median(speed) - 5.0) < 0.05
    before = teleop.poll(s.steps[0] - 0.01)["left"].tip_mm
    after = teleop.poll(s.steps[0] + 0.01)["left"].tip_mm
    np.testing.assert_allclose(after - before, [5.0, 0.0, 0.0], atol=1e-9)  # toward the axis
    r_before = teleop.poll(s.steps[0] - 0.01)["right"].tip_mm
    r_after = teleop.poll(s.steps[0] + 0.01)["right"].tip_mm
    np.testing.assert_allclose(r_after - r_before, [-5.0, 0.0, 0.0], atol=1e-9)
    end = teleop.poll(teleop.duration_s)["left"].tip_mm
    eight_end = teleop.poll(s.steps[0] - 0.01)["left"].tip_mm
    np.testing.assert_allclose(end, eight_end, atol=1e-9)  # the steps go out and back


def test_closed_loop_beats_open_loop_in_simulation(ideal_config, tmp_path):
    config = ideal_config  # the mechanism; the realistic world is the accuracy work's
    opts = sim.SimOptions(duration_s=8.0, camera="points", seed=1)
    closed = sim.run_once(config, opts, feedback=True)
    open_loop = sim.run_once(config, opts, feedback=False)
    rep = sim.report(config, closed, open_loop)
    for e in rep["instruments"]:
        assert e["estimate_valid_fraction"] > 0.95
        assert e["tracking_rms_mm"]["3d"] < 0.8 * e["open_loop_rms_mm"]["3d"]
        assert e["estimation_rms_mm"]["3d"] < 0.3
        # in the exact world the reported covariance is the error's own (chi-square, 3 dof)
        c = e["estimate_consistency"]
        assert 2.3 < c["nees_mean"] < 3.7, c
        assert min(c["within_2_sigma"].values()) > 0.88, c
    assert rep["loop"]["cycles"] == 2000 and rep["faults"] == []
    # nothing past a joint limit, whatever the targets
    for i, g in enumerate(config.instruments):
        sp = closed.log.setpoint[:, i]
        assert np.all(sp >= np.asarray(g.limits.lower) - 1e-9)
        assert np.all(sp <= np.asarray(g.limits.upper) + 1e-9)


def test_two_runs_with_one_seed_are_identical(config):
    opts = sim.SimOptions(duration_s=3.5, camera="points", seed=4)  # moves from 2 s
    a = sim.run_once(config, opts, feedback=True)
    b = sim.run_once(config, opts, feedback=True)
    assert_same_run(a, b, config)


def test_sim_command_writes_the_report(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["sim", "--camera", "points", "--duration-s", "4", "--out", str(out)])
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    for key in ("sim_time_s", "wall_time_s", "realtime_factor", "instruments", "loop",
                "estimator", "can", "faults"):
        assert key in rep
    e = rep["instruments"][0]
    for key in ("tracking_rms_mm", "open_loop_rms_mm", "estimation_rms_mm",
                "max_tracking_error_mm", "estimate_valid_fraction", "settling_time_s",
                "overshoot_percent"):
        assert key in e
    assert set(rep["loop"]["cycle_compute_us"]) == {"median", "p99", "max"}
    assert rep["reference_us"]["before"] > 0 and rep["reference_us"]["after"] > 0
    assert (out / "telemetry.csv").read_text().startswith("t_s,instrument,state")
    import cv2

    for name in ("left", "right"):
        sheet = cv2.imread(str(out / f"tip_{name}.png"))
        # x, y, z and the error, 2.3 in (230 px) a panel
        assert sheet is not None and sheet.shape[:2] == (4 * 230 + 40, 900)
        assert (out / f"tip_{name}.svg").is_file()
    printed = capsys.readouterr().out
    assert "closed-loop simulation" in printed and "a fixed reference work took" in printed
    assert rep["recorded"] and "--no-record times the simulation alone" in printed
    code = main(["sim", "--camera", "points", "--duration-s", "2", "--no-baseline",
                 "--no-record", "--out", str(out)])
    assert code == 0 and not json.loads((out / "report.json").read_text())["recorded"]
    assert "--no-record times" not in capsys.readouterr().out


def test_sim_follows_a_csv_script_and_measures_its_step(config, tmp_path):
    script = tmp_path / "step.csv"
    script.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n"
                      "0,left,0,0,0\n2,left,0,0,0\n2,left,0,3,0\n5,left,0,3,0\n"
                      "0,right,0,0,0\n5,right,-2,0,0\n")
    opts = sim.SimOptions(camera="points", seed=2, script=str(script))
    closed = sim.run_once(config, opts, feedback=True)
    rep = sim.report(config, closed, None)
    assert rep["sim_time_s"] == 5.0 and rep["faults"] == []
    left, right = rep["instruments"]
    assert len(left["settling_times_s"]) == 1 and 0.0 < left["settling_time_s"] < 2.0
    assert 0.0 <= left["overshoot_percent"] < 50.0
    assert right["settling_times_s"] == [] and right["tracking_rms_mm"]["3d"] < 1.0
    t = closed.log.t
    target = closed.log.target[:, 0]
    k = np.searchsorted(t, 3.0)
    np.testing.assert_allclose(target[k] - target[0], [0, 3, 0], atol=1e-9)


def test_sim_refuses_a_broken_script(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0,0\n0,right,0,x,0\n")
    assert main(["sim", "--camera", "points", "--script", str(bad),
                 "--out", str(tmp_path / "o")]) == 2
    assert "bad.csv:3: not a number" in capsys.readouterr().err
    assert not (tmp_path / "o" / "report.json").exists()


def test_run_refuses_a_broken_script_before_touching_the_bus(config, tmp_path):
    from drivers.teleop.scripted import ScriptError
    from servo.app import run

    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n1,left,0,0,0\n0,left,0,0,0\n")
    with pytest.raises(ScriptError, match="bad.csv:3: time 0.0 s goes back"):
        run.main(config, 1.0, None, "script", 0, str(bad))


def _stream(address, homes, stop, offset=(2.0, -1.0, 0.0)):
    """A master device: each instrument's start tip plus ``offset``, at 200 Hz."""
    import socket
    import time

    seq = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while not stop.is_set():
            seq += 1
            for name, home in homes.items():
                tip = [float(v) for v in np.asarray(home) + offset]
                s.sendto(json.dumps({"seq": seq, "time": 0.005 * seq, "instrument": name,
                                     "tip_mm": tip, "enable": True}).encode(), address)
            time.sleep(0.005)


def _udp_run(config, sent: dict, duration_s: float):
    """A real-time points sim whose master streams to the instruments in ``sent`` only."""
    import threading

    source = sim.udp_teleop(sim.start_homes(config))
    stop = threading.Event()
    sender = threading.Thread(target=_stream, args=(source.address, sent, stop), daemon=True)
    opts = sim.SimOptions(duration_s=duration_s, camera="points", realtime=True,
                          teleop="udp", seed=3)
    try:
        sender.start()
        return sim.run_once(config, opts, feedback=True, teleop=source)
    finally:
        stop.set()
        sender.join()
        source.close()


def test_sim_servos_to_a_udp_master_and_replays_it_for_the_baseline(ideal_config):
    config = ideal_config
    from drivers.teleop.scripted import ScriptedTeleop

    homes = sim.start_homes(config)
    closed = _udp_run(config, homes, 3.0)
    assert closed.teleop["accepted"] > 200 and closed.faults == []
    target = closed.log.target
    heard = np.all(np.isfinite(target), axis=(1, 2))
    assert heard[-1] and heard.mean() > 0.9
    for i, n in enumerate(closed.names):
        np.testing.assert_allclose(target[-1, i], homes[n] + [2.0, -1.0, 0.0])
        assert np.linalg.norm(closed.log.true[-1, i] - target[-1, i]) < 0.5
    replay = ScriptedTeleop(closed.scripts, config.period_s)
    base = sim.run_once(config, sim.SimOptions(duration_s=3.0, camera="points", seed=3),
                        feedback=False, teleop=replay)
    np.testing.assert_allclose(base.log.target[heard], target[heard], atol=1e-9)
    rep = sim.report(config, closed, base)
    assert all(np.isfinite(e["open_loop_rms_mm"]["3d"]) for e in rep["instruments"])


def test_udp_sim_needs_real_time(tmp_path, capsys):
    assert main(["sim", "--teleop", "udp", "--camera", "points",
                 "--out", str(tmp_path / "o")]) == 2
    assert "--teleop udp needs --realtime" in capsys.readouterr().err


def test_realtime_sim_runs_on_its_own_time_axis(config):
    """Paced by the wall clock, the run's time still starts at 0: the script, the camera
    (30 fps) and the log follow the run, not the monotonic clock's origin."""
    opts = sim.SimOptions(duration_s=1.0, camera="points", realtime=True, seed=1)
    closed = sim.run_once(config, opts, feedback=True)
    stats, period = closed.stats, config.period_s
    t = closed.log.t[:stats.cycles]
    # on deadlines from 0 s; a late cycle skips deadlines, never runs them late
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert t[-1] == pytest.approx((stats.cycles - 1 + stats.skipped_deadlines) * period)
    np.testing.assert_allclose(t / period, np.round(t / period), atol=1e-6)
    captured = math.floor(t[-1] * sim.FPS + 1e-9) + 1  # frames at 0, 1/30, ... of run time
    assert captured - 3 <= len(closed.estimator_latency_s) <= captured  # 1-2 frames late
    script = closed.scripts["left"]
    times, targets = script.table(config.period_s)
    np.testing.assert_allclose(closed.log.target[0, 0], targets[0])


def test_the_sim_gives_the_same_run_over_either_bus(config, no_gc_pauses, host_stalls):
    """Over python-can's threaded virtual bus a TPDO can be late past the 20 ms timeout
    when the whole machine stalls (`HostStalls`), and the closed loop then goes its own
    way: the runs must agree up to such a stall, and wherever no stall explains it."""
    walls = []
    runs = [sim.run_once(config, sim.SimOptions(duration_s=3.5, camera="points", seed=6,
                                                bus=bus), feedback=True,
                         events=None if bus == "direct" else
                         lambda k, t, rig, controllers: walls.append(time.monotonic()))
            for bus in ("direct", "virtual")]
    host_stalls.stop()
    first = first_difference(runs[0], runs[1], config)
    if first is not None:  # only after a stall, in the cycle or the two before it
        walls.append(time.monotonic())
        assert host_stalls.during(walls[max(first - 2, 0)] - 0.02, walls[first + 1]), (
            first, host_stalls.intervals)
        runs = [dataclasses.replace(r, log=r.log.head(first)) for r in runs]
    assert_same_run(runs[0], runs[1], config)
    # the frame counts agree here run after run, but one clean-clone run saw the threaded bus
    # count 156 of 6084 fewer with the run itself identical: the count is its listener's, on
    # a notifier thread, so it is held to 5 % and the run, above, to the cycle
    direct, virtual = runs[0].can["frames_rx"], runs[1].can["frames_rx"]
    assert direct > 0 and abs(virtual - direct) <= 0.05 * direct


def first_difference(a, b, config) -> int | None:
    """The first cycle where `assert_same_run` would find the runs apart, or None."""
    log0, log1 = a.log, b.log
    count = np.array([1.0 / d.counts_per_unit for d in config.drives[:3]])
    apart = (np.any(log0.state != log1.state, axis=1)
             | np.any(log0.target != log1.target, axis=(1, 2))
             | np.any(np.abs(log0.true - log1.true) > 1e-4, axis=(1, 2))
             | np.any(np.abs(log0.setpoint - log1.setpoint) > 1e-4, axis=(1, 2))
             | np.any(np.abs(log0.motor - log1.motor) > 1.01 * count, axis=(1, 2)))
    return int(np.argmax(apart)) if apart.any() else None


def assert_same_run(a, b, config):
    """The same supervisor states and targets on every cycle, the same joint motion.

    Two runs may still differ in the last bit of a float (BLAS picks its kernels by the arrays'
    memory alignment), and such a difference can flip the rounding of one encoder count. A frame
    late, lost or reordered would instead shift the joints by a cycle of their motion: tens of
    micrometres and many counts.
    """
    log0, log1 = a.log, b.log
    np.testing.assert_array_equal(log0.state, log1.state)
    np.testing.assert_array_equal(log0.target, log1.target)
    for key in ("true", "setpoint"):
        np.testing.assert_allclose(getattr(log0, key), getattr(log1, key), rtol=0, atol=1e-4)
    count = np.array([1.0 / d.counts_per_unit for d in config.drives[:3]])
    assert np.all(np.abs(log0.motor - log1.motor) <= 1.01 * count)


def test_a_udp_port_in_use_is_bad_input(tmp_path, capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        assert main(["sim", "--teleop", "udp", "--realtime", "--udp-port", str(port),
                     "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port {port} is in use" in err[0], err


def test_a_script_target_out_of_reach_is_clamped_and_reported(tmp_path, capsys):
    script = tmp_path / "far.csv"
    script.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,1000,0,0\n0,right,0,0,0\n")
    out = tmp_path / "s"
    assert main(["sim", "--camera", "points", "--script", str(script), "--duration-s", "1",
                 "--no-baseline", "--no-record", "--out", str(out)]) in (0, 3)
    rep = json.loads((out / "report.json").read_text())
    assert rep["teleop"]["clamped"] > 200  # every cycle's left target
    assert "outside its workspace" in capsys.readouterr().err


def test_a_script_past_the_longest_run_needs_a_duration(tmp_path, capsys):
    script = tmp_path / "long.csv"
    script.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0,0\n7200,left,1,0,0\n"
                      "0,right,0,0,0\n")
    assert main(["sim", "--camera", "points", "--script", str(script), "--no-baseline",
                 "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "past the longest run" in err[0], err
    far = tmp_path / "far.csv"
    far.write_text("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0,0\n1e9,left,1,0,0\n"
                   "0,right,0,0,0\n")
    assert main(["sim", "--camera", "points", "--script", str(far), "--duration-s", "1",
                 "--no-baseline", "--no-record", "--out", str(tmp_path / "f")]) == 0


def test_an_instrument_never_commanded_held_and_the_report_says_so(config, tmp_path):
    from drivers.teleop.scripted import ScriptedTeleop

    closed = _udp_run(config, {"left": sim.start_homes(config)["left"]}, 2.0)
    assert set(closed.scripts) == {"left"}
    assert closed.controllers[1].supervisor.state is not ServoState.SERVOING  # it held
    base = sim.run_once(config, sim.SimOptions(duration_s=2.0, camera="points", seed=3),
                        feedback=False, teleop=ScriptedTeleop(closed.scripts, config.period_s))
    rep = sim.report(config, closed, base)
    left, right = rep["instruments"]
    assert left["commanded"] and math.isfinite(left["tracking_rms_mm"]["3d"])
    assert not right["commanded"] and math.isnan(right["tracking_rms_mm"]["3d"])
    sim.write_outputs(tmp_path, rep, closed)
    sim.print_summary(rep)
    assert (tmp_path / "report.json").exists() and (tmp_path / "telemetry.csv").exists()


def test_the_can_log_is_written_in_the_format_its_name_asks_for(tmp_path, capsys):
    """--can-log can.blf: python-can's BLF writer; read back by python-can's reader, the
    same frames as the candump log of the same run."""
    import can

    runs = {}
    for name in ("can.log", "can.blf"):
        out = tmp_path / name
        assert main(["sim", "--camera", "points", "--duration-s", "1", "--no-baseline",
                     "--can-log", name, "--out", str(out)]) == 0
        assert not (out / ("can.log" if name == "can.blf" else "can.blf")).exists()
        assert name in (out / "report.html").read_text()
        runs[name] = [(m.arbitration_id, bytes(m.data), m.is_rx)
                      for m in can.LogReader(str(out / name))]
    assert len(runs["can.log"]) > 13 * 240  # a SYNC, six RPDOs, six TPDOs a cycle
    assert runs["can.blf"] == runs["can.log"]
    for bad in ("can.mp4", "logs/can.log", ""):
        capsys.readouterr()
        assert main(["sim", "--camera", "points", "--duration-s", "1", "--can-log", bad,
                     "--out", str(tmp_path / "bad")]) == 2
        assert "--can-log" in capsys.readouterr().err


def test_what_the_trackers_learn_is_in_the_report_and_printed(config, capsys):
    """`[tracker] learn_model` (on in configs/sim.toml): each instrument's learnt model at
    the end of the run, every parameter with its value, spread and pinned flag, in
    report.json and in the summary; with it off, the report says none was learnt."""
    from estimator.modelerror import PARAMETERS

    learning = dataclasses.replace(
        config, tracker=dataclasses.replace(config.tracker, learn_model=True))
    opts = sim.SimOptions(duration_s=6.0, camera="points", seed=1)
    rep = sim.report(learning, sim.run_once(learning, opts, feedback=True), None)
    for e in rep["instruments"]:
        m = e["model_learnt"]
        assert m["frames"] > 50 and isinstance(m["applied"], bool), m
        assert all(set(m[p]) == {"value", "std", "pinned"} for p in PARAMETERS)
        assert 0 < m["curvature_p1"]["std"] < 0.1  # it has learnt, from the declared 0.1
    sim.print_summary(rep)
    assert "model learnt online" in capsys.readouterr().out
    unlearnt = dataclasses.replace(
        config, tracker=dataclasses.replace(config.tracker, learn_model=False))
    plain = sim.report(unlearnt, sim.run_once(unlearnt, opts, feedback=True), None)
    assert all(e["model_learnt"] is None for e in plain["instruments"])
    sim.print_summary(plain)
    assert "model learnt online" not in capsys.readouterr().out


def test_the_closed_loop_is_held_to_its_world_s_share_of_the_open_loop(config, ideal_config,
                                                                       capsys):
    """The issue's targets: within 10 % of the open loop's error in the exact world, 15 % in
    one that differs from the model as a platform does (`[sim.shape]`, `[sim.camera]`)."""
    opts = sim.SimOptions(duration_s=6.0, camera="points", seed=0)
    for cfg, world, share in ((config, "realistic", 15), (ideal_config, "exact", 10)):
        rep = sim.report(cfg, sim.run_once(cfg, opts, feedback=True),
                         sim.run_once(cfg, opts, feedback=False))
        assert rep["world"] == world
        sim.print_summary(rep)
        out = capsys.readouterr().out
        assert f": <= {share} % of open loop" in out


def test_the_tracker_s_prior_keeps_the_camera_s_depth_bias_out_of_insertion(config):
    """A camera 4 % off in focal length biases the fits' depth. The law's slow offset learns
    that bias from the estimates; the prior the tracker gets (`Station.predicted`) must not
    carry it back into the next fit, in insertion, which the camera sees mostly along its
    line of sight: there the prior is the motors through the transmission's model alone."""
    world = dataclasses.replace(
        config, camera_error=dataclasses.replace(config.camera_error, focal_error=0.04))
    opts = sim.SimOptions(duration_s=6.0, camera="points", seed=1)
    run = sim.run_once(world, opts, feedback=True)
    rep = sim.report(world, run, None)
    half = run.log.t >= 3.0
    for i, e in enumerate(rep["instruments"]):
        assert e["estimation_rms_mm"]["z"] > 0.25, e  # the estimates are biased in depth
        err = run.log.prior[half, i, 0] - run.log.true_q[half, i, 0]
        # the band model predicts the insertion to within a tenth of its 1 mm backlash
        assert np.percentile(np.abs(err), 95) < 0.1, e["name"]
