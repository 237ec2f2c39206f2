"""The ``gain-operator`` backend: a learned operator tau -> (w_x, W_u), exact dot product for U.

``U = w_x @ x + (W_u * u).sum()`` is computed exactly from the predicted gains, so
the law is exactly linear in the measured state ``(x, u)``; the gains are cached per
delay (keyed by the bytes of the sanitized samples), so a control step with a known
delay is one dot product. A new delay costs one MLP evaluation, done in NumPy
(float64) from the checkpoint's weights, without the torch dispatcher.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from controller.backends.base import BackendBase, check_state
from controller.learned import build_from_checkpoint, check_compatible, load_checkpoint
from controller.delay_rules import sanitize_tau
from controller.nets import ROW_OFFSETS

_GELU_C = float(np.sqrt(2.0 / np.pi))


def _gelu(z: np.ndarray) -> np.ndarray:
    """tanh-approximated GELU, as ``torch.nn.GELU(approximate="tanh")``."""
    return 0.5 * z * (1.0 + np.tanh(_GELU_C * (z + 0.044715 * z * z * z)))


class GainOperatorBackend(BackendBase):
    """Learned gain operator; see the module docstring.

    Parameters
    ----------
    checkpoint : str or Path, optional
        A ``gain-operator`` checkpoint; default the shipped
        ``controller/checkpoints/gain_operator.pt``.
    n : int, optional
        Grid intervals of the scenario; a checkpoint for another grid is refused.
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    cache_size : int
        Number of delays whose gains are kept (least recently used are dropped).
    """

    name = "gain-operator"

    def __init__(self, checkpoint=None, n: int | None = None, c=None, f=None, cache_size: int = 64, **_):
        self.checkpoint = load_checkpoint(checkpoint, "gain-operator")
        check_compatible(self.checkpoint, n=n, c=c, f=f)
        model = build_from_checkpoint(self.checkpoint)
        self.n = model.n
        self.model = model
        sd = {k: v.double().numpy() for k, v in model.state_dict().items()}
        f32 = np.float32
        self._feat_mean, self._feat_std = sd["feat_mean"], sd["feat_std"]
        self._row_mean, self._row_std = sd["row_mean"], sd["row_std"]
        self._out_mean, self._out_std = sd["out_mean"], sd["out_std"]
        self._floor = float(sd["tau_floor"])

        def layers(prefix):
            idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith(prefix + ".") and k.endswith(".weight")})
            return [(np.ascontiguousarray(sd[f"{prefix}.{i}.weight"].T), sd[f"{prefix}.{i}.bias"]) for i in idx]

        enc = layers("encoder")
        W0, b0 = enc[0]                           # fold the feature standardisation into layer 0
        W0s = W0 / self._feat_std[:, None]
        enc[0] = (W0s, b0 - (self._feat_mean / self._feat_std) @ W0)
        self._enc = [(W.astype(f32), b.astype(f32)) for W, b in enc]
        self._head = [(W.astype(f32), b.astype(f32)) for W, b in layers("wx_head")]
        row = layers("row_mlp")
        W1, b1 = row[0]
        nr = model.n_row
        W1r = W1[:nr] / self._row_std[:, None]    # fold the row standardisation
        b1 = b1 - (self._row_mean / self._row_std) @ W1[:nr]
        self._row_first = (np.ascontiguousarray(W1r[:3]).astype(f32), np.ascontiguousarray(W1[nr:]).astype(f32),
                           b1.astype(f32))
        self._Wh = np.ascontiguousarray(W1r[3:]).astype(f32)                    # hat features
        self._row_rest = [(W.astype(f32), b.astype(f32)) for W, b in row[1:]]
        self._alpha = sd["alpha"].astype(f32)
        n1 = self.n + 1
        self._s = np.linspace(0.0, 1.0, n1)
        K = len(ROW_OFFSETS)
        self._q = np.stack([np.clip(self._s + o / self.n, 0.0, 1.0) for o in ROW_OFFSETS])   # (K, n+1)
        self._spline = sd["spline"]                                              # (K, n+1, n+1)
        self._kk, self._ii = np.meshgrid(np.arange(K), np.arange(n1), indexing="ij")
        self._rows = np.zeros((n1, 3), dtype=f32)
        self._rows[:, 0] = self._s
        self._hats = np.zeros((n1, K, n1), dtype=f32)
        self._cache: OrderedDict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = int(cache_size)
        self._last_key: bytes | None = None
        self._last = None

    def predict_flat(self, tau) -> np.ndarray:
        """Flat gains ``[w_x, W_u.ravel()]`` of one delay, shape ((n+1) + (n+1)^2,), no cache.

        The computation of :class:`controller.nets.GainOperatorNet` in NumPy float32 (the
        weights' precision), with the input standardisation folded into the first layers;
        returned as float64.

        Parameters
        ----------
        tau : array_like, shape (n+1,)
            Delay samples, seconds (sanitized here by :func:`controller.delay_rules.sanitize_tau`).
        """
        t = sanitize_tau(tau, self._floor)
        s, n = self._s, self.n
        z = np.concatenate([np.log(t), np.clip(s / t, 0.0, 2.0)]).astype(np.float32)
        W, b = self._enc[0]
        z = _gelu(z @ W + b)
        for W, b in self._enc[1:]:
            z = _gelu(z @ W + b)
        wx = z
        for i, (W, b) in enumerate(self._head):
            wx = wx @ W + b
            if i < len(self._head) - 1:
                wx = _gelu(wx)
        rows = self._rows
        rows[:, 1] = np.log(t)
        rows[:, 2] = np.clip(s / t, 0.0, 1.5)
        hats = self._hats
        hats[:] = 0.0
        tq = np.maximum(self._spline @ t, 1e-3)                                  # (K, n+1)
        rho = np.clip(self._q / tq, 0.0, 1.5) * n                                # (K, n+1)
        j0 = np.floor(rho).astype(np.intp)
        f = rho - j0
        ok0 = j0 <= n
        ok1 = j0 + 1 <= n
        kk, ii = self._kk, self._ii
        hats[ii[ok0], kk[ok0], j0[ok0]] = 1.0 - f[ok0]
        hats[ii[ok1], kk[ok1], j0[ok1] + 1] = f[ok1]
        point = np.einsum("ikj,ik->ij", hats, self._alpha)
        Wr, Wz, b1 = self._row_first
        h = _gelu(rows @ Wr + hats.reshape(n + 1, -1) @ self._Wh + (z @ Wz + b1))
        last = len(self._row_rest) - 1
        for i, (W, b) in enumerate(self._row_rest):
            h = h @ W + b
            if i < last:
                h = _gelu(h)
        h = h + point
        return np.concatenate([wx, h.ravel()]).astype(np.float64) * self._out_std + self._out_mean

    def gains(self, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(w_x, W_u)`` of one delay, shapes (n+1,) and (n+1, n+1), cached per delay."""
        _, w, Wu = self._lookup(np.asarray(tau, dtype=np.float64))
        n1 = self.n + 1
        return w, Wu.reshape(n1, n1)

    def _lookup(self, tau: np.ndarray):
        key = tau.tobytes()
        if key == self._last_key:
            return self._last
        hit = self._cache.get(key)
        if hit is None:
            if tau.shape != (self.n + 1,):
                raise ValueError(f"tau has shape {tau.shape}; this checkpoint expects ({self.n + 1},)")
            flat = self.predict_flat(tau)
            n1 = self.n + 1
            hit = (flat, flat[:n1].copy(), flat[n1:].copy())
            self._cache[key] = hit
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        self._last_key, self._last = key, hit
        return hit

    def control(self, tau, x, u) -> float:
        """Boundary control ``U = w_x @ x + (W_u * u).sum()``.

        Parameters
        ----------
        tau, x : ndarray, shape (n+1,)
            Delay (seconds) and state on the grid.
        u : ndarray, shape (n+1, n+1)
            Delay state ``u[i, j] = u(s_i, r_j)``.

        Returns
        -------
        float
        """
        tau, x, u = check_state(self.n, tau, x, u)
        _, w, Wu = self._lookup(tau)
        return float(w @ x + Wu @ u.ravel())


def make(checkpoint=None, **options) -> GainOperatorBackend:
    """Registry factory: ``make_backend("gain-operator", checkpoint=..., n=..., c=..., f=...)``."""
    return GainOperatorBackend(checkpoint=checkpoint, **options)
