"""The controller's drive group and the simulated drives on one in-process virtual bus.

Two python-can ``virtual`` buses on a channel of their own, one per side, each under its own
canopen network: the client cannot tell the drives from real ones on a bus.
"""

from __future__ import annotations

import itertools
import os

from drivers.can.bus import BusConfig, connect_network, open_bus
from drivers.can.config import CanSettings, DriveSpec
from drivers.can.drive import DriveGroup

from .drives import DriveBank, SimSettings

_channels = itertools.count()


class InProcessRig:
    """``with InProcessRig(specs, can, sim) as rig: rig.group.start() ...``"""

    def __init__(self, specs: list[DriveSpec], can: CanSettings, sim: SimSettings,
                 channel: str | None = None, clock=None, sim_specs: list[DriveSpec] | None = None,
                 client_can: CanSettings | None = None, initial_q=None) -> None:
        """``sim_specs`` / ``client_can``: what the simulated side really has, when a test
        gives the controller a different belief (a wrong node id, a broken EDS)."""
        self.channel = channel or f"endoservo-rig-{os.getpid()}-{next(_channels)}"
        bus = BusConfig("virtual", self.channel)
        self.sim_network = connect_network(open_bus(bus))
        self.bank = DriveBank(self.sim_network, sim_specs or specs, can.eds_path, sim,
                              can.period_s, initial_q)
        self.network = connect_network(open_bus(bus))
        self.group = DriveGroup(self.network, specs, client_can or can, clock=clock)
        self._taps: list = []

    def tap(self):
        """A further bus on the channel that sees every frame either side sends."""
        bus = open_bus(BusConfig("virtual", self.channel))
        self._taps.append(bus)
        return bus

    def close(self) -> None:
        self.group.close()
        for bus in self._taps:
            bus.shutdown()
        self.network.disconnect()
        self.sim_network.disconnect()

    def __enter__(self) -> InProcessRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
