"""One input layout for the learned operators: the ONNX, eager and TorchScript runtimes of every shipped
checkpoint and the training input path agree with the documented layout ``[u, tau tiled, x tiled]`` built
here independently, and a permuted layout would not pass. The learned backends take the delay state as
an outlet history by the one rule, and report their gain solves."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller.backends import make_backend
from controller.delay_rules import sanitize_tau_batch
from controller.input_layout import Channel, pack, state_size, unpack
from controller.learned import DEFAULT_CHECKPOINTS, load_checkpoint

OPERATORS = ("deeponet-state", "deeponet-state-noisy", "fno", "fno-noisy")
LEARNED = OPERATORS + ("gain-operator",)
SHIPPED = all(p.is_file() and (k == "gain-operator" or p.with_suffix(".onnx").is_file())
              for k, p in DEFAULT_CHECKPOINTS.items() if k in LEARNED)
needs = pytest.mark.skipif(not SHIPPED, reason="shipped checkpoints missing")
S = np.linspace(0.0, 1.0, 21)
#: |U_runtime - U_ref| <= AGREE * scale, scale = m * max_b(|U_ref| / m) (m the state size): float32 round-off.
#: Measured on these 16 states (2-core x86_64, onnxruntime 1.32, torch 2.13 CPU): at most 4.1e-7 (ONNX, DeepONet)
AGREE = 2e-6


def _states(B: int = 16):
    """Delays of both classes (half with noise), states spread over ten orders of magnitude."""
    rng = np.random.default_rng(11)
    taus = np.stack([0.5 * np.exp(-1.6 * S), 3 + 0.5 * np.cos(5 * np.arccos(S)), 0.4 * np.exp(-2.3 * S),
                     3.2 + 0.1 * S] * (B // 4))
    taus[B // 2:] += rng.normal(0, 0.05, taus[B // 2:].shape)
    x = rng.normal(size=(B, 21)) * np.exp(rng.uniform(-5, 5, (B, 1)))
    u = rng.normal(size=(B, 21, 21)) * np.exp(rng.uniform(-5, 5, (B, 1, 1)))
    return taus, x, u


def _documented_input(tau, x, u) -> np.ndarray:
    """``[u, tau tiled along r, x tiled along r]``, written out here without the layout module."""
    n1 = tau.shape[-1]
    tau_tiled = np.repeat(tau[:, :, None], n1, axis=2)
    x_tiled = np.repeat(x[:, :, None], n1, axis=2)
    return np.stack([u, tau_tiled, x_tiled], axis=1).astype(np.float32)


def test_pack_is_the_documented_layout_and_unpack_inverts_it():
    tau, x, u = _states(4)
    inp = pack(tau, x, u)
    assert inp.shape == (4, 3, 21, 21) and inp.dtype == np.float32
    np.testing.assert_array_equal(inp, _documented_input(tau, x, u))
    t2, x2, u2 = unpack(inp)
    np.testing.assert_array_equal(t2, tau.astype(np.float32))
    np.testing.assert_array_equal(x2, x.astype(np.float32))
    np.testing.assert_array_equal(u2, u.astype(np.float32))
    one = pack(tau[1], x[1], u[1])                                   # no batch axis
    np.testing.assert_array_equal(one, inp[1])
    m = np.sqrt(np.mean(u.astype(np.float32) ** 2, axis=(1, 2)) + np.mean(x.astype(np.float32) ** 2, axis=1))
    np.testing.assert_allclose(state_size(inp), m, rtol=1e-6)
    assert [c.name for c in Channel] == ["U", "TAU", "X"]


@needs
@pytest.mark.parametrize("name", OPERATORS)
@pytest.mark.slow
def test_runtimes_and_training_agree_on_the_shipped_checkpoint(name):
    import torch

    from training.state_io import model_from_checkpoint
    from training.train_operator import predict

    torch.set_num_threads(1)
    tau, x, u = _states()
    model = model_from_checkpoint(load_checkpoint(None, name))
    ref_inp = _documented_input(sanitize_tau_batch(tau), x, u)
    with torch.inference_mode():
        ref = model(torch.from_numpy(ref_inp)).double().numpy()
    m = state_size(ref_inp).astype(float)
    scale = m * np.max(np.abs(ref) / m)
    # the training input path (stack_input) feeds the network exactly the documented layout
    train = predict(model, sanitize_tau_batch(tau).astype(np.float32), x.astype(np.float32), u.astype(np.float32))
    np.testing.assert_array_equal(train, ref)
    for runtime in ("onnx", "eager", "torchscript"):
        b = make_backend(name, runtime=runtime)
        assert b.runtime == runtime
        single = np.array([b.control(tau[i], x[i], u[i]) for i in range(len(tau))])
        batch = b.control_batch(tau, x, u)
        for how, got in (("control", single), ("control_batch", batch)):
            err = np.max(np.abs(got - ref) / scale)
            assert err <= AGREE, f"{name} {runtime} {how}: {err:.3g} of the state's scale"
    # a permuted layout moves U far beyond that agreement, on every permutation of the channels
    for perm in itertools.permutations(range(3)):
        if perm == (0, 1, 2):
            continue
        with torch.inference_mode():
            moved = model(torch.from_numpy(np.ascontiguousarray(ref_inp[:, list(perm)]))).double().numpy()
        assert np.max(np.abs(moved - ref) / scale) > 5000 * AGREE, perm
    swapped = ref_inp.copy()
    swapped[:, 0] = np.swapaxes(swapped[:, 0], 1, 2)                 # u(r, s) instead of u(s, r)
    with torch.inference_mode():
        moved = model(torch.from_numpy(swapped)).double().numpy()
    assert np.max(np.abs(moved - ref) / scale) > 5000 * AGREE


@needs
def test_shipped_probes_are_reproduced_by_every_runtime_through_the_layout():
    """The recorded probe outputs of each checkpoint (made by training) come back through unpack -> control."""
    from controller.learned import probe_inputs

    for name in OPERATORS:
        ck = load_checkpoint(None, name)
        inp = probe_inputs(ck.n, int(ck.meta["probes"]["count"]), int(ck.meta["probes"]["seed"]))
        want = np.asarray(ck.meta["probes"]["U"])
        tau, x, u = unpack(inp)
        for runtime in ("onnx", "eager"):
            got = make_backend(name, runtime=runtime).control_batch(tau, x, u)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max(), err_msg=f"{name} {runtime}")


def _plant_pair(name: str, steps: int):
    """A point-sensor exact-transport plant publishing the grid, and the same plant publishing its history."""
    from pide.scenario import load_scenario
    from plant_sim.characteristics import CharacteristicsPlant

    grid = CharacteristicsPlant(load_scenario(name, scheme="characteristics", delay_state="grid"))
    hist = CharacteristicsPlant(load_scenario(name, scheme="characteristics", delay_state="history"))
    out = []
    for k in range(steps):
        og, oh = grid.observe(), hist.observe()
        assert oh.history is not None and oh.u.size == 0
        out.append((og, oh))
        U = 2.0 * np.sin(0.07 * k)
        grid.step(U)
        hist.step(U)
    return out


@needs
@pytest.mark.parametrize("name", LEARNED)
def test_a_history_state_gives_the_grid_of_the_one_rule(name):
    """Fed the outlet history of a real exact-transport plant, a learned backend answers exactly what it
    answers to that plant's own point-sensor grid; a batch of histories as a batch of grids."""
    from pide.delay_state import OutletHistory, history_to_grid

    b = make_backend(name)
    pairs = _plant_pair("paper-d2", 120)
    picked = pairs[40], pairs[80], pairs[119]
    for og, oh in picked:
        assert b.control(oh.tau, oh.x, oh.history) == b.control(og.tau, og.x, og.u)
        np.testing.assert_array_equal(history_to_grid(oh.history, oh.tau, 20), og.u)
    tau = np.stack([oh.tau for _, oh in picked])
    x = np.stack([oh.x for _, oh in picked])
    hist = OutletHistory(np.stack([oh.history.y for _, oh in picked]), picked[0][1].history.dt,
                         t=np.array([oh.history.t for _, oh in picked]))
    np.testing.assert_array_equal(b.control_batch(tau, x, hist),
                                  b.control_batch(tau, x, np.stack([og.u for og, _ in picked])))


@needs
def test_gain_solves_are_counted_where_there_are_some():
    """The gain operator counts one solve per delay whose gains it predicts (cache misses only); the
    neural operators have no gain solve and say 0."""
    rng = np.random.default_rng(2)
    taus = np.stack([0.5 * np.exp(-1.6 * S), 0.45 * np.exp(-1.2 * S), 3 + 0.3 * np.cos(4 * np.arccos(S))])
    x, u = rng.normal(size=(3, 21)), rng.normal(size=(3, 21, 21))
    g = make_backend("gain-operator", cache_size=2)
    assert g.telemetry().solves == 0
    g.control(taus[0], x[0], u[0])
    t = g.telemetry()
    assert t.solves == 1 and t.last_solve_s > 0
    g.control(taus[0], x[1], u[1])                                   # cached
    assert g.telemetry().solves == 1
    g.control_batch(taus, x, u)                                      # two new delays in one pass
    assert g.telemetry().solves == 3
    g.control(taus[0], x[0], u[0])                                   # evicted (cache of 2): solved again
    assert g.telemetry().solves == 4
    for name in ("deeponet-state", "fno"):
        b = make_backend(name)
        for tau in taus:
            b.control(tau, x[0], u[0])
        b.control_batch(taus, x, u)
        assert b.telemetry().solves == 0


@needs
def test_learned_capabilities_are_what_the_backends_do():
    """caches_gains <=> the factory takes cache_size; reports_solves: telemetry grows exactly on a new delay."""
    import inspect

    from controller.backends import REGISTRY
    from controller.backends.base import BackendCapabilities

    rng = np.random.default_rng(4)
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    for name in LEARNED:
        b = make_backend(name)
        caps = b.capabilities
        assert isinstance(caps, BackendCapabilities)
        module, factory = REGISTRY[name].split(":")
        make = getattr(__import__(module, fromlist=[factory]), factory)
        assert caps.caches_gains == ("cache_size" in inspect.signature(make).parameters), name
        assert caps.batched and caps.warm_up and caps.reports_solves and not caps.per_run_state, name
        before = b.telemetry().solves
        b.control(0.5 * np.exp(-1.7 * S), x, u)
        grew = b.telemetry().solves - before
        b.control(0.5 * np.exp(-1.7 * S), 2 * x, u)
        assert b.telemetry().solves - before == grew == (1 if caps.caches_gains else 0), name
