"""How ``pide up`` ends its recorder (pide_cli/local.py): waited for while it still writes, stopped when it stalls,
and moved out of ``SCHED_IDLE`` once the loop it yielded to is over (where Linux permits it). Real child processes."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from pide_cli.local import lift_idle, wait_while_progressing

#: a child that appends a line to FILE every 0.2 s for SECONDS, then exits 0
WRITER = ("import sys, time\n"
          "path, seconds = sys.argv[1], float(sys.argv[2])\n"
          "end = time.monotonic() + seconds\n"
          "while time.monotonic() < end:\n"
          "    with open(path, 'a') as f: f.write('x' * 100 + '\\n')\n"
          "    time.sleep(0.2)\n")


def _size(path) -> int:
    return path.stat().st_size if path.exists() else 0


def test_a_child_that_keeps_writing_is_waited_for_past_the_stall_bound(tmp_path):
    out = tmp_path / "w.txt"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(out), "3.0"])
    t0 = time.monotonic()
    rc = wait_while_progressing(p, lambda: _size(out), stall_s=1.0, limit_s=30.0)
    took = time.monotonic() - t0
    assert rc == 0                       # it ran to its own end: not stopped at the 1-s stall bound
    assert took >= 2.5, took
    assert _size(out) >= 10 * 101


def test_a_child_that_stops_writing_is_stopped_after_the_stall_bound(tmp_path):
    out = tmp_path / "w.txt"
    p = subprocess.Popen([sys.executable, "-c", WRITER + "time.sleep(60)\n", str(out), "1.0"])
    t0 = time.monotonic()
    rc = wait_while_progressing(p, lambda: _size(out), stall_s=1.0, limit_s=30.0)
    took = time.monotonic() - t0
    assert rc == -15                     # SIGTERM: it wrote for 1 s, then 1 s without a byte
    assert 1.5 <= took < 10, took


def test_a_child_that_writes_forever_is_stopped_at_the_limit(tmp_path):
    out = tmp_path / "w.txt"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(out), "60"])
    t0 = time.monotonic()
    rc = wait_while_progressing(p, lambda: _size(out), stall_s=5.0, limit_s=2.0)
    assert rc == -15 and time.monotonic() - t0 < 10


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_lift_idle_moves_every_thread_of_an_idle_child_back_to_the_normal_policy():
    # the child lowers itself to SCHED_IDLE (any process may), then starts a second thread, which inherits it
    code = ("import os, threading, time\n"
            "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\n"
            "threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n"
            "print('ready', flush=True)\n"
            "time.sleep(30)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        tids = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert len(tids) == 2 and all(os.sched_getscheduler(t) == os.SCHED_IDLE for t in tids)
        moved = lift_idle(p.pid)
        after = [os.sched_getscheduler(t) for t in tids]
        if moved == 0:                   # only where this process may not do it (no CAP_SYS_NICE): nothing raised
            with pytest.raises(PermissionError):
                os.sched_setscheduler(tids[0], os.SCHED_OTHER, os.sched_param(0))
            assert after == [os.SCHED_IDLE, os.SCHED_IDLE]
        else:
            assert moved == 2 and after == [os.SCHED_OTHER, os.SCHED_OTHER]
    finally:
        p.kill()
        p.wait()
    assert lift_idle(p.pid) == 0         # a process that is gone: nothing to move
