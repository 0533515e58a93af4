import numpy as np
import pytest

from drivers.teleop.scripted import (
    ScriptedTeleop,
    ScriptError,
    default_script,
    load_csv,
    make_scripts,
)

HOMES = {"left": np.array([-5.0, 5.0, 35.0]), "right": np.array([5.0, 5.0, 35.0])}


def _write(tmp_path, text, name="script.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_circle_runs_at_the_path_speed_and_closes_on_home():
    s = default_script(HOMES, "circle")["left"]
    times, path = s.table(0.004)
    during = (times > s.hold_s + 0.01) & (times < s.steps[0] - 0.01)
    speed = np.linalg.norm(np.diff(path[during], axis=0), axis=1) / 0.004
    assert abs(np.median(speed) - 5.0) < 0.05
    radius = np.linalg.norm(path[during] - (HOMES["left"] + [s.eight_size_mm / 2, 0, 0]), axis=1)
    np.testing.assert_allclose(radius, s.eight_size_mm / 2, atol=1e-9)  # toward the axis
    assert np.all(path[:, 2] == HOMES["left"][2])


def test_steps_only_script_steps_right_after_the_hold():
    s = default_script(HOMES, "steps")["right"]
    assert s.steps[0] == pytest.approx(s.hold_s + 0.5 * s.step_every_s)
    jumps = [j for _, j in s.step_events]
    np.testing.assert_allclose(jumps, [[-5, 0, 0], [5, 0, 0], [0, -5, 0], [0, 5, 0]])
    times, path = s.table(0.004)
    assert np.all(path[times < s.steps[0]] == HOMES["right"])


def test_unknown_builtin_or_file_kind_is_refused():
    with pytest.raises(ScriptError, match="neither a built-in"):
        make_scripts("spiral", HOMES)
    with pytest.raises(ScriptError, match="unknown built-in"):
        default_script(HOMES, "spiral")


def test_csv_waypoints_are_interpolated_and_a_repeated_time_is_a_step(tmp_path):
    p = _write(tmp_path, "time_s,instrument,dx_mm,dy_mm,dz_mm\n"
                         "# a comment line\n"
                         "0,left,0,0,0\n"
                         "2,left,4,0,0\n"
                         "3,left,4,0,0\n"
                         "3,left,4,3,0\n"
                         "\n"
                         "5,left,4,3,-2\n"
                         "0,right,1,1,1\n")
    scripts = load_csv(p, HOMES)
    teleop = ScriptedTeleop(scripts, 0.004)
    assert teleop.duration_s == 5.0
    np.testing.assert_allclose(teleop.poll(1.0)["left"].tip_mm, HOMES["left"] + [2, 0, 0])
    np.testing.assert_allclose(teleop.poll(2.996)["left"].tip_mm, HOMES["left"] + [4, 0, 0])
    np.testing.assert_allclose(teleop.poll(3.0)["left"].tip_mm, HOMES["left"] + [4, 3, 0])
    np.testing.assert_allclose(teleop.poll(4.0)["left"].tip_mm, HOMES["left"] + [4, 3, -1])
    np.testing.assert_allclose(teleop.poll(9.0)["left"].tip_mm, HOMES["left"] + [4, 3, -2])
    np.testing.assert_allclose(teleop.poll(2.0)["right"].tip_mm, HOMES["right"] + 1)  # holds
    (ts, jump), = scripts["left"].step_events
    assert ts == 3.0
    np.testing.assert_allclose(jump, [0, 3, 0])
    assert scripts["right"].step_events == []


def test_csv_with_absolute_coordinates(tmp_path):
    p = _write(tmp_path, "instrument,time_s,x_mm,y_mm,z_mm\n"
                         "left,0,-5,5,35\nleft,1,-4,5,35\nright,0,5,5,35\n")
    left = load_csv(p, HOMES)["left"]
    np.testing.assert_allclose(left.at(np.array([0.5])), [[-4.5, 5, 35]])


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("time_s,instrument,x_mm,y_mm\n0,left,1,2\n", "header needs"),
    ("time_s,instrument,x_mm,y_mm,z_mm,dx_mm\n0,left,1,2,3,0\n", "header needs"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0\n", ":2: 4 fields"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,middle,0,0,0\n", ":2: unknown instrument"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,zero,0\n", ":2: not a number"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,nan,0\n", ":2: .*finite"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n-1,left,0,0,0\n", "before the start"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n2,left,0,0,0\n1,left,0,0,0\n",
     ":3: time 1.0 s goes back"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n1,left,0,0,0\n1,left,1,0,0\n1,left,2,0,0\n",
     ":4: a third row"),
    ("time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0,0\n",
     r"no rows for instrument\(s\) \['right'\]"),
])
def test_broken_csv_scripts_name_the_line(tmp_path, text, match):
    with pytest.raises(ScriptError, match=match):
        load_csv(_write(tmp_path, text), HOMES)


def test_unreadable_csv_is_a_script_error(tmp_path):
    with pytest.raises(ScriptError, match="cannot read"):
        load_csv(tmp_path / "missing.csv", HOMES)
    p = tmp_path / "binary.csv"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScriptError, match="cannot read"):
        load_csv(p, HOMES)


def test_a_far_waypoint_is_tabulated_only_as_far_as_the_run(tmp_path):
    p = _write(tmp_path, "time_s,instrument,dx_mm,dy_mm,dz_mm\n0,left,0,0,0\n1e9,left,4,0,0\n"
                         "0,right,0,0,0\n")
    teleop = ScriptedTeleop(load_csv(p, HOMES), 0.004, until_s=3.0)
    assert teleop.duration_s == 1e9  # the script's own length
    assert len(teleop._tables["left"][2]) <= 3.0 / 0.004 + 2  # the run's, not 1e9 s of it
    np.testing.assert_allclose(teleop.poll(2.0)["left"].tip_mm, HOMES["left"], atol=1e-6)


def test_a_target_outside_the_workspace_is_clamped_counted_and_warned(tmp_path, caplog):
    from drivers.teleop.base import workspace_around

    p = _write(tmp_path, "time_s,instrument,x_mm,y_mm,z_mm\n0,left,1000,5,35\n"
                         "0,right,5,5,35\n")
    teleop = ScriptedTeleop(load_csv(p, HOMES), 0.004, workspace=workspace_around(HOMES))
    with caplog.at_level("WARNING"):
        for k in range(10):
            sample = teleop.poll(0.004 * k)
    np.testing.assert_allclose(sample["left"].tip_mm, [HOMES["left"][0] + 25.0, 5.0, 35.0])
    np.testing.assert_allclose(sample["right"].tip_mm, [5.0, 5.0, 35.0])
    assert teleop.counters["clamped"] == 10
    assert sum("outside its workspace" in r.message for r in caplog.records) == 1
