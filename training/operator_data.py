"""``pide dataset --operator``: delays with their exact gains, and a bank of states from several plants.

The exact law is linear in the measured state for a fixed delay, ``U = w_x @ x + <W_u, u>``
(:mod:`controller.gains`), so *any* state has an exact label, and the gains are the
gradient of ``U`` with respect to the state. A network therefore does not need stored
``(state, U)`` samples: the training batches are made on the fly (:mod:`training.sampler`)
from two things this module writes once:

delays (``taus.npz``)
    Pairs ``(tau, x0)`` of the paper's families (:func:`training.pairs.draw_pair`), split
    **by pair** into train / validation / test (stratified by class), with the exact gains of
    every delay (one kernel solve each, 3-5 ms).
states (``states.npz``)
    Closed-loop states ``(x, u)`` of *training* pairs only, on the three plant variants of
    :mod:`training.plants` (upwind, upwind with the other stepping convention, characteristics
    with the averaged sensor), each loop either under the exact law or under a perturbed law
    (gains scaled by a random factor, plus a coloured random input) that leaves the exact
    trajectories the way an imperfect learned law would. States are kept densely during the
    first settling window ``1 + max tau`` (where ``U`` is largest) and sparsely after; every
    state records its pair, plant variant and law.

Layout of ``DIR``: ``meta.json`` (format, generation parameters, counts, pairs with their
split, file hashes, data set hash), ``taus.npz``, ``states.npz``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from pide.delay_state import as_grid

__all__ = ["FORMAT", "SPLITS", "StateLaw", "OperatorData", "generate_operator_data", "operator_data_hash",
           "load_operator_data"]

FORMAT = "pide-operator-data/1"
SPLITS = ("train", "val", "test")


class StateLaw(str, Enum):
    """Which law drove the closed loop a bank state comes from."""

    EXACT = "exact"
    PERTURBED = "perturbed"


@dataclass(frozen=True)
class OperatorData:
    """A loaded operator data set (see the module docstring).

    Attributes
    ----------
    meta : dict
        ``meta.json``.
    tau : ndarray, shape (P, n+1)
        Delay samples of every pair (seconds).
    w_x : ndarray, shape (P, n+1)
    W_u : ndarray, shape (P, n+1, n+1)
        Exact gains of every pair's delay.
    cls : ndarray of int, shape (P,)
        Class (1 or 2) of every pair.
    split : ndarray of str, shape (P,)
        ``"train"``, ``"val"`` or ``"test"``.
    state_pair : ndarray of int, shape (S,)
        Pair (row of ``tau``) whose closed loop produced each bank state.
    state_x : ndarray, shape (S, n+1)
    state_u : ndarray, shape (S, n+1, n+1)
        The bank states (float32).
    state_variant : ndarray of int, shape (S,)
        Index into ``meta["variants"]``.
    state_law : ndarray of int, shape (S,)
        Index into ``meta["laws"]``.
    state_t : ndarray, shape (S,)
        Sample time of each state (seconds).
    """

    meta: dict
    tau: np.ndarray
    w_x: np.ndarray
    W_u: np.ndarray
    cls: np.ndarray
    split: np.ndarray
    state_pair: np.ndarray
    state_x: np.ndarray
    state_u: np.ndarray
    state_variant: np.ndarray
    state_law: np.ndarray
    state_t: np.ndarray

    @property
    def n(self) -> int:
        """Grid intervals."""
        return self.tau.shape[1] - 1

    @property
    def hash(self) -> str:
        """Content hash of the data set."""
        return self.meta["hash"]

    def pairs(self, split: str) -> np.ndarray:
        """Rows of ``tau`` in ``split``."""
        return np.nonzero(self.split == split)[0]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _perturbed_law(rng: np.random.Generator, exact, period: float):
    """A controller that leaves the exact trajectories: ``U = a U_exact + e_k`` with ``a ~ U[0.85, 1.15]``
    and ``e_k`` an AR(1) input of relative size ``~ U[0, 0.1]`` of the state's gain scale."""
    a = rng.uniform(0.85, 1.15)
    rel = rng.uniform(0.0, 0.1)
    corr = np.exp(-period / rng.uniform(0.05, 1.0))
    state = {"e": 0.0}
    gen = np.random.default_rng(rng.integers(1 << 62))

    class _Law:
        name = "perturbed"

        def control(self, tau, x, u):
            g = exact.gains(tau)
            U = g.control(x, u)
            scale = float(np.abs(g.w_x).sum() * np.abs(x).max() + np.abs(g.W_u).sum() * np.abs(u).max()) / 10.0
            state["e"] = corr * state["e"] + np.sqrt(1 - corr * corr) * gen.normal()
            return a * U + rel * scale * state["e"]

    return _Law(), {"gain_factor": a, "input_rel": rel, "input_corr": corr}


def _keep_mask(t: np.ndarray, window: float, dense: int, sparse: int) -> np.ndarray:
    """Every ``dense``-th sample while ``t < window``, every ``sparse``-th after."""
    k = np.arange(t.size)
    return np.where(t < window, k % dense == 0, k % sparse == 0)


def _loop_states(sc, variant, law, window: float, dense: int, sparse: int):
    """Closed loop of ``sc`` on ``variant`` under ``law``; kept states, times. Stops where the state blows up."""
    from training.plants import make_variant_plant

    sc_v, plant = make_variant_plant(sc, variant)
    xs, us, ts = [], [], []
    period = sc_v.control_period
    x0n = None
    keep = _keep_mask(np.arange(sc_v.steps) * period, window, dense, sparse)
    for k in range(sc_v.steps):
        obs = plant.observe()
        u = as_grid(obs.delay_state, obs.tau, sc_v.n)     # the grid of a history by the one rule
        m = float(np.sqrt(np.mean(obs.x ** 2) + np.mean(u ** 2)))
        x0n = m if x0n is None else x0n
        if not np.isfinite(m) or m > 1e4 * x0n:
            break
        if keep[k]:
            xs.append(obs.x.copy())
            us.append(u.copy())
            ts.append(obs.t)
        U = law.control(obs.tau, obs.x, u)
        if not np.isfinite(U):
            break
        plant.step(U)
    return np.array(xs), np.array(us), np.array(ts)


def generate_operator_data(out, d1: int = 1500, d2: int = 2000, seed: int = 11, n: int = 20,
                           test_d1: int = 60, test_d2: int = 40, loops_d1: int = 160, loops_d2: int = 200,
                           perturbed_frac: float = 0.5, T: float = 15.0, progress: bool = True) -> dict:
    """Write an operator data set (module docstring) to ``out``.

    Parameters
    ----------
    out : str or Path
        Output directory (created; must not hold a data set already).
    d1, d2 : int
        Pairs of each class drawn from the paper's families.
    seed : int
        Seed of the draws, the split and the perturbed laws.
    n : int
        Grid intervals.
    test_d1, test_d2 : int
        Held-out test pairs of each class (validation gets as many).
    loops_d1, loops_d2 : int
        Training pairs of each class whose closed loops fill the state bank, per plant variant.
    perturbed_frac : float
        Fraction of those loops run under a perturbed law instead of the exact one.
    T : float
        Horizon of the bank loops (seconds).

    Returns
    -------
    dict
        The metadata written to ``meta.json``.
    """
    from tqdm import tqdm

    from controller.backends.exact import ExactBackend
    from training.pairs import draw_pair, scenario_for_pair, split_pairs
    from training.plants import TRAINING_VARIANTS
    from training.provenance import code_version, plant_meta

    out = Path(out)
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out} already holds a data set; choose another --out or delete it")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    fr1 = (1 - 2 * test_d1 / d1, test_d1 / d1, test_d1 / d1)
    fr2 = (1 - 2 * test_d2 / d2, test_d2 / d2, test_d2 / d2)
    sp1 = split_pairs(d1, 0, seed, fractions=fr1)
    sp2 = split_pairs(0, d2, seed, fractions=fr2)
    jobs = [(1, k, sp1[(1, k)]) for k in range(d1)] + [(2, k, sp2[(2, k)]) for k in range(d2)]
    s = np.linspace(0.0, 1.0, n + 1)
    taus, wxs, Wus, classes, splits, pairs = [], [], [], [], [], []
    exact = ExactBackend(n=n, cache_size=1)
    from pide.expr import Expression

    for cls, k, sp in tqdm(jobs, desc="kernel solves", unit="tau", disable=not progress):
        x0_text, tau_text, params = draw_pair(seed, cls, k)
        tau = np.asarray(Expression(tau_text, ("s",), "tau")(s), dtype=float)
        g = exact.gains(tau)
        taus.append(tau)
        wxs.append(g.w_x)
        Wus.append(g.W_u)
        classes.append(cls)
        splits.append(sp)
        pairs.append({"row": len(pairs), "class": cls, "k": k, "split": sp, "x0": x0_text, "tau": tau_text})
    tau_arr = np.array(taus)
    split_arr = np.array(splits)
    cls_arr = np.array(classes, np.int8)
    np.savez(out / "taus.npz", tau=tau_arr, w_x=np.array(wxs), W_u=np.array(Wus), cls=cls_arr,
             split=split_arr.astype("U5"))

    variants = [v.value for v in TRAINING_VARIANTS]
    laws = [law.value for law in StateLaw]
    rng = np.random.default_rng([seed, 77])
    loop_jobs = []
    for cls, count in ((1, loops_d1), (2, loops_d2)):
        rows = np.nonzero((split_arr == "train") & (cls_arr == cls))[0]
        chosen = rng.choice(rows, size=min(count, rows.size), replace=False)
        for vi, _ in enumerate(variants):
            for row in chosen:
                loop_jobs.append((int(row), vi, int(rng.random() < perturbed_frac), int(rng.integers(1 << 62))))
    bank = {"pair": [], "variant": [], "law": [], "t": [], "x": [], "u": []}
    loops_meta = []
    for row, vi, li, lseed in tqdm(loop_jobs, desc="bank loops", unit="loop", disable=not progress):
        p = pairs[row]
        sc = scenario_for_pair(seed, p["class"], p["k"], n=n, T=T)
        ex = ExactBackend(n=n, cache_size=2)
        window = 1.0 + float(tau_arr[row].max())
        law, lmeta = (ex, {}) if li == 0 else _perturbed_law(np.random.default_rng(lseed), ex, sc.control_period)
        dense, sparse = (2, 8) if p["class"] == 1 else (6, 30)
        x, u, t = _loop_states(sc, variants[vi], law, window, dense, sparse)
        if len(t) == 0:
            continue
        bank["pair"].append(np.full(len(t), row, np.int32))
        bank["variant"].append(np.full(len(t), vi, np.int8))
        bank["law"].append(np.full(len(t), li, np.int8))
        bank["t"].append(t.astype(np.float32))
        bank["x"].append(x.astype(np.float32))
        bank["u"].append(u.astype(np.float32))
        loops_meta.append({"row": row, "variant": variants[vi], "law": laws[li], "states": int(len(t)), **lmeta})
    np.savez(out / "states.npz", **{k: np.concatenate(v) for k, v in bank.items()})
    from pide.scenario import load_scenario

    counts = {sp: {"D1": int(np.sum((split_arr == sp) & (cls_arr == 1))),
                   "D2": int(np.sum((split_arr == sp) & (cls_arr == 2)))} for sp in SPLITS}
    meta = {
        "format": FORMAT, "kind": "operator",
        "generation": {"d1": d1, "d2": d2, "seed": seed, "n": n, "test_d1": test_d1, "test_d2": test_d2,
                       "loops_d1": loops_d1, "loops_d2": loops_d2, "perturbed_frac": perturbed_frac, "T": T,
                       "law": "exact"},
        "grid": {"n": n, "s": s.tolist()},
        "plant": plant_meta(load_scenario("paper-d2", n=n), n),
        "variants": variants, "laws": laws, "counts": counts,
        "states": int(sum(len(v) for v in bank["t"])), "loops": loops_meta, "pairs": pairs,
        "files": {name: _sha256(out / name) for name in ("taus.npz", "states.npz")},
        "versions": code_version(), "seconds": round(time.perf_counter() - t0, 1),
    }
    meta["hash"] = operator_data_hash(meta)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def operator_data_hash(meta: dict) -> str:
    """Content hash: sha256 over the generation parameters and the file hashes (16 hex digits)."""
    h = hashlib.sha256()
    h.update(json.dumps(meta["generation"], sort_keys=True).encode())
    for name in sorted(meta["files"]):
        h.update(name.encode())
        h.update(meta["files"][name].encode())
    return h.hexdigest()[:16]


def load_operator_data(root, verify: bool = False) -> OperatorData:
    """Load an operator data set; with ``verify``, check the file hashes against ``meta.json``."""
    root = Path(root)
    p = root / "meta.json"
    if not p.is_file():
        raise FileNotFoundError(f"{root} is not a pide data set (no meta.json); create one with "
                                f"`pide dataset --operator`")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{p}: not an operator data set (format {meta.get('format')!r}, expected {FORMAT!r})")
    if verify:
        for name, sha in meta["files"].items():
            if _sha256(root / name) != sha:
                raise ValueError(f"{root / name}: sha256 differs from meta.json (data set modified or corrupt)")
    with np.load(root / "taus.npz") as z:
        t = {k: z[k] for k in z.files}
    with np.load(root / "states.npz") as z:
        st = {k: z[k] for k in z.files}
    return OperatorData(meta=meta, tau=t["tau"], w_x=t["w_x"], W_u=t["W_u"], cls=t["cls"].astype(int),
                        split=t["split"].astype(str), state_pair=st["pair"].astype(np.int64), state_x=st["x"],
                        state_u=st["u"], state_variant=st["variant"].astype(int), state_law=st["law"].astype(int),
                        state_t=st["t"])
