"""The plants' steps (in-place, padded history reads) equal the plain NumPy expressions they replace, bit for bit."""

import pytest

from pide.scenario import load_scenario
from plant_sim import kernels
from plant_sim.characteristics import CharacteristicsPlant, DelayedSource
from plant_sim.upwind import UpwindConvention, UpwindPlant


def _same(a, b) -> bool:
    """Equal bit for bit (NaN where NaN, the sign of zero included)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("convention", list(UpwindConvention))
@pytest.mark.parametrize("name", ["paper-d1", "paper-d2"])
def test_upwind_step_is_the_reference_step_bit_for_bit(name, convention, rng):
    sc = load_scenario(name, n=int(rng.integers(4, 25)))
    fast, ref = UpwindPlant(sc, convention), UpwindPlant(sc, convention)
    for k in range(300):
        U = float(rng.normal()) if k % 7 else -0.0
        fast.step(U)
        ref.step_reference(U)
        a, b = fast.observe(), ref.observe()
        assert _same(a.x, b.x) and _same(a.u, b.u), k


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.skipif(
    kernels.load() is None, reason="numba is not installed (the compiled substep is optional)"))])
@pytest.mark.parametrize("source", list(DelayedSource))
@pytest.mark.parametrize("name,over", [
    ("paper-d1", {"delay_state": "history"}), ("paper-d2", {}), ("paper-d1", {"sensor": "average"}),
    ("paper-d2", {"delay_state": "history", "sensor": "average"})])
def test_characteristics_step_is_the_reference_step_bit_for_bit(name, over, source, compiled, rng):
    """From t = 0 (every lag reaching before the start, and exactly the jump at t = 0 on some steps) to past the
    run's end (the history's buffer grows), for both delayed sources, both delay states and both sensors, with
    NumPy alone and with the compiled substep (numba, quadrature only)."""
    sc = load_scenario(name, n=20, T=4.0, scheme="characteristics", **over)
    fast = CharacteristicsPlant(sc, delayed_source=source)
    ref = CharacteristicsPlant(sc, delayed_source=source)
    fast.compiled = compiled and source is DelayedSource.QUADRATURE
    for k in range(sc.steps + 20):
        U = float(rng.normal())
        fast.step(U)
        ref.step_reference(U)
        a, b = fast.observe(), ref.observe()
        assert _same(a.x, b.x) and _same(a.u, b.u) and _same(fast.y[:fast.j + 1], ref.y[:ref.j + 1]), k
        if a.history is not None:
            assert _same(a.history.y, b.history.y), k
    assert fast.y.size > sc.steps * sc.substeps() + 2       # it grew
