import dataclasses
import math
import re
import struct
import time

import can
import numpy as np
import pytest

from drivers.can import DriveSetupError, FaultKind, SetpointRefused
from drivers.can.cia402 import State
from drivers.sim import direct as direct_bus


def _drain(bus, settle_s=0.05):
    frames, deadline = [], time.monotonic() + settle_s
    while True:
        msg = bus.recv(timeout=max(0.0, deadline - time.monotonic()))
        if msg is None:
            return frames
        frames.append((msg.arbitration_id, bytes(msg.data)))


def test_start_up_and_cyclic_frames_byte_for_byte(config, make_rig):
    rig = make_rig()
    tap = rig.tap()
    rig.group.start()
    frames = _drain(tap)
    n = 1  # left insertion
    # NMT pre-operational, then operational, per node
    assert (0x000, bytes([0x80, n])) in frames and (0x000, bytes([0x01, n])) in frames
    assert frames.index((0x000, bytes([0x80, n]))) < frames.index((0x000, bytes([0x01, n])))
    # SDO upload of the device type, and the drive's expedited 4-byte answer 0x00020192
    assert (0x600 + n, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])) in frames
    assert (0x580 + n, bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])) in frames
    # SDO download of the heartbeat time, 50 ms in 2 bytes, and its confirmation
    assert (0x600 + n, bytes([0x2B, 0x17, 0x10, 0x00, 50, 0, 0, 0])) in frames
    assert (0x580 + n, bytes([0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0])) in frames
    # RPDO1 mapping: controlword 0x6040:00/16, target position 0x607A:00/32
    assert (0x600 + n, bytes([0x23, 0x00, 0x16, 0x01, 0x10, 0x00, 0x40, 0x60])) in frames
    assert (0x600 + n, bytes([0x23, 0x00, 0x16, 0x02, 0x20, 0x00, 0x7A, 0x60])) in frames
    # mode of operation 8 written as one byte
    assert (0x600 + n, bytes([0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0])) in frames

    spec = rig.group.drives[0].spec
    target = 17.25
    fb = rig.group.cycle([target if i == 0 else fb_q for i, fb_q in
                          enumerate(rig.group._feedback(0, []).positions)])
    frames = _drain(tap)
    counts = spec.to_counts(target)
    rpdo = (0x200 + n, struct.pack("<Hi", 0x000F, counts))
    assert rpdo in frames
    assert (0x080, b"") in frames  # SYNC, no data
    assert frames.index(rpdo) < frames.index((0x080, b""))
    tpdo = [f for f in frames if f[0] == 0x180 + n]
    assert len(tpdo) == 1 and len(tpdo[0][1]) == 7
    statusword, position, mode = struct.unpack("<Hib", tpdo[0][1])
    assert statusword & 0x6F == 0x27 and mode == 8
    assert abs(fb.positions[0] - spec.to_joint(position)) < 1e-12


def test_heartbeat_boot_up_and_emcy_frames(config, make_rig):
    rig = make_rig()
    tap = rig.tap()
    fb = rig.group.start()
    for _ in range(30):  # 120 ms: two heartbeats of 50 ms
        fb = rig.group.cycle(fb.positions)
    frames = _drain(tap)
    assert frames.count((0x703, bytes([0x05]))) >= 2  # operational
    rig.bank.drive(3).inject_fault(0x2310)
    rig.group.cycle(fb.positions)
    frames = _drain(tap)
    assert (0x083, bytes([0x10, 0x23, 0x01, 0, 0, 0, 0, 0])) in frames
    # boot-up is sent when a drive starts
    tap2 = rig.tap()
    from drivers.sim.drive import SimulatedDrive
    from drivers.sim.motor import MotorParams

    SimulatedDrive(42, str(config.can.eds_path), MotorParams(), 0.004).attach(rig.sim_network)
    assert (0x72A, bytes([0x00])) in _drain(tap2)


def test_positions_follow_targets_through_the_drives(rig):
    fb = rig.group.start()
    start = fb.positions.copy()
    goal = start + np.array([3.0, 0.4, -0.2, -2.0, -0.3, 0.25])
    for k in range(1, 301):  # 1.2 s, a smooth ramp over the first second
        s = min(1.0, k / 250)
        s = s * s * (3 - 2 * s)
        fb = rig.group.cycle(start + s * (goal - start))
        assert not fb.faults, fb.faults
    np.testing.assert_allclose(fb.positions, goal, atol=2e-3)
    # the transmission behind the motors: backlash leaves the true insertion behind
    true = rig.bank.true_q("left")
    assert abs(true[0] - goal[0]) <= 0.5 + 1e-6 and abs(true[0] - goal[0]) > 0.3


def test_setpoint_beyond_a_joint_limit_is_refused_before_the_bus(rig):
    fb = rig.group.start()
    tap = rig.tap()
    bad = fb.positions.copy()
    bad[2] = 1.7  # bending limit is 1.6 rad
    with pytest.raises(SetpointRefused, match=r"node 3 \(left bending\): setpoint 1.7"):
        rig.group.cycle(bad)
    bad[2] = math.nan
    with pytest.raises(SetpointRefused):
        rig.group.cycle(bad)
    assert _drain(tap) == []  # nothing reached the bus
    assert not rig.group.faulted


def test_emcy_mid_motion_quick_stops_on_the_next_cycle(rig):
    fb = rig.group.start()
    start = fb.positions.copy()
    for k in range(50):
        target = start + np.array([0.01 * k, 0, 0, 0, 0.002 * k, 0])
        fb = rig.group.cycle(target)
    rig.bank.drive(5).inject_fault(0x7121)
    fb = rig.group.cycle(target)
    assert any(f.kind is FaultKind.EMCY and f.node_id == 5 and "0x7121 motor blocked" in
               f.detail for f in fb.faults)
    assert fb.faulted
    tap = rig.tap()
    fb = rig.group.cycle(target + 1.0 * np.array([1, 0, 0, 0, 0, 0]))
    sent = {cid: data for cid, data in _drain(tap) if 0x201 <= cid <= 0x206}
    assert len(sent) == 6 and all(struct.unpack("<Hi", d)[0] == 0x0002 for d in sent.values())
    # nothing moves until reset, whatever the targets say
    push = np.array([1.0, 0, 0, 0, 0, 0])
    for k in range(100):
        fb = rig.group.cycle(target + 0.01 * k * push)
    held = fb.positions.copy()
    for _ in range(20):
        fb = rig.group.cycle(target + 2.0 * push)
    np.testing.assert_array_equal(fb.positions, held)
    assert fb.states[4] is State.FAULT
    assert all(s is State.QUICK_STOP_ACTIVE for i, s in enumerate(fb.states) if i != 4)
    fb = rig.group.reset_faults()
    assert not fb.faulted and all(s is State.OPERATION_ENABLED for s in fb.states)
    fb = rig.group.cycle(fb.positions + np.array([0.05, 0, 0, 0, 0, 0]))
    assert not fb.faults


def test_heartbeat_lost_faults_within_three_periods(rig, config):
    fb = rig.group.start()
    for _ in range(20):
        fb = rig.group.cycle(fb.positions)
    rig.bank.drive(2).heartbeat_enabled = False
    stopped = fb.time_s
    for _ in range(100):
        fb = rig.group.cycle(fb.positions)
        if fb.faults:
            break
    (fault,) = [f for f in fb.faults if f.kind is FaultKind.HEARTBEAT_LOST]
    assert fault.node_id == 2
    assert fault.time_s - stopped <= 3 * config.can.heartbeat_period_ms / 1000.0


@pytest.mark.parametrize("probability, cycles", [(0.01, 1000), (0.10, 400)])
@pytest.mark.parametrize("direct", [True, False], ids=["direct bus", "virtual bus"])
def test_dropped_tpdos_are_counted(config, make_rig, probability, cycles, direct):
    # a missing TPDO costs the feedback timeout: keep it short so the test stays quick
    can_settings = dataclasses.replace(config.can, feedback_timeout_ms=4.0,
                                       max_missed_feedback=1000)
    rig = make_rig(can=can_settings, drop_tpdo_probability=probability, seed=3,
                   direct=direct)
    fb = rig.group.start()
    dropped_at_start = sum(d.dropped_tpdos for d in rig.bank.drives)
    missed_at_start = rig.group.missed_feedback
    for _ in range(cycles):
        fb = rig.group.cycle(fb.positions)
    dropped = sum(d.dropped_tpdos for d in rig.bank.drives) - dropped_at_start
    missed = rig.group.missed_feedback - missed_at_start
    assert dropped > 0.5 * probability * 6 * cycles
    if direct:
        # the drives answer inside the send: every lost TPDO counted, and nothing else
        assert missed == dropped
    else:
        # on the threaded bus a TPDO later than the (short) timeout counts as well: at
        # most 2 % of them on a quiet machine, more when other processes load both cores
        assert dropped <= missed <= dropped + 0.02 * 6 * cycles
    assert not fb.faulted  # no run of 1000 misses: nothing to fault on


def test_consecutive_missing_tpdos_fault_after_the_configured_run(make_rig, config):
    can_settings = dataclasses.replace(config.can, max_missed_feedback=3)
    rig = make_rig(can=can_settings)
    fb = rig.group.start()
    rig.bank.drive(6).drop_tpdo_probability = 1.0
    cycles = 0
    while not fb.faults and cycles < 10:
        fb = rig.group.cycle(fb.positions)
        cycles += 1
    assert cycles == 3
    (fault,) = [f for f in fb.faults if f.kind is FaultKind.FEEDBACK_MISSING]
    assert fault.node_id == 6 and "3 cycles in a row" in fault.detail


@pytest.mark.parametrize("error_id, kind", [(0x080, FaultKind.BUS_ERROR),
                                            (0x040, FaultKind.BUS_OFF)])
def test_error_frames_and_bus_off_fault(rig, error_id, kind):
    fb = rig.group.start()
    tap = rig.tap()
    tap.send(can.Message(arbitration_id=error_id, is_error_frame=True, is_extended_id=False,
                         data=bytes(8)))
    time.sleep(0.02)
    fb = rig.group.cycle(fb.positions)
    assert [f.kind for f in fb.faults] == [kind] and fb.faulted
    assert rig.group.watcher.error_frames == 1


def test_refused_csp_is_a_clear_error_and_nothing_is_enabled(rig):
    rig.bank.drive(4).refused_modes.add(8)
    with pytest.raises(DriveSetupError, match=r"node 4 \(right insertion\): refused mode 8 "
                                              r"\(cyclic synchronous position\): object 0x6061"):
        rig.group.start()
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)


def test_a_node_that_does_not_answer(config, make_rig):
    specs = list(config.drives)
    specs[5] = dataclasses.replace(specs[5], node_id=9)  # configured id, no such drive
    rig = make_rig(specs=specs, sim_specs=list(config.drives)[:5])
    t0 = time.monotonic()
    with pytest.raises(DriveSetupError, match=r"node 9 \(right bending\): no answer to SDO "
                                              r"read of 0x1000 \(Device type\) within 0.5 s"):
        rig.group.start()
    assert time.monotonic() - t0 < 5
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)


def test_an_eds_without_a_mapped_object(config, make_rig, tmp_path):
    text = config.can.eds_path.read_text()
    eds = tmp_path / "no_target.eds"
    eds.write_text(text[:text.index("[607A]")] + text[text.index("[6085]"):])
    rig = make_rig(client_can=dataclasses.replace(config.can, eds_path=eds))
    with pytest.raises(DriveSetupError, match=r"node 1 \(left insertion\): object 0x607A is "
                                              r"missing from the object dictionary .*no_target"):
        rig.group.start()
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)


def test_close_quick_stops_and_disables(rig):
    fb = rig.group.start()
    for _ in range(40):
        fb = rig.group.cycle(fb.positions + np.array([0.004, 0, 0, 0, 0, 0]))
    rig.group.close()
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)
    assert all(abs(d.motor.velocity) < 1.0 for d in rig.bank.drives)
    deadline = time.monotonic() + 1.0  # the NMT command is processed on the drives' thread
    while time.monotonic() < deadline and any(d.node.nmt.state != "PRE-OPERATIONAL"
                                              for d in rig.bank.drives):
        time.sleep(0.01)
    assert all(d.node.nmt.state == "PRE-OPERATIONAL" for d in rig.bank.drives)


def test_context_manager_stops_the_drives_on_an_exception(rig):
    with pytest.raises(RuntimeError, match="boom"), rig.group as group:
        fb = group.start()
        group.cycle(fb.positions)
        raise RuntimeError("boom")
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)


def test_candump_log_records_both_directions_and_replays(rig, tmp_path):
    from drivers.can.bus import BusConfig, CanLog

    path = tmp_path / "traffic.log"
    fb = rig.group.start()
    with CanLog(BusConfig("virtual", rig.channel), path):
        for _ in range(25):
            fb = rig.group.cycle(fb.positions)
        time.sleep(0.1)
    lines = path.read_text().splitlines()
    assert all(line.startswith("(") and f" {rig.channel} " in line for line in lines)
    frames = list(can.LogReader(str(path)))
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x080) == 25  # SYNC from the controller
    assert ids.count(0x181) == 25 and ids.count(0x201) == 25  # TPDO from a drive, RPDO to it
    assert " 080#" in "\n".join(lines)


def _bring_to(rig, state):
    """Every drive into ``state`` through the bus: the client's route, or an injected
    fault, or a quick stop out of OPERATION ENABLED."""
    from drivers.can.cia402 import path_to

    group = rig.group
    fb = group.send_controlwords([0] * 6)
    if state is State.FAULT:
        for d in rig.bank.drives:
            d.inject_fault()
        for _ in range(50):
            fb = group.send_controlwords([0] * 6)
        group.faulted = False
        return fb
    via = State.OPERATION_ENABLED if state is State.QUICK_STOP_ACTIVE else state
    for _ in range(6):
        if all(s is via for s in fb.states):
            break
        hops = [path_to(s, via) for s in fb.states]
        fb = group.send_controlwords([h[0][1] if h else 0x0F if via is
                                      State.OPERATION_ENABLED else 0 for h in hops])
    if state is State.QUICK_STOP_ACTIVE:
        fb = group.send_controlwords([0x02] * 6)
    return fb


@pytest.mark.parametrize("src, dst", sorted(
    {(s, d) for (s, _), (d, _) in __import__("drivers.can.cia402", fromlist=["x"])
     .TRANSITIONS.items()}, key=str))
def test_every_transition_pair_over_the_bus(rig, src, dst):
    from drivers.can.cia402 import controlword_for

    rig.group.start()
    fb = _bring_to(rig, src)
    assert all(s is src for s in fb.states), fb.states
    cw = controlword_for(src, dst)
    fb = rig.group.send_controlwords([cw] * 6)
    assert all(s is dst for s in fb.states), (src, dst, fb.states)


def test_lockstep_runs_are_deterministic_per_seed(config, make_rig):
    # on the synchronous bus: over python-can's threaded one a TPDO that a busy machine
    # delivers after the 20 ms feedback timeout is, rightly, a missed one, and the runs part
    runs = []
    for _ in range(2):
        rig = make_rig(seed=11, drop_tpdo_probability=0.05, direct=True)
        fb = rig.group.start()
        q0 = fb.positions.copy()
        trace = []
        for k in range(300):
            fb = rig.group.cycle(q0 + np.array([2.0, 0.3, 0.4, -2.0, -0.3, -0.4])
                                 * math.sin(0.02 * k))
            trace.append(np.concatenate([fb.positions, fb.fresh, rig.bank.true_q("left"),
                                         rig.bank.true_q("right")]))
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


class _Recorder(can.Listener):
    def __init__(self, ids: list[int]) -> None:
        self.ids = ids

    def on_message_received(self, msg: can.Message) -> None:
        self.ids.append(msg.arbitration_id)


def test_the_direct_bus_runs_the_same_frames_as_the_virtual_bus(config, make_rig,
                                                                no_gc_pauses, host_stalls):
    """The sim's synchronous bus: same start-up, same cycles, same drops, same results.

    The virtual bus delivers on python-can's threads: a cycle the whole machine stalled
    through (`HostStalls`) may see a TPDO after the 20 ms timeout, and only such a cycle
    may differ, in its feedback, from the synchronous run."""
    runs, frames, times = [], [], []
    for direct in (False, True):
        rig = make_rig(seed=5, drop_tpdo_probability=0.05, direct=direct)
        seen: list[int] = []
        rig.listen(_Recorder(seen))
        fb = rig.group.start()
        q0 = fb.positions.copy()
        trace, spans = [], []
        for k in range(200):
            t0 = time.monotonic()
            fb = rig.group.cycle(q0 + np.array([1.0, 0.2, -0.3, 1.5, 0.1, 0.2])
                                 * math.sin(0.03 * k))
            spans.append((t0, time.monotonic()))
            assert not fb.faults, fb.faults
            trace.append(np.concatenate([fb.positions, fb.fresh, rig.bank.true_q("left")]))
        runs.append(np.array(trace))
        frames.append(seen)
        times.append(spans)
    host_stalls.stop()
    differ = np.nonzero(np.any(runs[0] != runs[1], axis=1))[0]
    unexplained = [int(k) for k in differ
                   if not host_stalls.during(times[0][k][0] - 0.1, times[0][k][1])]
    assert not unexplained, (unexplained, host_stalls.intervals)
    assert len(differ) <= 10, differ
    # the plant never depends on the feedback here: its true joints are the same, but for
    # the stalled cycles, where they were read before the stalled drives had stepped
    calm = np.setdiff1d(np.arange(len(runs[0])), differ)
    np.testing.assert_array_equal(runs[0][calm, -3:], runs[1][calm, -3:])
    tpdos = [sorted(i for i in f if 0x180 <= i < 0x200) for f in frames]
    assert len(tpdos[0]) > 6 * 150 and tpdos[0] == tpdos[1]
    with pytest.raises(RuntimeError, match="virtual bus"):
        rig.tap()


def test_emcy_over_the_direct_bus_quick_stops(config, make_rig):
    rig = make_rig(direct=True)
    fb = rig.group.start()
    rig.bank.drive(2).inject_fault(0x7121)
    fb = rig.group.cycle(fb.positions)  # answered within the send: faulted on this cycle
    assert any(f.kind is FaultKind.EMCY and f.node_id == 2 for f in fb.faults)
    assert fb.faulted and fb.states[1] is State.FAULT


def test_the_client_cost_leaves_out_what_the_drives_do_inside_a_direct_send(config,
                                                                           make_rig):
    """On the direct bus the drives answer within the client's SYNC; their time is theirs:
    each drive here takes 5 ms a step, and the cycle's cost stays below the 30 ms they took
    (and at or above the feedback's decoding, which happens meanwhile)."""
    rig = make_rig(direct=True)
    fb = rig.group.start()
    for d in rig.bank.drives:
        d.on_stepped = lambda follow=d.on_stepped: (time.sleep(0.005), follow())
    peer0 = rig.network.bus.peer_s
    t0 = time.perf_counter()
    fb = rig.group.cycle(fb.positions)
    wall = time.perf_counter() - t0
    assert fb.fresh.all()
    assert rig.network.bus.peer_s - peer0 >= 0.030 and wall >= 0.030
    assert 0.0 < rig.group.last_cost_s < 0.030
    assert rig.group.last_cost_s >= rig.group._decode_s > 0.0


def test_a_node_that_is_not_a_402_drive(config, make_rig, tmp_path):
    eds = tmp_path / "io_module.eds"
    eds.write_text(config.can.eds_path.read_text().replace(
        "DefaultValue=0x00020192", "DefaultValue=0x00000191"))
    rig = make_rig(can=dataclasses.replace(config.can, eds_path=eds),
                   client_can=config.can)
    with pytest.raises(DriveSetupError, match=r"node 1 \(left insertion\): object 0x1000 "
                                              r"\(device type\) = 0x00000191: not a CiA 402 "
                                              r"drive \(wrong node id\?\)"):
        rig.group.start()


def test_a_drive_that_dies_mid_run_faults_the_group(rig):
    fb = rig.group.start()
    for _ in range(10):
        fb = rig.group.cycle(fb.positions)
    rig.bank.drive(4).silence()
    kinds = set()
    for _ in range(60):
        fb = rig.group.cycle(fb.positions)
        kinds |= {(f.kind, f.node_id) for f in fb.faults}
    assert (FaultKind.FEEDBACK_MISSING, 4) in kinds and (FaultKind.HEARTBEAT_LOST, 4) in kinds
    assert fb.faulted and all(s is State.QUICK_STOP_ACTIVE for i, s in enumerate(fb.states)
                              if i != 3)


class _Frames(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)


def test_a_recording_listener_sees_every_frame_of_either_side_on_either_bus(make_rig):
    """`record`: both directions, as sent, in order, on the direct bus (a monitor of the
    channel: a copy per frame made only for a plain listener) as on the virtual one."""
    for direct in (True, False):
        rig = make_rig(seed=2, direct=direct)
        log = _Frames()
        rig.record(log)
        fb = rig.group.start()
        for _ in range(20):
            fb = rig.group.cycle(fb.positions)
        rig.close()
        if not direct:
            time.sleep(0.2)  # the notifier thread delivers what is in flight
        ids = [f.arbitration_id for f in log.frames]
        syncs = ids.count(0x80)
        assert syncs >= 20 and ids.count(0x201) >= 20 and ids.count(0x181) >= 20
        first_sync = ids.index(0x80, ids.index(0x201))
        assert 0x181 in ids[first_sync:first_sync + 8]  # the TPDOs answer the SYNC after it
        assert all(f.channel == rig.channel for f in log.frames)
        rpdo = next(f for f in reversed(log.frames) if f.arbitration_id == 0x201)
        assert len(rpdo.data) == 6 and rpdo.dlc == 6  # controlword + target: its own bytes
        if direct:
            assert not direct_bus._monitors[rig.channel]  # closing the rig removed it


def test_the_direct_bus_copy_of_a_frame_has_every_field_of_a_message():
    """Made field by field: a field python-can adds to `can.Message` must be copied too."""
    sent = can.Message(timestamp=2.5, arbitration_id=0x1ABCDE, is_extended_id=True, dlc=3,
                       data=bytes([1, 2, 3]), is_rx=False, channel="sender")
    copy = direct_bus.copy_frame(sent, "bus0")
    fields = [s for s in can.Message.__slots__ if s != "__weakref__"]
    assert all(hasattr(copy, s) for s in fields)
    for s in fields:
        if s not in ("channel", "is_rx", "data"):
            assert getattr(copy, s) == getattr(sent, s), s
    assert copy.channel == "bus0" and copy.is_rx and copy.data == sent.data
    assert copy.data is not sent.data
    assert copy.equals(can.Message(timestamp=2.5, arbitration_id=0x1ABCDE, dlc=3,
                                   data=bytes([1, 2, 3]), channel="bus0"))


def test_the_direct_bus_gives_each_kind_of_receiver_what_it_may_keep(caplog):
    """canopen's subscribers get their own data and a failing one is logged, not raised into
    the sender; a plain listener gets its own received copy, a reader the sent frame
    itself; a frame sent while its receiver is busy comes right after, as it was sent."""
    import canopen

    channel = "endoservo-test-receivers"
    sender = direct_bus.DirectBus(channel)
    network = canopen.Network(direct_bus.DirectBus(channel))
    network.bus.listen(network.listeners)
    kept, read, plain = [], [], _Frames()

    class Reader:
        def frame(self, msg, ch):
            read.append((msg, ch))

    network.listeners += [plain, Reader()]
    network.subscribe(0x181, lambda cid, data, ts: kept.append(data))

    def fails(cid, data, ts):
        raise ValueError("broken subscriber")

    network.subscribe(0x182, fails)

    def answers(cid, data, ts):  # a reply reaches this bus while it delivers 0x183
        reply.data = bytearray([7])
        sender.send(reply)
        reply.data[0] = 8  # and its sender changes it right after

    reply = can.Message(arbitration_id=0x181, data=b"", is_extended_id=False)
    network.subscribe(0x183, answers)
    try:
        msg = can.Message(arbitration_id=0x181, data=bytearray([1, 2]), is_extended_id=False)
        sender.send(msg)
        msg.data[0] = 9
        with caplog.at_level("ERROR"):
            sender.send(can.Message(arbitration_id=0x182, data=b"\x00", is_extended_id=False))
        sender.send(can.Message(arbitration_id=0x183, data=b"", is_extended_id=False))
    finally:
        network.bus.shutdown()
        sender.shutdown()
    assert kept[0] == bytearray([1, 2]) and kept[1] == bytearray([7])  # copies, not the sent
    assert "broken subscriber" in caplog.text and "0x182" in caplog.text
    assert [m.arbitration_id for m in plain.frames] == [0x181, 0x182, 0x183, 0x181]
    assert all(m.is_rx and m.channel == channel for m in plain.frames)
    assert read[0][0] is msg and read[0][1] == channel
    assert sender._peers == () and not direct_bus._channels[channel]


def test_a_udp_multicast_bus_stays_on_the_loopback():
    import socket

    import can

    from drivers.can.bus import BusConfig, open_bus

    config = BusConfig("udp_multicast", "239.74.163.2", options=(("port", 43197),))
    a, b = open_bus(config), open_bus(config)
    try:
        for bus in (a, b):  # sends on 127.0.0.1, as python-can alone would not
            sock = bus._multicast._socket
            assert socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                                    4)) == "127.0.0.1"
        a.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181 and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_udp_multicast_bus_does_not_hear_its_own_frames_as_a_can_controller_would_not():
    import can

    from drivers.can.bus import BusConfig, open_bus

    config = BusConfig("udp_multicast", "239.74.163.2", options=(("port", 43198),))
    a, b = open_bus(config), open_bus(config)
    try:
        for k in range(3):
            a.send(can.Message(arbitration_id=0x200 + k, data=bytes([k]), is_extended_id=False))
        b.send(can.Message(arbitration_id=0x181, data=b"\x07", is_extended_id=False))
        heard_by_a = [a.recv(0.3) for _ in range(2)]
        heard_by_b = [b.recv(0.3) for _ in range(4)]
        # a hears b's frame and nothing of its own; b hears a's three and not its own
        assert [m.arbitration_id for m in heard_by_a if m is not None] == [0x181]
        assert [m.arbitration_id for m in heard_by_b if m is not None] == [0x200, 0x201, 0x202]
        assert a.own_echoes.dropped == 3 and b.own_echoes.dropped == 1
    finally:
        a.shutdown()
        b.shutdown()


def test_a_split_cycle_collects_the_same_feedback_after_the_callers_wait(make_rig, config):
    # the real-time loop's way: send, sleep to the next deadline, collect
    rig = make_rig(direct=False)  # the threaded virtual bus: the answers come meanwhile
    fb = rig.group.start()
    for _ in range(20):
        rig.group.send(fb.positions + 0.01)
        sent = time.perf_counter()  # the SYNC went before this
        assert rig.group.pending
        time.sleep(config.can.period_s)
        t0 = time.perf_counter()
        fb = rig.group.collect()
        assert not rig.group.pending and fb.fresh.all() and not fb.faults
        assert 0 < rig.group.round_trip_s < config.can.period_s + 0.05
        # it had come during the caller's wait, so collect had nothing to wait for: the last
        # answer came before collect began (a bound on collect's own time would only
        # measure how loaded the machine is: 2.5 ms was seen against 2 on a clean clone)
        assert sent + rig.group.round_trip_s < t0
    # a drive that stays silent: the wait ends at the feedback timeout counted from the SYNC,
    # the caller's own wait included
    rig.bank.drive(6).drop_tpdo_probability = 1.0
    rig.group.send(fb.positions)
    time.sleep(0.010)
    t0 = time.perf_counter()
    fb = rig.group.collect()
    waited = time.perf_counter() - t0
    timeout = config.can.feedback_timeout_ms / 1000.0
    assert not fb.fresh[-1] and fb.fresh[:-1].all() and math.isnan(rig.group.round_trip_s)
    assert timeout - 0.010 - 0.003 < waited < timeout - 0.010 + 0.010
    # and a SYNC left uncollected is collected (supervised) before the next one is sent
    rig.group.send(fb.positions)
    missed = rig.group.missed_feedback
    rig.group.send(fb.positions)
    assert rig.group.missed_feedback == missed + 1
    rig.group.collect()


@pytest.mark.parametrize("index, sub, kept, said", [
    (0x1A00, 2, 0x60620020, "entry 2 is 0x60620020, written 0x60640020"),  # its own object
    (0x1A00, 0, 2, "2 objects mapped, written 3"),  # a shorter, fixed mapping
    (0x1800, 2, 0xFE, "transmission type 254, written 1"),  # event-driven, not on SYNC
    (0x1400, 1, 0x80000205, "COB-ID 0x80000205")])  # left invalid
def test_a_drive_that_keeps_its_own_pdo_mapping_is_refused(rig, index, sub, kept, said):
    """The mapping is read back after it is written: a drive that takes the writes and
    keeps its own would be misread every cycle."""
    node = rig.bank.drive(5).node
    node.add_read_callback(lambda **asked: kept if (asked["index"], asked["subindex"]) ==
                           (index, sub) else None)
    with pytest.raises(DriveSetupError, match=rf"node 5 \(right roll\): PDO .* read back: "
                                              rf"{re.escape(said)}"):
        rig.group.start()
    assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.bank.drives)


def test_drives_sim_beats_on_the_wall_clock_without_syncs(rig):
    """Across processes the simulated drives beat as real ones do, on their own clock: no
    SYNC for 0.5 s, and each drive still beats every 50 ms (0x1017)."""
    rig.group.start()
    tap = rig.tap()
    rig.bank.beat_on_the_wall_clock()
    try:
        t_end = time.monotonic() + 0.5
        beats: dict[int, list[float]] = {}
        while (left := t_end - time.monotonic()) > 0:
            msg = tap.recv(left)
            if msg is not None and 0x701 <= msg.arbitration_id <= 0x77F:
                beats.setdefault(msg.arbitration_id - 0x700, []).append(msg.timestamp)
    finally:
        rig.bank.stop_beating()
    assert set(beats) == {d.id for d in rig.bank.drives}
    for times in beats.values():
        assert 8 <= len(times) <= 12, times  # 0.5 s at 50 ms
        assert max(np.diff(times)) < 0.1
