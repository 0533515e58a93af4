"""Shared fixtures: the default config and the models built from it."""

from __future__ import annotations

import dataclasses
import gc
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from drivers.sim.rig import InProcessRig
from estimator import CameraIntrinsics, InstrumentModel, make_camera
from servo.config import load_config

# The property tests draw the same examples on every run ("repeatable", the default), so a
# red suite is the code's doing and reproduces; `make fuzz` ("explore") draws new ones on
# each of its rounds, to look for what the fixed draw misses.
settings.register_profile("repeatable", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "configs" / "sim.toml"  # the realistic world: the model does not match it
IDEAL_TOML = ROOT / "configs" / "sim-ideal.toml"  # the world exactly as the model has it


class HostStalls:
    """When the whole machine stalled: a separate, idle process sleeps 1 ms at a time and
    reports every wake-up later than ``threshold_s``, on the system-wide monotonic clock.

    On this virtual machine a bare sleep loop has been seen waking up to 90 ms late, tens of
    times a minute, with nothing else running: a drive's TPDO is then late past the 20 ms
    feedback timeout through no fault of the code. The cross-process tests check each late
    cycle against these stalls instead of a fixed count that such a minute would break."""

    _CODE = ("import sys, time\n"
             "th = float(sys.argv[1])\n"
             "while True:\n"
             "    t = time.monotonic(); time.sleep(0.001); d = time.monotonic()\n"
             "    if d - t > th: print(t, d, flush=True)\n")

    def __init__(self, threshold_s: float = 0.008) -> None:
        self._proc = subprocess.Popen([sys.executable, "-c", self._CODE, str(threshold_s)],
                                      stdout=subprocess.PIPE, text=True)
        self.intervals: list[tuple[float, float]] = []

    def stop(self) -> list[tuple[float, float]]:
        if self._proc.poll() is None:
            self._proc.kill()
            out = self._proc.communicate()[0]
            self.intervals = [tuple(map(float, line.split())) for line in out.splitlines()
                              if line.strip()]
        return self.intervals

    def during(self, t0: float, t1: float) -> bool:
        """Whether a stall overlapped [t0, t1]."""
        return any(a < t1 and b > t0 for a, b in self.intervals)


@pytest.fixture
def host_stalls():
    stalls = HostStalls()
    yield stalls
    stalls.stop()


@pytest.fixture(scope="session")
def config():
    return load_config(SIM_TOML)


@pytest.fixture(scope="session")
def ideal_config():
    """For the tests of a mechanism in the exact world: the camera as calibrated, the
    instrument at constant curvature on its configured exit (the same for every seed)."""
    return load_config(IDEAL_TOML)


@pytest.fixture
def no_gc_pauses():
    """For tests on python-can's threaded buses, which wait 20 ms for each TPDO: a full pass
    of the cyclic collector over what the suite has built took 29 ms here, and a TPDO held
    up by it is, rightly, a missed one. The heap so far is frozen and collection is off for
    the test."""
    gc.collect()
    gc.freeze()
    enabled = gc.isenabled()
    gc.disable()
    yield
    if enabled:
        gc.enable()
    gc.unfreeze()


@pytest.fixture(scope="session")
def model(config):
    return InstrumentModel(config.instruments[0])


@pytest.fixture(scope="session")
def right_model(config):
    return InstrumentModel(config.instruments[1])


@pytest.fixture(scope="session")
def fisheye(config):
    return make_camera(config.camera)


@pytest.fixture(scope="session")
def pinhole():
    return make_camera(CameraIntrinsics("pinhole", 720, 576, 520.0, 523.0, 361.2, 286.7,
                                        (-0.28, 0.09, 0.0012, -0.0007, -0.012)))


def random_q(rng: np.random.Generator, model: InstrumentModel, n: int) -> np.ndarray:
    lo, hi = np.asarray(model.limits.lower), np.asarray(model.limits.upper)
    return rng.uniform(lo, hi, size=(n, 3))


@pytest.fixture
def rig(config):
    with InProcessRig(list(config.drives), config.can, config.sim) as r:
        yield r


@pytest.fixture
def make_rig(config):
    """A rig with changed CAN or sim settings: make_rig(can=..., sim=..., specs=...)."""
    rigs = []

    def make(specs=None, can=None, sim=None, sim_specs=None, client_can=None, direct=False,
             **sim_changes):
        sim = sim or dataclasses.replace(config.sim, **sim_changes)
        r = InProcessRig(list(specs or config.drives), can or config.can, sim,
                         sim_specs=sim_specs, client_can=client_can, direct=direct)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()
