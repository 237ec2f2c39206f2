"""Plant simulators of the delayed PIDE: the paper's upwind scheme and exact transport.

``make_plant(scenario)`` returns the scheme the scenario names; both have
``observe() -> Observation`` and ``step(U)`` (see :mod:`plant_sim.base`).
"""

from __future__ import annotations

from plant_sim.base import Observation  # noqa: F401
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.upwind import UpwindPlant

SCHEMES = {"upwind": UpwindPlant, "characteristics": CharacteristicsPlant}


def make_plant(scenario):
    """The plant of ``scenario.scheme`` (``"upwind"`` or ``"characteristics"``), reset to t = 0."""
    try:
        cls = SCHEMES[scenario.scheme]
    except KeyError:
        raise ValueError(f"unknown plant scheme {scenario.scheme!r}; expected one of {sorted(SCHEMES)}") from None
    return cls(scenario)
