"""Neural networks of the learned backends, in plain PyTorch (pure: no I/O).

Two models approximate the backstepping law of the delayed PIDE on the published
grid ``s_i = i/n``, ``r_j = j/n`` (``n = 20`` in the paper):

:class:`DeepONet`
    The paper's operator ``(tau, x, u) -> U`` (section "Numerical Results").
    Branch: two 5x5 stride-2 convolutions (3 -> 64 -> 128 channels, ReLU) on the
    ``3 x 21 x 21`` input ``[u, tau tiled, x tiled]`` (:mod:`controller.input_layout`, the
    one definition of that layout and of its state scaling), flattened (128*3*3 = 1152)
    and a fully connected layer 1152 -> 256 (ReLU).
    Trunk: fully connected layers on the 441 grid points ``(s, r)``:
    ``441 x 2 -> 441 x 128 -> 441 x 256`` (ReLU).
    Output: the DeepONet inner product over the ``p = 256`` latent features,
    ``G[b, k] = sum_p branch[b, p] * trunk[k, p] + b0``, one value per grid point
    (shape ``(B, 441)``), then a projection head 441 -> 256 -> 128 -> 1 (ReLU)
    that reduces the 441 point values to the scalar ``U``.  This reduction is
    the one of the paper's published code (deepxde ``DeepONetCartesianProd``
    followed by three linear layers); the paper's text does not say how the
    441 values become one ``U``.  Parameter count: 684 546 (the paper's text says
    "approximately 3 million"; the layers it describes cannot reach that, its
    own code's variant has 758 466).
    Input and output normalisation are buffers of the model, so ``forward``
    takes physical inputs and returns ``U`` in physical units.

:class:`GainOperatorNet`
    A neural operator ``tau -> (w_x, W_u)``, the gain arrays of the exact law
    (``U = w_x @ x + (W_u * u).sum()``): a global encoder of ``tau``
    (:func:`tau_features`: ``log tau``, because the D2 family spans a decade, and
    ``s_i / tau_i``), an MLP head for ``w_x``, and one MLP shared by the rows of
    ``W_u`` that sees the row's own features (:func:`row_features`: where the law
    reads ``u`` on that row, with hat functions of the r-grid) and the global
    embedding.  ``U`` is then computed exactly as a dot product, so it is
    exactly linear in ``(x, u)``.

Delay samples made non-physical by measurement noise go through
:func:`controller.delay_rules.sanitize_tau` (positive floor, then projection onto the admissible class)
before any learned model sees them; the rule never produces NaN.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from controller.delay_rules import TAU_FLOOR, sanitize_tau
from controller.input_layout import N_CHANNELS, STATE_CHANNELS, Channel, pack

#: channel indices of the network input (:mod:`controller.input_layout`) as plain ints, for tensor indexing
_U, _X = int(Channel.U), int(Channel.X)


def tau_features(tau: torch.Tensor) -> torch.Tensor:
    """Input features of the gain operator.

    Parameters
    ----------
    tau : Tensor, shape (B, n+1)
        Delay samples (already sanitized, positive), seconds.

    Returns
    -------
    Tensor, shape (B, 2(n+1))
        ``[log tau, clip(s / tau, 0, 2)]``: ``log tau`` because the D2 family
        spans a decade (0.036 .. 0.8), ``s/tau`` because the law reads the delay
        state at ``r = p/tau(q)``.
    """
    n1 = tau.shape[-1]
    s = torch.linspace(0.0, 1.0, n1, dtype=tau.dtype, device=tau.device)
    return torch.cat([torch.log(tau), torch.clamp(s / tau, 0.0, 2.0)], dim=-1)


# --------------------------------------------------------------------------- DeepONet
#: the branch input ``[u, tau tiled, x tiled]`` of one state or a batch: :func:`controller.input_layout.pack`
branch_input = pack


def trunk_grid(n: int) -> torch.Tensor:
    """The ``(n+1)^2`` trunk points ``(s_i, r_j)``, row-major in ``(i, j)``, shape ((n+1)^2, 2)."""
    g = torch.linspace(0.0, 1.0, n + 1)
    s, r = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([s.reshape(-1), r.reshape(-1)], dim=1)


def _check_readout(readout: str, odd_eps: float) -> None:
    if readout not in ("direct", "odd"):
        raise ValueError(f"readout must be 'direct' or 'odd', not {readout!r}")
    if not 0 < float(odd_eps) <= 1:
        raise ValueError(f"odd_eps must be in (0, 1], not {odd_eps!r}")


def state_size(inp: torch.Tensor) -> torch.Tensor:
    """The state's size ``m = (mean_ij u^2 + mean_i x^2)^(1/2)``, shape (B,), of inputs (B, 3, n+1, n+1).

    The torch form of :func:`controller.input_layout.state_size` (the ``rms`` scaling convention).
    """
    return torch.sqrt(inp[:, _U].square().mean(dim=(1, 2)) + inp[:, _X, :, 0].square().mean(dim=1))


def _channel_weights(state: float | torch.Tensor, other: float | torch.Tensor) -> list:
    """Per channel of the input layout: ``state`` for the state channels (u, x), ``other`` for the delay."""
    return [state if c in STATE_CHANNELS else other for c in Channel]


def _state_weights(m: torch.Tensor) -> torch.Tensor:
    """Channel weights ``(1/m, 1, 1/m)``, shape (B, 3, 1, 1), that scale the state channels to unit size.

    ``m`` is floored only inside the division: the zero state stays zero, and the output, multiplied by the
    unfloored ``m``, is exactly 0 there, as the exact law's.
    """
    r = 1.0 / m.clamp_min(1e-30)
    return torch.stack(_channel_weights(r, torch.ones_like(m)), dim=1)[:, :, None, None]


def odd_readout(fn, z: torch.Tensor, eps: float) -> torch.Tensor:
    """``(fn(z+) - fn(z-)) / (2 eps)`` where ``z+-`` are ``z`` with the state channels (u, x) times ``+-eps``.

    ``fn`` maps a batch (B, 3, n+1, n+1) to (B,); both signs go through one call of batch 2B.
    The result is exactly odd in the state and, as ``eps -> 0``, the slope of ``fn`` at the zero
    state in the direction ``z``.
    """
    w = torch.tensor(_channel_weights(eps, 1.0), dtype=z.dtype, device=z.device)[None, :, None, None]
    wn = torch.tensor(_channel_weights(-eps, 1.0), dtype=z.dtype, device=z.device)[None, :, None, None]
    y = fn(torch.cat([z * w, z * wn], dim=0))
    B = z.shape[0]
    return (y[:B] - y[B:]) / (2.0 * eps)


class DeepONet(nn.Module):
    """The paper's DeepONet ``(tau, x, u) -> U``; see the module docstring.

    Parameters
    ----------
    n : int
        Grid intervals; the input is ``3 x (n+1) x (n+1)``.
    channels : tuple of int
        Output channels of the two convolutions.
    kernel, stride : int
        Convolution kernel size and stride.
    p : int
        Latent width shared by branch and trunk (256 in the paper).
    trunk_hidden : int
        Hidden width of the trunk (128 in the paper).
    head : tuple of int
        Hidden widths of the projection head 441 -> ... -> 1.
    state_scaling : {"none", "rms"}
        ``"none"``: the paper's network as is.  ``"rms"``: the state channels
        ``u`` and ``x`` are divided by the state's size
        ``m = (mean(u^2) + mean(x^2))^{1/2}`` before the network and the output is
        multiplied by ``m``; the exact law is linear in ``(x, u)``, so this makes
        the learned law positively homogeneous of degree 1 like the exact one
        (``U = 0`` at the zero state, equal relative accuracy at every amplitude).
        The layers are unchanged; only the normalisation differs.
    readout : {"direct", "odd"}
        ``"direct"``: the network's output. ``"odd"``: the odd small-signal readout
        ``(N(tau, eps z) - N(tau, -eps z)) / (2 eps)`` of the scaled state ``z`` (see
        :func:`odd_readout`): odd in the state like the exact law, and, for small ``eps``, the
        network's slope in the state at the origin, so the learned law is close to linear in
        the state whatever the state distribution. Two passes of the same layers.
    odd_eps : float
        ``eps`` of the odd readout (the state channels' amplitude inside the network).
    """

    def __init__(self, n: int = 20, channels=(64, 128), kernel: int = 5, stride: int = 2,
                 p: int = 256, trunk_hidden: int = 128, head=(256, 128), state_scaling: str = "none",
                 readout: str = "direct", odd_eps: float = 0.1):
        super().__init__()
        if state_scaling not in ("none", "rms"):
            raise ValueError(f"state_scaling must be 'none' or 'rms', not {state_scaling!r}")
        self.state_scaling = state_scaling
        _check_readout(readout, odd_eps)
        self.readout, self.odd_eps = readout, float(odd_eps)
        self.n = int(n)
        n1 = self.n + 1
        c1, c2 = channels
        self.conv1 = nn.Conv2d(N_CHANNELS, c1, kernel, stride=stride)
        self.conv2 = nn.Conv2d(c1, c2, kernel, stride=stride)
        side = (n1 - kernel) // stride + 1
        side = (side - kernel) // stride + 1
        if side < 1:
            raise ValueError(f"grid n={n} too small for two {kernel}x{kernel} stride-{stride} convolutions")
        self.flat = c2 * side * side
        self.fc_branch = nn.Linear(self.flat, p)
        self.trunk1 = nn.Linear(2, trunk_hidden)
        self.trunk2 = nn.Linear(trunk_hidden, p)
        self.b0 = nn.Parameter(torch.zeros(1))
        widths = [n1 * n1, *head, 1]
        self.head = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.register_buffer("grid", trunk_grid(self.n))
        # normalisation: per-channel input mean/std, output mean/std (physical units)
        self.register_buffer("in_mean", torch.zeros(N_CHANNELS))
        self.register_buffer("in_std", torch.ones(N_CHANNELS))
        self.register_buffer("out_mean", torch.zeros(()))
        self.register_buffer("out_std", torch.ones(()))

    def set_normalization(self, in_mean, in_std, out_mean, out_std) -> None:
        """Store normalisation constants: per input channel (:class:`controller.input_layout.Channel` order
        ``u, tau, x``) mean and std of the state-scaled input, and the mean and std of ``U / m``."""
        self.in_mean.copy_(torch.as_tensor(in_mean, dtype=torch.float32))
        self.in_std.copy_(torch.as_tensor(in_std, dtype=torch.float32).clamp_min(1e-8))
        self.out_mean.copy_(torch.as_tensor(out_mean, dtype=torch.float32))
        self.out_std.copy_(torch.as_tensor(out_std, dtype=torch.float32).clamp_min(1e-8))

    def state_scale(self, inp: torch.Tensor) -> torch.Tensor:
        """Per-sample state size ``m``, shape (B,): RMS of the ``u`` and ``x`` channels (1 without scaling)."""
        if self.state_scaling == "none":
            return torch.ones(inp.shape[0], dtype=inp.dtype, device=inp.device)
        return state_size(inp)

    def scaled_input(self, inp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(input with u, x divided by m, m)``; the identity without scaling."""
        m = self.state_scale(inp)
        if self.state_scaling == "none":
            return inp, m
        w = _state_weights(m)
        return inp * w, m

    def branch(self, inp: torch.Tensor) -> torch.Tensor:
        """Branch features, shape (B, p), of an input of shape (B, 3, n+1, n+1) (already state-scaled)."""
        z = (inp - self.in_mean[:, None, None]) / self.in_std[:, None, None]
        z = torch.relu(self.conv1(z))
        z = torch.relu(self.conv2(z))
        return torch.relu(self.fc_branch(z.flatten(1)))

    def trunk(self) -> torch.Tensor:
        """Trunk features of the grid points, shape ((n+1)^2, p)."""
        return torch.relu(self.trunk2(torch.relu(self.trunk1(self.grid))))

    def forward_normalized(self, inp: torch.Tensor) -> torch.Tensor:
        """Normalised prediction ``(U / m - out_mean) / out_std``, shape (B,), of a state-scaled input."""
        g = self.branch(inp) @ self.trunk().T + self.b0          # (B, (n+1)^2)
        for i, lin in enumerate(self.head):
            g = lin(g)
            if i < len(self.head) - 1:
                g = torch.relu(g)
        return g[:, 0]

    def predict_normalized(self, z: torch.Tensor) -> torch.Tensor:
        """:meth:`forward_normalized` through the model's readout (``"odd"``: :func:`odd_readout`)."""
        if self.readout == "odd":
            return odd_readout(self.forward_normalized, z, self.odd_eps)
        return self.forward_normalized(z)

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        """Control ``U`` in physical units, shape (B,), of physical inputs of shape (B, 3, n+1, n+1)."""
        z, m = self.scaled_input(inp)
        return (self.predict_normalized(z) * self.out_std + self.out_mean) * m

    @torch.no_grad()
    def folded(self) -> nn.Module:
        """An exactly equivalent inference module with the trunk folded in.

        The trunk does not depend on the input, so ``head[0](branch @ trunk.T + b0)``
        is one affine map ``p -> head[0].out_features``; the folded module skips
        the 441-point product.  Output: physical ``U``, shape (B,).
        """
        return _FoldedDeepONet(self)


class _FoldedDeepONet(nn.Module):
    """Inference-only DeepONet with trunk and first head layer merged (see :meth:`DeepONet.folded`)."""

    def __init__(self, net: DeepONet):
        super().__init__()
        with torch.no_grad():
            T = net.trunk()                                      # (441, p)
            W0, c0 = net.head[0].weight, net.head[0].bias        # (h, 441), (h,)
            W = W0 @ T                                           # (h, p)
            c = c0 + net.b0 * W0.sum(dim=1)
            scale = (1.0 / net.in_std)
            self.register_buffer("scale", scale[:, None, None].clone())
            self.register_buffer("shift", (-net.in_mean * scale)[:, None, None].clone())
            self.conv1 = _copy(net.conv1)
            self.conv2 = _copy(net.conv2)
            self.fc_branch = _copy(net.fc_branch)
            self.fused = nn.Linear(W.shape[1], W.shape[0])
            self.fused.weight.copy_(W)
            self.fused.bias.copy_(c)
            self.rest = nn.ModuleList(_copy(m) for m in net.head[1:])
            self.register_buffer("out_std", net.out_std.clone())
            self.register_buffer("out_mean", net.out_mean.clone())
            self.rms = net.state_scaling == "rms"
            self.odd = net.readout == "odd"
            self.odd_eps = net.odd_eps

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        if self.rms:
            m = state_size(inp)
            w = _state_weights(m)
            inp = inp * w
        else:
            m = torch.ones(inp.shape[0], dtype=inp.dtype, device=inp.device)
        if self.odd:
            y = odd_readout(self._normalized, inp, self.odd_eps)
        else:
            y = self._normalized(inp)
        return (y * self.out_std + self.out_mean) * m

    def _normalized(self, inp: torch.Tensor) -> torch.Tensor:
        z = inp * self.scale + self.shift
        z = torch.relu(self.conv1(z))
        z = torch.relu(self.conv2(z))
        z = torch.relu(self.fc_branch(z.flatten(1)))
        z = torch.relu(self.fused(z))
        n = len(self.rest)
        for i, lin in enumerate(self.rest):
            z = lin(z)
            if i < n - 1:
                z = torch.relu(z)
        return z[:, 0]


def _copy(m: nn.Module) -> nn.Module:
    import copy

    return copy.deepcopy(m)


# --------------------------------------------------------------------------- gain operator
from controller.gain_features import ROW_OFFSETS, spline_matrix  # noqa: E402  (NumPy, shared with the backend)


def row_features(tau: torch.Tensor, spline: torch.Tensor | None = None) -> torch.Tensor:
    """Per-row input features of the gain operator.

    Row ``i`` of ``W_u`` weighs ``u(s_i, r_j)``; the exact law reads ``u`` at
    ``(q, p / tau(q))`` for ``q`` near ``s_i`` (bilinear interpolation) and
    ``p <= min(q, tau(q))``, so the row's entries are (integrated) hat functions
    of ``rho(q) = q / tau(q)`` — kinks that a global MLP fits poorly.

    Parameters
    ----------
    tau : Tensor, shape (B, n+1)
        Delay samples (positive), seconds.
    spline : Tensor, shape (9, n+1, n+1), optional
        :func:`spline_matrix` of the grid (computed when omitted).

    Returns
    -------
    Tensor, shape (B, n+1, 3 + 9 (n+1))
        For each row ``i``: ``[s_i, log tau_i, rho_i]`` and, for the nine points
        ``q = s_i + o h`` with ``o`` in :data:`ROW_OFFSETS` (clipped to [0, 1]; tau from
        the cubic spline of the samples, floored at 1e-3), the hats
        ``hat_j(rho(q))`` of the r-grid nodes ``r_j = j/n``, ``rho`` clipped to [0, 1.5].
    """
    n1 = tau.shape[-1]
    n = n1 - 1
    if spline is None:
        spline = torch.as_tensor(spline_matrix(n), dtype=tau.dtype, device=tau.device)
    s = torch.linspace(0.0, 1.0, n1, dtype=tau.dtype, device=tau.device)
    nodes = torch.arange(n1, dtype=tau.dtype, device=tau.device)
    rho0 = torch.clamp(s / tau, 0.0, 1.5)
    feats = [s.expand_as(tau)[..., None], torch.log(tau)[..., None], rho0[..., None]]
    tq_all = torch.einsum("kim,bm->bki", spline.to(tau.dtype), tau).clamp_min(1e-3)   # (B, K, n+1)
    for k, o in enumerate(ROW_OFFSETS):
        q = torch.clamp(s + o / n, 0.0, 1.0)
        rho = torch.clamp(q / tq_all[:, k], 0.0, 1.5)
        feats.append(torch.clamp(1.0 - torch.abs(rho[..., None] * n - nodes), min=0.0))
    return torch.cat(feats, dim=-1)


def _mlp(widths, act_last: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2 or act_last:
            layers.append(nn.GELU(approximate="tanh"))
    return nn.Sequential(*layers)


class GainOperatorNet(nn.Module):
    """Operator ``tau -> (w_x, W_u)``; see the module docstring.

    Structure (all activations tanh-GELU):

    - a global encoder ``E``: :func:`tau_features` (``2(n+1)``) -> ``hidden`` -> ``latent``;
    - ``w_x = H(E(tau))``, an MLP head ``latent -> hidden -> n+1``;
    - row ``i`` of ``W_u`` is ``R([row_features_i, E(tau)]) + sum_k alpha[i, k] hat(rho(q_ik))``:
      one MLP shared by all rows, ``n_row + latent -> row_hidden -> row_hidden -> n+1``,
      plus a term linear in the hat features with one learned coefficient per
      row and point (the exact law's point term ``-int c(q) u(q, q/tau(q)) dq`` has
      exactly this form, up to the interpolation of tau).

    Inputs are standardised (stored means/stds), outputs are scaled by one
    global constant per array (so the loss is the error of ``U`` on a state of
    unit size).

    Parameters
    ----------
    n : int
        Grid intervals.
    hidden : int
        Width of the encoder and of the ``w_x`` head.
    latent : int
        Size of the global embedding.
    row_hidden : int
        Width of the row MLP.
    """

    def __init__(self, n: int = 20, hidden: int = 256, latent: int = 64, row_hidden: int = 128):
        super().__init__()
        self.n = int(n)
        n1 = self.n + 1
        self.n_in = 2 * n1
        self.n_row = 3 + len(ROW_OFFSETS) * n1
        self.n_out = n1 + n1 * n1
        self.encoder = _mlp([self.n_in, hidden, hidden, latent], act_last=True)
        self.wx_head = _mlp([latent, hidden, n1])
        self.row_mlp = _mlp([self.n_row + latent, row_hidden, row_hidden, n1])
        self.alpha = nn.Parameter(torch.zeros(n1, len(ROW_OFFSETS)))
        self.register_buffer("spline", torch.as_tensor(spline_matrix(self.n), dtype=torch.float32))
        self.register_buffer("feat_mean", torch.zeros(self.n_in))
        self.register_buffer("feat_std", torch.ones(self.n_in))
        self.register_buffer("row_mean", torch.zeros(self.n_row))
        self.register_buffer("row_std", torch.ones(self.n_row))
        self.register_buffer("out_mean", torch.zeros(self.n_out))
        self.register_buffer("out_std", torch.ones(self.n_out))
        self.register_buffer("tau_floor", torch.tensor(TAU_FLOOR))

    def set_normalization(self, feat_mean, feat_std, row_mean, row_std, out_mean, out_std) -> None:
        """Store feature standardisation (global and per-row) and output scaling (``[w_x, W_u.ravel()]``)."""
        self.feat_mean.copy_(torch.as_tensor(feat_mean, dtype=torch.float32))
        self.feat_std.copy_(torch.as_tensor(feat_std, dtype=torch.float32).clamp_min(1e-6))
        self.row_mean.copy_(torch.as_tensor(row_mean, dtype=torch.float32))
        self.row_std.copy_(torch.as_tensor(row_std, dtype=torch.float32).clamp_min(1e-6))
        self.out_mean.copy_(torch.as_tensor(out_mean, dtype=torch.float32))
        self.out_std.copy_(torch.as_tensor(out_std, dtype=torch.float32).clamp_min(1e-6))

    def forward_normalized(self, tau: torch.Tensor) -> torch.Tensor:
        """Scaled gains, shape (B, (n+1) + (n+1)^2), of delays of shape (B, n+1)."""
        z = self.encoder((tau_features(tau) - self.feat_mean) / self.feat_std)      # (B, latent)
        wx = self.wx_head(z)                                                      # (B, n+1)
        raw = row_features(tau, self.spline)                                      # (B, n+1, n_row)
        rows = (raw - self.row_mean) / self.row_std
        zr = z[:, None, :].expand(-1, rows.shape[1], -1)
        wu = self.row_mlp(torch.cat([rows, zr], dim=-1))                          # (B, n+1, n+1)
        n1 = self.n + 1
        hats = raw[..., 3:].reshape(raw.shape[0], n1, len(ROW_OFFSETS), n1)
        wu = wu + torch.einsum("bikj,ik->bij", hats, self.alpha)
        return torch.cat([wx, wu.flatten(1)], dim=1)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        """Flat gains ``[w_x, W_u.ravel()]`` in physical units, shape (B, (n+1) + (n+1)^2)."""
        return self.forward_normalized(tau) * self.out_std + self.out_mean

    @torch.no_grad()
    def gains(self, tau) -> tuple[np.ndarray, np.ndarray]:
        """Gains of one delay.

        Parameters
        ----------
        tau : array_like, shape (n+1,)
            Delay samples, seconds; passed through :func:`sanitize_tau` first.

        Returns
        -------
        w_x : ndarray, shape (n+1,), float64
        W_u : ndarray, shape (n+1, n+1), float64
            ``U = w_x @ x + (W_u * u).sum()``.
        """
        t = sanitize_tau(tau, float(self.tau_floor))
        out = self(torch.as_tensor(t, dtype=torch.float32)[None])[0].double().numpy()
        n1 = self.n + 1
        return out[:n1].copy(), out[n1:].reshape(n1, n1).copy()


# --------------------------------------------------------------------------- FNO
def _dft_matrices(n1: int, modes: int, padded: int, onesided: bool) -> tuple[np.ndarray, np.ndarray]:
    """Truncated DFT of ``n1`` samples zero-padded to ``padded``, and its inverse (real and imaginary parts).

    Returns
    -------
    forward : ndarray, shape (2, K, n1)
        ``X[k] = sum_j v[j] exp(-2 pi i f_k j / padded)`` for the kept frequencies ``f_k``
        (``0..modes-1``, and ``-(modes-1)..-1`` unless ``onesided``).
    inverse : ndarray, shape (2, n1, K)
        ``v[j] = Re sum_k c_k X[k] exp(2 pi i f_k j / padded) / padded`` restricted to the first
        ``n1`` points, ``c_k = 2`` for ``f_k > 0`` when ``onesided`` (Hermitian symmetry), else 1.
    """
    f = np.arange(modes) if onesided else np.concatenate([np.arange(modes), np.arange(-(modes - 1), 0)])
    j = np.arange(n1)
    ang = 2 * np.pi * np.outer(f, j) / padded                       # (K, n1)
    fwd = np.stack([np.cos(ang), -np.sin(ang)])
    c = np.where(f > 0, 2.0, 1.0) if onesided else np.ones(f.size)
    inv = np.stack([np.cos(ang).T * c, np.sin(ang).T * c]) / padded
    return fwd.astype(np.float32), inv.astype(np.float32)


class SpectralConv2d(nn.Module):
    """Fourier layer of an FNO on the ``(n+1) x (n+1)`` grid, written as real matrix products.

    ``v -> F^-1 (R . F v)``: a truncated 2-D DFT of the zero-padded field (``modes`` frequencies
    of each sign along ``s``, ``modes`` non-negative ones along ``r``), a learned complex
    channel mixing ``R[c_in, c_out, k_s, k_r]`` per kept mode, and the inverse transform back
    to the grid. The same operation as the FFT form of Li et al.'s FNO, but as fixed DFT
    matrices (21 points, at most 11 modes: cheaper than an FFT here, and exportable to ONNX).
    """

    def __init__(self, n1: int, channels: int, modes: int, padded: int):
        super().__init__()
        fs, gs = _dft_matrices(n1, modes, padded, onesided=False)      # (2, K1, n1), (2, n1, K1)
        fr, gr = _dft_matrices(n1, modes, padded, onesided=True)       # (2, K2, n1), (2, n1, K2)
        self.n1, self.k1, self.k2 = n1, fs.shape[1], fr.shape[1]
        # every transform is one 2-D matrix product on a reshaped tensor (real | imaginary stacked)
        self.register_buffer("fr_t", torch.as_tensor(np.concatenate([fr[0].T, fr[1].T], axis=1)))   # (n1, 2 K2)
        self.register_buffer("fs_t", torch.as_tensor(np.concatenate([fs[0].T, fs[1].T], axis=1)))   # (n1, 2 K1)
        self.register_buffer("gs_t", torch.as_tensor(np.concatenate([gs[0].T, gs[1].T], axis=1)))   # (K1, 2 n1)
        self.register_buffer("gr_t", torch.as_tensor(np.concatenate([gr[0].T, -gr[1].T], axis=0)))  # (2 K2, n1)
        scale = 1.0 / (channels * channels)
        # one complex channel-mixing matrix per kept mode (k_r-major), for a batched product
        self.wr = nn.Parameter(scale * torch.rand(self.k2 * self.k1, channels, channels))
        self.wi = nn.Parameter(scale * torch.rand(self.k2 * self.k1, channels, channels))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        """``v``: (B, C, n+1, n+1) -> (B, C, n+1, n+1)."""
        B, C, n1 = v.shape[0], v.shape[1], self.n1
        k1, k2 = self.k1, self.k2
        a = (v.reshape(-1, n1) @ self.fr_t).reshape(B, C, n1, 2, k2)            # along r
        a = a.permute(0, 1, 3, 4, 2).reshape(-1, n1) @ self.fs_t                # along s
        a = a.reshape(B, C, 2, k2, 2, k1)
        yr = (a[:, :, 0, :, 0] - a[:, :, 1, :, 1]).reshape(B, C, -1).permute(2, 0, 1)   # (K, B, C)
        yi = (a[:, :, 0, :, 1] + a[:, :, 1, :, 0]).reshape(B, C, -1).permute(2, 0, 1)
        zr = torch.bmm(yr, self.wr) - torch.bmm(yi, self.wi)
        zi = torch.bmm(yr, self.wi) + torch.bmm(yi, self.wr)
        z = torch.stack([zr, zi], dim=0).permute(2, 3, 0, 1).reshape(-1, k1)       # (B C 2 K2, K1)
        q = (z @ self.gs_t).reshape(B, C, 2, k2, 2, n1)                            # inverse along s
        qr = q[:, :, 0, :, 0] - q[:, :, 1, :, 1]                                   # (B, C, K2, n1)
        qi = q[:, :, 0, :, 1] + q[:, :, 1, :, 0]
        q = torch.stack([qr, qi], dim=2).permute(0, 1, 4, 2, 3).reshape(-1, 2 * k2)  # (B C n1, 2 K2)
        return (q @ self.gr_t).reshape(B, C, n1, n1)                               # inverse along r


class FNO(nn.Module):
    """A Fourier neural operator ``(tau, x, u) -> U`` on the ``(s, r)`` grid (the paper's FN).

    Input as the DeepONet's, ``[u, tau tiled, x tiled]`` of shape (B, 3, n+1, n+1), plus the
    coordinates ``s`` and ``r`` as two more channels. A pointwise lift to ``width`` channels,
    ``layers`` Fourier layers ``v <- GELU(K v + W v)`` (:class:`SpectralConv2d` plus a pointwise
    linear map; no activation after the last), a pointwise projection ``width -> head -> 1``
    giving a field ``P(s_i, r_j)``, and ``U = sum_ij q_ij P_ij + b`` with learned quadrature
    weights ``q`` (the exact law is such a sum, ``<W_u, u> + <w_x, x>``).

    Normalisation as :class:`DeepONet` (per-channel input standardisation, output scale,
    and ``state_scaling="rms"`` for degree-1 homogeneity). The shipped models use
    ``state_scaling="rms"``.
    """

    def __init__(self, n: int = 20, width: int = 32, modes: int = 6, layers: int = 4, head: int = 128,
                 padding: int = 7, state_scaling: str = "rms", readout: str = "direct", odd_eps: float = 0.1):
        super().__init__()
        if state_scaling not in ("none", "rms"):
            raise ValueError(f"state_scaling must be 'none' or 'rms', not {state_scaling!r}")
        self.state_scaling = state_scaling
        _check_readout(readout, odd_eps)
        self.readout, self.odd_eps = readout, float(odd_eps)
        self.n = int(n)
        n1 = self.n + 1
        self.lift = nn.Linear(N_CHANNELS + 2, width)                      # the input's channels and (s, r)
        self.spectral = nn.ModuleList(SpectralConv2d(n1, width, modes, n1 + padding) for _ in range(layers))
        self.pointwise = nn.ModuleList(nn.Linear(width, width) for _ in range(layers))
        self.proj1 = nn.Linear(width, head)
        self.proj2 = nn.Linear(head, 1)
        self.quad = nn.Parameter(torch.full((n1, n1), 1.0 / (n1 * n1)))
        self.bias = nn.Parameter(torch.zeros(()))
        g = torch.linspace(0.0, 1.0, n1)
        S, R = torch.meshgrid(g, g, indexing="ij")
        self.register_buffer("coords", torch.stack([S, R])[None])          # (1, 2, n1, n1)
        self.register_buffer("in_mean", torch.zeros(N_CHANNELS))
        self.register_buffer("in_std", torch.ones(N_CHANNELS))
        self.register_buffer("out_mean", torch.zeros(()))
        self.register_buffer("out_std", torch.ones(()))

    set_normalization = DeepONet.set_normalization
    state_scale = DeepONet.state_scale
    scaled_input = DeepONet.scaled_input
    predict_normalized = DeepONet.predict_normalized

    def forward_normalized(self, inp: torch.Tensor) -> torch.Tensor:
        """Normalised prediction ``(U / m - out_mean) / out_std``, shape (B,), of a state-scaled input."""
        z = (inp - self.in_mean[:, None, None]) / self.in_std[:, None, None]
        z = torch.cat([z, self.coords.expand(z.shape[0], -1, -1, -1)], dim=1)      # (B, 5, n1, n1)
        v = self.lift(z.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)                    # (B, W, n1, n1)
        last = len(self.spectral) - 1
        for i, (k, w) in enumerate(zip(self.spectral, self.pointwise, strict=True)):
            v = k(v) + w(v.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
            if i < last:
                v = torch.nn.functional.gelu(v)
        p = self.proj2(torch.nn.functional.gelu(self.proj1(v.permute(0, 2, 3, 1))))[..., 0]   # (B, n1, n1)
        return (p * self.quad).sum(dim=(1, 2)) + self.bias

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        """Control ``U`` in physical units, shape (B,), of physical inputs of shape (B, 3, n+1, n+1)."""
        z, m = self.scaled_input(inp)
        return (self.predict_normalized(z) * self.out_std + self.out_mean) * m


# --------------------------------------------------------------------------- kernel DeepONet
def kernel_tau_features(tau: torch.Tensor) -> torch.Tensor:
    """Branch input of the kernel DeepONet: ``[log tau, tau]`` of the ``n+1`` delay samples, shape (B, 2(n+1))."""
    return torch.cat([torch.log(tau), tau], dim=-1)


def kernel_trunk_points(n: int) -> np.ndarray:
    """The points ``(s, q, q - s)`` of the kernel grid with ``q >= s``, row-major, shape ((n+1)(n+2)/2, 3)."""
    i, j = np.triu_indices(n + 1)
    s, q = i / n, j / n
    return np.stack([s, q, q - s], axis=1)


class KernelDeepONet(nn.Module):
    """Operator ``tau -> dK``: the delay-dependent part of the backstepping kernel, ``K = K1 + dK``.

    ``dK(s, q) = relu(q - s - tau(1)) * scale * (sum_k b_k(tau) t_k(s, q) + b0)``: a DeepONet whose branch
    ``b`` reads the delay samples (:func:`kernel_tau_features`, standardised by ``feat_mean``/``feat_std``)
    and whose trunk ``t`` reads a point of the triangle ``(s, q, q - s)``. The factor ``relu(q - s - tau(1))``
    is the structure of the kernel (docs/MATH.md): ``dK`` vanishes where ``q - s <= tau(1)``, continuously,
    with a jump of its derivative on that line, whose place moves with the delay; the network only learns the
    smooth factor. The trunk takes any point, so one network gives the kernel on any grid.

    Parameters
    ----------
    n_tau : int
        Delay samples the branch reads (``n + 1`` of the training grid).
    width : int
        Hidden width of the branch.
    trunk_width : int
        Hidden width of the trunk.
    basis : int
        Number of basis functions ``p``.
    depth : int
        Hidden layers of the branch and of the trunk.
    """

    def __init__(self, n_tau: int = 21, width: int = 256, trunk_width: int = 128, basis: int = 96, depth: int = 3):
        super().__init__()
        self.n_tau = int(n_tau)
        self.branch = _mlp([2 * n_tau] + [width] * depth + [basis])
        self.trunk = _mlp([3] + [trunk_width] * depth + [basis])
        self.b0 = nn.Parameter(torch.zeros(1))
        self.register_buffer("feat_mean", torch.zeros(2 * n_tau))
        self.register_buffer("feat_std", torch.ones(2 * n_tau))
        self.register_buffer("scale", torch.ones(1))

    def forward(self, tau: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """``dK`` at ``points`` (P, 3) for delays ``tau`` (B, n_tau) [time units]; shape (B, P)."""
        z = (kernel_tau_features(tau) - self.feat_mean) / self.feat_std
        b = self.branch(z)
        t = self.trunk(points)
        g = b @ t.T / b.shape[-1] ** 0.5 + self.b0
        return torch.relu(points[None, :, 2] - tau[:, -1:]) * self.scale * g


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def build_model(kind: str, args: dict) -> nn.Module:
    """Construct ``"deeponet"``, ``"fno"`` or ``"gain-operator"`` from its keyword arguments."""
    if kind == "deeponet":
        return DeepONet(**args)
    if kind == "fno":
        return FNO(**args)
    if kind == "gain-operator":
        return GainOperatorNet(**args)
    if kind == "kernel-deeponet":
        return KernelDeepONet(**args)
    raise ValueError(f"unknown model kind {kind!r} (expected 'deeponet', 'fno' or 'gain-operator')")


__all__ = [
    "tau_features", "row_features", "branch_input", "trunk_grid", "state_size", "odd_readout",
    "DeepONet", "FNO", "SpectralConv2d", "GainOperatorNet", "KernelDeepONet", "kernel_tau_features",
    "kernel_trunk_points", "count_parameters", "build_model",
]

