"""A CiA 402 drive's start-up over SDO: what `DriveGroup.start` does to each node before
the group is enabled. Every refusal is a `DriveSetupError` naming the node and the object."""

from __future__ import annotations

import configparser
import struct
from pathlib import Path

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from . import cia402
from .cia402 import MODE_CSP
from .config import CanSettings, DriveSpec
from .errors import DriveSetupError

__all__ = ["RPDO_OBJECTS", "TPDO_OBJECTS", "check_mapping", "configure", "eds_problem",
           "load_od", "map_pdo", "sdo"]

RPDO_OBJECTS = (0x6040, 0x607A)  # controlword, target position
TPDO_OBJECTS = (0x6041, 0x6064, 0x6061)  # statusword, position actual, mode display
_REQUIRED = (0x1000, 0x1017, 0x1400, 0x1600, 0x1800, 0x1A00, 0x6060, 0x6502) + RPDO_OBJECTS \
    + TPDO_OBJECTS
_FORMATS = {8: "bB", 16: "hH", 32: "iI"}


def configure(network: canopen.Network, d, settings: CanSettings, on_tpdo) -> None:
    """One drive ``d`` checked and set up for CSP, by SDO, in NMT PRE-OPERATIONAL: its object
    dictionary, device type and modes, heartbeat, following-error window, RPDO1 and TPDO1
    (``on_tpdo(cob_id, data, timestamp)`` gets the TPDO), mode 8 read back."""
    od, label = d.node.object_dictionary, d.spec.label
    for index in _REQUIRED:
        if index not in od:
            raise DriveSetupError(f"{label}: object 0x{index:04X} is missing from the "
                                  f"object dictionary {settings.eds_path}")
    for index in RPDO_OBJECTS + TPDO_OBJECTS:
        if not od[index].pdo_mappable:
            raise DriveSetupError(f"{label}: object 0x{index:04X} ({od[index].name}) is "
                                  f"not PDO-mappable in {settings.eds_path}")
    device_type = sdo(d, settings, 0x1000)
    if device_type & 0xFFFF != 402:
        raise DriveSetupError(f"{label}: object 0x1000 (device type) = 0x{device_type:08X}"
                              ": not a CiA 402 drive (wrong node id?)")
    if not sdo(d, settings, 0x6502) & cia402.SUPPORTS_CSP_BIT:
        raise DriveSetupError(f"{label}: object 0x6502 (supported drive modes) lacks "
                              "cyclic synchronous position")
    sdo(d, settings, 0x1017, settings.heartbeat_period_ms)
    window = d.spec.following_error_window_counts
    if window is not None:
        for index, value in ((0x6065, window), (0x6066, d.spec.following_error_timeout_ms)):
            if index not in od:
                raise DriveSetupError(f"{label}: object 0x{index:04X} is missing from the "
                                      f"object dictionary {settings.eds_path}")
            sdo(d, settings, index, value)
    if d.node.nmt.state != "PRE-OPERATIONAL":
        raise DriveSetupError(f"{label}: PDOs are configured in NMT PRE-OPERATIONAL, the "
                              f"node is {d.node.nmt.state}")
    d.rpdo = map_pdo(network, d, d.node.rpdo[1], 0x200, RPDO_OBJECTS)
    check_mapping(d, settings, 0x1400, 0x1600, d.rpdo[0], RPDO_OBJECTS)
    d.rpdo_message = can.Message(arbitration_id=d.rpdo[0], is_extended_id=False,
                                 data=bytes(d.rpdo[1].size))
    d.tpdo = map_pdo(network, d, d.node.tpdo[1], 0x180, TPDO_OBJECTS)
    check_mapping(d, settings, 0x1800, 0x1A00, d.tpdo[0], TPDO_OBJECTS)
    network.subscribe(d.tpdo[0], on_tpdo)
    sdo(d, settings, 0x6060, MODE_CSP)
    shown = sdo(d, settings, 0x6061)
    if shown != MODE_CSP:
        raise DriveSetupError(f"{label}: refused mode {MODE_CSP} (cyclic synchronous "
                              f"position): object 0x6061 (mode display) = {shown}")

def map_pdo(network: canopen.Network, d, pdo, base: int, objects) -> tuple[int, struct.Struct]:
    """``pdo`` mapped to ``objects``, synchronous, saved; its precompiled decoder."""
    pdo.clear()
    fmt = "<"
    for index in objects:
        var = pdo.add_variable(index)
        signed = var.od.data_type in (canopen.objectdictionary.INTEGER8,
                                      canopen.objectdictionary.INTEGER16,
                                      canopen.objectdictionary.INTEGER32)
        fmt += _FORMATS[var.length][0 if signed else 1]
    pdo.cob_id = base + d.spec.node_id
    pdo.trans_type = 1  # synchronous, every SYNC
    pdo.enabled = True
    try:
        pdo.save()
    except SdoCommunicationError as exc:
        raise DriveSetupError(f"{d.spec.label}: no answer while writing the PDO mapping "
                              f"0x{pdo.map_array.od.index:04X}: {exc}") from None
    except SdoAbortedError as exc:
        raise DriveSetupError(f"{d.spec.label}: PDO mapping 0x{pdo.map_array.od.index:04X} "
                              f"refused: {exc}") from None
    # our own decoder replaces canopen's per-variable one on the cyclic path
    network.unsubscribe(pdo.cob_id, pdo.on_message)
    return pdo.cob_id, struct.Struct(fmt)

def check_mapping(d, settings: CanSettings, comm: int, mapping: int, cob_id: int,
                  objects) -> None:
    """Read the PDO's communication and mapping parameters back from the drive and check
    they are what was written: its COB-ID valid and ours, synchronous on every SYNC, the
    objects in order with their lengths. A drive with a fixed or partial mapping, or one
    that takes the writes and keeps its own, is refused here, not misread every cycle."""
    label, od = d.spec.label, d.node.object_dictionary

    def fail(what: str) -> None:
        raise DriveSetupError(f"{label}: PDO 0x{comm:04X}/0x{mapping:04X} read back: {what}")

    cob = sdo(d, settings, comm, subindex=1)
    if cob & 0x80000000 or cob & 0x7FF != cob_id:
        fail(f"COB-ID 0x{cob:08X}, written 0x{cob_id:03X} (valid)")
    if (kind := sdo(d, settings, comm, subindex=2)) != 1:
        fail(f"transmission type {kind}, written 1 (every SYNC)")
    if (count := sdo(d, settings, mapping, subindex=0)) != len(objects):
        fail(f"{count} objects mapped, written {len(objects)}")
    for k, index in enumerate(objects, start=1):
        entry = sdo(d, settings, mapping, subindex=k)
        bits = len(od[index])  # the object's size in bits, as the EDS gives it
        if entry >> 16 != index or (entry >> 8) & 0xFF != 0 or entry & 0xFF != bits:
            fail(f"entry {k} is 0x{entry:08X}, written 0x{index:04X}00{bits:02X}")


def sdo(d, settings: CanSettings, index: int, value: int | None = None,
        subindex: int | None = None) -> int:
    """SDO read (value None) or write of a variable, or of one ``subindex`` of a record,
    with the node and object named."""
    name = d.node.object_dictionary[index].name
    if subindex is not None:
        name += f" sub {subindex}"
    op = "read" if value is None else "write"
    try:
        var = d.node.sdo[index] if subindex is None else d.node.sdo[index][subindex]
        if value is None:
            return var.raw
        var.raw = value
        return value
    except SdoCommunicationError:
        raise DriveSetupError(
            f"{d.spec.label}: no answer to SDO {op} of 0x{index:04X} ({name}) within "
            f"{settings.sdo_timeout_s:g} s") from None
    except SdoAbortedError as exc:
        raise DriveSetupError(f"{d.spec.label}: SDO {op} of 0x{index:04X} ({name}) "
                              f"refused: {exc}") from None


# what canopen's EDS import raises on a file that is not one (configparser.Error on text
# that is not INI, UnicodeDecodeError on binary)
_EDS_ERRORS = (OSError, ValueError, KeyError, configparser.Error)


def load_od(settings: CanSettings, spec: DriveSpec):
    try:
        return canopen.import_od(str(settings.eds_path), spec.node_id)
    except _EDS_ERRORS as exc:
        raise DriveSetupError(f"{spec.label}: cannot read the EDS {settings.eds_path}: "
                              f"{_one_line(exc)}") from None


def eds_problem(path: Path) -> str | None:
    """Why the file at ``path`` is not an EDS the drives can be set up from (not a file, not
    an EDS, an object the start-up needs missing), or None."""
    if not path.is_file():
        return "no such file" if not path.exists() else "not a regular file"
    try:
        od = canopen.import_od(str(path), 1)
    except _EDS_ERRORS as exc:
        return f"not an EDS: {_one_line(exc)}"
    missing = [f"0x{i:04X}" for i in _REQUIRED if i not in od]
    if missing:
        return f"objects {', '.join(missing)} missing (a CiA 402 drive in CSP needs them)"
    return None


def _one_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"
