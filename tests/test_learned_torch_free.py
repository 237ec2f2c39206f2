"""Inference needs no torch: every backend (and the guard) builds and answers in a process where `import torch`
fails."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from controller.learned import DEFAULT_CHECKPOINTS

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent('''
    import importlib.abc, sys

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this process")
            return None

    sys.meta_path.insert(0, NoTorch())
    try:
        import torch  # noqa: F401
        raise SystemExit("torch imported despite the blocker")
    except ImportError:
        pass
    import numpy as np
    from controller.backends import make_backend
    s = np.linspace(0, 1, 21)
    rng = np.random.default_rng(0)
    tau = np.stack([0.5 * np.exp(-1.6 * s), 3 + 0.5 * np.cos(5 * np.arccos(s))])
    x, u = rng.normal(size=(2, 21)), rng.normal(size=(2, 21, 21))
    for name in ("exact", "zero", "gain-operator", "deeponet", "deeponet-noisy", "deeponet-state",
                 "deeponet-state-noisy", "fno", "fno-noisy"):
        b = make_backend(name, n=20)
        U = b.control(tau[0], x[0], u[0])
        UB = b.control_batch(tau, x, u)
        assert np.isfinite(U) and UB.shape == (2,) and np.isfinite(UB).all(), name
        print(name, round(float(U), 6))
    g = make_backend("deeponet", guard="exact", n=20, control_period=0.005)
    assert np.isfinite(g.control(tau[0], x[0], u[0]))
    assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
    print("ok")
''')


@pytest.mark.skipif(not all(p.is_file() for p in DEFAULT_CHECKPOINTS.values()), reason="shipped checkpoints missing")
def test_every_backend_runs_without_torch():
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.strip().endswith("ok")
