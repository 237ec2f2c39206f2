"""Settings of a closed loop that are known not to settle, said up front (a warning line each, never a refusal).

:func:`known_issues` looks only at the scenario and the backend's name. Every rule rests on a measured figure of
``benchmarks/study_sensitivity.py`` (docs/results/sensitivity.md: the exact law, T = 16, n = 20, the paper's two
examples and 12 held-out draws of each of its families), quoted in the rule's text:

- ``zero``: U = 0 is the open loop, which grows (``||x(16)|| > 5 ||x0||`` on both presets and both plants,
  tests/test_plant.py::test_open_loop_grows).
- characteristics plant, D1, ``grid`` delay state: the (n+1)^2 grid samples the outlet history only every
  ``tau / n`` (0.15 time units at n = 20): paper-d1 ends at 13 (point) / 3.3 (averaged) ``||x0||`` at control
  period 0.005, D1 draws at a median of 10 (point) / 0.43 (averaged).
- characteristics plant, D2, point sensors: the point samples alias the plant's short waves, the loop diverges
  whatever the delay state (paper-d2: 3e8 ``||x0||`` with the history; D2 draws: median 4e4).
- characteristics plant, D1, control period above :data:`D1_SETTLING_PERIOD` (0.01): the zero-order hold
  leaves a bounded oscillation. With the history and point sensors paper-d1 ends at 4.4e-2 ``||x0||`` at the
  paper's 0.025 and the D1 draws reach 0.14 ``||x0||`` over the last 4 time units; at 0.01 they end at 3.9e-3
  (paper-d1) and at most 3.1e-3 (draws), at 0.005 at 7.8e-6 and 7.3e-6.

Only NumPy-free problem code is used (no middleware), so every command can call it before it starts a run.
"""

from __future__ import annotations

from pide.delay_state import DelayStateKind

#: the longest control period that settled in D1 on the exact-transport plant (M = 200, history delay state)
D1_SETTLING_PERIOD = 0.01
#: the period that settles to discretisation level there (the figures above)
D1_RECOMMENDED_PERIOD = 0.005


def known_issues(scenario, backend_name: str | None) -> list[str]:
    """Lines saying why this closed loop is known not to settle (empty when none is known).

    Parameters
    ----------
    scenario : pide.scenario.Scenario
        A validated scenario.
    backend_name : str or None
        The backend in charge (``exact``, ``zero``, a learned one, ...; a guard's name ``X+guard`` counts as ``X``;
        None: not known).

    Returns
    -------
    list of str
        One sentence per known issue, each naming the setting and the measured figure behind it.
    """
    issues: list[str] = []
    name = str(backend_name).split("+", 1)[0]
    if name == "zero":
        issues.append("backend zero applies U = 0, the open loop, which grows: ||x(16)|| > 5 ||x0|| on both presets "
                      "and both plants")
        return issues
    if scenario.scheme != "characteristics":
        return issues
    domain = scenario.domain
    if domain == "D1" and scenario.delay_state_kind is DelayStateKind.GRID:
        issues.append("the grid delay state samples the outlet history only every tau/n (about 0.15 time units here) "
                      "and the exact-transport plant does not settle with it in D1 (paper-d1: 13 ||x0|| at t = 16 "
                      "with point sensors); use --delay-state history")
    if domain == "D2" and scenario.sensor == "point":
        issues.append("point sensors alias the exact-transport plant's short waves in D2 and the loop diverges "
                      "whatever the delay state (paper-d2: 3e8 ||x0|| at t = 16); use --sensor average")
    if domain == "D1" and scenario.control_period > D1_SETTLING_PERIOD * (1 + 1e-9):
        issues.append(f"control period {scenario.control_period:g} > {D1_SETTLING_PERIOD:g}: on the exact-transport "
                      f"plant in D1 the zero-order hold leaves a bounded oscillation (paper-d1 with the history: "
                      f"4.4e-2 ||x0|| at 0.025, 7.8e-6 at 0.005, t = 16); use --control-period "
                      f"{D1_RECOMMENDED_PERIOD:g}")
    return issues
