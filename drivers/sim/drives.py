"""The simulated drive side of a bus: one `SimulatedDrive` per motor and the transmission.

`DriveBank` puts the drives on a canopen network of their own (another python-can bus on
the same channel, or another process over the remote bus) and, after every SYNC, carries
each motor's position through its joint's `TransmissionState` to the instrument's true
joint values, which the camera renderer draws.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import canopen
import numpy as np

from drivers.can.config import DriveSpec

from .drive import SimulatedDrive
from .motor import MotorParams
from .transmission import JointTransmission, TransmissionState, default_transmissions

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimSettings:
    """The simulated hardware: seed, motor dynamics, transmission per joint kind, the
    joint values the instruments start at, fault injection."""

    seed: int = 0
    motor_bandwidth_hz: float = 40.0
    motor_damping: float = 1.0
    motor_max_accel_rev_s2: float = 5000.0
    transmissions: tuple[JointTransmission, JointTransmission, JointTransmission] = field(
        default_factory=default_transmissions)
    initial_q: tuple[float, float, float] = (15.0, 0.0, 0.3)
    drop_tpdo_probability: float = 0.0


class DriveBank:
    """All simulated drives on one network, and the plant behind them."""

    def __init__(self, network: canopen.Network, specs: Sequence[DriveSpec], eds_path,
                 settings: SimSettings, period_s: float,
                 initial_q: dict[str, np.ndarray] | None = None) -> None:
        """``initial_q``: each instrument's starting joints; ``settings.initial_q`` for any
        not given."""
        self.network = network
        self.specs = list(specs)
        self.settings = settings
        self.period_s = period_s
        self.drives: list[SimulatedDrive] = []
        self.joints: list[TransmissionState] = []
        for k, spec in enumerate(self.specs):
            start = (initial_q or {}).get(spec.instrument, settings.initial_q)
            q0 = float(start[spec.joint.index])
            cpr = spec.encoder_counts_per_rev
            motor = MotorParams(bandwidth_hz=settings.motor_bandwidth_hz,
                                damping=settings.motor_damping,
                                max_speed_counts_s=spec.max_speed_counts_s,
                                max_accel_counts_s2=settings.motor_max_accel_rev_s2 * cpr)
            od = canopen.import_od(str(eds_path), spec.node_id)
            drive = SimulatedDrive(spec.node_id, od, motor, period_s,
                                   initial_counts=q0 * spec.counts_per_unit,
                                   seed=settings.seed * 1000 + k,
                                   drop_tpdo_probability=settings.drop_tpdo_probability)
            drive.attach(network)
            self.drives.append(drive)
            self.joints.append(TransmissionState(settings.transmissions[spec.joint.index], q0))
        # each transmission follows its motor as soon as the motor has stepped, before the
        # drive reports: whoever has a cycle's feedback sees the plant of that cycle too
        for k, drive in enumerate(self.drives):
            drive.on_stepped = functools.partial(self._follow, k)
        network.subscribe(0x80, self._on_sync)
        self.sync_count = 0
        self._joints_of: dict[str, list] = {}

    def beat_on_the_wall_clock(self, tick_s: float = 0.005) -> None:
        """The drives' heartbeats on the wall clock from now on, from a thread of the
        bank's, as real drives beat; by default they are counted in SYNCs, so that a
        lockstep simulation is the same run after run. Across processes (drives-sim) a
        SYNC-counted heartbeat would come late whenever the controller's cycles do, and the
        controller would see a drive silent that is only waiting for its SYNC."""
        for d in self.drives:
            d.wall_heartbeat = True
        self._beating = threading.Event()

        def beat() -> None:
            while not self._beating.wait(tick_s):
                now = time.monotonic()
                for d in self.drives:
                    try:
                        d.beat_if_due(now)
                    except Exception as exc:  # noqa: BLE001 - a bus that is gone: stop
                        log.warning("drives-sim: heartbeat not sent (%s); no more", exc)
                        return

        self._beat_thread = threading.Thread(target=beat, name="endoservo-heartbeat",
                                             daemon=True)
        self._beat_thread.start()

    def stop_beating(self) -> None:
        beating = getattr(self, "_beating", None)
        if beating is not None:
            beating.set()
            self._beat_thread.join(2.0)

    def _follow(self, k: int) -> None:
        self.joints[k].update(self.drives[k].motor.position / self.specs[k].counts_per_unit,
                              self.period_s)

    def _on_sync(self, can_id, data, timestamp) -> None:
        self.sync_count += 1

    def true_q(self, instrument: str) -> np.ndarray:
        """The instrument's true joint values after the transmission, (3,)."""
        joints = self._joints_of.get(instrument)
        if joints is None:  # made once: each instrument's transmissions in joint order
            joints = [None, None, None]
            for spec, joint in zip(self.specs, self.joints, strict=True):
                if spec.instrument == instrument:
                    joints[spec.joint.index] = joint
            self._joints_of[instrument] = joints
        return np.array([math.nan if j is None else j.q for j in joints])

    def drive(self, node_id: int) -> SimulatedDrive:
        for d in self.drives:
            if d.id == node_id:
                return d
        raise KeyError(node_id)
