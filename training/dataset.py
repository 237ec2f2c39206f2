"""``pide dataset``: training data for the learned backends, from the exact law.

Two kinds of data set, both split **by pair** (never by sample) into
train / validation / test, reproducible from the seed:

``trajectories`` (default; for the DeepONet)
    For each random pair ``(x0, tau)`` of the paper's families (D1 and D2), the
    closed loop under the exact law on ``t in [0, T]``; every control step is a
    sample ``(tau, x, u, U)`` on the published grid.  Neighbouring time steps are
    nearly identical, so a trajectory lies wholly in one split.
``gains`` (``--gains``; for the gain operator)
    Pairs ``(tau, w_x, W_u)``: one kernel solve per random delay, no simulation.
    ``--noisy-frac`` adds delays measured with Gaussian noise (``--noise-sigma``):
    the input stored is the sanitized measurement
    (:func:`controller.delay_rules.sanitize_tau`, what a learned backend is fed), the
    target the exact gains of :func:`controller.delay_rules.admissible_tau` of the same
    measurement (what the exact law is fed), so the operator also learns the law
    that the exact backend computes from a noisy measurement.

Layout of ``DIR``::

    meta.json                      scenario, grid, seeds, versions, counts, pairs, shard hashes
    train/shard_0000.npz ...       float32 arrays (uncompressed npz)
    val/...   test/...

Trajectory shards hold ``tau (P, n+1)``, ``pair (P,)`` (global pair index),
``traj (N,)`` (row of ``tau`` for each sample), ``t (N,)``, ``x (N, n+1)``,
``u (N, n+1, n+1)``, ``U (N,)``.  Gains shards hold ``tau (P, n+1)``,
``pair (P,)``, ``w_x (P, n+1)``, ``W_u (P, n+1, n+1)``, ``domain (P,)`` (1 or 2).

Pair ``k`` of class ``Dc`` is drawn from ``numpy.random.default_rng([seed, c, k])``,
so a pair does not depend on how many others are drawn (:mod:`training.pairs`).  Every delay
drawn is checked to lie in its class (``pide.delay.DelayProfile``) before use.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from training.pairs import draw_pair, scenario_for_pair, split_pairs
from training.provenance import code_version, plant_meta

__all__ = ["SPLITS", "FORMAT", "split_pairs", "draw_pair", "scenario_for_pair", "write_shard", "load_meta",
           "dataset_hash", "load_split", "generate_trajectories", "generate_gains", "record_closed_loop"]

SPLITS = ("train", "val", "test")
FORMAT = "pide-dataset/1"


# --------------------------------------------------------------------------- split and storage
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_shard(path: Path, **arrays) -> str:
    """Write one uncompressed ``.npz`` shard; returns its sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return _sha256(path)


def load_meta(root) -> dict:
    """The ``meta.json`` of a data set directory."""
    p = Path(root) / "meta.json"
    if not p.is_file():
        raise FileNotFoundError(f"{root} is not a pide data set (no meta.json); create one with `pide dataset`")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{p}: unknown data set format {meta.get('format')!r}")
    return meta


def dataset_hash(meta: dict) -> str:
    """Content hash of a data set: sha256 over its shard hashes and generation parameters."""
    h = hashlib.sha256()
    h.update(json.dumps(meta["generation"], sort_keys=True).encode())
    for sh in sorted(meta["shards"], key=lambda d: d["file"]):
        h.update(sh["file"].encode())
        h.update(sh["sha256"].encode())
    return h.hexdigest()[:16]


def load_split(root, split: str, verify: bool = False) -> dict[str, np.ndarray]:
    """Concatenate the shards of one split.

    Parameters
    ----------
    root : str or Path
        Data set directory.
    split : {"train", "val", "test"}
    verify : bool
        Check each shard's sha256 against ``meta.json``.

    Returns
    -------
    dict of ndarray
        The shard arrays concatenated; for trajectory data ``traj`` is re-indexed
        into the concatenated ``tau`` and ``pair`` holds the global pair index.
    """
    root = Path(root)
    meta = load_meta(root)
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
    parts: dict[str, list] = {}
    offset = 0
    for sh in meta["shards"]:
        if sh["split"] != split:
            continue
        path = root / sh["file"]
        if verify and _sha256(path) != sh["sha256"]:
            raise ValueError(f"{path}: sha256 differs from meta.json (data set modified or corrupt)")
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
        if "traj" in d:
            d["traj"] = d["traj"] + offset
        offset += d["tau"].shape[0]
        for k, v in d.items():
            parts.setdefault(k, []).append(v)
    if not parts:
        raise ValueError(f"{root}: split {split!r} is empty")
    return {k: np.concatenate(v) for k, v in parts.items()}


# --------------------------------------------------------------------------- generation
def generate_trajectories(out, d1: int, d2: int, seed: int = 0, scheme: str = "upwind", n: int = 20,
                          T: float = 15.0, shard_pairs: int = 16, progress: bool = True) -> dict:
    """Closed loops under the exact law for random pairs of both classes.

    Parameters
    ----------
    out : str or Path
        Output directory (created; must not hold a data set already).
    d1, d2 : int
        Number of D1 and D2 pairs ``(x0, tau)``.
    seed : int
        Seed of the draws and of the split.
    scheme : str
        Plant scheme (``"upwind"``: the paper's; ``"characteristics"``).
    n : int
        Grid intervals of the published grid.
    T : float
        Final time, seconds (samples at every control step in ``[0, T)``).
    shard_pairs : int
        Trajectories per shard.

    Returns
    -------
    dict
        The metadata written to ``meta.json``.
    """
    from tqdm import tqdm

    from controller.backends import make_backend

    out = Path(out)
    _prepare(out)
    split = split_pairs(d1, d2, seed)
    jobs = [(1, k) for k in range(d1)] + [(2, k) for k in range(d2)]
    buffers: dict[str, list] = {s: [] for s in SPLITS}
    shards, pairs, counts = [], [], {s: {"pairs": 0, "samples": 0} for s in SPLITS}
    scen_meta: dict[str, dict] = {}
    t0 = time.perf_counter()

    def flush(sp: str):
        items = buffers[sp]
        if not items:
            return
        idx = sum(1 for sh in shards if sh["split"] == sp)
        fname = f"{sp}/shard_{idx:04d}.npz"
        arrays = {
            "tau": np.stack([it["tau"] for it in items]).astype(np.float32),
            "pair": np.array([it["pair"] for it in items], dtype=np.int32),
            "traj": np.concatenate([np.full(it["x"].shape[0], j, np.int32) for j, it in enumerate(items)]),
            "t": np.concatenate([it["t"] for it in items]).astype(np.float32),
            "x": np.concatenate([it["x"] for it in items]).astype(np.float32),
            "u": np.concatenate([it["u"] for it in items]).astype(np.float32),
            "U": np.concatenate([it["U"] for it in items]).astype(np.float32),
        }
        sha = write_shard(out / fname, **arrays)
        shards.append({"file": fname, "split": sp, "pairs": len(items), "samples": int(arrays["U"].size),
                       "sha256": sha})
        buffers[sp] = []

    bar = tqdm(jobs, desc="closed loops (exact law)", unit="pair", disable=not progress)
    for gi, (cls, k) in enumerate(bar):
        sc = scenario_for_pair(seed, cls, k, n=n, T=T, scheme=scheme)
        scen_meta.setdefault(f"D{cls}", _scenario_summary(sc))
        backend = make_backend("exact", n=sc.n, c=sc.problem.c, f=sc.problem.f)
        rec = record_closed_loop(sc, backend)
        sp = split[(cls, k)]
        pairs.append({"pair": gi, "class": cls, "k": k, "split": sp, "params": sc._pide_params,
                      "samples": int(rec["U"].size), "final_norm": rec["final_norm"],
                      "x0_norm": rec["x0_norm"]})
        buffers[sp].append({"pair": gi, **rec})
        counts[sp]["pairs"] += 1
        counts[sp]["samples"] += int(rec["U"].size)
        if len(buffers[sp]) >= shard_pairs:
            flush(sp)
        bar.set_postfix(split=sp, samples=sum(c["samples"] for c in counts.values()))
    for sp in SPLITS:
        flush(sp)
    meta = {
        "format": FORMAT, "kind": "trajectories",
        "generation": {"d1": d1, "d2": d2, "seed": seed, "scheme": scheme, "n": n, "T": T,
                       "law": "exact", "command": " ".join(["pide", "dataset", *sys.argv[2:]])
                       if sys.argv and sys.argv[0].endswith("pide") else None},
        "grid": {"n": n, "s": np.linspace(0, 1, n + 1).tolist()},
        "plant": plant_meta(sc, n),
        "scenarios": scen_meta,
        "counts": counts, "pairs": pairs, "shards": shards,
        "versions": code_version(), "seconds": round(time.perf_counter() - t0, 1),
    }
    meta["hash"] = dataset_hash(meta)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def generate_gains(out, d1: int, d2: int, seed: int = 0, n: int = 20, noisy_frac: float = 0.0,
                   noise_sigma: float = 0.05, shard_pairs: int = 4096, progress: bool = True,
                   preset: str = "paper-d2") -> dict:
    """Pairs ``(tau, w_x, W_u)`` of the exact law for random delays of both classes.

    Parameters
    ----------
    out : str or Path
        Output directory.
    d1, d2 : int
        Number of clean D1 and D2 delays.
    seed : int
        Seed of the draws and of the split.
    n : int
        Grid intervals.
    noisy_frac : float
        Extra fraction (of ``d1 + d2``) of delays measured with noise: ``tau + N(0, sigma^2)``
        on the grid; stored input: the sanitized samples, target: exact gains of their admissible version.
    noise_sigma : float
        Standard deviation of that noise, seconds.
    preset : str
        Scenario preset whose ``c`` and ``f`` define the plant.

    Returns
    -------
    dict
        The metadata written to ``meta.json``.
    """
    from tqdm import tqdm

    from controller.backstepping import solve_kernel
    from controller.delay_rules import admissible_tau, sanitize_tau
    from controller.gains import build_gains
    from pide.delay import DelayProfile
    from pide.expr import Expression
    from pide.scenario import load_scenario

    out = Path(out)
    _prepare(out)
    base = load_scenario(preset, n=n)
    c, f = base.problem.c, base.problem.f
    s = np.linspace(0.0, 1.0, n + 1)
    n_noisy = int(round(noisy_frac * (d1 + d2)))
    split = split_pairs(d1, d2, seed)
    # noisy delays: class 3 (noisy D1) and 4 (noisy D2), split like their own class
    nn1 = n_noisy * d1 // max(d1 + d2, 1)
    nn2 = n_noisy - nn1
    split_noisy = split_pairs(nn1, nn2, seed + 7)
    jobs = ([(1, k, False) for k in range(d1)] + [(2, k, False) for k in range(d2)]
            + [(1, k, True) for k in range(nn1)] + [(2, k, True) for k in range(nn2)])
    rows: dict[str, list] = {sp: [] for sp in SPLITS}
    rejected = 0
    t0 = time.perf_counter()
    gi = 0
    for cls, k, noisy in tqdm(jobs, desc="kernel solves", unit="tau", disable=not progress):
        if noisy:
            _, tau_text, _ = draw_pair(seed + 7, cls, k)
            rng = np.random.default_rng([seed + 7, 100 + cls, k])
            measured = Expression(tau_text, ("s",), "tau")(s) + rng.normal(0.0, noise_sigma, s.size)
            tau = sanitize_tau(measured)                 # what the learned backend is fed
            try:
                tau_exact, _ = admissible_tau(measured)  # what the exact law is fed
            except ValueError:
                rejected += 1
                continue
            sp = split_noisy[(cls, k)]
        else:
            _, tau_text, _ = draw_pair(seed, cls, k)
            tau = tau_exact = np.asarray(Expression(tau_text, ("s",), "tau")(s), dtype=float)
            sp = split[(cls, k)]
        g = build_gains(solve_kernel(DelayProfile.from_samples(tau_exact), n, c=c, f=f), n, c=c)
        rows[sp].append((gi, tau, g.w_x, g.W_u, 1 if g.domain == "D1" else 2, noisy))
        gi += 1
    shards = []
    counts = {}
    for sp in SPLITS:
        items = rows[sp]
        counts[sp] = {"pairs": len(items), "noisy": sum(1 for it in items if it[5])}
        for i0 in range(0, len(items), shard_pairs):
            chunk = items[i0:i0 + shard_pairs]
            fname = f"{sp}/shard_{i0 // shard_pairs:04d}.npz"
            sha = write_shard(out / fname,
                              pair=np.array([it[0] for it in chunk], np.int32),
                              tau=np.stack([it[1] for it in chunk]).astype(np.float32),
                              w_x=np.stack([it[2] for it in chunk]).astype(np.float32),
                              W_u=np.stack([it[3] for it in chunk]).astype(np.float32),
                              domain=np.array([it[4] for it in chunk], np.int8),
                              noisy=np.array([it[5] for it in chunk], bool))
            shards.append({"file": fname, "split": sp, "pairs": len(chunk), "sha256": sha})
    meta = {
        "format": FORMAT, "kind": "gains",
        "generation": {"d1": d1, "d2": d2, "seed": seed, "n": n, "noisy_frac": noisy_frac,
                       "noise_sigma": noise_sigma, "preset": preset, "law": "exact"},
        "grid": {"n": n, "s": s.tolist()},
        "plant": plant_meta(base, n),
        "counts": counts, "rejected_noisy": rejected, "shards": shards,
        "versions": code_version(), "seconds": round(time.perf_counter() - t0, 1),
    }
    meta["hash"] = dataset_hash(meta)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def _prepare(out: Path) -> None:
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out} already holds a data set; choose another --out or delete it")
    out.mkdir(parents=True, exist_ok=True)


def _scenario_summary(sc) -> dict:
    d = sc.to_dict()
    d["functions"].update({"tau": "drawn per pair (see pairs)", "x0": "drawn per pair (see pairs)"})
    d.pop("name", None)
    return d


def record_closed_loop(sc, backend) -> dict:
    """Run the closed loop of ``sc`` under ``backend`` and keep every control step as a sample.

    Returns
    -------
    dict
        ``tau (n+1,)``, ``t (K,)``, ``x (K, n+1)``, ``u (K, n+1, n+1)``, ``U (K,)`` (the law's
        output for the state published at ``t_k``), and ``x0_norm``, ``final_norm``
        (L2 norms of ``x`` at ``t = 0`` and ``t = T``).
    """
    from plant_sim.closed_loop import simulate

    tr = simulate(sc, backend, keep_u=True)
    nrm = tr.x_norm()
    return {"tau": sc.tau_samples(), "t": tr.t[:-1], "x": tr.x[:-1], "u": tr.u[:-1], "U": tr.U,
            "x0_norm": float(nrm[0]), "final_norm": float(nrm[-1])}
