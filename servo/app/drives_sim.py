"""``endoservo drives-sim``: the simulated drives and plant in a process of their own.

They answer on the configured bus (remote on 127.0.0.1, or SocketCAN ``vcan0``) exactly as
in-process; SYNC from the controller is their clock, so they idle while it is silent. With
``--start-server`` (remote bus) the python-can-remote server is started here as well, bound
to the loopback address of the channel. Stops cleanly on SIGINT / SIGTERM (exit 0); a bus
that fails under it ends the process with exit code 3 and the reason.
"""

from __future__ import annotations

import logging
import signal
import threading

from drivers.can.bus import CanLog, RemoteServer, connect_network, open_bus
from drivers.can.errors import CanError
from drivers.sim.drives import DriveBank

from .config import Config

EXIT_OK, EXIT_FAULT = 0, 3

log = logging.getLogger("endoservo.drives_sim")


def main(config: Config, start_server: bool, log_path=None) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server = None
    if start_server:
        if config.bus.interface != "remote":
            raise CanError("--start-server needs can.interface = \"remote\"")
        server = RemoteServer(config.bus).start()
    can_log = network = None
    try:
        network = connect_network(open_bus(config.bus))
        bank = DriveBank(network, list(config.drives), config.can.eds_path, config.sim,
                         config.can.period_s)
        can_log = CanLog(config.bus, log_path) if log_path else None
        nodes = ", ".join(str(d.node_id) for d in config.drives)
        print(f"drives-sim: {len(bank.drives)} drives (nodes {nodes}) on "
              f"{config.bus.interface} {config.bus.channel}; SYNC is the clock; "
              "SIGINT/SIGTERM stops", flush=True)
        while not stop.wait(0.1):
            if network.notifier.exception is not None:
                log.error("drives-sim: CAN bus failed: %s", network.notifier.exception)
                return EXIT_FAULT
        print(f"drives-sim: stopped after {bank.sync_count} SYNCs", flush=True)
        return EXIT_OK
    finally:
        if can_log is not None:
            can_log.close()
        if network is not None:
            network.disconnect()
        if server is not None:
            server.stop()
