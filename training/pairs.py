"""The random pairs ``(x0, tau)`` of the paper's families that every learned backend's data is drawn from.

Pair ``k`` of class ``Dc`` is drawn from ``numpy.random.default_rng([seed, c, k])``
(:func:`draw_pair`), so a pair does not depend on how many others are drawn; pairs are split into
train / validation / test **by pair**, stratified by class (:func:`split_pairs`); and
:func:`scenario_for_pair` is the closed-loop scenario of a pair (the preset of its class with the
drawn functions). Used by both data sets (:mod:`training.dataset`, :mod:`training.operator_data`),
the trainers' validation loops and the evaluation.
"""

from __future__ import annotations

import numpy as np

__all__ = ["split_pairs", "draw_pair", "scenario_for_pair"]


def split_pairs(n_d1: int, n_d2: int, seed: int, fractions=(0.8, 0.1, 0.1)) -> dict[tuple[int, int], str]:
    """Assign every pair to one split, stratified by class.

    Parameters
    ----------
    n_d1, n_d2 : int
        Number of D1 and D2 pairs.
    seed : int
        Split seed (the data set seed).
    fractions : tuple of float
        Train / validation / test fractions.

    Returns
    -------
    dict
        ``(class, k) -> split`` for class 1 or 2 and ``k`` the pair index within its class.
        With at least 3 pairs in a class, validation and test get at least one each.
    """
    out: dict[tuple[int, int], str] = {}
    for cls, count in ((1, n_d1), (2, n_d2)):
        perm = np.random.default_rng([seed, 99, cls]).permutation(count)
        n_val = int(round(fractions[1] * count))
        n_test = int(round(fractions[2] * count))
        if count >= 3:
            n_val, n_test = max(n_val, 1), max(n_test, 1)
        n_train = count - n_val - n_test
        for pos, k in enumerate(perm):
            out[(cls, int(k))] = "train" if pos < n_train else ("val" if pos < n_train + n_val else "test")
    return out


def draw_pair(seed: int, cls: int, k: int) -> tuple[str, str, dict]:
    """Draw pair ``k`` of class ``D{cls}`` from the paper's families (:mod:`pide.families`).

    Returns
    -------
    x0, tau : str
        Expressions of ``s`` (:mod:`pide.expr`).
    params : dict
        The drawn coefficients, the expressions and the class.

    Raises
    ------
    ValueError
        If the drawn delay is not in its class (checked again here with
        :class:`pide.delay.DelayProfile`, on top of the check in ``pide.families``).
    """
    from pide import families
    from pide.delay import DelayProfile
    from pide.expr import Expression

    rng = np.random.default_rng([seed, cls, k])
    tau = families.random_tau(rng, f"D{cls}")
    x0 = families.random_x0(rng)
    prof = DelayProfile.from_callable(Expression(tau.text, ("s",), "tau"), name=f"D{cls} pair {k}: tau = {tau.text}")
    if prof.domain != f"D{cls}":
        raise ValueError(f"D{cls} pair {k}: drawn tau = {tau.text} is in {prof.domain}, not D{cls}")
    return x0.text, tau.text, {"x0": x0.text, "tau": tau.text, **x0.params, **tau.params, "domain": f"D{cls}"}


def scenario_for_pair(seed: int, cls: int, k: int, n: int = 20, T: float = 15.0, scheme: str = "upwind"):
    """The scenario of pair ``k`` of class ``D{cls}``: preset ``paper-d{cls}`` (its c, f, control
    period) with the drawn ``x0`` and ``tau``, horizon ``T``, grid ``n`` and plant ``scheme``.

    The draw is attached as ``sc._pide_params`` (a dict).
    """
    from pide.scenario import Scenario, load_scenario

    x0, tau, params = draw_pair(seed, cls, k)
    d = load_scenario(f"paper-d{cls}").to_dict()
    d["functions"].update({"x0": x0, "tau": tau})
    d["grid"]["n"] = int(n)
    d["time"]["T"] = float(T)
    d["plant"]["scheme"] = scheme
    d.pop("domain", None)
    sc = Scenario.from_dict(d, name=f"D{cls}-pair-{k}").validate()
    sc._pide_params = params
    return sc
