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
    ("__import__('os').system('true')", "function \"__import__('os').system\" is not allowed"),
    ("__import__('os')", "function '__import__' is not allowed"),
    ("s.__class__", "attribute access ('.') is not allowed"),
    ("(lambda: 1)()", "'lambda' is not allowed"),
    ("clip(s, 1, 2, 3, 4)", "clip() takes 3 argument(s), got 5"),
    ("s" + "+s" * 70, "levels deep"),
    ("-" * 70 + "s", "levels deep"),
    ("s" + "+s" * 100_000, "longer than the limit of 2000 characters"),
    ("9" * 400 + " * s", "is too large"),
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


def test_messages_quote_at_most_about_80_characters_of_a_long_expression():
    with pytest.raises(ExpressionError) as exc:
        Expression("s" + " + s" * 300_000, name="tau")      # 1.2 MB
    assert len(str(exc.value)) < 200 and "(1200001 characters)" in str(exc.value)


@pytest.mark.parametrize("text", ["1/0*s + 1", "9**9**9", "10.0**400", "s**-1"])
def test_arithmetic_overflow_evaluates_to_non_finite_values_instead_of_raising(text):
    # 9**9**9 must not compute a 369-million-digit integer; the scenario check then reports "not finite"
    v = Expression(text, name="tau")(np.linspace(0.0, 1.0, 5))
    assert not np.isfinite(v).all()
