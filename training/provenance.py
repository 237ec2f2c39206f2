"""What a data set or a checkpoint records about where it came from: code versions and the plant."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import numpy as np

__all__ = ["code_version", "plant_meta"]


def code_version() -> dict:
    """Versions recorded with a data set or checkpoint: pide, git commit (short; None outside a checkout),
    NumPy, Python."""
    import pide

    version = getattr(pide, "__version__", None)
    if version is None:
        try:
            from importlib.metadata import version as _v

            version = _v("pide")
        except Exception:  # noqa: BLE001
            version = "unknown"
    try:
        git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except Exception:  # noqa: BLE001 - version info is best effort
        git = None
    return {"pide": version, "git": git, "numpy": np.__version__, "python": platform.python_version()}


def plant_meta(sc, n: int) -> dict:
    """The plant a data set or checkpoint is for: ``c``, ``f`` as text and sampled on the grid ``s_i = i/n``.

    Returns
    -------
    dict
        ``{"c", "f", "c_samples" (n+1,), "f_samples" (n+1, n+1)}`` (lists), what
        :func:`controller.learned.check_compatible` compares a scenario with.
    """
    s = np.linspace(0.0, 1.0, n + 1)
    S, Q = np.meshgrid(s, s, indexing="ij")
    c, f = sc.problem.c, sc.problem.f
    return {"c": getattr(c, "text", str(c)), "f": getattr(f, "text", str(f)),
            "c_samples": np.broadcast_to(np.asarray(c(s), float), s.shape).tolist(),
            "f_samples": np.broadcast_to(np.asarray(f(S, Q), float), S.shape).tolist()}
