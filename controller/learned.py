"""Checkpoints of the learned backends: a file format that cannot run code, and the compatibility checks.

A checkpoint is one `safetensors <https://github.com/huggingface/safetensors>`_ file
(format ``"pide-learned/2"``): the weights and normalisation buffers as named little-endian
tensors, and in the header's ``__metadata__`` one JSON document under the key ``"pide"``::

    format          "pide-learned/2"
    model           "kernel-deeponet" | "deeponet" | "fno" | "gain-operator"
    model_args      keyword arguments of the model class (controller.nets)
    weights_sha256  sha256 of the tensors (:func:`weights_sha256`), checked on every load
    grid            {"n": int, "s": list}  -- the published grid it was trained on
    plant           {"c", "f", "c_samples", "f_samples"}
    envelope        the delays it was trained on (:class:`Envelope`): classes, ranges, roughness, gain bounds
    training        the training configuration
    dataset         {"path", "hash", "counts", ...}
    code            {"pide", "git", "torch", ...}
    metrics         final figures
    history         learning curve
    probes          (optional) {"seed", "U"}: outputs on fixed random inputs, to check an ONNX export

Reading needs only NumPy (``safetensors.numpy``) and ``json``; there is no pickle anywhere, so a
checkpoint cannot execute code when loaded. Anything wrong — a missing, empty, truncated, random
or tampered file, weights whose hash differs from the recorded one, another model kind, another
grid or plant — raises :class:`CheckpointError` with one line naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from controller.input_layout import DTYPE, input_shape, pack
from pide.errors import PideError

__all__ = ["FORMAT", "METADATA_KEY", "CHECKPOINT_DIR", "DEFAULT_CHECKPOINTS", "MODEL_KINDS", "PROBE_SEED",
           "BACKEND_MODELS", "model_kind", "CheckpointError", "Checkpoint", "weights_sha256", "save_checkpoint",
           "read_header", "load_checkpoint",
           "check_compatible", "probe_inputs", "ROUGHNESS_DEGREE", "roughness", "delay_class", "Envelope"]

FORMAT = "pide-learned/2"
METADATA_KEY = "pide"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
#: the shipped checkpoints (controller/checkpoints/), by backend name
DEFAULT_CHECKPOINTS = {
    "deeponet": CHECKPOINT_DIR / "kernel_deeponet.safetensors",
    "deeponet-noisy": CHECKPOINT_DIR / "kernel_deeponet_noisy.safetensors",
    "deeponet-state": CHECKPOINT_DIR / "deeponet.safetensors",
    "deeponet-state-noisy": CHECKPOINT_DIR / "deeponet_noisy.safetensors",
    "fno": CHECKPOINT_DIR / "fno.safetensors",
    "fno-noisy": CHECKPOINT_DIR / "fno_noisy.safetensors",
    "gain-operator": CHECKPOINT_DIR / "gain_operator.safetensors",
}
MODEL_KINDS = ("kernel-deeponet", "deeponet", "fno", "gain-operator")
#: the model kind of every learned backend: ``deeponet`` is the kernel DeepONet (tau -> kernel, exact assembly),
#: ``deeponet-state`` the paper's state-to-U DeepONet
BACKEND_MODELS = {"deeponet": "kernel-deeponet", "deeponet-noisy": "kernel-deeponet", "deeponet-state": "deeponet",
                  "deeponet-state-noisy": "deeponet", "fno": "fno", "fno-noisy": "fno",
                  "gain-operator": "gain-operator"}


#: the ``pide train --model`` value that makes a model kind
TRAIN_MODEL = {"kernel-deeponet": "deeponet", "deeponet": "deeponet-state", "fno": "fno",
               "gain-operator": "gain-operator"}


def model_kind(name: str) -> str:
    """The model kind of backend ``name`` (a model kind is its own)."""
    return BACKEND_MODELS.get(name, name)
#: largest header accepted (the shipped ones are ~100 kB: the history is in it)
_MAX_HEADER = 64 << 20
#: largest checkpoint or ONNX export read [bytes] (the shipped ones are under 3 MB)
MAX_CHECKPOINT_BYTES = 256 << 20


class CheckpointError(PideError, ValueError):
    """A checkpoint cannot be used: unreadable, tampered, another model, or trained on another grid or plant."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded, verified checkpoint.

    Attributes
    ----------
    path : Path
    meta : dict
        The JSON metadata (module docstring).
    tensors : dict of str to ndarray
        Weights and buffers by their ``state_dict`` names (float32 unless stored otherwise).
    """

    path: Path
    meta: dict
    tensors: dict

    @property
    def kind(self) -> str:
        """``"kernel-deeponet"``, ``"deeponet"``, ``"fno"`` or ``"gain-operator"``."""
        return self.meta["model"]

    @property
    def n(self) -> int:
        """Grid intervals of the published grid it was trained on."""
        return int(self.meta["grid"]["n"])

    @property
    def weights_sha256(self) -> str:
        """The verified sha256 of the weights."""
        return self.meta["weights_sha256"]

    @property
    def envelope(self) -> "Envelope | None":
        """The training envelope, if recorded."""
        env = self.meta.get("envelope")
        return None if env is None else Envelope.from_dict(env)


def weights_sha256(tensors: dict) -> str:
    """sha256 over the tensors in name order: name, dtype, shape and the little-endian C-order bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        h.update(name.encode())
        h.update(a.dtype.str.encode())
        h.update(repr(tuple(a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checkpoint(path, tensors: dict, meta: dict) -> str:
    """Write a checkpoint; returns the weights' sha256 (also stored in the metadata).

    Parameters
    ----------
    path : str or Path
        Output file (``.safetensors``).
    tensors : dict of str to ndarray
        Weights and buffers (NumPy arrays; any torch tensor must be converted by the caller).
    meta : dict
        JSON-able metadata; ``format`` and ``weights_sha256`` are filled in here.
    """
    from safetensors.numpy import save_file

    arrays = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    digest = weights_sha256(arrays)
    doc = _finite_json({**meta, "format": FORMAT, "weights_sha256": digest})
    text = json.dumps(doc, allow_nan=False, default=_json_default)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(arrays, str(path), metadata={METADATA_KEY: text})
    return digest


def _finite_json(v):
    """``v`` with non-finite floats replaced by None (strict JSON has no inf / NaN)."""
    if isinstance(v, dict):
        return {k: _finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite_json(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    return v


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")


def read_checkpoint_bytes(path: Path, what: str) -> bytes:
    """The bytes of a checkpoint file, read as a regular file of at most :data:`MAX_CHECKPOINT_BYTES`.

    Raises
    ------
    CheckpointError
        One line: a directory, FIFO or device, a file over the limit, or an unreadable one.
    """
    from pide.errors import InputError
    from pide.paths import read_input

    try:
        return read_input(path, what, MAX_CHECKPOINT_BYTES, limit_name="MAX_CHECKPOINT_BYTES")
    except InputError as exc:
        raise CheckpointError(str(exc)) from None


def read_header(data: bytes, where: str) -> dict:
    """The JSON header of safetensors bytes (tensor index and ``__metadata__``); CheckpointError if malformed."""
    if len(data) < 8:
        raise CheckpointError(f"{where}: not a checkpoint ({len(data)} bytes; empty or truncated)")
    (size,) = struct.unpack("<Q", data[:8])
    if size < 2 or size > _MAX_HEADER or 8 + size > len(data):
        raise CheckpointError(f"{where}: not a safetensors checkpoint (header length {size} does not fit the "
                              f"{len(data)}-byte file; truncated or not this format)")
    try:
        header = json.loads(data[8:8 + size].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{where}: corrupt checkpoint header ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0]})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{where}: corrupt checkpoint header (not a JSON object)")
    return header


def load_checkpoint(path, kind: str | None = None) -> Checkpoint:
    """Read and verify a checkpoint file.

    Parameters
    ----------
    path : str or Path or None
        File to read; ``None`` means the shipped default of ``kind`` (a backend name such as
        ``"deeponet"`` or ``"fno-noisy"``).
    kind : str, optional
        With a ``path``: the expected model kind (``"kernel-deeponet"``, ``"deeponet"`` -- the paper's
        state-to-U network --, ``"fno"``, ``"gain-operator"``, or a backend name such as ``"fno-noisy"``, read as
        its model); with ``path=None``: a backend name, whose shipped checkpoint is read (``"deeponet"`` is then
        the kernel DeepONet). A checkpoint of another kind is refused.

    Returns
    -------
    Checkpoint

    Raises
    ------
    CheckpointError
        One line naming the file and what is wrong.
    """
    # with no path, ``kind`` is a backend name (its shipped checkpoint and model); with a path, a model kind
    # (or a backend name, read as its model)
    if kind is None:
        model_kind_ = None
    elif path is None or kind not in MODEL_KINDS:
        model_kind_ = model_kind(kind)
    else:
        model_kind_ = kind
    if path is None:
        if kind is None or kind not in DEFAULT_CHECKPOINTS:
            raise CheckpointError(f"no checkpoint path and no shipped default for {kind!r}")
        path = DEFAULT_CHECKPOINTS[kind]
    path = Path(path)
    where = str(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {where} does not exist"
                              + (f" (train one with `pide train --model {TRAIN_MODEL[model_kind_]}`)"
                                 if model_kind_ in TRAIN_MODEL else ""))
    if path.suffix == ".pt":
        raise CheckpointError(f"{where}: pickled torch checkpoints are not loaded (they can run code); "
                              f"use a .safetensors checkpoint (format {FORMAT!r})")
    data = read_checkpoint_bytes(path, "checkpoint")
    header = read_header(data, where)
    meta_text = (header.get("__metadata__") or {}).get(METADATA_KEY)
    if not isinstance(meta_text, str):
        raise CheckpointError(f"{where}: not a pide checkpoint (no {METADATA_KEY!r} metadata in the header)")
    try:
        meta = json.loads(meta_text)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{where}: corrupt checkpoint metadata ({exc.msg} at {exc.pos})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise CheckpointError(f"{where}: not a pide learned-backend checkpoint (format {got!r}, expected {FORMAT!r})")
    for key in ("model", "model_args", "grid", "plant", "weights_sha256"):
        if key not in meta:
            raise CheckpointError(f"{where}: checkpoint metadata lacks {key!r}")
    if meta["model"] not in MODEL_KINDS:
        raise CheckpointError(f"{where}: unknown model {meta['model']!r} (expected one of {MODEL_KINDS})")
    if model_kind_ is not None and meta["model"] != model_kind_:
        raise CheckpointError(f"{where} holds a {meta['model']!r} model, not {model_kind_!r}")
    try:
        from safetensors.numpy import load as st_load

        tensors = st_load(data)
    except Exception as exc:  # noqa: BLE001 - any parse failure of the tensor section is a bad file
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{where}: unreadable checkpoint tensors ({msg})") from None
    digest = weights_sha256(tensors)
    if digest != meta["weights_sha256"]:
        raise CheckpointError(f"{where}: weights sha256 {digest[:16]}… differs from the recorded "
                              f"{str(meta['weights_sha256'])[:16]}… (file modified or corrupt)")
    for name, arr in tensors.items():
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise CheckpointError(f"{where}: tensor {name!r} holds non-finite values")
    return Checkpoint(path=path, meta=meta, tensors=tensors)


def _samples(fn, n: int, two_d: bool):
    s = np.linspace(0.0, 1.0, n + 1)
    if two_d:
        S, Q = np.meshgrid(s, s, indexing="ij")
        return np.broadcast_to(np.asarray(fn(S, Q), dtype=float), S.shape)
    return np.broadcast_to(np.asarray(fn(s), dtype=float), s.shape)


def check_compatible(ck: Checkpoint, n: int | None = None, c=None, f=None) -> None:
    """Refuse a checkpoint trained on another grid or another plant.

    Parameters
    ----------
    ck : Checkpoint
    n : int, optional
        Grid intervals of the scenario (published grid ``s_i = i/n``).
    c, f : callable, optional
        The scenario's ``c(s)`` and ``f(s, q)``; compared with the checkpoint's samples on its
        grid (relative tolerance 1e-9).

    Raises
    ------
    CheckpointError
        With the checkpoint's and the scenario's values in the message.
    """
    where = str(ck.path)
    cn = ck.n
    if n is not None and int(n) != cn:
        raise CheckpointError(
            f"{where}: trained on the grid n={cn} ({cn + 1} points, s_i = i/{cn}); the scenario publishes "
            f"n={int(n)} ({int(n) + 1} points). A learned backend only runs on its training grid: use n={cn} "
            f"or train a model for n={int(n)}.")
    for name, fn, two_d in (("c", c, False), ("f", f, True)):
        if fn is None or not callable(fn):
            continue
        want = np.asarray(ck.meta["plant"][f"{name}_samples"], dtype=float)
        got = _samples(fn, cn, two_d)
        if not np.allclose(got, want, rtol=1e-9, atol=1e-9 * (1 + np.abs(want).max())):
            raise CheckpointError(
                f"{where}: trained for {name} = {ck.meta['plant'][name]!r}; the scenario's {name} differs "
                f"(max difference {np.abs(got - want).max():.3g} on the grid)")


PROBE_SEED = 20240611


def probe_inputs(n: int = 20, count: int = 8, seed: int = PROBE_SEED) -> np.ndarray:
    """Fixed random network inputs (:mod:`controller.input_layout`), shape (count, 3, n+1, n+1), float32.

    Row ``i``: ``u`` and ``x`` standard normal, the delay a D1 (even ``i``) or a D2 (odd ``i``) profile.
    The checkpoint records its model's outputs on them (``probes``); an ONNX export must reproduce them.
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n + 1)
    taus = [3 + 0.5 * np.cos(5 * np.arccos(s)), 0.5 * np.exp(-1.6 * s)]
    out = np.empty(input_shape(n, count), DTYPE)
    for i in range(count):
        u = rng.normal(size=(n + 1, n + 1))
        x = rng.normal(size=n + 1)
        pack(taus[i % 2], x, u, out=out[i])
    return out


# --------------------------------------------------------------------------- training envelope
#: Chebyshev degree of the smooth part of a delay; the rest is its roughness
ROUGHNESS_DEGREE = 8


def roughness(tau) -> float | np.ndarray:
    """RMS residual of the least-squares Chebyshev fit of degree :data:`ROUGHNESS_DEGREE`, seconds.

    Smooth delays of the paper's families have a residual of ~1e-3 s or less on 21 samples;
    measurement noise of standard deviation ``sigma`` leaves about ``0.75 sigma``.

    Parameters
    ----------
    tau : array_like, shape (n+1,) or (B, n+1)

    Returns
    -------
    float or ndarray, shape (B,)
    """
    t = np.atleast_2d(np.asarray(tau, dtype=float))
    s = np.linspace(-1.0, 1.0, t.shape[1])
    V = np.polynomial.chebyshev.chebvander(s, ROUGHNESS_DEGREE)
    coef, *_ = np.linalg.lstsq(V, t.T, rcond=None)
    r = np.sqrt(np.mean((t.T - V @ coef) ** 2, axis=0))
    return float(r[0]) if np.ndim(tau) == 1 else r


def delay_class(tau) -> str:
    """``"D1"`` if the samples have ``tau(1) >= 1``, else ``"D2"``."""
    return "D1" if float(np.asarray(tau)[-1]) >= 1.0 else "D2"


@dataclass(frozen=True)
class Envelope:
    """The delays a learned law was trained on, as the runtime guard checks them.

    Attributes
    ----------
    classes : dict of str to dict
        Per class (``"D1"``, ``"D2"``): ``tau_min``, ``tau_max`` (over all samples),
        ``tau1_min``, ``tau1_max`` (``tau(1)``) and ``roughness_max`` (:func:`roughness`) of the
        delays the network saw (after noise and sanitisation, for a noisy-trained model), seconds.
    gain_l1_x, gain_l1_u : float
        Largest ``sum |w_x|`` and ``sum |W_u|`` of the exact gains over the training delays, so that
        ``|U| <= gain_l1_x max|x| + gain_l1_u max|u|`` for the exact law on the envelope.
    noise_sigma : float
        Standard deviation of the delay noise seen in training (0 for a clean model), seconds.
    """

    classes: dict
    gain_l1_x: float
    gain_l1_u: float
    noise_sigma: float = 0.0

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {"classes": self.classes, "gain_l1_x": self.gain_l1_x, "gain_l1_u": self.gain_l1_u,
                "noise_sigma": self.noise_sigma}

    @classmethod
    def from_dict(cls, d: dict) -> "Envelope":
        """Inverse of :meth:`to_dict`."""
        return cls(classes=d["classes"], gain_l1_x=float(d["gain_l1_x"]), gain_l1_u=float(d["gain_l1_u"]),
                   noise_sigma=float(d.get("noise_sigma", 0.0)))

    @classmethod
    def of_delays(cls, taus: np.ndarray, w_x: np.ndarray, W_u: np.ndarray, noise_sigma: float = 0.0) -> "Envelope":
        """The envelope of the delays ``taus`` (shape (P, n+1)) with their exact gains."""
        taus = np.asarray(taus, dtype=float)
        rough = cast(np.ndarray, roughness(taus))   # taus is 2-D: one residual per row
        classes = {}
        for name in ("D1", "D2"):
            sel = taus[:, -1] >= 1.0 if name == "D1" else taus[:, -1] < 1.0
            if not sel.any():
                continue
            t = taus[sel]
            classes[name] = {"tau_min": float(t.min()), "tau_max": float(t.max()),
                             "tau1_min": float(t[:, -1].min()), "tau1_max": float(t[:, -1].max()),
                             "roughness_max": float(rough[sel].max())}
        return cls(classes=classes, gain_l1_x=float(np.abs(w_x).sum(axis=1).max()),
                   gain_l1_u=float(np.abs(W_u).reshape(len(W_u), -1).sum(axis=1).max()), noise_sigma=noise_sigma)

    def violation(self, tau, margin: float = 0.05) -> str | None:
        """Why ``tau`` (shape (n+1,), as the network would see it) is outside the envelope, or None.

        ``margin`` widens every range by that fraction (roughness: by ``1 + 4 margin``, and by at
        least 2 ms, since its value on smooth delays is at round-off level).
        """
        tau = np.asarray(tau, dtype=float)
        if not np.isfinite(tau).all():
            return "delay samples are not finite"
        cls = delay_class(tau)
        env = self.classes.get(cls)
        if env is None:
            return f"delay is in {cls}; trained on {', '.join(sorted(self.classes))} only"
        lo, hi = env["tau_min"] * (1 - margin), env["tau_max"] * (1 + margin)
        if tau.min() < lo or tau.max() > hi:
            return (f"delay range [{tau.min():.3g}, {tau.max():.3g}] s leaves the {cls} training range "
                    f"[{env['tau_min']:.3g}, {env['tau_max']:.3g}] s")
        lo1, hi1 = env["tau1_min"] * (1 - margin), env["tau1_max"] * (1 + margin)
        if not lo1 <= tau[-1] <= hi1:
            return (f"tau(1) = {tau[-1]:.3g} s leaves the {cls} training range "
                    f"[{env['tau1_min']:.3g}, {env['tau1_max']:.3g}] s")
        r = roughness(tau)
        r_max = max(env["roughness_max"] * (1 + 4 * margin), env["roughness_max"] + 2e-3)
        if not math.isfinite(r) or r > r_max:
            return f"delay roughness {r:.3g} s exceeds the {cls} training envelope {env['roughness_max']:.3g} s"
        return None
