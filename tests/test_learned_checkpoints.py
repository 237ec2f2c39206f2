"""The shipped checkpoints: they load through make_backend, match the exact law on held-out states,
refuse another grid or plant, and the gain operator is exactly linear in the state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.backends import make_backend
from controller.learned import DEFAULT_CHECKPOINTS, CheckpointError, load_checkpoint

#: stated accuracy on the six fixed held-out states below (docs/LEARNED.md), |U_hat - U| / |U|:
#: (median, max). Measured for the shipped checkpoints: deeponet 1.6 % / 13 %, gain-operator 0.11 % / 4.7 %
#: (the largest errors on paper-d1 at t = 0.4, early in the transient).
TOLERANCE = {"deeponet": (0.03, 0.20), "gain-operator": (0.005, 0.08)}

pytestmark = pytest.mark.skipif(not all(p.is_file() for p in DEFAULT_CHECKPOINTS.values()),
                                reason="shipped checkpoints missing")


@pytest.fixture(scope="module")
def held_out_states():
    """States of the exact closed loop of the paper examples (never in any training set: the
    training pairs are random draws) at times where the state is far from converged and U is
    not near a zero crossing."""
    from plant_sim.closed_loop import simulate
    from pide.scenario import load_scenario

    out = []
    for name, times in (("paper-d1", (0.4, 2.0, 4.0)), ("paper-d2", (0.2, 0.5, 1.0))):
        sc = load_scenario(name, T=4.5)
        exact = make_backend("exact", n=sc.n)
        tr = simulate(sc, exact, keep_u=True)
        for t in times:
            k = int(round(t / sc.control_period))
            U = exact.control(sc.tau_samples(), tr.x[k], tr.u[k])
            out.append((name, sc.tau_samples(), tr.x[k], tr.u[k], U))
    return out


@pytest.mark.parametrize("kind", ["deeponet", "gain-operator"])
def test_shipped_checkpoint_matches_the_exact_law(kind, held_out_states):
    b = make_backend(kind)                    # default checkpoint path
    assert b.name == kind
    errs = []
    for name, tau, x, u, U in held_out_states:
        Uh = b.control(tau, x, u)
        assert np.isfinite(Uh)
        errs.append(abs(Uh - U) / abs(U))
    med, worst = TOLERANCE[kind]
    assert np.median(errs) <= med and max(errs) <= worst, f"{kind}: errors {np.round(errs, 4)}"


@pytest.mark.parametrize("kind", ["deeponet", "gain-operator"])
def test_checkpoint_is_self_describing(kind):
    ck = load_checkpoint(None, kind)
    for key in ("state_dict", "model_args", "normalization", "grid", "plant", "training", "dataset", "code",
                "metrics", "history"):
        assert key in ck
    assert ck["grid"]["n"] == 20 and len(ck["dataset"]["hash"]) == 16
    json.dumps({k: ck[k] for k in ("model_args", "normalization", "grid", "training", "metrics")})
    assert Path(DEFAULT_CHECKPOINTS[kind]).stat().st_size < 4_000_000


@pytest.mark.parametrize("kind", ["deeponet", "gain-operator"])
def test_checkpoint_for_another_grid_or_plant_is_refused(kind):
    with pytest.raises(CheckpointError, match=r"n=20.*n=40"):
        make_backend(kind, n=40)
    with pytest.raises(CheckpointError, match="f ="):
        make_backend(kind, n=20, f=lambda s, q: 5 * np.cos(2 * np.pi * q) + 5 * np.sin(2 * np.pi * s))
    with pytest.raises(CheckpointError, match="holds a"):
        other = "gain-operator" if kind == "deeponet" else "deeponet"
        make_backend(kind, checkpoint=DEFAULT_CHECKPOINTS[other])
    from pide.scenario import load_scenario

    sc = load_scenario("paper-d2")
    make_backend(kind, n=sc.n, c=sc.problem.c, f=sc.problem.f)        # the matching plant is accepted


def test_gain_operator_is_exactly_linear_in_the_state():
    b = make_backend("gain-operator")
    rng = np.random.default_rng(0)
    tau = 0.6 * np.exp(-2.0 * np.linspace(0, 1, 21))
    x1, x2 = rng.normal(size=21), rng.normal(size=21)
    u1, u2 = rng.normal(size=(21, 21)), rng.normal(size=(21, 21))
    a, c = 2.5, -0.75
    lhs = b.control(tau, a * x1 + c * x2, a * u1 + c * u2)
    rhs = a * b.control(tau, x1, u1) + c * b.control(tau, x2, u2)
    assert abs(lhs - rhs) <= 1e-12 * (abs(lhs) + 1)
    assert b.control(tau, np.zeros(21), np.zeros((21, 21))) == 0.0
    w, W = b.gains(tau)
    assert b.control(tau, x1, u1) == pytest.approx(w @ x1 + (W * u1).sum(), rel=1e-12)


def test_noisy_tau_never_gives_nan():
    rng = np.random.default_rng(1)
    tau = 0.5 * np.exp(-1.6 * np.linspace(0, 1, 21))
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    for kind in ("deeponet", "gain-operator"):
        b = make_backend(kind)
        for _ in range(20):
            noisy = tau + rng.normal(0, 0.2, 21)
            assert np.isfinite(b.control(noisy, x, u))


def test_deeponet_onnx_export_matches_its_checkpoint_and_torch():
    """The shipped ONNX export is the shipped checkpoint's folded network (hash), and runs it."""
    import numpy as np

    from controller.backends import make_backend
    from controller.learned import DEFAULT_CHECKPOINTS
    from controller.onnx_export import METADATA_KEY, file_sha256, onnx_path_for

    import onnxruntime as ort

    ck = DEFAULT_CHECKPOINTS["deeponet"]
    sess = ort.InferenceSession(str(onnx_path_for(ck)), providers=["CPUExecutionProvider"])
    assert sess.get_modelmeta().custom_metadata_map[METADATA_KEY] == file_sha256(ck)
    fast, eager = make_backend("deeponet"), make_backend("deeponet", runtime="eager")
    assert fast.runtime == "onnx" and eager.runtime == "eager"
    rng = np.random.default_rng(7)
    s = np.linspace(0, 1, 21)
    for tau in (0.5 * np.exp(-1.6 * s), 3 + 0.5 * np.cos(5 * np.arccos(s))):
        x = rng.normal(scale=3, size=21)
        u = rng.normal(scale=3, size=(21, 21))
        a, b = fast.control(tau, x, u), eager.control(tau, x, u)
        assert abs(a - b) <= 1e-4 * max(1.0, abs(b)), (a, b)
