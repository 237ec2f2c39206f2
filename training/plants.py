"""The plant variants that learned controllers are trained and judged on.

A learned law must hold on more than the plant whose trajectories it saw. Three
discretisations of the same PIDE on the published grid ``n = 20``:

``upwind``
    The paper's explicit upwind scheme (:class:`plant_sim.upwind.UpwindPlant`, ``PAPER``
    convention: ``u(., ., 0) = 0``, ``U_k`` enters before the step).
``upwind-late``
    The same scheme with the other stepping convention (``CONSISTENT_LATE``:
    ``u(., 1, 0) = x0(1)``, ``U_k`` enters after the step), as a third-party plant would step it.
``characteristics``
    Exact transport on a fine grid (``M = 200`` cells) with the averaged sensor
    (:class:`plant_sim.characteristics.CharacteristicsPlant`, ``sensor = "average"``).

Every variant publishes the grid delay state ``u`` (``delay_state = "grid"``): the data sets, the
trainers' validation loops and the evaluation of docs/LEARNED.md were made on it, and the averaged
sensor applies to ``u`` only on the grid (an outlet history is the point value ``y`` itself).
"""

from __future__ import annotations

from enum import Enum

from pide.delay_state import DelayStateKind
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.upwind import UpwindConvention, UpwindPlant

__all__ = ["CHARACTERISTICS_CELLS", "PlantVariant", "variant_scenario", "make_variant_plant"]

#: fine grid of the characteristics variant
CHARACTERISTICS_CELLS = 200


class PlantVariant(str, Enum):
    """One of the three plants of the module docstring."""

    UPWIND = "upwind"
    UPWIND_LATE = "upwind-late"
    CHARACTERISTICS = "characteristics"


def variant_scenario(sc, variant: PlantVariant | str):
    """The scenario ``sc`` with the scheme (and plant grid, sensor) of ``variant``, validated."""
    variant = PlantVariant(variant)
    grid = DelayStateKind.GRID.value
    if variant is PlantVariant.CHARACTERISTICS:
        return sc.with_overrides(scheme="characteristics", plant_cells=CHARACTERISTICS_CELLS, sensor="average",
                                 delay_state=grid)
    return sc.with_overrides(scheme="upwind", sensor="point", delay_state=grid)


def make_variant_plant(sc, variant: PlantVariant | str):
    """``(scenario, plant)`` of ``variant`` for the pair or preset ``sc`` (plant reset to t = 0)."""
    variant = PlantVariant(variant)
    sc = variant_scenario(sc, variant)
    if variant is PlantVariant.CHARACTERISTICS:
        return sc, CharacteristicsPlant(sc)
    conv = UpwindConvention.PAPER if variant is PlantVariant.UPWIND else UpwindConvention.CONSISTENT_LATE
    return sc, UpwindPlant(sc, convention=conv)
