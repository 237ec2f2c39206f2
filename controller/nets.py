"""Neural networks of the learned backends, in plain PyTorch (pure: no I/O).

Two models approximate the backstepping law of the delayed PIDE on the published
grid ``s_i = i/n``, ``r_j = j/n`` (``n = 20`` in the paper):

:class:`DeepONet`
    The paper's operator ``(tau, x, u) -> U`` (section "Numerical Results").
    Branch: two 5x5 stride-2 convolutions (3 -> 64 -> 128 channels, ReLU) on the
    ``3 x 21 x 21`` input ``[u, tau tiled, x tiled]``, flattened (128*3*3 = 1152)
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
def branch_input(tau, x, u) -> np.ndarray:
    """Stack one state into the branch input ``[u, tau tiled, x tiled]``.

    Parameters
    ----------
    tau, x : array_like, shape (..., n+1)
        Delay (seconds) and state on the grid.
    u : array_like, shape (..., n+1, n+1)
        Delay state, ``u[..., i, j] = u(s_i, r_j)``.

    Returns
    -------
    ndarray, shape (..., 3, n+1, n+1), float32
        Channel 0 is ``u``; channels 1 and 2 hold ``tau(s_i)`` and ``x(s_i)`` on
        row ``i`` (tiled along ``r``), so all three share the ``(s, r)`` layout.
    """
    u = np.asarray(u, dtype=np.float32)
    tau = np.asarray(tau, dtype=np.float32)
    x = np.asarray(x, dtype=np.float32)
    shape = u.shape
    t = np.broadcast_to(tau[..., :, None], shape)
    xx = np.broadcast_to(x[..., :, None], shape)
    return np.stack([u, t, xx], axis=-3)


def trunk_grid(n: int) -> torch.Tensor:
    """The ``(n+1)^2`` trunk points ``(s_i, r_j)``, row-major in ``(i, j)``, shape ((n+1)^2, 2)."""
    g = torch.linspace(0.0, 1.0, n + 1)
    s, r = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([s.reshape(-1), r.reshape(-1)], dim=1)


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
    """

    def __init__(self, n: int = 20, channels=(64, 128), kernel: int = 5, stride: int = 2,
                 p: int = 256, trunk_hidden: int = 128, head=(256, 128), state_scaling: str = "none"):
        super().__init__()
        if state_scaling not in ("none", "rms"):
            raise ValueError(f"state_scaling must be 'none' or 'rms', not {state_scaling!r}")
        self.state_scaling = state_scaling
        self.n = int(n)
        n1 = self.n + 1
        c1, c2 = channels
        self.conv1 = nn.Conv2d(3, c1, kernel, stride=stride)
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
        self.head = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.register_buffer("grid", trunk_grid(self.n))
        # normalisation: per-channel input mean/std, output mean/std (physical units)
        self.register_buffer("in_mean", torch.zeros(3))
        self.register_buffer("in_std", torch.ones(3))
        self.register_buffer("out_mean", torch.zeros(()))
        self.register_buffer("out_std", torch.ones(()))

    def set_normalization(self, in_mean, in_std, out_mean, out_std) -> None:
        """Store normalisation constants (channel order ``u, tau, x``; ``U``)."""
        self.in_mean.copy_(torch.as_tensor(in_mean, dtype=torch.float32))
        self.in_std.copy_(torch.as_tensor(in_std, dtype=torch.float32).clamp_min(1e-8))
        self.out_mean.copy_(torch.as_tensor(out_mean, dtype=torch.float32))
        self.out_std.copy_(torch.as_tensor(out_std, dtype=torch.float32).clamp_min(1e-8))

    def state_scale(self, inp: torch.Tensor) -> torch.Tensor:
        """Per-sample state size ``m``, shape (B,): RMS of the ``u`` and ``x`` channels (1 without scaling)."""
        if self.state_scaling == "none":
            return torch.ones(inp.shape[0], dtype=inp.dtype, device=inp.device)
        return torch.sqrt(inp[:, 0].square().mean(dim=(1, 2)) + inp[:, 2, :, 0].square().mean(dim=1)) + 1e-12

    def scaled_input(self, inp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(input with u, x divided by m, m)``; the identity without scaling."""
        m = self.state_scale(inp)
        if self.state_scaling == "none":
            return inp, m
        w = torch.stack([1.0 / m, torch.ones_like(m), 1.0 / m], dim=1)[:, :, None, None]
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

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        """Control ``U`` in physical units, shape (B,), of physical inputs of shape (B, 3, n+1, n+1)."""
        z, m = self.scaled_input(inp)
        return (self.forward_normalized(z) * self.out_std + self.out_mean) * m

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

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        if self.rms:
            m = torch.sqrt(inp[:, 0].square().mean(dim=(1, 2)) + inp[:, 2, :, 0].square().mean(dim=1)) + 1e-12
            w = torch.stack([1.0 / m, torch.ones_like(m), 1.0 / m], dim=1)[:, :, None, None]
            inp = inp * w
        else:
            m = torch.ones(inp.shape[0], dtype=inp.dtype, device=inp.device)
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
        return (z[:, 0] * self.out_std + self.out_mean) * m


def _copy(m: nn.Module) -> nn.Module:
    import copy

    return copy.deepcopy(m)


# --------------------------------------------------------------------------- gain operator
#: offsets (in cells) of the points around s_i where the row features read rho = q / tau(q):
#: s_i itself and the 2-point Gauss nodes of the half cells on both sides (where the exact
#: law's quadrature reads u).
_G = (0.25 - 0.25 / 3 ** 0.5, 0.25 + 0.25 / 3 ** 0.5, 0.75 - 0.25 / 3 ** 0.5, 0.75 + 0.25 / 3 ** 0.5)
ROW_OFFSETS = tuple(sorted([-g for g in _G] + [0.0] + list(_G)))


def spline_matrix(n: int, offsets=ROW_OFFSETS) -> np.ndarray:
    """Linear map from delay samples to their not-a-knot cubic spline at ``q = s_i + o h``.

    The exact law evaluates ``tau`` between the grid points through that spline
    (:meth:`pide.delay.DelayProfile.from_samples`); it is linear in the samples.

    Returns
    -------
    ndarray, shape (len(offsets), n+1, n+1)
        ``P[k, i, m]``: weight of sample ``m`` in ``tau(clip(s_i + offsets[k] / n, 0, 1))``.
    """
    from scipy.interpolate import CubicSpline

    s = np.linspace(0.0, 1.0, n + 1)
    eye = np.eye(n + 1)
    sp = CubicSpline(s, eye, axis=0)
    return np.stack([sp(np.clip(s + o / n, 0.0, 1.0)) for o in offsets])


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
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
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


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def build_model(kind: str, args: dict) -> nn.Module:
    """Construct ``"deeponet"`` or ``"gain-operator"`` from its keyword arguments."""
    if kind == "deeponet":
        return DeepONet(**args)
    if kind == "gain-operator":
        return GainOperatorNet(**args)
    raise ValueError(f"unknown model kind {kind!r} (expected 'deeponet' or 'gain-operator')")


__all__ = [
    "tau_features", "branch_input", "trunk_grid",
    "DeepONet", "GainOperatorNet", "count_parameters", "build_model",
]

