import json
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.teleop.udp import UdpTeleop

BOX = {"left": (np.array([-30.0, -30.0, 10.0]), np.array([30.0, 30.0, 70.0]))}


@pytest.fixture
def teleop():
    t = UdpTeleop(BOX, "127.0.0.1", 0)
    yield t
    t.close()


def _send(teleop, *payloads):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in payloads:
            s.sendto(p if isinstance(p, bytes) else json.dumps(p).encode(), teleop.address)
    time.sleep(0.05)


def _msg(seq, tip=(1.0, 2.0, 40.0), **extra):
    m = {"seq": seq, "time": 0.1 * seq, "instrument": "left", "tip_mm": list(tip),
         "enable": True}
    m.update(extra)
    return m


def test_a_valid_stream_is_taken(teleop):
    _send(teleop, _msg(1), _msg(2, (2.0, 2.0, 41.0)))
    sample = teleop.poll(5.0)["left"]
    np.testing.assert_allclose(sample.tip_mm, [2.0, 2.0, 41.0])
    assert sample.enable and sample.time_s == 5.0  # stamped with the controller's clock
    assert teleop.counters["accepted"] == 2


def test_bad_packets_are_dropped_and_counted_never_raised(teleop):
    _send(teleop, _msg(5),
          b"\xff\xfe not json", b"[1, 2, 3]", json.dumps({"seq": 6}).encode(),
          _msg(7, (float("nan"), 0.0, 40.0)) | {},
          json.dumps(_msg(8)).replace("1.0", "Infinity").encode(),
          _msg(4),  # out of order
          _msg(9, instrument="elbow"),
          _msg(10, tip=(1.0, 2.0)),
          {"seq": 11, "instrument": "left", "tip_mm": [1, 2, 40], "enable": "yes"})
    sample = teleop.poll(1.0)["left"]
    np.testing.assert_allclose(sample.tip_mm, [1.0, 2.0, 40.0])  # the one good packet
    c = teleop.counters
    assert c["accepted"] == 1 and c["out_of_order"] == 1 and c["unknown_instrument"] == 1
    assert c["non_finite"] == 2 and c["malformed"] == 5


def test_out_of_workspace_is_clamped(teleop):
    _send(teleop, _msg(1, (100.0, -100.0, 5.0)))
    np.testing.assert_allclose(teleop.poll(0.0)["left"].tip_mm, [30.0, -30.0, 10.0])
    assert teleop.counters["clamped"] == 1


def test_velocity_commands_move_the_last_target(teleop):
    _send(teleop, _msg(1))
    teleop.poll(1.0)
    _send(teleop, {"seq": 2, "instrument": "left", "tip_velocity_mm_s": [2.0, 0.0, 0.0],
                   "enable": True})
    np.testing.assert_allclose(teleop.poll(1.5)["left"].tip_mm, [2.0, 2.0, 40.0])


def test_a_flood_is_cut_and_counted(teleop):
    _send(teleop, *[_msg(k) for k in range(1, 400)])
    teleop.poll(0.0)
    assert teleop.counters["accepted"] == teleop.max_per_poll
    # the rest that reached the socket is dropped as a flood (the kernel may drop more
    # before that when its buffer fills: UDP)
    assert 100 <= teleop.counters["flood"] <= 399 - teleop.max_per_poll
    assert teleop.poll(0.1)["left"] is not None  # and the source keeps working


def test_binding_beyond_loopback_needs_the_key():
    with pytest.raises(ValueError, match="not a loopback address"):
        UdpTeleop(BOX, "0.0.0.0", 0)


def test_deep_nesting_and_huge_numbers_are_malformed_not_a_crash(teleop):
    huge = '{"seq": 1, "instrument": "left", "enable": true, "tip_mm": [1' + "0" * 400 + \
        ", 0, 0]}"
    _send(teleop, b"[" * 2000, huge.encode(), _msg(2))
    sample = teleop.poll(1.0)["left"]
    np.testing.assert_allclose(sample.tip_mm, [1.0, 2.0, 40.0])
    assert teleop.counters["malformed"] == 2 and teleop.counters["accepted"] == 1
    assert teleop.counters["rejected_by_error"] == 0


# -- whatever a sender sends: dropped and counted by a check, or taken; never raised ------

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["seq", "time", "instrument", "tip_mm", "tip_velocity_mm_s",
                         "enable", "x"]), inner, max_size=6),
    max_leaves=20)
_fields = st.fixed_dictionaries(
    {}, optional={"seq": st.integers() | _json, "instrument": st.sampled_from(["left", "x"]) |
                  _json, "enable": st.booleans() | _json,
                  "tip_mm": st.lists(st.floats() | st.integers(), max_size=4) | _json,
                  "tip_velocity_mm_s": st.lists(st.floats(), max_size=4) | _json})


def _verdicts(t) -> int:
    """Datagrams judged so far: each is accepted or dropped by one check ("clamped" is said
    of an accepted one besides)."""
    return sum(v for k, v in t.counters.items() if k != "clamped")


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300) | _json.map(lambda v: json.dumps(v).encode())
       | _fields.map(lambda v: json.dumps(v).encode()))
def test_any_datagram_gets_one_verdict_and_never_raises(data):
    t = UdpTeleop(BOX, "127.0.0.1", 0)
    try:
        t._accept(data, 1.0)
        assert _verdicts(t) == 1
        assert t.counters["rejected_by_error"] == 0  # a check said why, not the safety net
        sample = t.poll(2.0).get("left")
        if sample is not None:  # taken: finite, inside the workspace
            lo, hi = BOX["left"]
            assert np.all(np.isfinite(sample.tip_mm))
            assert np.all(sample.tip_mm >= lo) and np.all(sample.tip_mm <= hi)
    finally:
        t.close()


def test_a_port_in_use_is_said_so(teleop):
    from drivers.teleop.base import TeleopError

    port = teleop.address[1]
    with pytest.raises(TeleopError, match=f"port {port} is in use"):
        UdpTeleop(BOX, "127.0.0.1", port)
