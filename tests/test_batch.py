"""A batch of upwind plants steps as each of its members would alone."""

from __future__ import annotations

import numpy as np
import pytest

from plant_sim.batch import UpwindBatch, batch_key
from plant_sim.fleet import fleet_scenarios
from plant_sim.upwind import UpwindPlant


def _one_key(scenarios):
    keys_: dict = {}
    for sc in scenarios:
        keys_.setdefault(batch_key(sc), []).append(sc)
    return max(keys_.values(), key=len)


def test_a_batch_equals_its_members_stepped_alone():
    group = _one_key(fleet_scenarios(24, seed=3, family="both", T=1.0))
    assert len(group) >= 4 and len({tuple(sc.tau_samples()) for sc in group}) == len(group)   # distinct delays
    batch = UpwindBatch(group)
    alone = [UpwindPlant(sc) for sc in group]
    rng = np.random.default_rng(0)
    for _ in range(60):
        U = rng.normal(size=len(group))
        batch.step(U)
        for p, u in zip(alone, U, strict=True):
            p.step(float(u))
    for g, p in enumerate(alone):
        o = batch.observe(g)
        scale = np.abs(p.x).max()
        assert o.k == p.k == 60 and o.t == p.t
        np.testing.assert_allclose(o.x, p.x, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(o.u, p.u, rtol=0, atol=1e-12 * max(scale, np.abs(p.u).max()))
        np.testing.assert_array_equal(o.tau, p.tau)


def test_a_batch_refuses_what_it_cannot_step_together():
    scs = fleet_scenarios(24, seed=3, family="both", T=1.0)
    keys_ = {}
    for sc in scs:
        keys_.setdefault(batch_key(sc), sc)
    if len(keys_) >= 2:
        with pytest.raises(ValueError, match="must share grid, step, substeps"):
            UpwindBatch(list(keys_.values())[:2])
    b = UpwindBatch(_one_key(scs))
    with pytest.raises(ValueError, match="finite controls"):
        b.step(np.full(b.size, np.nan))


def test_the_exact_law_of_a_batch_stacks_the_gains_and_equals_each_state_alone():
    from controller.backends import make_backend

    scs = fleet_scenarios(12, seed=5, family="both", T=1.0)
    taus = np.stack([sc.tau_samples() for sc in scs])
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=(12, 21)), rng.normal(size=(12, 21, 21))
    alone = np.array([make_backend("exact", n=20).control(taus[i], x[i], u[i]) for i in range(12)])
    tol = dict(rtol=0, atol=0)                         # bit for bit: a lockstep run served in a batch equals simulate
    b = make_backend("exact", n=20, cache_size=10)     # a stack of at most 10 delays
    assert b.capabilities.batched
    first, second = slice(0, 8), slice(4, 12)          # 8 delays, then 4 of them and 4 new: the stack starts afresh
    for _ in range(2):
        np.testing.assert_allclose(b.control_batch(taus[first], x[first], u[first]), alone[first], **tol)
        np.testing.assert_allclose(b.control_batch(taus[second], x[second], u[second]), alone[second], **tol)
    Ub = b.control_batch(taus, x, u)                   # 12 distinct delays > 10: answered one by one
    np.testing.assert_allclose(Ub, alone, **tol)
    # a permuted batch gives the permuted answers (rows are not mixed up by the gather)
    perm = rng.permutation(12)
    np.testing.assert_array_equal(b.control_batch(taus[perm], x[perm], u[perm]), Ub[perm])
