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
from dataclasses import dataclass, field

import numpy as np

from pide.families import random_scenario
from plant_sim.batch import BatchMember, UpwindBatch, batch_key
from plant_sim.node import PlantRun
from plant_sim.settings import DEFAULT_MISS_BUDGET_PCT, PlantSettings
from services import keys, schema
from services.deadline import HOPS, ShedCounts, overloaded
from services.enums import LogLevel, NodeName, NodeStatus, RunMode
from services.latest import LatestSubscriber
from services.node import Node, NodeResult
from services.summary_book import SummaryBook

__all__ = ["FleetNode", "TickGroup", "fleet_scenarios", "FLEET_QUIET_KINDS", "SUMMARY_GRACE_S", "SUMMARY_WAIT_MAX_S",
           "GROUP_SIZE", "PHASES", "group_size_for"]

#: the most plants ticked together (one array operation, their states published back to back); groups are
#: spread over the period, so the controller gets bursts of at most this many states
GROUP_SIZE = 10
#: a fleet has about this many tick phases per period: small fleets tick one plant per phase (no burst to wait
#: behind), large ones group up to GROUP_SIZE plants per phase (fewer, cheaper ticks)
PHASES = 10


def group_size_for(plants: int) -> int:
    """Plants per tick group for a fleet of ``plants``: ``ceil(plants / PHASES)``, between 1 and GROUP_SIZE."""
    return max(1, min(GROUP_SIZE, -(-plants // PHASES)))


@dataclass
class TickGroup:
    """Plants that tick at the same instant.

    Attributes
    ----------
    runs : list of PlantRun
    batch : UpwindBatch or None
        Their plants as one batch (upwind plants of one :func:`~plant_sim.batch.batch_key`); None: stepped one
        by one (e.g. characteristics plants).
    active : list of bool
        Which runs still tick (a run ends at its last step, or when it diverges).
    """

    runs: list
    batch: UpwindBatch | None = None
    active: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.active = [True] * len(self.runs)

    def tick(self, k: int) -> bool:
        """Tick k of every active run: choose the controls, step (as one batch), publish; False when all ended."""
        if self.batch is None:
            for i, r in enumerate(self.runs):
                if self.active[i]:
                    self.active[i] = r.realtime_tick(k)
            return any(self.active)
        U = np.zeros(len(self.runs))
        for i, r in enumerate(self.runs):
            if self.active[i]:
                U[i] = r.realtime_choose(k)
        with np.errstate(over="ignore", invalid="ignore"):   # a diverged member's row may overflow; it has ended
            self.batch.step(U)
        for i, r in enumerate(self.runs):
            if self.active[i]:
                self.active[i] = r.realtime_publish(k, float(U[i]), self.batch.observe(i))
        return any(self.active)
#: the least capacity of the fleet's control ring (8 per plant above it)
CONTROL_RING_MIN = 256
#: event kinds of the fleet's runs that are published (``pide/<prefix>/p<i>/event/plant``) and counted in the
#: summary's ``events``, but not logged line by line
FLEET_QUIET_KINDS = frozenset({"fallback_hold", "fallback_zero", "recovered"})
#: how long the fleet waits for the controllers' next summary after its runs ended or the last one came [s]
SUMMARY_GRACE_S = 3.0
#: the longest it waits for them in all [s]
SUMMARY_WAIT_MAX_S = 30.0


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
    miss_budget_pct : float
        The share of its deadlines each run may miss before it ends ``late`` [%].
    wait_timeout_s : float
        How long :meth:`serve` waits for a controller to serve every run first [s] (0: not at all).
    group_size : int, optional
        Plants per tick group (default :func:`group_size_for` the fleet's size).
    first_index, width : int, optional
        The number of the first plant (its run ``<prefix>/p<first_index>``) and the digits of the numbers: one
        process's share of a fleet spread over several (default 0, and enough digits for this one).
    clock, log, bus :
        As for :class:`services.node.Node` (the clock's ``sleep`` paces the ticks).
    """


    def __init__(self, session, scenarios, prefix: str = "fleet", rate_hz: float = 100.0, hold_s: float = 0.25, *,
                 wait_timeout_s: float = 0.0, group_size: int | None = None, clock=None, log=None, bus=None,
                 miss_budget_pct: float = DEFAULT_MISS_BUDGET_PCT, first_index: int = 0, width: int | None = None):
        super().__init__(session, NodeName.PLANT, log=log, clock=clock, bus=bus)
        keys.check_run(prefix)
        group_size = group_size_for(len(scenarios)) if group_size is None else group_size
        if group_size < 1:
            raise ValueError(f"group size must be >= 1, got {group_size}")
        # first_index / width: this process's share of a fleet spread over processes (its plants' numbers)
        width = max(3, len(str(first_index + len(scenarios) - 1))) if width is None else width
        self.first_index = first_index
        self.settings = PlantSettings(mode=RunMode.REALTIME, rate_hz=rate_hz, hold_s=hold_s,
                                      miss_budget_pct=miss_budget_pct).validate()
        self.groups = self._group(scenarios, prefix, width, group_size)
        self.runs = sorted((r for g in self.groups for r in g.runs), key=lambda r: r.run)
        self.prefix = prefix
        self._own_runs = frozenset(r.run for r in self.runs)
        self.wait_timeout_s = wait_timeout_s
        # one line per fallback of N runs floods a terminal: they stay on the bus, the summary counts them
        self.quiet_kinds = FLEET_QUIET_KINDS
        self.overruns = 0
        # run -> the controllers' summaries of the run, one per controller instance (replicas each send their own)
        self.controller_summaries: dict[str, SummaryBook] = {}
        self._summaries_cond = threading.Condition()
        self._last_summary_ns = 0

    def _group(self, scenarios, prefix: str, width: int, group_size: int) -> list[TickGroup]:
        """Tick groups of at most ``group_size`` plants; upwind plants of one batch key share an array batch."""
        by_key: dict[tuple, list[int]] = {}
        for i, sc in enumerate(scenarios):
            by_key.setdefault(batch_key(sc) if sc.scheme == "upwind" else ("single", i), []).append(i)
        groups = []
        for key, idx in by_key.items():
            for start in range(0, len(idx), group_size):
                chunk = idx[start:start + group_size]
                batch = UpwindBatch([scenarios[i] for i in chunk]) if key[0] != "single" else None
                runs = [PlantRun(self, scenarios[i], f"{prefix}/p{self.first_index + i:0{width}d}", self.settings,
                                 plant=BatchMember(batch, j) if batch is not None else None)
                        for j, i in enumerate(chunk)]
                for r in runs:
                    r.record_hops = True
                    r.subscribe_controls = False   # one ring subscriber for all (start): nothing queues
                    r.drop_late_states = True      # a state that cannot go now is worthless later
                groups.append(TickGroup(runs, batch))
        return groups

    def start(self) -> None:
        """Declare every run's entities, one control subscriber for all runs and the controllers' summaries'.

        The controls come through a :class:`~services.latest.LatestSubscriber` (a bounded ring, the newest
        control per run): a fleet busy with its ticks never makes the controls wait in Zenoh or the sockets.
        """
        for r in self.runs:
            r.start()
        by_run = {r.run: r for r in self.runs}

        def on_control(smp, replaced: int) -> None:
            r = by_run.get(keys.parse(str(smp.key_expr))[0])
            if r is not None:
                r.on_latest_control(smp, replaced)

        self._own(LatestSubscriber(self.session, keys.control(f"{self.prefix}/*"), on_control,
                                   capacity=max(CONTROL_RING_MIN, 8 * len(self.runs)), name="fleet-controls",
                                   on_error=lambda exc: self.note(None, LogLevel.ERROR, "callback_error",
                                                                  f"control drain failed: {exc!r}",
                                                                  reason=type(exc).__name__)))

        def on_summary(smp):
            run = keys.parse(str(smp.key_expr))[0]
            try:
                s = schema.decode_summary(smp.payload.to_bytes(), run_id=run)
            except schema.SchemaError:
                return
            with self._summaries_cond:
                self.controller_summaries.setdefault(run, SummaryBook()).add(s)
                self._last_summary_ns = self.clock()
                self._summaries_cond.notify_all()

        self.subscribe(keys.end(f"{self.prefix}/*", NodeName.CONTROLLER), on_summary, "controller summaries")

    def wait_for_controllers(self, timeout: float, stop: threading.Event | None = None) -> list[str]:
        """Block until a controller's liveliness token exists for every run; return the runs still without one."""

        def hint(missing) -> str:
            where = self.bus.describe() if self.bus is not None else "its session"
            return (f"no controller serves {len(missing)} of {len(self.runs)} runs yet; this fleet: {where}; start "
                    f"pide controller --runs '{self.prefix}/*'"
                    + (self.bus.join_hint() if self.bus is not None else "")
                    + f"; it waits at most {timeout:g} s (--wait-timeout)")

        want = {(r.run, NodeName.CONTROLLER.value) for r in self.runs}
        return sorted(run for run, _ in self.wait_alive(f"{self.prefix}/*", want, timeout, stop, hint))

    def serve(self, stop: threading.Event | None = None) -> NodeResult:
        """Wait for the controllers (``wait_timeout_s``), then tick every plant to its T; publish each run's summary."""
        if self.wait_timeout_s > 0:
            missing = self.wait_for_controllers(self.wait_timeout_s, stop)
            if missing:
                hint = self.bus.join_hint() if self.bus is not None else ""
                return NodeResult(NodeStatus.TIMEOUT, f"no controller serves {len(missing)} of {len(self.runs)} runs "
                                  f"after {self.wait_timeout_s} s (e.g. {missing[0]}); start one with: pide controller "
                                  f"--runs '{self.prefix}/*'{hint}")
        return self.tick_all(stop)

    def wait_for_summaries(self, runs: int) -> dict[str, SummaryBook]:
        """The controllers' summaries once every run has one, or when none arrived for :data:`SUMMARY_GRACE_S`
        (a controller that keeps serving sends none; a busy one sends its runs' one after the other), at most
        :data:`SUMMARY_WAIT_MAX_S` after the runs ended."""
        t_end = self.clock()
        with self._summaries_cond:
            while True:
                have = sum(run in self._own_runs for run in self.controller_summaries)
                now = self.clock()
                last = max(t_end, self._last_summary_ns)
                remaining = min(last + SUMMARY_GRACE_S * 1e9, t_end + SUMMARY_WAIT_MAX_S * 1e9) - now
                if have >= runs or remaining <= 0:
                    return {run: SummaryBook(book) for run, book in self.controller_summaries.items()}
                self._summaries_cond.wait(min(remaining / 1e9, 0.25))

    def shed_counts(self, summaries: dict) -> ShedCounts:
        """What the runs shed: controls at the plants (expired, replaced) and states at the controllers (from their
        summaries' per-run counts; replicas each count their own)."""
        shed = ShedCounts(controls_expired=sum(r.shed_controls for r in self.runs))
        mine = {r.run for r in self.runs}
        for run, book in summaries.items():
            for sm in book if run in mine else ():
                c = (sm.stats.get("runs") or {}).get(run)
                if isinstance(c, dict):
                    shed.states_expired += int(c.get("expired", 0))
                    shed.states_replaced += int(c.get("skipped", 0))
        return shed

    @staticmethod
    def overloaded_runs(results) -> int:
        """Runs that ended ``overloaded`` (their plant shed more than the budget of controls)."""
        return sum(res.status is NodeStatus.OVERLOADED for res in results)

    def tick_all(self, stop: threading.Event | None = None) -> NodeResult:
        """Tick every group to its T (the groups' phases spread over the period); publish each run's summary."""
        period = int(round(1e9 / self.settings.rate_hz))
        N = len(self.runs)
        G = len(self.groups)
        t0 = self.clock()
        heap = []
        for r in self.runs:
            r.realtime_begin()
        for i in range(G):
            heap.append((t0 + period + (i * period) // G, i, 1))
        heapq.heapify(heap)
        status, reason = NodeStatus.OK, ""
        while heap:
            if stop is not None and stop.is_set():
                status, reason = NodeStatus.STOPPED, "stopped (signal)"
                break
            due, i, k = heapq.heappop(heap)
            now = self.clock()
            if now < due:
                self.clocks.sleep((due - now) / 1e9)
            elif now - due > period:
                self.overruns += 1
                due = now     # re-phase this plant; the schedule does not try to catch up
            if self.groups[i].tick(k):
                heapq.heappush(heap, (due + period, i, k + 1))
        wall = (self.clock() - t0) / 1e9
        results = [r.finish(status if r.steps < r.sc.steps and r.diverged_at is None else NodeStatus.OK, reason, wall,
                            overruns=self.overruns)
                   for r in self.runs]
        diverged = [(r.run, res.reason) for r, res in zip(self.runs, results, strict=True)
                    if res.status is NodeStatus.DIVERGED]
        late = [(r.run, res.reason) for r, res in zip(self.runs, results, strict=True)
                if res.status in (NodeStatus.LATE, NodeStatus.OVERLOADED)]
        if diverged and status is NodeStatus.OK:
            status = NodeStatus.DIVERGED
            reason = f"{len(diverged)} of {N} runs diverged (e.g. {diverged[0][0]}: {diverged[0][1]})"
        elif late and status is NodeStatus.OK:
            status = NodeStatus.LATE
            reason = f"{len(late)} of {N} runs late (e.g. {late[0][0]}: {late[0][1]})"
        # only this process's runs (with the fleet spread over processes, the others' summaries come too)
        summaries = {run: book for run, book in self.wait_for_summaries(N).items() if run in self._own_runs}
        lost: int | None = 0
        published = 0
        for r in self.runs:
            book = summaries.get(r.run)
            sent = book.published(keys.control(r.run)) if book is not None else 0
            published += sent
            lost += max(0, sent - r.controls_received)
        events: dict[str, int] = {}
        for r in self.runs:
            for kind, d in r.book.summary().items():
                events[kind] = events.get(kind, 0) + int(d["count"])
        quiet = {k: v for k, v in sorted(events.items()) if k in self.quiet_kinds}
        if quiet:
            self.log.info("events of the runs (each on pide/<run>/event/plant, not logged one by one): "
                          + ", ".join(f"{k} x{v}" for k, v in quiet.items()))
        problems = []
        if len(summaries) < N:
            lost = None       # unknown: without every run's controller summary the count would be a guess
            # controllers that keep serving (no --exit-on-end) or died send no summary: unknown is said, not failed
            self.log.warning(f"lost controls unknown: controller summaries arrived for "
                             f"{len(summaries)} of {N} runs")
        elif lost:
            problems.append(f"{lost} control(s) lost between the controller and the plants")
        shed = self.shed_counts(summaries)
        steps = sum(r.steps for r in self.runs)
        misses = sum(r.deadline_misses for r in self.runs)
        budget = self.settings.miss_budget_pct
        # shedding past the budget is the cause of what followed (misses, then open-loop runs that diverged)
        if status in (NodeStatus.OK, NodeStatus.LATE, NodeStatus.DIVERGED) and overloaded(misses, steps, budget) \
                and overloaded(shed.total, steps, budget):
            status = NodeStatus.OVERLOADED
            reason = (f"{shed.total} of {steps} states or controls shed past their deadline or for a "
                      f"newer one (states expired {shed.states_expired}, replaced {shed.states_replaced}, controls "
                      f"expired {shed.controls_expired}; budget {self.settings.miss_budget_pct:g} %, --miss-budget)"
                      + (f"; {reason}" if reason else ""))
        return NodeResult(status, reason, problems=problems, summary={
            "plants": N, "rate_hz": self.settings.rate_hz, "wall_s": wall,
            "states": sum(r.steps + 1 for r in self.runs), "steps": sum(r.steps for r in self.runs),
            "rtt_us": self.histogram_stats("rtt"), "deadline_misses": sum(r.deadline_misses for r in self.runs),
            "rtt_shed_us": self.histogram_stats("rtt_shed"),
            "hops_us": {h: self.histogram_stats(f"hop/{h}") for h in HOPS},
            "fallbacks": sum(r.fallback.episodes for r in self.runs), "overruns": self.overruns,
            "controls_received": sum(r.controls_received for r in self.runs),
            "controls_published": published, "lost": lost,
            "controller_summaries": sum(len(book) for book in summaries.values()),
            "runs_with_controller_summary": len(summaries),
            "rejected_controls": sum(r.rejected for r in self.runs),
            "runs_ok": sum(res.status is NodeStatus.OK for res in results),
            "runs_diverged": sum(res.status is NodeStatus.DIVERGED for res in results),
            "shed": shed.as_dict(), "runs_overloaded": self.overloaded_runs(results),
            "runs_late": len(late), "miss_budget_pct": self.settings.miss_budget_pct, "events": events,
            "final_x_norm_max": max(res.summary["final_x_norm"] for res in results) if results else None,
        })
