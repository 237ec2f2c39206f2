"""Networks of the learned backends: shapes, parameter count, exact identities, the tau rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controller.delay_rules import sanitize_tau
from controller.nets import DeepONet, GainOperatorNet, branch_input, count_parameters, row_features, tau_features

S = np.linspace(0.0, 1.0, 21)


def test_deeponet_shapes_and_parameter_count():
    m = DeepONet(n=20)
    # conv1 3->64 (4864) + conv2 64->128 (204928) + fc 1152->256 (295168) + trunk 2->128->256 (33408)
    # + b0 (1) + head 441->256->128->1 (146177)
    assert count_parameters(m) == 684_546
    assert m.flat == 1152
    assert m.trunk().shape == (441, 256)
    x = torch.randn(5, 3, 21, 21)
    assert m(x).shape == (5,)
    assert m.branch(x).shape == (5, 256)


def test_branch_input_layout():
    tau, x = 3 + S, np.cos(S)
    u = np.outer(S, S)
    inp = branch_input(tau, x, u)
    assert inp.shape == (3, 21, 21) and inp.dtype == np.float32
    np.testing.assert_allclose(inp[0], u, rtol=1e-6)
    np.testing.assert_allclose(inp[1][:, 7], tau, rtol=1e-6)       # tau(s_i) on row i, tiled along r
    np.testing.assert_allclose(inp[2][:, 3], x, rtol=1e-6)


@pytest.mark.parametrize("scaling", ["none", "rms"])
def test_folded_deeponet_is_the_same_function(scaling):
    torch.manual_seed(0)
    m = DeepONet(n=20, state_scaling=scaling)
    m.set_normalization([0.1, 2.0, -0.3], [1.5, 0.7, 2.0], 0.2, 3.0)
    x = torch.randn(7, 3, 21, 21)
    f = m.folded()
    with torch.no_grad():
        np.testing.assert_allclose(f(x).numpy(), m(x).numpy(), rtol=1e-4, atol=1e-5)


def test_rms_scaling_makes_the_deeponet_homogeneous():
    torch.manual_seed(1)
    m = DeepONet(n=20, state_scaling="rms")
    x = torch.randn(4, 3, 21, 21)
    y = x.clone()
    y[:, 0] *= 7.5
    y[:, 2] *= 7.5                      # scale the state (u, x), keep tau
    with torch.no_grad():
        np.testing.assert_allclose(m(y).numpy(), 7.5 * m(x).numpy(), rtol=1e-4, atol=1e-6)
        z = x.clone()
        z[:, 0] = 0
        z[:, 2] = 0
        assert torch.all(m(z).abs() < 1e-6)          # zero state -> zero control


def test_gain_operator_shapes():
    g = GainOperatorNet(n=20)
    tau = torch.tensor(np.stack([3 + 0.5 * np.cos(5 * np.arccos(S)), 0.5 * np.exp(-1.6 * S)]), dtype=torch.float32)
    assert tau_features(tau).shape == (2, 42)
    assert row_features(tau).shape == (2, 21, g.n_row)
    assert g(tau).shape == (2, 21 + 441)
    w, W = g.gains(tau[1].numpy())
    assert w.shape == (21,) and W.shape == (21, 21)


def test_sanitize_tau_rule():
    clean_d2 = 0.5 * np.exp(-1.6 * S)
    clean_d1 = 3 + 0.5 * np.cos(5 * np.arccos(S))
    np.testing.assert_array_equal(sanitize_tau(clean_d2), clean_d2)   # admissible samples pass unchanged
    np.testing.assert_array_equal(sanitize_tau(clean_d1), clean_d1)
    rng = np.random.default_rng(0)
    for _ in range(200):
        noisy = clean_d2 + rng.normal(0, 0.05, S.size)
        noisy[rng.integers(0, 21)] = np.nan if rng.random() < 0.2 else noisy[0]
        t = sanitize_tau(noisy)
        assert np.isfinite(t).all() and t.min() >= 0.018 - 1e-15
        g = S - t
        pos = np.nonzero(g > 0)[0]
        if pos.size:                     # g increasing (tau' < 1) once positive
            assert np.all(np.diff(g[pos[0]:]) > 0)


def test_spectral_layer_is_the_fft_form_of_li_et_al():
    """The DFT-matrix Fourier layer equals pad -> rfft2 -> keep modes -> mix -> irfft2 -> crop."""
    from controller.nets import SpectralConv2d

    torch.manual_seed(0)
    sc = SpectralConv2d(21, 3, 6, 28)
    v = torch.randn(2, 3, 21, 21)
    X = torch.fft.rfft2(torch.nn.functional.pad(v, (0, 7, 0, 7)))
    k1 = torch.cat([torch.arange(6), torch.arange(28 - 5, 28)])
    W = torch.complex(sc.wr, sc.wi).reshape(6, 11, 3, 3).permute(2, 3, 1, 0)       # (c, o, k_s, k_r)
    Z = torch.einsum("bckl,cokl->bokl", X[:, :, k1, :6], W)
    full = torch.zeros(2, 3, 28, 15, dtype=torch.complex64)
    full[:, :, k1, :6] = Z
    ref = torch.fft.irfft2(full, s=(28, 28))[:, :, :21, :21]
    with torch.no_grad():
        np.testing.assert_allclose(sc(v).numpy(), ref.numpy(), atol=1e-6 * float(ref.abs().max()))


@pytest.mark.parametrize("kind", ["deeponet", "fno"])
def test_odd_readout_is_odd_and_homogeneous(kind):
    from controller.nets import FNO

    torch.manual_seed(2)
    m = DeepONet(n=20, state_scaling="rms", readout="odd") if kind == "deeponet" else \
        FNO(n=20, width=8, head=16, readout="odd")
    x = torch.randn(4, 3, 21, 21)
    y = x.clone()
    y[:, 0] *= -2.5
    y[:, 2] *= -2.5
    with torch.no_grad():
        np.testing.assert_allclose(m(y).numpy(), -2.5 * m(x).numpy(), rtol=1e-4, atol=1e-6)
        if kind == "deeponet":
            np.testing.assert_allclose(m.folded()(x).numpy(), m(x).numpy(), rtol=1e-4, atol=1e-5)


def test_numpy_gain_operator_equals_the_torch_model(tmp_path):
    """The backend's batched NumPy forward reproduces GainOperatorNet on the weights of a checkpoint."""
    from controller.backends import make_backend
    from training.state_io import write_model_checkpoint

    torch.manual_seed(3)
    g = GainOperatorNet(n=20, hidden=32, latent=8, row_hidden=16)
    with torch.no_grad():
        for p in g.parameters():
            p.add_(0.05 * torch.randn_like(p))
    from controller.learned import Envelope

    env = Envelope.of_delays(np.stack([0.5 * np.exp(-1.6 * S)]), np.ones((1, 21)), np.ones((1, 21, 21)))
    s = np.linspace(0, 1, 21)
    plant = {"c": "20*(1-s)", "f": "0", "c_samples": (20 * (1 - s)).tolist(), "f_samples": np.zeros((21, 21)).tolist()}
    path = tmp_path / "g.safetensors"
    write_model_checkpoint(path, g, {"model": "gain-operator", "model_args": {"n": 20, "hidden": 32, "latent": 8,
                                                                              "row_hidden": 16},
                                     "grid": {"n": 20}, "plant": plant, "envelope": env.to_dict()})
    b = make_backend("gain-operator", checkpoint=path)
    T = np.stack([0.5 * np.exp(-1.6 * S), 3 + 0.5 * np.cos(5 * np.arccos(S)), 0.4 * np.exp(-2.3 * S)])
    with torch.no_grad():
        want = g(torch.tensor(T, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(b.predict_flat_batch(T), want, rtol=2e-5, atol=2e-6 * np.abs(want).max())
