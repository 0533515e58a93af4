"""The station: every instrument's controller, cycle by cycle, as sim, run and the benchmark
drive it.

One object owns what a cycle needs beyond the drives themselves: the controllers (built at
the drives' positions when the drives are up), the map between the instruments' joints and
the drives, the control period, the enable sequence, the hold of an instrument not yet
commanded, and the fault trip. Its drivers own the bus, the clock, the camera and the
teleop source; what they add (the recording, the sim's true tips, a test's incidents) comes
in through the recorder and the hooks of `step`'s caller, so the cycle that is measured is the
cycle that drives hardware::

    station = Station(config, feedback=True)
    fb = group.start()
    station.start(fb)
    while running:
        station.on_frame(estimates, pixels, sigmas)   # when a frame is done
        setpoints = station.step(t, teleop.poll(t), fb).setpoints
        fb = group.cycle(setpoints)
        station.on_feedback(t, fb)                     # new faults trip every instrument
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from estimator import InstrumentModel, PoseEstimate, make_camera

from .controller import InstrumentController
from .errors import StationError
from .law import LawKind
from .supervisor import ServoState

# Per joint (insertion, roll, bending): whether the tracker's prior takes the law's slow
# offset ``d0``. The law learns ``d0`` from the estimates, so a prior that carries it
# carries the estimates' own bias back into the next fit, which then takes it for the
# encoders' agreement. Insertion is seen mostly along the line of sight, where the fit is
# weakest and the model's error (exit play, focal length) biases it most: with its ``d0``
# in the prior, `endoservo sim` seeds 0-11 tracked 0.54 mm median, 1.57 mm at worst (seed
# 3 right: the prior 1.6 mm off in insertion, its z within 2 sigma 0 %); without, 0.43 /
# 0.84 mm. The lead screw has no slow offset of its own; the band model stays in the
# prior. Roll and bending keep theirs: the camera sees them across the view, and their
# tendons creep (taking it out of them as well changed nothing on those seeds).
PRIOR_SLOW_OFFSET = (False, True, True)
_NOT_SLOW = np.array([0.0 if k else 1.0 for k in PRIOR_SLOW_OFFSET])

if TYPE_CHECKING:  # the shell's types, for annotations only: the core never imports it
    from drivers.can.drive import Feedback
    from drivers.can.errors import DriveFault
    from drivers.teleop.base import TeleopSample

    from .config import Config

__all__ = ["Cycle", "CycleRecorder", "Station"]

NAN3 = (math.nan, math.nan, math.nan)


class CycleRecorder(Protocol):
    """What the station writes into a recording, each cycle (`servo.record.Recorder`)."""

    def cycle(self, t: float, demand, actual, targets, true_tips=None) -> None: ...

    def supervisors(self, t: float, supervisors) -> None: ...

    def event(self, t: float, level: str, source: str, text: str) -> None: ...


class Cycle(NamedTuple):
    """One cycle's result. ``setpoints`` (n_drives,) in the drives' order; per instrument:
    ``demand`` and ``motor`` (3,) joint units, ``targets`` the tip target this cycle (camera
    frame, mm; NaN while nothing has been heard)."""

    setpoints: np.ndarray
    demand: list[np.ndarray]
    motor: list[np.ndarray]
    targets: list


class Station:
    """The controllers of every instrument in ``config``; ``feedback`` False runs the law on
    the encoders alone (the open-loop baseline, or no camera), ``law`` overrides the
    config's kind."""

    def __init__(self, config: Config, feedback: bool, law: LawKind | None = None,
                 recorder: CycleRecorder | None = None) -> None:
        self.config = config
        self.period_s = config.period_s
        self.names = [g.name for g in config.instruments]
        self.models = [InstrumentModel(g) for g in config.instruments]
        self.camera = make_camera(config.camera)
        self.law = dataclasses.replace(config.servo.law, feedback=feedback,
                                       kind=law or config.servo.law.kind)
        index = {(d.instrument, d.joint.index): k for k, d in enumerate(config.drives)}
        missing = [(n, j) for n in self.names for j in range(3) if (n, j) not in index]
        if missing or len(index) != len(config.drives):
            raise StationError(f"the drives do not map one to one onto the instruments' "
                               f"joints (without a drive: {missing})")
        # each instrument's drives, and the drives' setpoints from the instruments' (3,)
        # each in one step: the joints are a permutation of the drives
        self.order = [[index[(n, j)] for j in range(3)] for n in self.names]
        self._to_drives = np.argsort([k for o in self.order for k in o])
        self.recorder = recorder
        self.controllers: list[InstrumentController] = []
        self.last_targets: list = [None] * len(self.names)  # the last heard, per instrument
        self.faults: list[DriveFault] = []

    # -- start-up ------------------------------------------------------------------------
    def start(self, fb: Feedback, t: float = 0.0) -> None:
        """The drives are enabled (``fb``, their first feedback): every controller starts at
        rest at its motors, enabled, in HOLD until it is commanded and sees."""
        self.controllers = []
        for g, m, o in zip(self.config.instruments, self.models, self.order, strict=True):
            limits = dataclasses.replace(self.config.servo.motion, lower=g.limits.lower,
                                         upper=g.limits.upper)
            q = fb.positions[o]
            c = InstrumentController(m, self.camera, self.law, limits,
                                     self.config.servo.supervisor, self.period_s, q)
            c.hold_here(q)
            c.supervisor.enable(t)
            c.supervisor.drives_enabled(t)
            self.controllers.append(c)

    # -- per cycle -----------------------------------------------------------------------
    def motors(self, fb: Feedback) -> list[np.ndarray]:
        """Each instrument's motor joints (3,) from the drives' feedback."""
        return [fb.positions[o] for o in self.order]

    def predicted(self, motor: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The encoders' prediction of each instrument's true joints: the motors plus the
        transmission's modelled offset (the tracker's prior, the camera's hand-over),
        without the insertion's slow offset (`PRIOR_SLOW_OFFSET`)."""
        return [m + c.law.offset - c.law.d0 * _NOT_SLOW
                for m, c in zip(motor, self.controllers, strict=True)]

    def on_frame(self, estimates: Sequence[PoseEstimate], pixels: Sequence,
                 sigmas: Sequence | None = None) -> None:
        """One processed camera frame: an estimate, its points and their sigmas (px) per
        instrument, in the station's order."""
        sigmas = sigmas if sigmas is not None else [None] * len(estimates)
        for c, e, px, sg in zip(self.controllers, estimates, pixels, sigmas, strict=True):
            c.on_estimate(e, px, sg)

    def step(self, t: float, samples: Mapping[str, TeleopSample], fb: Feedback,
             true_tips: list | None = None) -> Cycle:
        """The setpoints of the cycle at run time ``t`` from the teleop ``samples`` and the
        drives' last feedback; an instrument not heard from yet holds at its motors.
        ``true_tips`` (the simulation's) go into the recording beside the cycle."""
        motor = self.motors(fb)
        demand: list[np.ndarray] = []
        targets: list = []
        for i, c in enumerate(self.controllers):
            s = samples.get(self.names[i])
            if s is None:  # nothing heard yet: the supervisor holds
                demand.append(c.step(t, self.models[i].tip(motor[i]), -1.0, False, motor[i]))
                targets.append(NAN3)
            else:  # s.tip_mm: the sample's (3,) target
                demand.append(c.step(t, s.tip_mm, s.time_s, s.enable, motor[i]))
                targets.append(s.tip_mm)
                self.last_targets[i] = s.tip_mm
        if self.recorder is not None:
            self.recorder.cycle(t, np.array(demand), np.array(motor), self.last_targets,
                                true_tips)
            self.recorder.supervisors(t, [c.supervisor for c in self.controllers])
        return Cycle(np.concatenate(demand)[self._to_drives], demand, motor, targets)

    def on_feedback(self, t: float, fb: Feedback) -> tuple[DriveFault, ...]:
        """The feedback of the cycle at ``t``: each new fault trips every instrument (the
        drive group quick-stops them all from the next cycle on); returns the new ones."""
        for f in fb.faults:
            self.trip(t, str(f))
            self.faults.append(f)
        return fb.faults

    def trip(self, t: float, why: str) -> None:
        """FAULT for every instrument, recorded with its reason."""
        if self.recorder is not None:
            self.recorder.event(t, "error", "drives", why)
        for c in self.controllers:
            c.supervisor.trip(t, why)

    # -- what the reports read -----------------------------------------------------------
    @property
    def states(self) -> dict[str, ServoState]:
        return {n: c.supervisor.state for n, c in zip(self.names, self.controllers,
                                                       strict=True)}
