"""Shared fixtures: the default config and the models built from it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator import CameraIntrinsics, InstrumentModel, make_camera
from servo.app.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "configs" / "sim.toml"


@pytest.fixture(scope="session")
def config():
    return load_config(SIM_TOML)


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
