"""The delayed PIDE: coefficient functions and their validation.

    x_t(s,t) = -x_s + int_s^1 f(s,q) x(q,t) dq + c(s) x(1, t - tau(s)),   s in (0, 1)
    x(0,t) = U(t),   x(s,0) = x0(s),   x(1,h) = 0 for h < 0

:class:`Problem` holds ``c``, ``f``, ``tau`` and ``x0`` as :class:`~pide.expr.Expression`
objects, so that a scenario can be written to and read from text; the argument order of
``f`` is ``f(s, q)`` (the paper's appendix and code use ``5cos(2 pi s) + 5 sin(2 pi q)``;
its text swaps s and q).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pide.delay import DelayDomainError, DelayProfile
from pide.errors import InputError, quote
from pide.expr import Expression

#: the paper's coefficients (numerical section).
PAPER_C = "20*(1-s)"
PAPER_F = "5*cos(2*pi*s) + 5*sin(2*pi*q)"
#: the order printed in the paper's text, selectable for comparison.
PAPER_F_TEXT_ORDER = "5*cos(2*pi*q) + 5*sin(2*pi*s)"
PAPER_X0 = "5*cos(4*arccos(s-0.2))"
PAPER_TAU_D1 = "3 + 0.5*cos(5*arccos(s))"
PAPER_TAU_D2 = "0.5*exp(-1.6*s)"

CHECK_POINTS = 1025


class ProblemError(InputError):
    """A coefficient function violates an assumption of the problem; the message says which and where."""


def paper_c() -> Expression:
    """The paper's ``c(s) = 20 (1 - s)``."""
    return Expression(PAPER_C, ("s",), "c")


def paper_f() -> Expression:
    """The paper's ``f(s, q) = 5 cos(2 pi s) + 5 sin(2 pi q)`` (appendix and code order)."""
    return Expression(PAPER_F, ("s", "q"), "f")


@dataclass
class Problem:
    """Coefficients of the delayed PIDE, as expressions.

    Parameters
    ----------
    c, tau, x0 : str or Expression
        Functions of ``s`` on [0, 1]. ``c(1)`` must be 0; ``tau`` must be in D.
    f : str or Expression
        Function of ``(s, q)`` on ``0 <= s <= q <= 1``.
    """

    c: Expression
    f: Expression
    tau: Expression
    x0: Expression
    _profile: DelayProfile | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        for name, vars_ in (("c", ("s",)), ("f", ("s", "q")), ("tau", ("s",)), ("x0", ("s",))):
            v = getattr(self, name)
            if not isinstance(v, Expression):
                setattr(self, name, Expression(str(v), vars_, name))

    @property
    def profile(self) -> DelayProfile:
        """The validated :class:`~pide.delay.DelayProfile` of ``tau`` (built once)."""
        if self._profile is None:
            self._profile = DelayProfile.from_callable(self.tau, name=f"tau = {self.tau.text}")
        return self._profile

    @property
    def domain(self) -> str:
        """``"D1"`` (tau(1) >= 1) or ``"D2"`` (tau(1) < 1)."""
        return self.profile.domain

    def validate(self) -> "Problem":
        """Check every assumption; raise :class:`ProblemError` naming the condition and the point.

        Checks: all functions finite on [0, 1] (f on the triangle); ``tau > 0``;
        ``tau'(s) < 1`` wherever ``tau(s) < s``; ``c(1) = 0``. Returns ``self``.
        """
        s = np.linspace(0.0, 1.0, CHECK_POINTS)
        for name in ("c", "x0"):
            expr = getattr(self, name)
            vals = expr(s)
            bad = ~np.isfinite(vals)
            if bad.any():
                i = int(np.argmax(bad))
                raise ProblemError(f"{name} = {quote(expr.text)}: not finite at s = {s[i]:.4g} ({vals[i]})")
        S, Q = np.meshgrid(s[::8], s[::8], indexing="ij")
        fv = self.f(S, Q)
        bad = ~np.isfinite(fv) & (S <= Q)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise ProblemError(f"f = {quote(self.f.text)}: not finite at (s, q) = ({S[i, j]:.4g}, {Q[i, j]:.4g})")
        c1 = float(self.c(np.array([1.0]))[0])
        if abs(c1) > 1e-12:
            raise ProblemError(f"c = {quote(self.c.text)}: c(1) = 0 is required (the kernel is continuous across "
                               f"q - s = tau(1) only then), got c(1) = {c1:.6g}")
        try:
            self._profile = None
            self.profile  # noqa: B018  (builds and validates)
        except DelayDomainError as exc:
            raise ProblemError(str(exc)) from None
        return self
