"""The kernel DeepONet (``--backend deeponet``): a learned delay -> kernel operator, the law assembled exactly.

Checked against the exact law built independently (solve_kernel + the same assembly) on delays the network was
not trained on (the paper's D2 family, another seed), on the grid state and on the outlet history, and for the
structure it claims: linear in the state, exactly the exact law in D1, any published grid, the NumPy forward
equal to the torch model it was trained as, and the delay filter for noisy samples."""

from __future__ import annotations

import numpy as np
import pytest

from controller.backends import make_backend
from controller.backstepping import solve_kernel, undelayed_kernel
from controller.delay_rules import filter_tau, sanitize_tau
from controller.learned import DEFAULT_CHECKPOINTS
from pide.delay import DelayDomainError, DelayProfile
from pide.delay_state import OutletHistory, history_length

S = np.linspace(0.0, 1.0, 21)
D1 = 3 + 0.5 * np.cos(5 * np.arccos(S))
D2 = 0.5 * np.exp(-1.6 * S)


def d2_draws(count, seed=777):
    """D2 delays of the paper's family from a seed the training data did not use."""
    rng = np.random.default_rng(seed)
    return [rng.uniform(0.4, 0.8) * np.exp(-rng.uniform(0.8, 2.4) * S) for _ in range(count)]


@pytest.fixture(scope="module")
def dn():
    return make_backend("deeponet")


def test_shipped_checkpoint_is_a_kernel_deeponet():
    from controller.learned import load_checkpoint

    ck = load_checkpoint(None, "deeponet")
    assert ck.kind == "kernel-deeponet" and ck.path == DEFAULT_CHECKPOINTS["deeponet"]
    assert ck.meta["envelope"]["classes"].keys() == {"D1", "D2"}


def test_in_D1_the_predicted_kernel_is_the_undelayed_one_and_the_law_is_the_exact_one(dn):
    """tau(1) >= 1: dK vanishes (the relu factor), K = K1 = the exact kernel, so U is the exact law bit for bit."""
    exact = make_backend("exact")
    prof = DelayProfile.from_samples(D1)
    assert np.array_equal(dn.kernel(prof).K, solve_kernel(prof, 20).K)
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    assert dn.control(D1, x, u) == exact.control(D1, x, u)
    H = history_length(D1.max(), 0.005)
    hist = OutletHistory(rng.normal(size=H), 0.005)
    assert dn.control(D1, x, hist) == exact.control(D1, x, hist)


def test_in_D2_the_kernel_and_the_law_match_the_exact_ones_on_unseen_delays(dn):
    """Held-out D2 delays: the whole kernel within 1 % (relative L2, the trained figure is ~0.1 %), U within 1.5 % of
    the exact law's on random states and histories (median below 0.5 %). A kernel that ignored the delay (K1 only)
    misses by far more, so the delay-dependent part is what is checked."""
    exact = make_backend("exact")
    rng = np.random.default_rng(1)
    k_err, u_err, k1_err = [], [], []
    for tau in d2_draws(12):
        prof = DelayProfile.from_samples(tau)
        K, Kp = solve_kernel(prof, 20).K, dn.kernel(prof).K
        iu = np.triu_indices(21)
        k_err.append(np.linalg.norm((Kp - K)[iu]) / np.linalg.norm(K[iu]))
        k1_err.append(np.linalg.norm((undelayed_kernel(20).K - K)[iu]) / np.linalg.norm(K[iu]))
        H = history_length(tau.max(), 0.005)
        t = np.arange(H) * 0.005
        y = np.sin(3 * t) + 0.3 * np.cos(11 * t + rng.uniform(0, 6))
        x = np.cos(2 * S + rng.uniform(0, 3))
        hist = OutletHistory(y, 0.005)
        U = exact.control(tau, x, hist)
        u_err.append(abs(dn.control(tau, x, hist) - U) / abs(U))
    assert max(k_err) < 0.01 and min(k1_err) > 0.3, (k_err, k1_err)
    assert np.median(u_err) < 0.005 and max(u_err) < 0.015, u_err


@pytest.mark.parametrize("form", ["grid", "history"])
def test_the_law_is_linear_in_the_state(dn, form):
    rng = np.random.default_rng(2)
    H = history_length(D2.max(), 0.005)

    def state():
        return rng.normal(size=21), (rng.normal(size=(21, 21)) if form == "grid" else rng.normal(size=H))

    (x1, z1), (x2, z2) = state(), state()
    wrap = (lambda z: z) if form == "grid" else (lambda z: OutletHistory(z, 0.005))
    a, b = 2.5, -0.75
    lhs = dn.control(D2, a * x1 + b * x2, wrap(a * z1 + b * z2))
    rhs = a * dn.control(D2, x1, wrap(z1)) + b * dn.control(D2, x2, wrap(z2))
    assert abs(lhs - rhs) <= 1e-12 * (abs(lhs) + 1)
    assert dn.control(D2, 0 * x1, wrap(0 * z1)) == 0.0


def test_one_network_serves_another_published_grid():
    """n = 40 (the branch reads the delay's spline at its 21 training points, the trunk the 41-point kernel grid):
    U within 2 % of the exact law at n = 40 (measured 0.6 %)."""
    s40 = np.linspace(0.0, 1.0, 41)
    tau = 0.55 * np.exp(-1.9 * s40)
    dn40, ex40 = make_backend("deeponet", n=40), make_backend("exact", n=40)
    x = np.cos(3 * s40) + s40 ** 2
    u = np.sin(2 * s40)[:, None] * np.cos(s40)[None, :]
    U = ex40.control(tau, x, u)
    assert abs(dn40.control(tau, x, u) - U) < 0.02 * abs(U)


def test_numpy_forward_equals_the_torch_model():
    torch = pytest.importorskip("torch")
    from controller.nets import KernelDeepONet, kernel_trunk_points
    from training.state_io import load_numpy_state

    b = make_backend("deeponet")
    ck = b.checkpoint
    model = KernelDeepONet(**ck.meta["model_args"])
    load_numpy_state(model, ck.tensors)
    model.eval()
    taus = np.stack(d2_draws(4, seed=5))
    with torch.no_grad():
        ref = model(torch.from_numpy(taus).float(), torch.from_numpy(kernel_trunk_points(20)).float()).double().numpy()
    got = np.stack([b.predict_dK(t) for t in taus])
    assert np.abs(got - ref).max() <= 1e-4 * np.abs(ref).max()


def test_the_delay_filter_keeps_clean_samples_and_removes_most_of_the_noise():
    """sigma = 0: the class projection only (an admissible delay unchanged); sigma = 0.05 on the paper's D2 delay:
    the filtered samples are closer to the truth than the measurement (RMS over 20 draws), admissible, finite."""
    assert np.array_equal(filter_tau(D2, sigma=0.0), sanitize_tau(D2))
    assert np.array_equal(filter_tau(D2, sigma=0.0), D2)
    rng = np.random.default_rng(3)
    raw, filt = [], []
    for _ in range(20):
        z = D2 + rng.normal(0.0, 0.05, D2.shape)
        f = filter_tau(z, sigma=0.05)
        assert np.isfinite(f).all() and f.min() > 0
        raw.append(np.sqrt(np.mean((z - D2) ** 2)))
        filt.append(np.sqrt(np.mean((f - D2) ** 2)))
    assert np.mean(filt) < 0.6 * np.mean(raw), (np.mean(filt), np.mean(raw))
    bad = D2.copy()
    bad[3] = np.nan
    assert np.isfinite(filter_tau(bad)).all()
    with pytest.raises(ValueError, match="sigma"):
        filter_tau(D2, sigma=-1.0)


def test_noisy_samples_the_clean_law_refuses_are_answered_with_the_filter():
    """A noisy measurement that is no admissible delay: the exact law and ``deeponet`` refuse it (as the exact law
    always has); with ``tau_noise`` (``deeponet-noisy`` by default) both answer, finite."""
    rng = np.random.default_rng(4)
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    for _ in range(50):
        z = D2 + rng.normal(0.0, 0.05, 21)
        try:
            DelayProfile.from_samples(z)
        except DelayDomainError:
            break
    else:  # pragma: no cover - the draw above always finds one
        pytest.fail("no inadmissible noisy draw")
    with pytest.raises(ValueError):
        make_backend("deeponet").control(z, x, u)
    assert np.isfinite(make_backend("exact", tau_noise=0.05).control(z, x, u))
    assert np.isfinite(make_backend("deeponet", tau_noise=0.05).control(z, x, u))


@pytest.mark.parametrize("case", ["paper-d1", "paper-d2"])
@pytest.mark.slow
def test_on_the_faithful_plant_the_learned_law_settles_by_itself_and_the_guard_keeps_it(case):
    """Exact transport (M = 200), the outlet history as the delay state, point sensors and a 0.005 control period in
    D1, averaged sensors in D2 (training.plants.variant_scenario): ``deeponet`` alone ends within 2x the exact law's
    ||x(T)|| (or below 0.05 ||x0||), and under ``--guard exact`` -- whose monitors read the history -- the learned law
    answers at least 95 % of the steps, also ending within 2x."""
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate
    from training.plants import make_variant_plant

    base = load_scenario(case, T=15.0)

    def run(backend):
        sc, plant = make_variant_plant(base, "characteristics-history")
        tr = simulate(sc, backend, plant=plant)
        nrm = tr.x_norm()
        return nrm[-1] / nrm[0], sc

    exact, sc = run(make_backend("exact"))
    alone, _ = run(make_backend("deeponet"))
    g = make_backend("deeponet", guard="exact", control_period=sc.control_period)
    guarded, _ = run(g)
    steps = g.telemetry().steps_by_law
    assert alone <= max(2 * exact, 0.05) and guarded <= max(2 * exact, 0.05), (alone, guarded, exact)
    assert steps.get("deeponet", 0) >= 0.95 * sum(steps.values()), steps


@pytest.mark.slow
def test_the_guard_catches_a_failing_learned_law_on_the_history(tmp_path):
    """The shipped kernel DeepONet with its delay-dependent kernel scaled by 2 (a real checkpoint, deliberately
    wrong) diverges on the faithful plant in D2; under the guard, whose monitors read the history and whose fallback
    is the history law, the loop ends within 2x the exact law's residual (or at round-off)."""
    from controller.learned import load_checkpoint, save_checkpoint
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate
    from training.plants import make_variant_plant

    ck = load_checkpoint(None, "deeponet")
    tensors = dict(ck.tensors)
    tensors["scale"] = (tensors["scale"] * 2.0).astype(tensors["scale"].dtype)
    weak = tmp_path / "weak_kernel_deeponet.safetensors"
    save_checkpoint(weak, tensors, {k: v for k, v in ck.meta.items() if k not in ("format", "weights_sha256")})
    base = load_scenario("paper-d2", T=15.0)

    def run(backend):
        sc, plant = make_variant_plant(base, "characteristics-history")
        nrm = simulate(sc, backend, plant=plant).x_norm()
        return nrm[-1] / nrm[0], sc

    exact, sc = run(make_backend("exact"))
    bad, _ = run(make_backend("deeponet", checkpoint=weak))
    g = make_backend("deeponet", checkpoint=weak, guard="exact", control_period=sc.control_period)
    guarded, _ = run(g)
    assert bad > 1.0, bad
    assert guarded <= max(2 * exact, 1e-9), (guarded, exact)
    assert g.telemetry().steps_by_law.get("exact", 0) > 0 and any(e.kind == "guard_switch" for e in g.drain_events())


def test_tau_noise_is_one_flag_for_the_laws_that_take_it(capsys):
    """--tau-noise reaches the backend in pide simulate; a backend without the filter and a bad value are one line."""
    from pide_cli.main import main

    assert main(["simulate", "--scenario", "paper-d2", "--T", "2", "--backend", "deeponet", "--tau-noise", "0.05"]) == 0
    for argv, word in ((["--backend", "fno", "--tau-noise", "0.05"], "does not apply to the fno backend"),
                       (["--backend", "exact", "--tau-noise", "nan"], "--tau-noise must be")):
        capsys.readouterr()
        assert main(["simulate", "--scenario", "paper-d2", "--T", "2", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], err


def test_dataset_and_training_commands_make_a_checkpoint_the_backend_loads(tmp_path, capsys):
    """`pide dataset --kernels` then `pide train --model deeponet` (tiny): the checkpoint carries its envelope, its
    learning curve falls, and the backend loads it and answers; an existing output is refused before any work."""
    pytest.importorskip("torch")
    from pide_cli.main import main

    data, ck = tmp_path / "k", tmp_path / "k.safetensors"
    assert main(["dataset", "--kernels", "--out", str(data), "--count", "60", "--quiet"]) == 0
    assert main(["train", "--model", "deeponet", "--data", str(data), "--out", str(ck), "--steps", "60",
                 "--quiet"]) == 0
    from controller.learned import load_checkpoint

    meta = load_checkpoint(ck, "kernel-deeponet").meta
    hist = meta["history"]
    assert meta["model"] == "kernel-deeponet" and {"D1", "D2"} <= set(meta["envelope"]["classes"])
    assert hist[-1]["val_dK_rel_mean"] < hist[0]["val_dK_rel_mean"], hist
    assert np.isfinite(make_backend("deeponet", checkpoint=ck).control(D2, np.ones(21), np.zeros((21, 21))))
    capsys.readouterr()
    assert main(["dataset", "--kernels", "--out", str(data), "--count", "60", "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
