"""``bench faults``: its rows are measured from outside, as the contract says."""

from servo.bench.faults import CASES, run_case
from servo.config import load_config
from tests.conftest import SIM_TOML


def test_a_fault_matrix_row_measures_exit_time_states_and_recording(no_gc_pauses):
    case = next(c for c in CASES if c.name == "drives killed")
    row = run_case(load_config(SIM_TOML), case)
    assert row["ok"], row
    assert row["exit"] == 3 and row["seconds_to_exit"] < 2.0
    assert set(row["states"].values()) == {"fault"}
    assert row["mcap_complete"] and row["mcap_last_cycle_s"] > -0.2
