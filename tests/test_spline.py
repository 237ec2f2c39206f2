"""The NumPy not-a-knot spline behind DelayProfile equals SciPy's CubicSpline, and is exact on cubics."""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from pide.spline import UniformCubicSpline


@pytest.mark.parametrize("n", [4, 5, 6, 9, 21, 100, 2049])
@pytest.mark.parametrize("f", [lambda s: 1 + 0.5 * np.sin(7 * s), lambda s: np.exp(-3 * s) + 0.2,
                               lambda s: 0.4 * np.exp(-2.4 * s) + 0.1 * np.cos(20 * s)])
def test_the_spline_and_its_derivative_equal_scipys_not_a_knot_spline(n, f):
    s = np.linspace(0.0, 1.0, n)
    y = f(s)
    ref, ours = CubicSpline(s, y), UniformCubicSpline(y)
    h = 1.0 / (n - 1)
    q = np.concatenate([np.linspace(0.0, 1.0, 4001), [-h / 2, 1 + h / 2]])   # half a piece out: the end pieces go on
    scale = max(1.0, float(np.abs(ref.derivative()(q)).max()))
    assert np.abs(ours(q) - ref(q)).max() < 1e-13
    assert np.abs(ours.derivative(q) - ref.derivative()(q)).max() < 1e-13 * scale
    np.testing.assert_allclose(ours(s), y, rtol=0, atol=1e-15)   # through every sample


def test_a_cubic_is_reproduced_exactly_including_its_derivative():
    """Not-a-knot on a cubic is the cubic itself (a wrong boundary row, e.g. natural, would bend the ends)."""
    cubic = np.polynomial.Polynomial([0.3, -1.0, 2.0, 5.0])
    for n in (4, 7, 33):
        y = cubic(np.linspace(0.0, 1.0, n))
        sp = UniformCubicSpline(y)
        q = np.linspace(0.0, 1.0, 501)
        assert np.abs(sp(q) - cubic(q)).max() < 1e-13
        assert np.abs(sp.derivative(q) - cubic.deriv()(q)).max() < 1e-12


def test_the_spline_is_linear_in_its_samples():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=50), rng.normal(size=50)
    q = np.linspace(0.0, 1.0, 777)
    lhs = UniformCubicSpline(2.0 * a - 3.0 * b).derivative(q)
    rhs = 2.0 * UniformCubicSpline(a).derivative(q) - 3.0 * UniformCubicSpline(b).derivative(q)
    assert np.abs(lhs - rhs).max() < 1e-10 * np.abs(lhs).max()


def test_too_few_samples_are_refused():
    with pytest.raises(ValueError, match="N >= 4"):
        UniformCubicSpline(np.ones(3))
