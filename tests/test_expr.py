import numpy as np
import pytest

from pide.expr import Expression, ExpressionError


def test_evaluates_numpy_math_vectorised():
    e = Expression("3 + 0.5*cos(5*arccos(s))")
    s = np.linspace(0, 1, 7)
    np.testing.assert_allclose(e(s), 3 + 0.5 * np.cos(5 * np.arccos(s)), rtol=0, atol=0)
    f = Expression("5*cos(2*pi*s) + 5*sin(2*pi*q)", ("s", "q"))
    assert f(np.array([0.25]), np.array([0.25]))[0] == pytest.approx(5.0)


def test_constant_is_broadcast():
    assert Expression("2.5")(np.zeros(4)).tolist() == [2.5] * 4


@pytest.mark.parametrize("text, fragment", [
    ("__import__('os').system('true')", "not allowed"),
    ("s.__class__", "Attribute is not allowed"),
    ("(lambda: 1)()", "not allowed"),
    ("open('x')", "function 'open' is not allowed"),
    ("foo + s", "unknown name 'foo'"),
    ("s +", "syntax error"),
    ("'abc'", "only numbers"),
    ("cos(s, key=1)", "keyword"),
])
def test_rejects_unsafe_or_invalid_text(text, fragment):
    with pytest.raises(ExpressionError) as exc:
        Expression(text, name="tau")
    assert fragment in str(exc.value)
    assert str(exc.value).startswith("tau:")
