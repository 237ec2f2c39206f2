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

These three publish the grid delay state ``u`` (``delay_state = "grid"``): the data sets and the
trainers' validation loops are made on them (:data:`TRAINING_VARIANTS`), and the averaged sensor
applies to ``u`` only on the grid (an outlet history is the point value ``y`` itself). A fourth, for
the evaluation only:

``characteristics-history``
    The faithful plant of docs/MATH.md section 7: exact transport (``M = 200``) publishing the outlet
    history (``delay_state = "history"``), point sensors in D1 and averaged ones in D2, the control
    period at most :data:`pide.settle.D1_RECOMMENDED_PERIOD` in D1 — the setting in which the exact
    law settles (``pide/settle.py`` names the others). The exact law answers it with the history
    weights; a learned law resamples the history onto its grid (:func:`pide.delay_state.as_grid`).
"""

from __future__ import annotations

from enum import Enum

from pide.delay_state import DelayStateKind
from pide.settle import D1_RECOMMENDED_PERIOD
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.upwind import UpwindConvention, UpwindPlant

__all__ = ["CHARACTERISTICS_CELLS", "PlantVariant", "TRAINING_VARIANTS", "variant_scenario", "make_variant_plant"]

#: fine grid of the characteristics variant
CHARACTERISTICS_CELLS = 200


class PlantVariant(str, Enum):
    """One of the three plants of the module docstring."""

    UPWIND = "upwind"
    UPWIND_LATE = "upwind-late"
    CHARACTERISTICS = "characteristics"
    CHARACTERISTICS_HISTORY = "characteristics-history"


#: the variants of the operator data set's bank and of the trainers' validation loops (grid delay state)
TRAINING_VARIANTS = (PlantVariant.UPWIND, PlantVariant.UPWIND_LATE, PlantVariant.CHARACTERISTICS)


def variant_scenario(sc, variant: PlantVariant | str):
    """The scenario ``sc`` with the scheme (and plant grid, sensor) of ``variant``, validated."""
    variant = PlantVariant(variant)
    grid = DelayStateKind.GRID.value
    if variant is PlantVariant.CHARACTERISTICS_HISTORY:
        d1 = sc.domain == "D1"
        period = min(sc.control_period, D1_RECOMMENDED_PERIOD) if d1 else sc.control_period
        return sc.with_overrides(scheme="characteristics", plant_cells=CHARACTERISTICS_CELLS,
                                 sensor="point" if d1 else "average", delay_state=DelayStateKind.HISTORY.value,
                                 control_period=period)
    if variant is PlantVariant.CHARACTERISTICS:
        return sc.with_overrides(scheme="characteristics", plant_cells=CHARACTERISTICS_CELLS, sensor="average",
                                 delay_state=grid)
    return sc.with_overrides(scheme="upwind", sensor="point", delay_state=grid)


def make_variant_plant(sc, variant: PlantVariant | str, history_span: float | None = None):
    """``(scenario, plant)`` of ``variant`` for the pair or preset ``sc`` (plant reset to t = 0).

    ``history_span`` [time units]: the history plant publishes at least this span (for controllers told
    of longer delays than its own, e.g. noisy samples); ignored by the grid-state variants.
    """
    variant = PlantVariant(variant)
    sc = variant_scenario(sc, variant)
    if variant is PlantVariant.CHARACTERISTICS_HISTORY:
        return sc, CharacteristicsPlant(sc, history_span=history_span)
    if variant is PlantVariant.CHARACTERISTICS:
        return sc, CharacteristicsPlant(sc)
    conv = UpwindConvention.PAPER if variant is PlantVariant.UPWIND else UpwindConvention.CONSISTENT_LATE
    return sc, UpwindPlant(sc, convention=conv)
