"""``endoservo bench can``: per-cycle cost of the drive group and the bus load it makes.

- Bus load at 250, 500 and 1,000 Hz from the frames a cycle puts on the bus (one RPDO per
  drive, SYNC, one TPDO per drive, plus heartbeats), each frame's length in bits with
  worst-case bit stuffing, in % of the configured bitrate.
- Per-cycle cost for the configured drives: the controller's own time per cycle (encode,
  transmit, SYNC, TPDO decode, supervision; the wait for the drives excluded) and the round
  trip (the whole `cycle()` call), in process on the virtual bus and across processes over
  python-can-remote and over python-can's udp_multicast, both on 127.0.0.1 (the server and
  ``drives-sim`` started here), side by side in one run.
- The same cycles on the simulation's direct bus, which says how long the simulated drives
  took inside each send (`DirectBus.peer_s`): the controller's share without the virtual
  bus's own costs (a deep copy of every frame, and the wake-up of its receiving thread,
  which runs the drives, at every send). The target is read on the virtual bus.
- Baselines in the same run: encoding and decoding one cycle's PDOs through canopen's own
  `PdoMap` variables versus the precompiled `struct` the group uses; a fixed reference work
  (`reference.reference_us`) timed before and after the virtual bus's cycles, since the
  machine's speed drifts (the cost over it is the figure to compare between runs).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time

import numpy as np

from drivers.can.bus import connect_network, open_bus
from drivers.can.drive import DriveGroup
from drivers.can.load import bus_load_percent
from drivers.sim.rig import InProcessRig
from servo.app.reference import reference_us
from servo.config import Config, load_config
from servo.errors import EXIT_FAULT

from .pair import drives_sim

RATES_HZ = (250, 500, 1000)
TARGET_LOAD_PERCENT = 60.0
TARGET_CYCLE_US = 150.0


def _measure(group: DriveGroup, cycles: int) -> tuple[np.ndarray, np.ndarray]:
    fb = group.start()
    q0 = fb.positions.copy()
    amplitude = np.array([0.5 if d.spec.joint.value == "insertion" else 0.05
                          for d in group.drives])
    cost, trip = [], []
    for k in range(cycles):
        t0 = time.perf_counter()
        fb = group.cycle(q0 + amplitude * np.sin(0.01 * k))
        trip.append(time.perf_counter() - t0)
        cost.append(group.last_cost_s)
    if fb.faults or group.faulted:
        raise BenchFault("; ".join(str(f) for f in group.faults) or "drive fault")
    return np.array(cost) * 1e6, np.array(trip) * 1e6


def _stats(values: np.ndarray) -> dict:
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def _codec_baseline(group: DriveGroup, repeats: int = 2000) -> dict:
    """One cycle's encode + decode: canopen PdoMap variables vs the group's struct."""
    drives = group.drives
    maps = [(d.node.rpdo[1], d.node.tpdo[1]) for d in drives]
    layouts = [d.tpdo for d in drives]
    if any(t is None for t in layouts):
        raise ValueError("the drives' TPDOs are not mapped: start the group first")
    tpdo_bytes = [t[1].pack(0x1237, 123456, 8) for t in layouts if t is not None]

    def with_canopen():
        for (rpdo, tpdo), data in zip(maps, tpdo_bytes, strict=True):
            rpdo[0].raw = 0x0F
            rpdo[1].raw = 123456
            bytes(rpdo.data)
            tpdo.data = bytearray(data)
            (tpdo[0].raw, tpdo[1].raw, tpdo[2].raw)

    def with_struct():
        for d, data in zip(drives, tpdo_bytes, strict=True):
            d.rpdo[1].pack(0x0F, 123456)
            d.tpdo[1].unpack(data)

    out = {}
    for name, fn in (("canopen_pdo_map", with_canopen), ("struct", with_struct)):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times) * 1e6)
    return out


class BenchFault(RuntimeError):
    """A drive fault stopped the measurement: its figures would not be a clean run's."""


# across processes the heartbeats are allowed 500 ms, as in the HIL tests: what is measured
# is the cycle's cost, and a stall of this machine's (tens of ms) is not the drives' fault
REMOTE_HEARTBEAT_TIMEOUT_MS = 500.0


def _cross_process(config: Config, cycles: int, transport: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The group's cycles against drives-sim in another process, over ``transport``:
    "remote" (python-can-remote, its server started here) or "udp_multicast"."""
    can = dataclasses.replace(config.can, heartbeat_timeout_ms=max(
        config.can.heartbeat_timeout_ms, REMOTE_HEARTBEAT_TIMEOUT_MS))
    with drives_sim(dataclasses.replace(config, can=can), transport) as pair:
        hil = load_config(pair.path)
        network = connect_network(open_bus(hil.bus))
        group = DriveGroup(network, list(hil.drives), hil.can, clock=time.monotonic)
        try:
            return _measure(group, cycles)
        finally:
            group.close()
            network.disconnect()


def run(config: Config, cycles: int = 2000, log=print) -> dict:
    log(f"  in process, virtual bus: {cycles} cycles ...")
    before = reference_us()
    with InProcessRig(list(config.drives), config.can, config.sim) as rig:
        cost_v, trip_v = _measure(rig.group, cycles)
        loads = {str(r): bus_load_percent(rig.group, r, config.can.heartbeat_period_ms,
                                          config.bus.bitrate) for r in RATES_HZ}
        codec = _codec_baseline(rig.group)
    after = reference_us()
    with InProcessRig(list(config.drives), config.can, config.sim, direct=True) as rig:
        cost_d, trip_d = _measure(rig.group, cycles)
    log(f"  across processes, python-can-remote on 127.0.0.1: {cycles // 2} cycles ...")
    cost_r, trip_r = _cross_process(config, cycles // 2, "remote")
    log(f"  across processes, udp_multicast on 127.0.0.1: {cycles // 2} cycles ...")
    cost_m, trip_m = _cross_process(config, cycles // 2, "udp_multicast")
    return {
        "drives": len(config.drives),
        "bitrate": config.bus.bitrate,
        "default_rate_hz": config.servo.rate_hz,
        "bus_load_percent": loads,
        "cycle_us": {"virtual": _stats(cost_v), "remote": _stats(cost_r),
                     "udp_multicast": _stats(cost_m), "direct": _stats(cost_d)},
        "round_trip_us": {"virtual": _stats(trip_v), "remote": _stats(trip_r),
                          "udp_multicast": _stats(trip_m), "direct": _stats(trip_d)},
        "reference_us": {"before": before, "after": after},
        "virtual_over_reference": float(np.median(cost_v)) / (0.5 * (before + after)),
        "codec_us": codec,
        "codec_speedup_vs_canopen": codec["canopen_pdo_map"] / codec["struct"],
    }


def print_table(r: dict) -> None:
    ok = lambda c: "ok" if c else "MISSED"  # noqa: E731
    print(f"\nCAN benchmark: {r['drives']} drives, {r['bitrate'] // 1000} kbit/s")
    print(f"\n{'bus load (worst-case stuffing)':<40}" + "".join(
        f"{k + ' Hz':>10}" for k in r["bus_load_percent"]))
    print(f"{'':<40}" + "".join(f"{v:9.1f}%" for v in r["bus_load_percent"].values()))
    print(f"\n{'per cycle [us]':<40}{'median':>10}{'p99':>10}")
    for where in ("virtual", "remote", "udp_multicast", "direct"):
        c, t = r["cycle_us"][where], r["round_trip_us"][where]
        print(f"{'controller cost, ' + where:<40}{c['median']:10.1f}{c['p99']:10.1f}")
        print(f"{'round trip incl. drives, ' + where:<40}{t['median']:10.1f}{t['p99']:10.1f}")
    ref = r["reference_us"]
    print(f"(direct: the simulation's synchronous bus, the drives' time inside the sends left "
          f"out)\nthis machine now: the reference work took {ref['before']:.1f} us before the "
          f"virtual bus's cycles and {ref['after']:.1f} us after;\ntheir median controller "
          f"cost is {r['virtual_over_reference']:.2f} times it")
    cd = r["codec_us"]
    print(f"\nencode + decode of one cycle's PDOs: canopen PdoMap {cd['canopen_pdo_map']:.1f} us, "
          f"struct {cd['struct']:.1f} us ({r['codec_speedup_vs_canopen']:.1f}x)")
    rate = r["default_rate_hz"]
    load = r["bus_load_percent"].get(str(int(rate)), float("nan"))
    med = r["cycle_us"]["virtual"]["median"]
    label = f"bus load <= 60 % at {rate:g} Hz"
    print(f"\n{'target':<48}{'measured':>10}  status")
    print(f"{label:<48}{load:>9.1f}%  {ok(load <= TARGET_LOAD_PERCENT)}")
    print(f"{'controller cost <= 150 us median, in process':<48}{med:>8.1f}us  "
          f"{ok(med <= TARGET_CYCLE_US)}")


def main(config: Config, as_json: bool) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench can: config {config.source}")
    try:
        result = run(config, log=log)
    except BenchFault as exc:
        logging.getLogger("endoservo.bench").error("a drive fault during the benchmark: %s",
                                                   exc)
        return EXIT_FAULT
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0
