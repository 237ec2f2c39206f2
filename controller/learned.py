"""Checkpoints of the learned backends: format, loading and the grid / plant check.

A checkpoint is a ``torch.save`` dict (format ``"pide-learned/1"``)::

    format        "pide-learned/1"
    model         "deeponet" | "gain-operator"
    model_args    keyword arguments of the model class (controller.nets)
    state_dict    weights and the normalisation buffers
    normalization the same constants as plain lists (for reading without torch)
    grid          {"n": int, "s": list}  -- the published grid it was trained on
    plant         {"c": expression, "f": expression, "c_samples", "f_samples"}
    training      the training configuration (epochs, lr, batch size, ...)
    dataset       {"path", "hash", "counts"}
    code          {"pide": version, "git": commit or None, "torch": version}
    metrics       final train / validation figures
    history       per-epoch losses

Loading is the only I/O here (reading the file the caller names).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FORMAT = "pide-learned/1"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINTS = {
    "deeponet": CHECKPOINT_DIR / "deeponet.pt",
    "gain-operator": CHECKPOINT_DIR / "gain_operator.pt",
}


class CheckpointError(ValueError):
    """A checkpoint cannot be used: wrong format, wrong model, or trained on another grid or plant."""


def load_checkpoint(path, kind: str | None = None) -> dict:
    """Read and check a checkpoint file.

    Parameters
    ----------
    path : str or Path or None
        File to read; ``None`` means the shipped default of ``kind``.
    kind : str, optional
        Expected model kind; a checkpoint of another kind is refused.

    Returns
    -------
    dict
        The checkpoint (see the module docstring).
    """
    import torch

    if path is None:
        if kind is None:
            raise CheckpointError("no checkpoint path and no model kind to pick a default")
        path = DEFAULT_CHECKPOINTS[kind]
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist"
                              + (f" (train one with `pide train --model {kind}`)" if kind else ""))
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a pide learned-backend checkpoint (format {FORMAT!r})")
    if kind is not None and ck["model"] != kind:
        raise CheckpointError(f"{path} holds a {ck['model']!r} model, not {kind!r}")
    ck["_path"] = str(path)
    return ck


def _samples(fn, n: int, two_d: bool):
    s = np.linspace(0.0, 1.0, n + 1)
    if two_d:
        S, Q = np.meshgrid(s, s, indexing="ij")
        return np.broadcast_to(np.asarray(fn(S, Q), dtype=float), S.shape)
    return np.broadcast_to(np.asarray(fn(s), dtype=float), s.shape)


def check_compatible(ck: dict, n: int | None = None, c=None, f=None) -> None:
    """Refuse a checkpoint trained on another grid or another plant.

    Parameters
    ----------
    ck : dict
        A checkpoint from :func:`load_checkpoint`.
    n : int, optional
        Grid intervals of the scenario (published grid ``s_i = i/n``).
    c, f : callable, optional
        The scenario's ``c(s)`` and ``f(s, q)``; compared with the checkpoint's
        samples on its grid (relative tolerance 1e-9).

    Raises
    ------
    CheckpointError
        With the checkpoint's and the scenario's values in the message.
    """
    where = ck.get("_path", "checkpoint")
    cn = int(ck["grid"]["n"])
    if n is not None and int(n) != cn:
        raise CheckpointError(
            f"{where}: trained on the grid n={cn} ({cn + 1} points, s_i = i/{cn}); the scenario publishes "
            f"n={int(n)} ({int(n) + 1} points). A learned backend only runs on its training grid: use n={cn} "
            f"or train a model for n={int(n)}.")
    for name, fn, two_d in (("c", c, False), ("f", f, True)):
        if fn is None or not callable(fn):
            continue
        want = np.asarray(ck["plant"][f"{name}_samples"], dtype=float)
        got = _samples(fn, cn, two_d)
        if not np.allclose(got, want, rtol=1e-9, atol=1e-9 * (1 + np.abs(want).max())):
            raise CheckpointError(
                f"{where}: trained for {name} = {ck['plant'][name]!r}; the scenario's {name} differs "
                f"(max difference {np.abs(got - want).max():.3g} on the grid)")


def build_from_checkpoint(ck: dict):
    """The model of a checkpoint, in eval mode, weights loaded."""
    from controller.nets import build_model

    model = build_model(ck["model"], ck["model_args"])
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model
