import math
import re
import tomllib

import numpy as np
import pytest

from servo.config import ConfigError, format_config, load_config, parse_config
from tests.conftest import SIM_TOML


def _data():
    return tomllib.loads(SIM_TOML.read_text())


def _errors(data, source="bad.toml"):
    with pytest.raises(ConfigError) as exc:
        parse_config(data, source)
    return exc.value.errors


def test_default_config_matches_the_platform(config):
    assert [g.name for g in config.instruments] == ["left", "right"]
    assert config.camera.model == "fisheye"
    assert (config.camera.width_px, config.camera.height_px) == (720, 576)
    from estimator import make_camera

    assert 120 <= make_camera(config.camera).diagonal_fov_deg() <= 140
    for g in config.instruments:
        assert g.limits.lower == pytest.approx((5.0, -math.pi, -1.6))
        assert g.limits.upper == pytest.approx((35.0, math.pi, 1.6))
        R, p = g.T_cam_exit[:3, :3], g.T_cam_exit[:3, 3]
        tilt = math.degrees(math.acos(R[2, 2]))
        assert 8 <= tilt <= 12
        # tilted toward the optical axis: the exit axis points back across the camera centre
        toward = -p[:2] / np.linalg.norm(p[:2])
        assert R[:2, 2] @ toward > 0.95 * np.linalg.norm(R[:2, 2])
    left, right = config.instruments
    assert left.T_cam_exit[0, 3] < 0 < right.T_cam_exit[0, 3]


def test_printed_config_reads_back_equal(config):
    text = format_config(config)
    again = parse_config(tomllib.loads(text), "printed")
    assert again.camera == config.camera and again.tracker == config.tracker
    assert again.markers == config.markers and again.shape == config.shape
    assert again.drives == config.drives and again.sim == config.sim and again.bus == config.bus
    assert again.servo == config.servo
    for a, b in zip(again.instruments, config.instruments, strict=True):
        np.testing.assert_array_equal(a.T_cam_exit, b.T_cam_exit)
        assert (a.name, a.limits, a.bending_length_mm) == (b.name, b.limits, b.bending_length_mm)


MESSAGE = re.compile(r"^bad\.toml: \S+ (= .+|\(missing\)): expected .+$"
                     r"|^bad\.toml: \S+: unknown key$")


def _mutate(path, value):
    data = _data()
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


@pytest.mark.parametrize("path, value, expected", [
    (("camera", "fx_px"), KeyError, "camera.fx_px (missing): expected a number in pixels"),
    (("camera", "fx_px"), "400", "camera.fx_px = '400': expected a number"),
    (("camera", "fy_px"), float("nan"), "camera.fy_px = nan: expected a number"),
    (("camera", "width_px"), 720.5, "camera.width_px = 720.5: expected an integer"),
    (("camera", "model"), "kb8", "camera.model = 'kb8': expected one of 'pinhole', 'fisheye'"),
    (("camera", "distortion"), [0.1, 0.0], "camera.distortion = [0.1, 0.0]: expected a list of 4"),
    (("tracker", "max_tip_std_mm"), -1.0, "tracker.max_tip_std_mm = -1.0: expected a number"),
    (("tracker", "gate_probability"), True, "tracker.gate_probability = True"),
    (("tracker", "offset_correlation_s"), -0.5,
     "tracker.offset_correlation_s = -0.5: expected a number in s in [0, 3600]"),
    (("tracker", "gate_probabilty"), 0.9, "tracker.gate_probabilty: unknown key"),
    (("instruments", 0, "limits", "bending_rad"), [1.6, -1.6],
     "instruments[0].limits.bending_rad = [1.6, -1.6]: expected [min, max] in rad with min < max"),
    (("instruments", 1, "limits", "insertion_mm"), [5.0, float("inf")],
     "instruments[1].limits.insertion_mm = [5.0, inf]: expected a list of 2 finite numbers"),
    (("instruments", 0, "tip_offset_mm"), 9.0,
     "instruments[0].tip_offset_mm = 9.0: expected a number in mm in [0, 8]"),
    (("instruments", 0, "exit", "euler_xyz_deg"), KeyError,
     "instruments[0].exit = {'position_mm': [-7.0, 2.0, 1.0]}: expected exactly one of"),
    (("instruments", 1, "name"), "left", "instruments: names ['left', 'left']: expected unique"),
    (("instruments",), [], "instruments = []: expected an array of [[instruments]] tables"),
    (("servo", "law"), "pid", "servo.law = 'pid': expected one of 'ibvs', 'tip'"),
    (("servo", "max_jerk"), [1.0, 0.0, 1.0], "servo.max_jerk = [1.0, 0.0, 1.0]: expected three"),
    (("servo", "tendon_lag_s"), [0.0, 0.0, 2.0],
     "servo.tendon_lag_s = [0.0, 0.0, 2.0]: expected three numbers from 0 to 1, 1, 1"),
    (("servo", "backlash"), [-1.0, 0.1, 0.1], "servo.backlash = [-1.0, 0.1, 0.1]: expected three"),
    (("servo", "crossing_acceleration"), [0.0, 0.0, 200.0],
     "servo.crossing_acceleration = [0.0, 0.0, 200.0]: expected a number > 0"),
    (("servo", "crossing_velocity"), [0.0, -7.5, 7.5],
     "servo.crossing_velocity = [0.0, -7.5, 7.5]: expected three numbers >= 0"),
])
def test_bad_values_name_file_key_value_and_expectation(path, value, expected):
    errors = _errors(_mutate(path, value))
    assert len(errors) == 1, errors
    assert errors[0].startswith("bad.toml: ")
    assert expected in errors[0], errors[0]
    assert "\n" not in errors[0]


def test_a_non_rotation_matrix_is_refused():
    data = _data()
    exit_ = data["instruments"][0]["exit"]
    del exit_["euler_xyz_deg"]
    exit_["rotation"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]  # a reflection
    errors = _errors(data)
    assert errors == ["bad.toml: instruments[0].exit.rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, "
                      "0.0], [0.0, 0.0, -1.0]]: expected a 3x3 rotation matrix (orthonormal "
                      "rows, det +1, to 1e-6)"]
    exit_["rotation"] = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    assert "expected a 3x3 rotation matrix" in _errors(data)[0]


def test_a_rotation_matrix_is_accepted():
    data = _data()
    exit_ = data["instruments"][0]["exit"]
    del exit_["euler_xyz_deg"]
    c, s = math.cos(0.2), math.sin(0.2)
    exit_["rotation"] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    g = parse_config(data).instruments[0]
    np.testing.assert_allclose(g.T_cam_exit[:3, :3], exit_["rotation"])


def test_all_problems_are_reported_at_once():
    data = _mutate(("camera", "fx_px"), -3.0)
    data["tracker"]["prior_roll_std_rad"] = 0.0
    data["instruments"][1]["diameter_mm"] = "thick"
    errors = _errors(data)
    assert len(errors) == 3
    assert all(MESSAGE.match(e) for e in errors), errors


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\nmodel = 'fisheye'\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        load_config(broken)


def test_defaults_fill_the_optional_tracker_section():
    data = _data()
    del data["tracker"]
    config = parse_config(data)
    assert config.pixel_sigma_px == 0.5 and config.tracker.max_iterations == 20


@pytest.mark.parametrize("name", ["sim.toml", "sim-ideal.toml", "hil.toml", "platform.toml"])
def test_every_shipped_config_loads(name):
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "configs" / name
    config = load_config(path)
    assert [g.name for g in config.instruments] == ["left", "right"]
    if name == "platform.toml":
        assert config.bus.interface == "socketcan" and config.can.log_path is not None
        assert max(config.servo.motion.max_velocity) <= 5.0


def _file_errors(folder, eds=None, log=None):
    """The errors of configs/sim.toml with ``[can] eds`` or ``log`` replaced, written in
    ``folder`` (which a relative path is then relative to) and loaded."""
    text = SIM_TOML.read_text()
    if eds is not None:
        text = text.replace('eds = "drives/endoservo_csp_drive.eds"', f"eds = {eds!r}")
    else:
        shipped = SIM_TOML.parent / "drives" / "endoservo_csp_drive.eds"
        text = text.replace('eds = "drives/endoservo_csp_drive.eds"', f"eds = {str(shipped)!r}")
    if log is not None:
        text = text.replace('log = ""', f"log = {log!r}")
    path = folder / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(path, drives=True)
    return exc.value.errors


@pytest.mark.parametrize("eds, expected", [
    ("missing.eds", "no such file"), (".", "not a regular file"),
    ("garbage.eds", "not an EDS"), ("/etc/passwd", "not an EDS"),
    ("partial.eds", "missing (a CiA 402 drive in CSP needs them)")])
def test_an_eds_that_cannot_set_up_the_drives_is_a_config_error(tmp_path, eds, expected):
    (tmp_path / "garbage.eds").write_bytes(b"garbage\x00\n[[[")
    (tmp_path / "partial.eds").write_text("[FileInfo]\nFileName=partial.eds\n")
    errors = _file_errors(tmp_path, eds=eds)
    assert len(errors) == 1 and "can.eds = " in errors[0] and expected in errors[0], errors


@pytest.mark.parametrize("log, expected", [(".", "is a folder"),
                                           ("nowhere/can.log", "does not exist")])
def test_a_can_log_that_cannot_be_written_is_a_config_error(tmp_path, log, expected):
    errors = _file_errors(tmp_path, log=log)
    assert len(errors) == 1 and "can.log = " in errors[0] and expected in errors[0], errors


def test_a_remote_channel_with_a_port_out_of_range_is_a_config_error():
    data = _data()
    data["can"].update(interface="remote", channel="ws://127.0.0.1:99999/")
    errors = _errors(data)
    assert len(errors) == 1 and "can.channel" in errors[0] and "1 to 65535" in errors[0]


def test_a_missing_table_is_said_once():
    assert _errors({}) == ["bad.toml: camera (missing): expected a table",
                           "bad.toml: instruments (missing): expected an array of "
                           "[[instruments]] tables"]
    data = _data()
    del data["instruments"][0]["exit"]
    errors = _errors(data)
    assert errors == ["bad.toml: instruments[0].exit (missing): expected a table"], errors


def test_any_python_can_interface_with_its_own_options():
    data = _data()
    data["can"].update(interface="udp_multicast", channel="239.74.163.2")
    data["can"]["options"] = {"port": 43199, "hop_limit": 1}
    config = parse_config(data, "ok.toml")
    assert config.bus.interface == "udp_multicast"
    assert dict(config.bus.options) == {"port": 43199, "hop_limit": 1}
    again = parse_config(tomllib.loads(format_config(config)), "printed")
    assert again.bus == config.bus
    data["can"].update(interface="pcan", channel="PCAN_USBBUS1")
    data["can"]["options"] = {}
    assert parse_config(data, "ok.toml").bus.interface == "pcan"


@pytest.mark.parametrize("can, expected", [
    ({"interface": "udp_multicast", "channel": "10.0.0.1"}, "not a multicast address"),
    ({"interface": "udp_multicast", "channel": "ff02::1"}, "only an IPv4 group"),
    ({"interface": "socketcand", "channel": "can0", "options": {"host": "192.0.2.7"}},
     "not a loopback address"),
    ({"options": {"channel": "x"}}, "it is [can] channel's"),
    ({"options": {"port": [1, 2]}}, "a number, a string, or true or false"),
    ({"interface": "carrier_pigeon"}, "expected one of")])
def test_a_bus_that_would_leave_the_loopback_or_is_malformed_is_refused(can, expected):
    data = _data()
    data["can"].update(can)
    errors = _errors(data)
    assert len(errors) == 1 and expected in errors[0], errors


def test_a_config_for_images_alone_needs_no_eds(tmp_path):
    """estimate, render, calibrate read the camera and the instruments: an EDS that is not
    there (a camera's config, sent without the drives) is only the drive commands' business."""
    text = SIM_TOML.read_text().replace('eds = "drives/endoservo_csp_drive.eds"',
                                        'eds = "nowhere/drive.eds"')
    path = tmp_path / "camera.toml"
    path.write_text(text)
    assert load_config(path).camera.model == "fisheye"
    with pytest.raises(ConfigError, match="no such file"):
        load_config(path, drives=True)


@pytest.mark.parametrize("value", [99, -1, 2.5, True, "20"])
def test_a_realtime_priority_outside_0_to_98_is_a_config_error(value):
    data = _data()
    data["servo"]["realtime_priority"] = value
    assert _errors(data) == [f"bad.toml: servo.realtime_priority = {value!r}: expected an "
                             "integer in [0, 98]"]
