"""Training state on disk without pickle: checkpoints and resume files as safetensors + JSON.

:func:`write_model_checkpoint` writes a model as a :mod:`controller.learned` checkpoint.
:func:`save_resume` / :func:`load_resume` keep what ``--resume`` needs — model, best model and
Adam moments as tensors, everything else (step, history, schedule, configuration) as JSON in
the safetensors metadata — so no training file is ever unpickled.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: version 2: the one training loop's state (:func:`training.loop.run_loop`: step, total, running means)
RESUME_FORMAT = "pide-resume/2"

__all__ = ["RESUME_FORMAT", "to_numpy", "from_numpy", "write_model_checkpoint", "model_from_checkpoint",
           "load_numpy_state", "save_resume", "load_resume"]


def to_numpy(state_dict) -> dict:
    """A torch ``state_dict`` as contiguous NumPy arrays (CPU)."""
    return {k: v.detach().cpu().contiguous().numpy() for k, v in state_dict.items()}


def from_numpy(arrays: dict, prefix: str = "") -> dict:
    """The tensors of ``arrays`` whose names start with ``prefix``, prefix removed, as torch tensors."""
    import torch

    return {k[len(prefix):]: torch.from_numpy(np.array(v)) for k, v in arrays.items() if k.startswith(prefix)}


def write_model_checkpoint(path, model, meta: dict) -> str:
    """Write ``model`` (a torch module) with ``meta`` as a safetensors checkpoint; returns the weights hash."""
    from controller.learned import save_checkpoint

    return save_checkpoint(path, to_numpy(model.state_dict()), meta)


def model_from_checkpoint(ck):
    """The torch model of a :class:`controller.learned.Checkpoint`, weights loaded, eval mode (training side)."""
    from controller.nets import build_model

    model = build_model(ck.kind, ck.meta["model_args"])
    load_numpy_state(model, ck.tensors)
    model.eval()
    return model


def load_numpy_state(model, arrays: dict, prefix: str = "") -> None:
    """Load NumPy arrays into ``model`` (0-d buffers come back from safetensors as shape (1,))."""
    want = model.state_dict()
    got = from_numpy(arrays, prefix)
    missing = set(want) - set(got)
    if missing:
        raise ValueError(f"checkpoint lacks tensors {sorted(missing)[:5]}")
    model.load_state_dict({k: got[k].reshape(want[k].shape) for k in want})


def save_resume(path, model, optimizer, best_state: dict | None, info: dict) -> None:
    """Write a resume file: tensors of the model, the best model and Adam's moments; JSON ``info``."""
    from safetensors.numpy import save_file

    arrays = {f"model/{k}": v for k, v in to_numpy(model.state_dict()).items()}
    if best_state is not None:
        arrays.update({f"best/{k}": v for k, v in to_numpy(best_state).items()})
    opt_steps = {}
    for gi, group in enumerate(optimizer.param_groups):
        for pi, p in enumerate(group["params"]):
            st = optimizer.state.get(p)
            if not st:
                continue
            key = f"{gi}.{pi}"
            arrays[f"opt/{key}/exp_avg"] = st["exp_avg"].detach().cpu().contiguous().numpy()
            arrays[f"opt/{key}/exp_avg_sq"] = st["exp_avg_sq"].detach().cpu().contiguous().numpy()
            opt_steps[key] = float(st["step"])
    doc = {"format": RESUME_FORMAT, "info": info, "opt_steps": opt_steps,
           "lr": [g["lr"] for g in optimizer.param_groups]}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_file(arrays, str(tmp), metadata={"pide": json.dumps(doc, allow_nan=True)})
    tmp.replace(path)


def load_resume(path, model, optimizer) -> tuple[dict, dict | None]:
    """Restore model and optimizer from a resume file; returns ``(info, best_state or None)``."""
    import torch
    from safetensors import safe_open
    from safetensors.numpy import load_file

    with safe_open(str(path), framework="numpy") as fh:
        doc = json.loads(fh.metadata()["pide"])
    if doc.get("format") != RESUME_FORMAT:
        fmt = doc.get("format")
        if isinstance(fmt, str) and fmt.startswith("pide-resume/"):
            raise ValueError(f"{path}: resume file of another version of pide train (format {fmt!r}, expected "
                             f"{RESUME_FORMAT!r}); delete it or drop --resume")
        raise ValueError(f"{path}: not a resume file (format {fmt!r})")
    arrays = load_file(str(path))
    load_numpy_state(model, arrays, "model/")
    best = from_numpy(arrays, "best/") or None
    for gi, group in enumerate(optimizer.param_groups):
        group["lr"] = doc["lr"][gi]
        for pi, p in enumerate(group["params"]):
            key = f"{gi}.{pi}"
            if key not in doc["opt_steps"]:
                continue
            optimizer.state[p] = {
                "step": torch.tensor(doc["opt_steps"][key]),
                "exp_avg": torch.from_numpy(np.array(arrays[f"opt/{key}/exp_avg"])),
                "exp_avg_sq": torch.from_numpy(np.array(arrays[f"opt/{key}/exp_avg_sq"])),
            }
    return doc["info"], best
