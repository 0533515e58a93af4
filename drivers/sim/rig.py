"""The controller's drive group and the simulated drives on one in-process virtual bus.

Two python-can ``virtual`` buses on a channel of their own, one per side, each under its own
canopen network: the client cannot tell the drives from real ones on a bus.
"""

from __future__ import annotations

import itertools
import os

import can
import canopen

from drivers.can.bus import BusConfig, add_listener, connect_network, open_bus
from drivers.can.config import CanSettings, DriveSpec
from drivers.can.drive import DriveGroup

from .direct import DirectBus, monitor, unmonitor
from .drives import DriveBank, SimSettings

_channels = itertools.count()


def _direct_network(channel: str) -> canopen.Network:
    bus = DirectBus(channel)
    network = canopen.Network(bus)
    bus.listen(network.listeners)
    return network


def _virtual_network(channel: str) -> canopen.Network:
    return connect_network(open_bus(BusConfig("virtual", channel)))


class InProcessRig:
    """``with InProcessRig(specs, can, sim) as rig: rig.group.start() ...``"""

    def __init__(self, specs: list[DriveSpec], can: CanSettings, sim: SimSettings,
                 channel: str | None = None, clock=None, sim_specs: list[DriveSpec] | None = None,
                 client_can: CanSettings | None = None, initial_q=None,
                 direct: bool = False) -> None:
        """``sim_specs`` / ``client_can``: what the simulated side really has, when a test
        gives the controller a different belief (a wrong node id, a broken EDS).
        ``direct``: the synchronous `DirectBus` instead of python-can's threaded virtual
        bus (no taps then: `tap` needs the virtual bus)."""
        self.channel = channel or f"endoservo-rig-{os.getpid()}-{next(_channels)}"
        self.direct = direct
        network = _direct_network if direct else _virtual_network
        self.sim_network = network(self.channel)
        self.bank = DriveBank(self.sim_network, sim_specs or specs, can.eds_path, sim,
                              can.period_s, initial_q)
        self.network = network(self.channel)
        self.group = DriveGroup(self.network, specs, client_can or can, clock=clock)
        self._taps: list = []
        self._notifiers: list = []
        self._monitors: list = []

    def listen(self, listener) -> None:
        """Give ``listener`` every frame the controller's side receives."""
        add_listener(self.network, listener)

    def record(self, listener) -> None:
        """Give ``listener`` every frame either side sends (a CAN log), on either bus: a
        passive peer on the channel, called in the sender's thread on the direct bus, from
        a notifier thread on the virtual one."""
        if self.direct:
            # no bus of its own: a monitor of the channel, the frames as sent
            self._monitors.append(monitor(self.channel, listener))
        else:
            bus = self.tap()
            self._notifiers.append(can.Notifier(bus, [listener], timeout=0.05))

    def tap(self):
        """A further bus on the channel that sees every frame either side sends."""
        if self.direct:
            raise RuntimeError("a tap needs the threaded virtual bus (direct=False)")
        bus = open_bus(BusConfig("virtual", self.channel))
        self._taps.append(bus)
        return bus

    def close(self) -> None:
        self.group.close()
        for callback in self._monitors:
            unmonitor(self.channel, callback)
        for notifier in self._notifiers:
            notifier.stop()
        for bus in self._taps:
            bus.shutdown()
        self.network.disconnect()
        self.sim_network.disconnect()

    def __enter__(self) -> InProcessRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
