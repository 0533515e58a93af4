"""The model learnt online (`estimator.selfcal`): it removes most of the tip's bias in the
simulator's world and in others (a quadratic profile, a bend that is not planar), leaves
what it learnt alone where a frame cannot teach it, reports a parameter pinned at its
bound, and starts again on a reset.

Besides the simulator's, the worlds are made here: the bend's shape is integrated from its
curvature and torsion along the arc, so the learner is not only checked against the very
formula the simulator draws its mismatch with."""

import dataclasses
import math

import numpy as np
import pytest

from estimator import InstrumentModel, Tracker, make_camera
from estimator.modelerror import PARAMETERS, ModelError
from estimator.se3 import exp_twist
from estimator.selfcal import CLIP_SIGMAS, ModelLearner
from servo.config import load_config
from tests.conftest import IDEAL_TOML, SIM_TOML

SPREAD = ModelError(focal=0.01, centre_px=1.5, exit_deg=0.5, exit_mm=0.2, curvature=0.1)
FPS = 30.0
P1 = PARAMETERS.index("curvature_p1")


@pytest.fixture(scope="module")
def config():
    return load_config(IDEAL_TOML)


class World:
    """A true instrument: the exit off by ``exit_twist`` (rotation, translation in the exit's
    frame), the curvature along the bend ``q3 / L * (1 + profile(x))`` (x from -1 at the
    exit to 1 at the bend's end; rescaled so the total bend stays q3) and the bending plane
    turning by ``torsion`` rad per mm along it. A, B, C tabulated in c2 over the bend."""

    def __init__(self, geometry, profile=lambda x: 0.0 * x, torsion=0.0,
                 exit_twist=(0.0,) * 6, steps=240):
        self.g = geometry
        self.T = geometry.T_cam_exit @ exp_twist(np.asarray(exit_twist, float))
        L = geometry.bending_length_mm
        x = np.linspace(-1.0, 1.0, steps + 1)
        w = 1.0 + profile(x)
        w = w / np.trapezoid(w, x) * 2.0  # the total bend stays q3
        self.q3_grid = np.linspace(-1.7, 1.7, 341)
        ds = L / steps
        table = []
        for q3 in self.q3_grid:
            R, p = np.eye(3), np.zeros(3)
            A = None
            for k in range(steps):
                kappa = q3 / L * 0.5 * (w[k] + w[k + 1])
                c, s = math.cos(torsion * ds), math.sin(torsion * ds)
                Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                c, s = math.cos(kappa * ds), math.sin(kappa * ds)
                Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
                half = R @ Rz @ np.array([[math.cos(kappa * ds / 2), 0, math.sin(kappa * ds / 2)],
                                          [0, 1, 0], [-math.sin(kappa * ds / 2), 0,
                                                      math.cos(kappa * ds / 2)]])
                p = p + half[:, 2] * ds
                R = R @ Rz @ Ry
                if k + 1 == steps // 2:
                    A = p.copy()
            B = p + R[:, 2] * geometry.b_offset_mm
            C = p + R[:, 2] * geometry.tip_offset_mm
            table.append(np.concatenate([A, B, C]))
        self.table = np.array(table)

    def points(self, q) -> np.ndarray:
        """A, B, C in the camera frame (3, 3)."""
        local = np.array([np.interp(q[2], self.q3_grid, self.table[:, j]) for j in range(9)])
        local = local.reshape(3, 3)
        c, s = math.cos(q[1]), math.sin(q[1])
        R = self.T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        origin = self.T[:3, 3] + q[0] * self.T[:3, 2]
        return origin + local @ R.T


def _trajectory(n: int, rng):
    t = np.arange(n) / FPS
    ph = rng.uniform(0.0, 2 * np.pi, 6)
    q = np.stack([17 + 6 * np.sin(2 * np.pi * t / 7 + ph[0]) + 2 * np.sin(2 * np.pi * t / 3.1
                                                                           + ph[1]),
                  0.9 * np.sin(2 * np.pi * t / 9 + ph[2]) + 0.3 * np.sin(2 * np.pi * t / 2.3
                                                                         + ph[3]),
                  0.55 + 0.35 * np.sin(2 * np.pi * t / 5 + ph[4])
                  + 0.1 * np.sin(2 * np.pi * t / 1.7 + ph[5])], axis=1)
    return t, q


def _run(config, world, learn: bool, seed: int = 0, frames: int = 900, camera=None,
         events=None):
    """Tip errors of the valid estimates after the first third, and the tracker. The
    encoders read the joints through a backlash of (1 mm, 0.1 rad, 0.14 rad), the pixels
    have 0.5 px of noise. ``events(k, uv)`` may change a frame's pixels."""
    settings = dataclasses.replace(config.tracker, model_error=SPREAD, learn_model=learn)
    model = InstrumentModel(world.g)
    tracker = Tracker(model, make_camera(config.camera), settings)
    world_camera = make_camera(camera or config.camera)
    rng = np.random.default_rng(seed)
    t, Q = _trajectory(frames, rng)
    sign = np.sign(np.gradient(Q, axis=0))
    errors = []
    for k in range(frames):
        P = world.points(Q[k])
        uv, ok = world_camera.project(P)
        uv = uv + rng.normal(0.0, 0.5, uv.shape)
        uv[~ok] = np.nan
        if events is not None:
            uv = events(k, uv)
        encoders = Q[k] + sign[k] * np.array([0.5, 0.05, 0.07])
        estimate = tracker.update(uv, 0.5, encoders, t[k])
        if estimate.valid and k >= frames // 3:
            errors.append(estimate.p_cam_tip - P[2])
    return np.array(errors), tracker


def _rms(errors) -> float:
    return float(np.sqrt((errors ** 2).sum(axis=1).mean()))


class SimulatedWorld:
    """The simulator's own realistic world of ``seed`` (`drivers.sim.shape`: a linear
    curvature profile, exit play; its camera off by a percent and two pixels)."""

    def __init__(self, config, seed: int, index: int = 0) -> None:
        from servo.app.images import true_camera, true_shapes

        self.shape = true_shapes(config, seed)[index]
        self.g = config.instruments[index]
        self.camera = true_camera(config, seed)

    def points(self, q) -> np.ndarray:
        return self.shape.points(q)


def test_learns_the_simulated_world_and_removes_most_of_the_bias():
    """Both instruments of three seeds of `configs/sim.toml`'s world: the tip's RMS error
    over the six falls by more than a third, and the profile's slope is found in each. From
    the images alone seed 2's left one lost 19 % (0.41 -> 0.48 mm), which set the
    per-instrument bound; with the encoders' insertion teaching too it gains (0.25 mm)."""
    config = load_config(SIM_TOML)
    plain_rms, learnt_rms = [], []
    for seed in (0, 1, 2):
        for index in (0, 1):
            world = SimulatedWorld(config, seed, index)
            plain, _ = _run(config, world, learn=False, seed=seed, camera=world.camera)
            learnt, tracker = _run(config, world, learn=True, seed=seed, camera=world.camera)
            plain_rms.append(_rms(plain))
            learnt_rms.append(_rms(learnt))
            assert learnt_rms[-1] < 1.25 * plain_rms[-1], (seed, index, plain_rms[-1],
                                                           learnt_rms[-1])
            model = tracker.model_terms.learnt()
            assert model.frames > 400 and not any(model.pinned) and model.applied
            assert abs(model.value[P1] - 0.15) < 0.05, (seed, index, model.value[P1])
            assert model.std[P1] < 0.5 * SPREAD.curvature  # and it knows that it learnt it
    assert sum(learnt_rms) < 0.67 * sum(plain_rms), (plain_rms, learnt_rms)


@pytest.mark.parametrize("name, kwargs", [
    ("quadratic profile", dict(profile=lambda x: 0.2 * (x * x - 1 / 3))),
    ("a bend that turns out of its plane", dict(torsion=0.01)),
])
def test_helps_in_worlds_other_than_the_simulators(config, name, kwargs):
    """Worlds other than the simulator's, beside an exit 0.22 mm and 0.3 deg off: a
    quadratic profile (the simulator draws a linear one; the basis's second term is this
    one) and a bend that turns out of its plane (no term of the basis is). A profile with
    higher terms (0.25 tanh(3x)) is not here: there it is mixed, see docs/estimator.md."""
    world = World(config.instruments[0], exit_twist=(0.0, 0.005, 0.0, 0.2, 0.1, 0.0),
                  **kwargs)
    for seed in (0, 1):
        plain, _ = _run(config, world, learn=False, seed=seed)
        learnt, _ = _run(config, world, learn=True, seed=seed)
        assert _rms(learnt) < 0.8 * _rms(plain), (name, seed, _rms(plain), _rms(learnt))


def test_in_an_exact_world_what_the_noise_teaches_is_not_applied(config):
    """Nothing to learn: the model fitted to the noise explains the next frames no better
    than the calibrated one, so it is not trusted and the estimates are the plain ones."""
    world = World(config.instruments[0])
    for seed in (0, 1, 2):
        plain, _ = _run(config, world, learn=False, seed=seed)
        learnt, tracker = _run(config, world, learn=True, seed=seed)
        assert _rms(learnt) <= 1.02 * _rms(plain), (seed, _rms(plain), _rms(learnt))
        model = tracker.model_terms.learnt()
        assert model.frames > 400 and not model.applied


def test_frames_that_cannot_teach_leave_the_model_where_it_was(config):
    """After a first stretch, a marker lost for the rest (two points left), then a wrong
    blob 25 px off on C: no frame teaches, the model keeps its values and spread."""
    world = World(config.instruments[0], profile=lambda x: 0.15 * x)
    seen = {}

    def lose_a(k, uv):
        if k == 450:
            seen["before"] = tracker_ref[0].model_terms.learnt()
        if k >= 450:
            uv = uv.copy()
            uv[0] = np.nan if k < 700 else uv[0]
            if k >= 700:
                uv[2] = uv[2] + 25.0
        return uv

    tracker_ref: list = []
    settings = dataclasses.replace(config.tracker, model_error=SPREAD, learn_model=True)
    tracker_ref.append(Tracker(InstrumentModel(world.g), make_camera(config.camera), settings))
    _drive(config, world, tracker_ref[0], lose_a)
    before, after = seen["before"], tracker_ref[0].model_terms.learnt()
    assert before.frames > 300
    assert after.frames == before.frames
    assert after.value == before.value and after.std == before.std


def _drive(config, world, tracker, events, frames: int = 900, seed: int = 3):
    camera = make_camera(config.camera)
    rng = np.random.default_rng(seed)
    t, Q = _trajectory(frames, rng)
    sign = np.sign(np.gradient(Q, axis=0))
    for k in range(frames):
        uv, _ = camera.project(world.points(Q[k]))
        uv = events(k, uv + rng.normal(0.0, 0.5, uv.shape))
        tracker.update(uv, 0.5, Q[k] + sign[k] * np.array([0.5, 0.05, 0.07]), t[k])


def test_a_parameter_past_its_bound_is_pinned_and_reported(config):
    """A profile four times the declared spread's three sigmas would say: pinned there."""
    world = World(config.instruments[0], profile=lambda x: 1.2 * x)
    _, tracker = _run(config, world, learn=True, frames=600)
    model = tracker.model_terms.learnt()
    bound = CLIP_SIGMAS * SPREAD.curvature
    assert model.pinned[P1] and model.value[P1] == pytest.approx(bound)


def test_a_reset_forgets_what_was_learnt(config):
    world = World(config.instruments[0], profile=lambda x: 0.15 * x)
    _, tracker = _run(config, world, learn=True, frames=300)
    assert tracker.model_terms.learnt().frames > 0
    tracker.reset()
    model = tracker.model_terms.learnt()
    assert model.frames == 0 and not any(model.value)
    assert model.std[P1] == pytest.approx(SPREAD.curvature)


def test_no_learner_without_a_declared_spread_or_when_not_asked(config):
    world = World(config.instruments[0])
    settings = dataclasses.replace(config.tracker, model_error=ModelError(), learn_model=True)
    tracker = Tracker(InstrumentModel(world.g), make_camera(config.camera), settings)
    assert tracker.model_terms.learnt() is None
    _, plain = _run(config, world, learn=False, frames=30)
    assert plain.model_terms.learnt() is None


def test_the_learner_refuses_what_it_cannot_use():
    with pytest.raises(ValueError, match="must be > 0"):
        ModelLearner(SPREAD, correlation_s=0.0)
    learner = ModelLearner(SPREAD)
    rows = [[0.0] * len(PARAMETERS)] * 6
    H = [[1.0, 0.0, 0.0]] * 6
    assert not learner.update(rows, [0.0] * 6, H, math.nan)  # no time
    assert learner.update(rows, [0.0] * 6, H, 1.0)
    assert not learner.update(rows, [0.0] * 6, H, 1.0)  # not after the last
    assert not learner.update(rows, [math.nan] * 6, H, 2.0)
    assert learner.frames == 1


def test_a_residual_the_learnt_model_does_not_explain_teaches_nothing():
    """Frames whose residual is the model's effect plus unit noise teach; one whose residual
    is 20 sigmas beyond anything the model and the noise explain does not, and is counted."""
    rng = np.random.default_rng(4)
    learner = ModelLearner(SPREAD)
    theta = 0.5 * np.sqrt(SPREAD.variances())
    for k in range(40):
        E = rng.normal(size=(6, len(PARAMETERS))) * 20.0
        H = rng.normal(size=(6, 3))
        r = E @ theta + rng.normal(size=6)
        assert learner.update(E.tolist(), r.tolist(), H.tolist(), 0.1 * k)
    before = learner.learnt()
    E = rng.normal(size=(6, len(PARAMETERS))) * 20.0
    H = rng.normal(size=(6, 3))
    perp = np.eye(6) - H @ np.linalg.pinv(H)
    r = E @ learner.theta + 20.0 * perp @ rng.normal(size=6) / np.sqrt(3.0)
    assert not learner.update(E.tolist(), r.tolist(), H.tolist(), 4.1)
    assert learner.rejected == 1 and learner.learnt() == before


def test_a_stretch_without_motion_leaves_what_was_learnt_where_it_was():
    """30 s of motion in the simulator's world, then 20 s held at one pose: a pose teaches
    little of what only motion tells apart, and the frames of a held pose are one frame
    many times over (each counts for `dt / correlation_s`), so no parameter moves by half
    its spread, and the estimate stays corrected."""
    config = load_config(SIM_TOML)
    world = SimulatedWorld(config, 0, 0)
    settings = dataclasses.replace(config.tracker, model_error=SPREAD, learn_model=True)
    tracker = Tracker(InstrumentModel(world.g), make_camera(config.camera), settings)
    camera = make_camera(world.camera)
    rng = np.random.default_rng(0)
    t, Q = _trajectory(900, rng)
    sign = np.sign(np.gradient(Q, axis=0))
    before = None
    for k in range(1500):
        j = min(k, 899)
        uv, _ = camera.project(world.points(Q[j]))
        uv = uv + rng.normal(0.0, 0.5, uv.shape)
        tracker.update(uv, 0.5, Q[j] + sign[j] * np.array([0.5, 0.05, 0.07]), k / FPS)
        if k == 899:
            before = tracker.model_terms.learnt()
    after = tracker.model_terms.learnt()
    assert after.frames > before.frames + 500  # the held pose went on teaching
    moved = np.abs(np.subtract(after.value, before.value)) / np.array(before.std)
    assert moved.max() < 0.5, dict(zip(PARAMETERS, moved.round(2), strict=True))
    assert before.applied and after.applied


@pytest.mark.parametrize("seed, index", [(3, 1), (4, 0)])
def test_the_encoders_insertion_teaches_what_the_images_cannot(monkeypatch, seed, index):
    """The camera sees insertion mostly along its line of sight: the exit's play and the
    focal length's error move the fit's depth, and the images alone leave little of that
    in the residual no joint takes up. The encoders' insertion, one more row of the
    learner's evidence, tells it (here read through a 1 mm backlash, as the encoders of
    `_run` are). The simulator's two worlds where the closed loop was worst: the depth's
    RMS error with that row is less than half of what it is without (0.59 -> 0.19 mm,
    0.61 -> 0.27 mm)."""
    import estimator.selfcal as selfcal

    config = load_config(SIM_TOML)
    world = SimulatedWorld(config, seed, index)
    with_row, tracker = _run(config, world, learn=True, seed=seed, camera=world.camera)
    assert tracker.model_terms.learnt().applied
    monkeypatch.setattr(selfcal, "ENCODER_TRAVEL_SIGMAS", math.inf)  # the row weighs nothing
    without, _ = _run(config, world, learn=True, seed=seed, camera=world.camera)
    z_with, z_without = (float(np.sqrt(np.mean(e[:, 2] ** 2))) for e in (with_row, without))
    assert z_with < 0.5 * z_without, (z_with, z_without)
    assert _rms(with_row) < 0.6 * _rms(without), (_rms(with_row), _rms(without))
