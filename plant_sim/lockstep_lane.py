"""The plant node's lockstep lane: a control applied and the next state written in one compiled call.

In a lockstep run of the upwind plant, every control that answers the awaited seq goes the same way: it is decoded
and checked, the plant steps under it, ``||x||`` is checked against the divergence bound, and the next State is
encoded and published. Where ``plant_sim._lockstep_native`` is built, :class:`LockstepLane` does the first four in
one call (:class:`~plant_sim._lockstep_native.Stepper`), which reads the control with the wire codec's own checks
and steps with the upwind module's own operations (``native/wire.h``, ``native/upwind.h``), so the run's states and
its trajectory are the full path's bit for bit (tests/test_lockstep_lane.py). Only the Python between them is gone:
the decoded Control and the Observation objects, three calls and their CPU-clock reads.

Any control the lane does not take goes the full path unchanged, which then applies it or refuses it with its
reason: one that answers another seq, of another run, not plain, not finite, larger than the wire's bound, or from a
backend the full path has not accepted yet (the lane learns the name from the full path's apply).
"""

from __future__ import annotations

import threading
from typing import Any, Protocol

import numpy as np

from pide import native
from services import schema
from services.enums import NodeStatus, RunMode

__all__ = ["LockstepLane", "LaneRun", "open_lane", "PART"]

#: the CPU part of the lane's call (services.budget): decode and validation, the step, ||x||, the encode
PART = "decode+step+encode"

_compiled = native.load("plant_sim._lockstep_native")


class LaneRun(Protocol):
    """What the lane uses of its run (a :class:`plant_sim.node.PlantRun`): its settings and plant, its lock and
    lockstep progress, the bookkeeping of an applied control."""

    sc: Any
    node: Any
    plant: Any
    settings: Any
    run: str
    state_key: str
    subscribe_controls: bool
    record_hops: bool
    bound: float
    budget: Any
    _norm_w: np.ndarray
    _cond: threading.Condition
    _ls: Any
    diverged_at: float | None
    controls_received: int
    last_state_payload: bytes

    def record_step(self, U: float, t: float, xn: float) -> None: ...

    def record_rtt(self, rtt_ns: int, gain_solve_ns: int) -> None: ...


def open_lane(run: LaneRun) -> LockstepLane | None:
    """The lockstep lane of ``run`` where it applies: a lockstep run whose plant offers its compiled step
    (:meth:`~plant_sim.upwind.UpwindPlant.compiled_step_parts`), that subscribes to its own controls and does not
    record hops; else None."""
    if (_compiled is None or run.settings.mode is not RunMode.LOCKSTEP or not run.subscribe_controls
            or run.record_hops):
        return None
    parts = getattr(run.plant, "compiled_step_parts", None)
    got = parts() if callable(parts) else None
    if got is None:
        return None
    return LockstepLane(run, got)


class LockstepLane:
    """A lockstep run's controls answered in one compiled call (see the module docstring).

    Parameters
    ----------
    run : LaneRun
        The run (its lock, its progress, its bookkeeping).
    parts : tuple
        The plant's compiled step parts ``(x, u, B, dtc, mu, substeps, before)``.
    """

    def __init__(self, run: LaneRun, parts: tuple):
        self.run = run
        x, u, B, dtc, mu, substeps, before = parts
        self.x = x
        sc, node = run.sc, run.node
        assert _compiled is not None     # (open_lane's check)
        tau = run.plant.observe_live().tau       # the plant's own read-only samples, which the States carry
        self.stepper = _compiled.Stepper(
            x, u, B, dtc, mu, substeps, before, run._norm_w, tau, schema.state_head(run.run, x.size),
            run.run, schema.READABLE_VERSION_BITS, schema.MAX_PAYLOAD["Control"], sc.control_period, sc.steps,
            run.bound, node.clock, node.wall_ns)
        self.advance = self.stepper.advance
        #: the backend name of the controls the full path applied last (the lane takes only that name's)
        self.backend: str | None = None
        #: controls applied here (the rest of the run's went the full path)
        self.applied = 0

    def offer(self, payload: bytes, t_recv: int, mark: int) -> bool:
        """Apply the control ``payload`` received at ``t_recv`` [ns] and publish the next state; False (nothing
        changed) when the full path must read it. ``mark``: the budget's mark at the callback's start."""
        run = self.run
        with run._cond:
            ls = run._ls
            backend = self.backend
            if ls is None or ls.status is not None or backend is None or run.plant.x is not self.x:
                return False
            k = ls.k
            rtt = t_recv - ls.t_send
            got = self.advance(payload, k, rtt, run.diverged_at is not None, backend)
            if got is None:
                return False
            U, gain_ns, xn, final, out, t_send = got
            budget = run.budget
            mark = budget.lap(PART, mark)
            run.plant.k = k1 = k + 1
            run.node.put(run.state_key, out)
            budget.lap("put", mark)
            budget.count()
            run.controls_received += 1
            run.record_step(U, k1 * run.sc.control_period, xn)    # (the full path's bookkeeping, after the put)
            run.last_state_payload = out
            ls.k, ls.t_send, ls.t_first, ls.attempt, ls.obs, ls.u_prev, ls.rtt_ns = k1, t_send, t_send, 0, None, U, rtt
            run.record_rtt(rtt, gain_ns)
            self.applied += 1
            if final:
                ls.status = NodeStatus.OK
                run._cond.notify_all()
        return True
