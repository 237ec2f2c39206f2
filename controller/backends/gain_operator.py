"""The ``gain-operator`` backend: a learned operator tau -> (w_x, W_u), exact dot product for U.

``U = w_x @ x + (W_u * u).sum()`` is computed exactly from the predicted gains, so the law is
exactly linear in the measured state ``(x, u)``. The network runs in NumPy from the weights of
the safetensors checkpoint (no torch): the computation of
:class:`controller.nets.GainOperatorNet`, with the input standardisation folded into the first
layers, batched over delays. Gains are cached per delay (keyed by the bytes of the samples), so a
control step with a known delay is one dot product; ``control_batch`` predicts the gains of all
new delays of a batch in one pass. Each delay whose gains are predicted counts as one gain solve in
:meth:`GainOperatorBackend.telemetry` (``solves``; ``last_solve_s`` is the wall time of the last
prediction pass, which covers every new delay of its batch).

The delay state may be the grid ``u`` or an outlet history
(:class:`controller.backends.learned_base.LearnedBackend`).
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np

from controller.backends.base import BackendCapabilities, BackendTelemetry
from controller.backends.learned_base import LearnedBackend, open_checkpoint
from controller.backends.learned_base import gelu_tanh as _gelu
from controller.delay_rules import sanitize_tau_batch
from controller.gain_features import ROW_OFFSETS

__all__ = ["GainOperatorBackend", "make"]

class GainOperatorBackend(LearnedBackend):
    """Learned gain operator; see the module docstring.

    Parameters
    ----------
    checkpoint : str or Path, optional
        A ``gain-operator`` checkpoint; default the shipped
        ``controller/checkpoints/gain_operator.safetensors``.
    n : int, optional
        Grid intervals of the scenario; a checkpoint for another grid is refused.
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    cache_size : int
        Number of delays whose gains are kept (least recently used are dropped).

    Notes
    -----
    Capabilities: caches gains (takes ``cache_size``) and counts every gain prediction in
    ``telemetry().solves``; no per-run state; may be warmed up with a zero state (that predicts the
    gains of the run's delay); ``control_batch`` predicts the new delays of a batch in one pass.
    """

    name = "gain-operator"
    capabilities = BackendCapabilities(caches_gains=True, per_run_state=False, warm_up=True, batched=True,
                                       reports_solves=True)

    def __init__(self, checkpoint=None, n: int | None = None, c=None, f=None, cache_size: int = 64):
        self.checkpoint = open_checkpoint(self.name, checkpoint, n=n, c=c, f=f)
        sd = {k: np.asarray(v, dtype=np.float64) for k, v in self.checkpoint.tensors.items()}
        self.n = self.checkpoint.n
        n1 = self.n + 1
        f32 = np.float32
        self._out_mean, self._out_std = sd["out_mean"], sd["out_std"]
        self._floor = float(np.ravel(sd["tau_floor"])[0])

        def layers(prefix):
            idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith(prefix + ".") and k.endswith(".weight")})
            return [(np.ascontiguousarray(sd[f"{prefix}.{i}.weight"].T), sd[f"{prefix}.{i}.bias"]) for i in idx]

        enc = layers("encoder")
        W0, b0 = enc[0]                           # fold the feature standardisation into layer 0
        feat_mean, feat_std = sd["feat_mean"], sd["feat_std"]
        enc[0] = (W0 / feat_std[:, None], b0 - (feat_mean / feat_std) @ W0)
        self._enc = [(W.astype(f32), b.astype(f32)) for W, b in enc]
        self._head = [(W.astype(f32), b.astype(f32)) for W, b in layers("wx_head")]
        row = layers("row_mlp")
        W1, b1 = row[0]
        K = len(ROW_OFFSETS)
        nr = 3 + K * n1
        row_mean, row_std = sd["row_mean"], sd["row_std"]
        W1r = W1[:nr] / row_std[:, None]          # fold the row standardisation
        b1 = b1 - (row_mean / row_std) @ W1[:nr]
        self._Wr = np.ascontiguousarray(W1r[:3]).astype(f32)                     # [s, log tau, rho]
        self._Wh = np.ascontiguousarray(W1r[3:]).astype(f32)                     # hat features
        self._Wz = np.ascontiguousarray(W1[nr:]).astype(f32)                     # global embedding
        self._b1 = b1.astype(f32)
        self._row_rest = [(W.astype(f32), b.astype(f32)) for W, b in row[1:]]
        self._alpha = sd["alpha"].astype(f32)                                    # (n+1, K)
        self._s = np.linspace(0.0, 1.0, n1)
        self._q = np.stack([np.clip(self._s + o / self.n, 0.0, 1.0) for o in ROW_OFFSETS])   # (K, n+1)
        self._spline = sd["spline"]                                              # (K, n+1, n+1)
        self._nodes = np.arange(n1, dtype=np.float64)
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._cache_size = int(cache_size)
        self._solves = 0
        self._last_solve_s = 0.0

    def predict_flat_batch(self, tau) -> np.ndarray:
        """Flat gains ``[w_x, W_u.ravel()]`` of B delays, shape (B, (n+1) + (n+1)^2), float64, no cache.

        Parameters
        ----------
        tau : array_like, shape (B, n+1)
            Delay samples, seconds (sanitized here by :func:`controller.delay_rules.sanitize_tau_batch`).
        """
        t = sanitize_tau_batch(np.atleast_2d(tau), self._floor)
        B, n1 = t.shape
        n, s = self.n, self._s
        f32 = np.float32
        z = np.concatenate([np.log(t), np.clip(s / t, 0.0, 2.0)], axis=1).astype(f32)
        for W, b in self._enc:
            z = _gelu(z @ W + b)
        wx = z
        for i, (W, b) in enumerate(self._head):
            wx = wx @ W + b
            if i < len(self._head) - 1:
                wx = _gelu(wx)
        rows = np.stack([np.broadcast_to(s, t.shape), np.log(t), np.clip(s / t, 0.0, 1.5)], axis=-1).astype(f32)
        tq = np.maximum(np.einsum("kim,bm->bki", self._spline, t), 1e-3)          # (B, K, n+1)
        rho = np.clip(self._q[None] / tq, 0.0, 1.5) * n                          # (B, K, n+1)
        hats = np.maximum(0.0, 1.0 - np.abs(rho[..., None] - self._nodes))       # (B, K, i, j)
        hats = hats.transpose(0, 2, 1, 3).astype(f32)                            # (B, i, K, j)
        point = np.einsum("bikj,ik->bij", hats, self._alpha)
        h = rows @ self._Wr + hats.reshape(B, n1, -1) @ self._Wh + (z @ self._Wz + self._b1)[:, None, :]
        h = _gelu(h)
        last = len(self._row_rest) - 1
        for i, (W, b) in enumerate(self._row_rest):
            h = h @ W + b
            if i < last:
                h = _gelu(h)
        h = h + point
        flat = np.concatenate([wx, h.reshape(B, -1)], axis=1).astype(np.float64)
        return flat * self._out_std + self._out_mean

    def predict_flat(self, tau) -> np.ndarray:
        """:meth:`predict_flat_batch` of one delay (shape (n+1,)), shape ((n+1) + (n+1)^2,)."""
        return self.predict_flat_batch(np.asarray(tau, dtype=float)[None])[0]

    def _flat_gains(self, tau: np.ndarray) -> np.ndarray:
        """Cached flat gains of a batch of delays (B, n+1) -> (B, (n+1) + (n+1)^2)."""
        keys = [row.tobytes() for row in tau]
        missing = [i for i, k in enumerate(keys) if k not in self._cache]
        if missing:
            uniq: dict[bytes, int] = {}
            for i in missing:
                uniq.setdefault(keys[i], i)
            t0 = time.perf_counter()
            pred = self.predict_flat_batch(tau[list(uniq.values())])
            self._last_solve_s = time.perf_counter() - t0
            self._solves += len(uniq)
            for k, g in zip(uniq, pred, strict=True):
                self._cache[k] = g
        out = np.stack([self._cache[k] for k in keys])
        for k in keys:
            self._cache.move_to_end(k)
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def gains(self, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(w_x, W_u)`` of one delay, shapes (n+1,) and (n+1, n+1), cached per delay."""
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (self.n + 1,):
            raise ValueError(f"tau has shape {tau.shape}; this checkpoint expects ({self.n + 1},)")
        flat = self._flat_gains(tau[None])[0]
        n1 = self.n + 1
        return flat[:n1].copy(), flat[n1:].reshape(n1, n1).copy()

    def telemetry(self) -> BackendTelemetry:
        """Gain solves so far (one per delay whose gains were predicted) and the wall time of the last pass [s]."""
        return BackendTelemetry(solves=self._solves, last_solve_s=self._last_solve_s)

    def _control(self, tau, x, u) -> float:
        """``U = w_x @ x + (W_u * u).sum()`` of one checked state (tau [s], x: (n+1,); u: (n+1, n+1))."""
        flat = self._flat_gains(tau[None])[0]
        n1 = self.n + 1
        return float(flat[:n1] @ x + flat[n1:] @ u.ravel())

    def _control_batch(self, tau, x, u) -> np.ndarray:
        """U of B checked states, shape (B,): gains of the new delays in one batched pass, then B dot products."""
        flat = self._flat_gains(tau)
        n1 = self.n + 1
        return np.einsum("bi,bi->b", flat[:, :n1], x) + np.einsum("bi,bi->b", flat[:, n1:], u.reshape(len(u), -1))


def make(checkpoint=None, n: int | None = None, c=None, f=None, cache_size: int = 64) -> GainOperatorBackend:
    """Registry factory: ``make_backend("gain-operator", checkpoint=..., n=..., c=..., f=...)``."""
    return GainOperatorBackend(checkpoint=checkpoint, n=n, c=c, f=f, cache_size=cache_size)
