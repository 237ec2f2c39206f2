"""A plant run's end-of-run statistics: what its ``NodeSummary`` carries under ``stats`` (docs/SERVICE.md)."""

from __future__ import annotations

from typing import Any, Protocol

from services.enums import RunMode

__all__ = ["run_stats", "StatsRun"]


class StatsRun(Protocol):
    """What the statistics read of a run (a :class:`plant_sim.node.PlantRun`)."""

    settings: Any
    node: Any
    sc: Any
    plant: Any
    budget: Any
    _rt: Any
    delay_state: Any
    rtt_name: str
    steps: int
    rejected: int
    stale: int
    gain_solve_steps: int
    republished: int
    overruns: int
    controls_received: int
    controls_replaced: int
    bound: float
    diverged_at: float | None


def run_stats(run: StatsRun, wall: float) -> dict:
    """The statistics of ``run``, which took ``wall`` seconds of wall time: its mode and rate, its pace
    (``steps_per_s``), its round trips and shed controls [us], what it refused and republished, its divergence
    bound, its CPU split, its scenario and where it ended (``t_final``)."""
    s, node, sc = run.settings, run.node, run.sc
    realtime = s.mode is RunMode.REALTIME
    return {
        "mode": s.mode.value, "rate_hz": s.rate_hz if realtime else 0.0, "wall_s": wall,
        "steps_per_s": run.steps / wall if wall > 0 else 0.0, "rtt_us": node.histogram_stats(run.rtt_name),
        "rejected_controls": run.rejected, "stale_controls": run.stale,
        "gain_solve_steps": run.gain_solve_steps, "republished": run.republished, "overruns": run.overruns,
        "controls_received": run.controls_received, "controls_expired": run._rt.expired,
        "controls_replaced": run.controls_replaced,
        "rtt_shed_us": node.histogram_stats(run.rtt_name + "_shed"), "divergence_bound": run.bound,
        "diverged_at": run.diverged_at, "delay_state": run.delay_state.value, "cpu": run.budget.report(),
        "scenario": sc.name, "n": sc.n, "scheme": sc.scheme, "domain": sc.domain,
        "t_final": run.plant.observe().t, "steps_planned": sc.steps,
        "miss_budget_pct": s.miss_budget_pct if realtime else None,
    }
