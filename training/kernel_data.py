"""``pide dataset --kernels``: delays and their backstepping kernels, for the kernel DeepONet.

The kernel splits along the line ``q - s = tau(1)`` (docs/MATH.md): below it (``K1``) it is the kernel of
the undelayed problem and does not depend on the delay at all; above it (``K2``, only where
``tau(1) < 1``, class D2) it does. So the data set stores, for every delay drawn, the part that depends on
the delay, ``dK = K - K1`` on the kernel grid (zero wherever ``q - s <= tau(1)``, exactly), and once the
delay-free ``K1``. One kernel solve per delay (:func:`controller.backstepping.solve_kernel` on the spline of
the samples, exactly what the exact backend solves), no simulation.

Delays drawn (all class D2; in D1 ``dK = 0``):

``paper``
    the paper's D2 family ``A3 exp(-G3 s)``, ``A3 ~ U[0.4, 0.8]``, ``G3 ~ U[0.8, 2.4]``;
``wide``
    a wider family around it, so that the operator is not only fitted to two parameters:
    ``a exp(-g s) + b s + sum_k c_k sin(k pi s)`` with ``a ~ U[0.15, 1]``, ``g ~ U[-0.5, 3]``,
    ``b ~ U[-0.3, 0.3]``, ``c_k ~ U[-0.04, 0.04]`` (k = 1..3), kept when every sample is at least
    :data:`MIN_TAU` and the spline of the samples is in D2.

With ``noisy_frac > 0`` a share of the delays is also stored as *measured*: Gaussian noise of standard
deviation ``noise_sigma`` added once to the samples, then the delay filter
(:func:`controller.delay_rules.filter_tau`, what a backend is fed); the target stays the kernel of the
true delay, so a network trained on it learns to read a noisy measurement.

Layout of ``DIR`` (uncompressed ``.npz``, read with ``allow_pickle=False``)::

    meta.json         counts, seed, sources, grid, plant, hash, code version
    kernels.npz       tau_in (P, n+1), tau_true (P, n+1), dK (P, N+1, N+1), split (P,) 0/1/2 = train/val/test,
                      source (P,) 0/1 = paper/wide, noisy (P,) bool, K1 (N+1, N+1)
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from controller.backstepping import solve_kernel, undelayed_kernel
from controller.delay_rules import filter_tau
from pide.delay import DelayDomainError, DelayProfile
from training.provenance import code_version, plant_meta

__all__ = ["FORMAT", "MIN_TAU", "draw_delay", "generate_kernel_data", "load_kernel_data"]

FORMAT = "pide-kernels/1"
#: smallest delay sample of a ``wide`` draw [time units] (the paper's D2 family reaches 0.036)
MIN_TAU = 0.03
#: split fractions train / val / test
FRACTIONS = (0.85, 0.1, 0.05)


def draw_delay(rng: np.random.Generator, source: str, s: np.ndarray) -> np.ndarray:
    """Samples on ``s`` of one D2 delay from ``source`` (``"paper"`` or ``"wide"``), in D2 (rejection)."""
    for _ in range(1000):
        if source == "paper":
            tau = rng.uniform(0.4, 0.8) * np.exp(-rng.uniform(0.8, 2.4) * s)
        else:
            a, g, b = rng.uniform(0.15, 1.0), rng.uniform(-0.5, 3.0), rng.uniform(-0.3, 0.3)
            ck = rng.uniform(-0.04, 0.04, 3)
            tau = a * np.exp(-g * s) + b * s + sum(c * np.sin((k + 1) * np.pi * s) for k, c in enumerate(ck))
        if tau.min() < MIN_TAU:
            continue
        try:
            if DelayProfile.from_samples(tau).domain == "D2":
                return tau
        except DelayDomainError:
            continue
    raise RuntimeError(f"no admissible {source} delay in 1000 draws")  # pragma: no cover


def generate_kernel_data(out, count: int = 8000, seed: int = 23, n: int = 20, wide_frac: float = 0.4,
                         noisy_frac: float = 0.0, noise_sigma: float = 0.05, c=None, f=None,
                         progress: bool = True) -> dict:
    """Write a kernel data set (module docstring) to ``out``; returns its metadata.

    Parameters
    ----------
    out : str or Path
        New directory (an existing non-empty one is refused).
    count : int
        Delays drawn (before the noisy copies).
    seed : int
        Delay ``k`` comes from ``default_rng([seed, k])``.
    n : int
        Grid: ``n+1`` delay samples, and the kernel grid.
    wide_frac : float
        Share of ``wide`` draws.
    noisy_frac : float
        Share of delays stored once more as a filtered noisy measurement.
    noise_sigma : float
        Standard deviation of that noise [time units].
    c, f : callable, optional
        Plant coefficients; default the paper's.
    """
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty; not overwritten (choose another --out)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    s = np.linspace(0.0, 1.0, n + 1)
    K1 = undelayed_kernel(n, c=c, f=f).K
    rows: dict[str, list] = {k: [] for k in ("tau_in", "tau_true", "dK", "split", "source", "noisy")}
    bounds = np.cumsum(FRACTIONS) * count
    for k in tqdm(range(count), desc="kernels", disable=not progress):
        rng = np.random.default_rng([seed, k])
        source = "wide" if rng.uniform() < wide_frac else "paper"
        tau = draw_delay(rng, source, s)
        dK = solve_kernel(DelayProfile.from_samples(tau), n, c=c, f=f).K - K1
        split = int(np.searchsorted(bounds, k, side="right"))
        variants = [(tau, False)]
        if rng.uniform() < noisy_frac:
            variants.append((filter_tau(tau + rng.normal(0.0, noise_sigma, tau.shape)), True))
        for tin, noisy in variants:
            rows["tau_in"].append(tin)
            rows["tau_true"].append(tau)
            rows["dK"].append(dK)
            rows["split"].append(min(split, 2))
            rows["source"].append(int(source == "wide"))
            rows["noisy"].append(noisy)
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    arrays = {**{k: v.astype(np.float64) for k, v in arrays.items() if k in ("tau_in", "tau_true", "dK")},
              "split": arrays["split"].astype(np.int8), "source": arrays["source"].astype(np.int8),
              "noisy": arrays["noisy"].astype(bool), "K1": K1}
    np.savez(out / "kernels.npz", **arrays)
    digest = hashlib.sha256((out / "kernels.npz").read_bytes()).hexdigest()[:16]
    from pide.scenario import load_scenario

    plant_sc = load_scenario("paper-d2")
    if c is not None or f is not None:
        raise NotImplementedError("kernel data for another plant: pass a scenario's c and f (not wired yet)")
    meta = {"format": FORMAT, "count": count, "grid": {"n": n, "s": s.tolist()}, "plant": plant_meta(plant_sc, n),
            "rows": int(arrays["split"].size), "seed": seed, "n": n,
            "wide_frac": wide_frac, "noisy_frac": noisy_frac, "noise_sigma": noise_sigma,
            "counts": {name: int((arrays["split"] == i).sum()) for i, name in enumerate(("train", "val", "test"))},
            "hash": digest, "seconds": round(time.perf_counter() - t0, 1), "code": code_version()}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def load_kernel_data(path) -> tuple[dict, dict]:
    """``(meta, arrays)`` of a kernel data set directory; ValueError naming the file when it is not one."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a kernel data set ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a kernel data set (format {meta.get('format')!r}; make one with "
                         "`pide dataset --kernels --out DIR`)")
    with np.load(path / "kernels.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return meta, arrays
