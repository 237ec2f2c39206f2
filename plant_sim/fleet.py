"""A fleet of plants in one process: N realtime runs on one Zenoh session, one scheduler thread.

Plant ``i`` is the run ``<prefix>/p<i>`` (e.g. ``fleet/p007``) with a delay and an initial
condition drawn from the paper's families (:func:`pide.families.random_scenario`, seeded per
plant), so a controller serving ``--runs '<prefix>/*'`` sees plants that all need their own gains.
Every plant ticks at the same rate; their phases are spread evenly over the period, so the bus
carries an even stream of states instead of N at once. Each plant is a full
:class:`~plant_sim.node.PlantRun` (validation, fallback, events, end-of-run summary).

At the end the fleet waits briefly for the controller's summaries of its runs and compares the
controls the controller says it published with those the plants received: ``lost`` is exact, and
``None`` (unknown) when some run's controller summary did not arrive in time.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable

import numpy as np

from pide.families import random_scenario
from plant_sim.node import PlantRun, PlantSettings
from services import keys, schema
from services.enums import NodeStatus, RunMode
from services.node import Node, NodeResult

NODE = "plant"
#: how long the fleet waits for the controller's summaries after its runs ended [s]
SUMMARY_GRACE_S = 3.0


def fleet_scenarios(count: int, seed: int, family: str = "both", T: float = 15.0, n: int = 20):
    """``count`` scenarios from the paper's families, plant ``i`` from ``default_rng([seed, i])``.

    Parameters
    ----------
    family : {"D1", "D2", "both"}
        ``both`` alternates D2 (even ``i``) and D1 (odd ``i``).
    """
    if family not in ("D1", "D2", "both"):
        raise ValueError(f"--family must be D1, D2 or both, got {family!r}")
    out = []
    for i in range(count):
        dom = family if family != "both" else ("D2" if i % 2 == 0 else "D1")
        sc, _ = random_scenario(np.random.default_rng([seed, i]), dom, T=T, n=n)
        out.append(sc)
    return out


class FleetNode(Node):
    """N realtime plant runs on one session.

    Parameters
    ----------
    session : zenoh.Session
    scenarios : list of Scenario
        One per plant.
    prefix : str
        Run ids are ``<prefix>/p<i>`` (zero-padded).
    rate_hz : float
        Ticks per second of every plant [Hz].
    hold_s : float
        Fallback hold of every plant [s].
    """

    def __init__(self, session, scenarios, prefix: str = "fleet", rate_hz: float = 100.0, hold_s: float = 0.25, *,
                 clock: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep, log=None):
        super().__init__(session, NODE, log=log, clock=clock)
        keys.check_run(prefix)
        width = max(3, len(str(len(scenarios) - 1)))
        self.settings = PlantSettings(mode=RunMode.REALTIME, rate_hz=rate_hz, hold_s=hold_s).validate()
        self.runs = [PlantRun(self, sc, f"{prefix}/p{i:0{width}d}", self.settings, sleep=sleep)
                     for i, sc in enumerate(scenarios)]
        self.prefix = prefix
        self.sleep = sleep
        self.overruns = 0
        # (run, replica name or "") -> the controller's summary of the run; replicas each send their own
        self.controller_summaries: dict[tuple[str, str], schema.SummaryData] = {}
        self._summaries_cond = threading.Condition()

    def start(self) -> None:
        """Declare every run's entities and the subscriber of the controller's summaries."""
        for r in self.runs:
            r.start()

        def on_summary(smp):
            run = keys.parse(str(smp.key_expr))[0]
            try:
                s = schema.decode_summary(smp.payload.to_bytes(), run_id=run)
            except schema.SchemaError:
                return
            with self._summaries_cond:
                self.controller_summaries[(run, str(s.stats.get("replica") or ""))] = s
                self._summaries_cond.notify_all()

        self.subscribe(keys.end(f"{self.prefix}/*", "controller"), on_summary, "controller summaries")

    def wait_for_controllers(self, timeout: float, stop: threading.Event | None = None) -> list[str]:
        """Block until a controller's liveliness token exists for every run; return the runs still without one."""
        want = {r.run for r in self.runs}
        served: set[str] = set()
        cond = threading.Condition()

        def on_change(node, alive, key):
            if node != "controller":
                return
            with cond:
                (served.add if alive else served.discard)(keys.parse(key)[0])
                cond.notify_all()

        self.watch_alive(f"{self.prefix}/*", on_change)
        deadline = time.monotonic() + timeout
        with cond:
            while not want <= served and time.monotonic() < deadline and not (stop is not None and stop.is_set()):
                cond.wait(min(0.25, max(0.0, deadline - time.monotonic())))
            return sorted(want - served)

    def serve(self, stop: threading.Event | None = None) -> NodeResult:
        """Tick every plant to its T (phases spread over the period); publish each run's summary."""
        period = int(round(1e9 / self.settings.rate_hz))
        N = len(self.runs)
        t0 = self.clock()
        wall0 = time.perf_counter()
        heap = []
        for i, r in enumerate(self.runs):
            r.realtime_begin()
            heap.append((t0 + period + (i * period) // N, i, 1))
        heapq.heapify(heap)
        status, reason = NodeStatus.OK, ""
        while heap:
            if stop is not None and stop.is_set():
                status, reason = NodeStatus.STOPPED, "stopped (signal)"
                break
            due, i, k = heapq.heappop(heap)
            now = self.clock()
            if now < due:
                self.sleep((due - now) / 1e9)
            elif now - due > period:
                self.overruns += 1
                due = now     # re-phase this plant; the schedule does not try to catch up
            r = self.runs[i]
            r.realtime_tick(k)
            if k < r.sc.steps:
                heapq.heappush(heap, (due + period, i, k + 1))
        wall = time.perf_counter() - wall0
        results = [r.finish(status if r.steps < r.sc.steps else NodeStatus.OK, reason, wall) for r in self.runs]
        with self._summaries_cond:
            self._summaries_cond.wait_for(lambda: len({run for run, _ in self.controller_summaries}) >= N,
                                          timeout=SUMMARY_GRACE_S)
            summaries = dict(self.controller_summaries)
        lost, published = 0, 0
        for r in self.runs:
            sent = sum(s.published.get(keys.control(r.run), 0) for (run, _), s in summaries.items() if run == r.run)
            published += sent
            lost += max(0, sent - r.controls_received)
        if len({run for run, _ in summaries}) < N:
            lost = None       # unknown: without every run's controller summary the count would be a guess
        return NodeResult(status, reason, {
            "plants": N, "rate_hz": self.settings.rate_hz, "wall_s": wall,
            "states": sum(r.steps + 1 for r in self.runs), "steps": sum(r.steps for r in self.runs),
            "rtt_us": self.histogram_stats("rtt"), "deadline_misses": sum(r.deadline_misses for r in self.runs),
            "fallbacks": sum(r.fallback.episodes for r in self.runs), "overruns": self.overruns,
            "controls_received": sum(r.controls_received for r in self.runs),
            "controls_published": published, "lost": lost,
            "controller_summaries": len(summaries),
            "runs_with_controller_summary": len({run for run, _ in summaries}), "rejected_controls": sum(r.rejected for r in self.runs),
            "runs_ok": sum(res.status is NodeStatus.OK for res in results),
            "final_x_norm_max": max(res.summary["final_x_norm"] for res in results) if results else None,
        })
