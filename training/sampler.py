"""Training batches made on the fly from an operator data set: states, exact labels and gradients.

Every batch row is a delay (a training pair's) and a state ``(x, u)``, labelled with the
exact control ``U = w_x @ x + <W_u, u>`` and with the gradient of ``U`` with respect to the
state, which is the gain pair ``(w_x, W_u)`` itself (the law is linear). The states come from
(:class:`SamplerConfig` switches each ingredient, for the ablation):

- the state bank (:mod:`training.operator_data`): closed-loop states of the chosen plant
  variants and laws, labelled with their own pair's delay or, for ``mismatch_frac`` of the
  rows, with another training delay of the same class;
- random perturbations of those states (``perturb_prob``): ``+ eps m (xi_x, xi_u)`` with a
  smooth random ``xi`` (below), ``eps`` log-uniform in [0.01, 0.5], ``m`` the state's RMS size;
- synthetic states (``synthetic_frac``): ``x`` a random Chebyshev series, ``u`` the samples
  ``u(s_i, r_j) = y(tau_i (1 - r_j))`` of a random smooth history ``y`` of ``x(1, .)`` with
  ``y(0) = x(1)`` (what ``u`` is on an exact-transport plant), or the start states ``u = 0``
  (paper convention) and ``u[:, n] = x(1)`` (the other convention);
- a random sign (the law is odd).

With ``noisy_frac > 0`` that fraction of the rows sees the delay through measurement noise,
``sanitize_tau_batch(tau + N(0, noise_sigma^2))``, while the labels stay those of the true
delay (the network learns the control of the plant's delay from a noisy measurement, as the
paper's DN_d). Batches are a pure function of ``(seed, step)``, so a resumed run draws the
same batches without any saved random state.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from controller.delay_rules import sanitize_tau_batch

__all__ = ["SamplerConfig", "Batch", "chebyshev_matrix", "random_series", "synthetic_states", "BatchSampler"]


@dataclass(frozen=True)
class SamplerConfig:
    """Which ingredients a batch is made of (module docstring)."""

    variants: tuple[str, ...] = ("upwind", "upwind-late", "characteristics")
    laws: tuple[str, ...] = ("exact", "perturbed")
    perturb_prob: float = 0.5
    synthetic_frac: float = 0.2
    mismatch_frac: float = 0.1
    sign_flip: bool = True
    noisy_frac: float = 0.0
    noise_sigma: float = 0.05
    chebyshev_terms: int = 12

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "SamplerConfig":
        """Inverse of :meth:`to_dict` (unknown keys refused)."""
        known = set(cls.__dataclass_fields__)
        extra = set(d) - known
        if extra:
            raise ValueError(f"sampler config: unknown keys {sorted(extra)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass
class Batch:
    """One training batch (float32).

    Attributes
    ----------
    tau : ndarray, shape (B, n+1)
        Delay samples the network sees (noisy and sanitized where drawn so), seconds.
    x : ndarray, shape (B, n+1)
    u : ndarray, shape (B, n+1, n+1)
        The state.
    U : ndarray, shape (B,)
        Exact control of the true delay.
    w_x : ndarray, shape (B, n+1)
    W_u : ndarray, shape (B, n+1, n+1)
        Exact gains of the true delay: the gradient of ``U`` with respect to ``(x, u)``.
    noisy : ndarray of bool, shape (B,)
    """

    tau: np.ndarray
    x: np.ndarray
    u: np.ndarray
    U: np.ndarray
    w_x: np.ndarray
    W_u: np.ndarray
    noisy: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def chebyshev_matrix(points: np.ndarray, terms: int) -> np.ndarray:
    """``T_k(points)`` for ``k < terms``, shape (..., terms), points in [-1, 1]."""
    p = np.clip(points, -1.0, 1.0)
    # the recurrence runs over contiguous (terms, ...) planes, then the term axis is moved last (one copy): the
    # same products as writing the strided last axis, several times faster for the samplers' (B, n+1, n+1) points
    out = np.empty((terms,) + p.shape)
    out[0] = 1.0
    if terms > 1:
        out[1] = p
    for k in range(2, terms):
        out[k] = 2 * p * out[k - 1] - out[k - 2]
    return np.ascontiguousarray(np.moveaxis(out, 0, -1))


def random_series(rng: np.random.Generator, rows: int, terms: int) -> np.ndarray:
    """Coefficients of random smooth series, shape (rows, terms): ``N(0, 1) (1 + k)^-p``, ``p ~ U[0.5, 2.5]``."""
    p = rng.uniform(0.5, 2.5, size=(rows, 1))
    return rng.normal(size=(rows, terms)) * (1.0 + np.arange(terms))[None, :] ** -p


def synthetic_states(rng: np.random.Generator, tau: np.ndarray, terms: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Random states for the delays ``tau`` (shape (B, n+1)); see the module docstring.

    Returns
    -------
    x : ndarray, shape (B, n+1)
    u : ndarray, shape (B, n+1, n+1)
        40 %: a history-consistent ``u``; 30 %: ``u = 0``; 30 %: ``u = 0`` but ``u[:, n] = x(1)``.
    """
    B, n1 = tau.shape
    s = np.linspace(0.0, 1.0, n1)
    x = random_series(rng, B, terms) @ chebyshev_matrix(2 * s - 1, terms).T                   # (B, n+1)
    L = tau.max(axis=1)                                                                      # (B,)
    lag = tau[:, :, None] * (1.0 - s[None, None, :])                                          # (B, n+1, n+1)
    basis = chebyshev_matrix(2 * lag / L[:, None, None] - 1, terms)                           # (B, n+1, n+1, K)
    y = np.einsum("bijk,bk->bij", basis, random_series(rng, B, terms))
    y += (x[:, -1] - y[:, 0, -1])[:, None, None]        # y(0) = x(1): lag 0 is r = 1 on every row
    kind = rng.random(B)
    u = np.where((kind < 0.4)[:, None, None], y, 0.0)
    late = kind >= 0.7
    u[late, :, -1] = x[late, -1:]
    return x, u


class BatchSampler:
    """Batches of one split of an operator data set (module docstring).

    Parameters
    ----------
    data : training.operator_data.OperatorData
    config : SamplerConfig
    split : str
        Pairs whose delays (and bank states) are used: ``"train"`` for training.
    seed : int
    """

    def __init__(self, data, config: SamplerConfig = SamplerConfig(), split: str = "train", seed: int = 0):
        self.data, self.config, self.seed = data, config, int(seed)
        rows = data.pairs(split)
        if rows.size == 0:
            raise ValueError(f"operator data set has no {split!r} pairs")
        self.rows = rows
        self.rows_by_class = {c: rows[data.cls[rows] == c] for c in (1, 2)}
        variants = [data.meta["variants"].index(v) for v in config.variants]
        laws = [data.meta["laws"].index(v) for v in config.laws]
        in_split = np.isin(data.state_pair, rows)
        sel = in_split & np.isin(data.state_variant, variants) & np.isin(data.state_law, laws)
        self.states = np.nonzero(sel)[0]
        if self.states.size == 0:
            raise ValueError(f"no bank states for variants {config.variants} and laws {config.laws}")
        self._wx = data.w_x.astype(np.float64)
        self._Wu = data.W_u.astype(np.float64)

    def batch(self, step: int, size: int) -> Batch:
        """The batch of training step ``step`` (deterministic in ``(seed, step)``)."""
        cfg, d = self.config, self.data
        rng = np.random.default_rng([self.seed, 31337, int(step)])
        n_syn = int(round(cfg.synthetic_frac * size))
        n_bank = size - n_syn
        idx = self.states[rng.integers(0, self.states.size, n_bank)]
        rows = d.state_pair[idx].copy()
        x = d.state_x[idx].astype(np.float64)
        u = d.state_u[idx].astype(np.float64)
        if cfg.mismatch_frac > 0:
            mm = rng.random(n_bank) < cfg.mismatch_frac
            for c, pool in self.rows_by_class.items():
                sel = mm & (d.cls[rows] == c)
                rows[sel] = pool[rng.integers(0, pool.size, int(sel.sum()))]
        if n_syn:
            syn_rows = self.rows[rng.integers(0, self.rows.size, n_syn)]
            xs, us = synthetic_states(rng, d.tau[syn_rows], cfg.chebyshev_terms)
            rows = np.concatenate([rows, syn_rows])
            x = np.concatenate([x, xs])
            u = np.concatenate([u, us])
        tau = d.tau[rows].astype(np.float64)
        if cfg.perturb_prob > 0:
            pert = rng.random(size) < cfg.perturb_prob
            pert[n_bank:] = False
            if pert.any():
                px, pu = synthetic_states(rng, tau[pert], cfg.chebyshev_terms)
                m = np.sqrt(np.mean(x[pert] ** 2, axis=1) + np.mean(u[pert] ** 2, axis=(1, 2)))
                pm = np.sqrt(np.mean(px ** 2, axis=1) + np.mean(pu ** 2, axis=(1, 2))) + 1e-30
                eps = np.exp(rng.uniform(np.log(0.01), np.log(0.5), int(pert.sum()))) * m / pm
                x[pert] += eps[:, None] * px
                u[pert] += eps[:, None, None] * pu
        if cfg.sign_flip:
            sign = np.where(rng.random(size) < 0.5, -1.0, 1.0)
            x *= sign[:, None]
            u *= sign[:, None, None]
        wx, Wu = self._wx[rows], self._Wu[rows]
        U = np.einsum("bi,bi->b", wx, x) + np.einsum("bij,bij->b", Wu, u)
        noisy = np.zeros(size, bool)
        tau_in = tau
        if cfg.noisy_frac > 0:
            noisy = rng.random(size) < cfg.noisy_frac
            if noisy.any():
                tau_in = tau.copy()
                tau_in[noisy] = sanitize_tau_batch(tau[noisy] + rng.normal(0.0, cfg.noise_sigma,
                                                                               tau[noisy].shape))
        f32 = np.float32
        return Batch(tau=tau_in.astype(f32), x=x.astype(f32), u=u.astype(f32), U=U.astype(f32),
                     w_x=wx.astype(f32), W_u=Wu.astype(f32), noisy=noisy)
