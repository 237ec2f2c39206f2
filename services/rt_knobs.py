"""Linux knobs for a steady realtime loop: CPU affinity, SCHED_FIFO, mlockall, garbage-collector pauses.

Each is an option of the node commands (:mod:`pide_cli.rt_args`; ``pide up`` passes them on), off by default;
docs/SERVICE.md and the README give the figure each one was measured with. A knob the system does
not allow (SCHED_FIFO without CAP_SYS_NICE, mlockall over RLIMIT_MEMLOCK) is reported in one
warning line and the node runs without it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import resource
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RtKnobs:
    """Which knobs to apply.

    Attributes
    ----------
    cpus : list of int
        CPUs to pin the process to (empty: no pinning).
    fifo_priority : int
        SCHED_FIFO priority 1..99 (0: the normal scheduler).
    mlockall : bool
        Lock current and future pages in RAM (no page faults in the loop).
    gc_freeze : bool
        Move everything allocated at start-up out of the collector's reach (``gc.freeze``) and
        collect the youngest generation less often, so that collections during the loop are short.
    """

    cpus: list[int]
    fifo_priority: int = 0
    mlockall: bool = False
    gc_freeze: bool = False

    def any(self) -> bool:
        """True when some knob is on."""
        return bool(self.cpus or self.fifo_priority or self.mlockall or self.gc_freeze)



def apply(knobs: RtKnobs, log: logging.Logger) -> dict[str, str]:
    """Apply the knobs to this process; return what each one did (``"on"`` or why not)."""
    done: dict[str, str] = {}
    if knobs.cpus:
        try:
            os.sched_setaffinity(0, knobs.cpus)
            done["cpus"] = ",".join(map(str, knobs.cpus))
        except OSError as exc:
            done["cpus"] = f"not applied: {exc.strerror}"
    if knobs.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(knobs.fifo_priority))
            done["fifo"] = str(knobs.fifo_priority)
        except (OSError, AttributeError) as exc:
            done["fifo"] = f"not applied: {getattr(exc, 'strerror', None) or exc}"
    if knobs.mlockall:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            done["mlockall"] = "on"
        else:
            done["mlockall"] = f"not applied: {os.strerror(ctypes.get_errno())}"
    if knobs.gc_freeze:
        gc.collect()
        gc.freeze()
        gen0, gen1, gen2 = gc.get_threshold()
        gc.set_threshold(max(gen0, 50_000), gen1, gen2)
        done["gc_freeze"] = "on"
    for k, v in done.items():
        if v.startswith("not applied"):
            log.warning(f"realtime knob --{k.replace('_', '-')} {v}")
    return done


#: the open-file limit a node asks for when its hard limit is lower and the system lets it raise it (root, or
#: CAP_SYS_RESOURCE): room for the connections an unauthenticated peer can hold before Zenoh drops them
WANTED_OPEN_FILES = 65536


def raise_open_file_limit(wanted: int = WANTED_OPEN_FILES) -> tuple[int, int]:
    """Raise this process's open-file soft limit (``RLIMIT_NOFILE``) to its hard limit; return ``(before, after)``.

    Called before every session opens (:func:`services.session.make_config`). Where the hard limit is below
    ``wanted`` the hard limit is raised too when the process may (root, ``CAP_SYS_RESOURCE``), never above the
    kernel's ``fs.nr_open``; otherwise it stays as it is (no error: the soft limit still goes up to it).

    Parameters
    ----------
    wanted : int
        The number of open files asked for when the hard limit is lower [files].

    Returns
    -------
    tuple of int
        The soft limit before and after [files].
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        with open("/proc/sys/fs/nr_open") as f:
            ceiling = int(f.read().strip())
    except (OSError, ValueError):
        ceiling = wanted
    if hard != resource.RLIM_INFINITY and hard < wanted:
        target = min(wanted, ceiling)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, target))
            return soft, target
        except (OSError, ValueError):   # not allowed to raise the hard limit: the soft one up to it
            pass
    new = hard if hard != resource.RLIM_INFINITY else min(ceiling, max(soft, wanted))
    if new > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        except (OSError, ValueError):
            return soft, soft
        return soft, new
    return soft, soft
