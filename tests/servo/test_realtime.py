"""The real-time set-up of a process: SCHED_FIFO on request, what is said when the system
refuses it, and the side processes behind the loop. Each case runs in a process of its own,
so that the test process's scheduling is never touched."""

import json
import os
import subprocess
import sys

from servo.realtime import SIDE_NICE

_PROBE = r"""
import json, multiprocessing as mp, os, sys
from servo.realtime import behind_the_loop, realtime_priority

def side(q):
    before = os.sched_getscheduler(0)
    behind_the_loop()
    q.put((before, os.sched_getscheduler(0), os.nice(0)))

if __name__ == "__main__":
    out = {"nice": os.nice(0)}
    with realtime_priority(int(sys.argv[1]), "probe") as said:
        out["said"] = said
        out["inside"] = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
        out["priority"] = os.sched_getparam(0).sched_priority
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=side, args=(q,))
        p.start()
        out["side"] = q.get(timeout=60)
        p.join()
    out["after"] = os.sched_getscheduler(0)
    print(json.dumps(out))
"""


def _probe(tmp_path, priority: int) -> dict:
    script = tmp_path / "probe.py"  # a file: the spawned side process imports its main
    script.write_text(_PROBE)
    ran = subprocess.run([sys.executable, str(script), str(priority)], capture_output=True,
                         text=True, timeout=120)
    assert ran.returncode == 0, ran.stderr
    return {**json.loads(ran.stdout), "stderr": ran.stderr}


def test_a_priority_asked_for_is_had_or_said_to_be_refused_and_undone_at_the_end(tmp_path):
    out = _probe(tmp_path, 20)
    if out["said"] == "SCHED_FIFO 20":
        assert out["inside"] == os.SCHED_FIFO and out["priority"] == 20
    else:  # a system without the privilege: said once, as a warning, and the run goes on
        assert out["said"].startswith("ordinary (SCHED_FIFO 20 refused: ")
        assert "SCHED_FIFO priority 20 refused" in out["stderr"]
        assert out["inside"] == os.SCHED_OTHER
    assert out["after"] == os.SCHED_OTHER  # as it was before
    # a side process starts at the ordinary scheduling and stands behind the loop
    before, after, nice = out["side"]
    assert before == os.SCHED_OTHER and after == os.SCHED_OTHER
    assert nice == min(19, out["nice"] + SIDE_NICE)


def test_no_priority_leaves_the_scheduling_alone(tmp_path):
    out = _probe(tmp_path, 0)
    assert out["said"] == "ordinary" and out["inside"] == os.SCHED_OTHER
    assert out["stderr"] == ""
