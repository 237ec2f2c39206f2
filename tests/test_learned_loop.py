"""The one training loop and its one learning-rate schedule, on a small real torch model and real resume
files; the training package has no import circle."""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from training.loop import LoopConfig, StopPoint, lr, run_loop

ROOT = Path(__file__).resolve().parents[1]


def test_schedule_warms_up_linearly_then_decays_by_a_cosine_to_its_floor():
    peak, total, warm, lo = 2e-3, 1000, 100, 0.02
    assert [lr(s, peak, total, warm, lo) for s in (0, 49, 99)] == pytest.approx([peak / 100, peak / 2, peak])
    assert lr(warm, peak, total, warm, lo) == peak                                  # the peak right after warm-up
    mid = warm + (total - warm) // 2
    assert lr(mid, peak, total, warm, lo) == pytest.approx(peak * (lo + (1 - lo) / 2))
    assert lr(total, peak, total, warm, lo) == pytest.approx(lo * peak)
    assert lr(10 * total, peak, total, warm, lo) == lr(total, peak, total, warm, lo)  # the floor holds after the plan
    decay = [lr(s, peak, total, warm, lo) for s in range(warm, total + 1)]
    assert all(a >= b for a, b in itertools.pairwise(decay))
    # no warm-up, floor 0: the plain cosine of the gain operator, 0 at the end and symmetric about the middle
    assert lr(0, 1.0, 8) == 1.0 and lr(8, 1.0, 8) == pytest.approx(0.0, abs=1e-16)
    assert lr(2, 1.0, 8) + lr(6, 1.0, 8) == pytest.approx(1.0)


class _Regression:
    """Least squares on fixed data: a batch is a function of the step, the score the validation MSE."""

    score_key = "val"

    def __init__(self, model, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.model = model
        self.X = torch.randn(256, 4, generator=g)
        self.y = self.X @ torch.tensor([1.0, -2.0, 0.5, 3.0]) + 0.01 * torch.randn(256, generator=g)
        self.records = 0

    def batch(self, step: int):
        idx = torch.randperm(256, generator=torch.Generator().manual_seed(step))[:32]
        return self.X[idx], self.y[idx]

    def loss(self, bt):
        X, y = bt
        loss = torch.mean((self.model(X)[:, 0] - y) ** 2)
        return loss, {"train": float(loss.detach()) * len(y)}, len(y)

    def record(self, step, means, rate, seconds):
        self.records += 1
        with torch.no_grad():
            val = float(torch.mean((self.model(self.X)[:, 0] - self.y) ** 2))
        return {"step": step, "train": means["train"], "val": val, "lr": rate}

    def describe(self, rec):
        return {"val": f"{rec['val']:.2e}"}


def _run(tmp_path, name, stop_at=StopPoint.STEP, max_minutes=None, resume=False, total=12):
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 1)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    obj = _Regression(model)
    cfg = LoopConfig(total=total, eval_every=4, schedule=lambda s, t: lr(s, 0.5, t, warmup=2, min_frac=0.1),
                     state_path=tmp_path / f"{name}.state.safetensors", identity={"config": {"k": 1}},
                     resume=resume, max_minutes=max_minutes, stop_at=stop_at, progress=False)
    return run_loop(model, opt, obj, cfg), model


def test_loop_evaluates_keeps_the_best_and_resumes_the_same_run(tmp_path):
    full, model = _run(tmp_path, "full")
    assert [r["step"] for r in full.history] == [4, 8, 12] and full.step == 12 and not full.stopped_early
    assert full.history[-1]["val"] < full.history[0]["val"] / 3
    assert full.best == min(r["val"] for r in full.history)
    assert [r["lr"] for r in full.history] == [lr(s - 1, 0.5, 12, 2, 0.1) for s in (4, 8, 12)]
    # a run stopped by the clock after its first step, then resumed: the uninterrupted run, exactly
    part, _ = _run(tmp_path, "part", max_minutes=0.0)
    assert part.stopped_early and part.step == 1 and part.history == []
    again, model2 = _run(tmp_path, "part", resume=True)
    assert again.history == full.history and again.step == 12
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), model2.state_dict().values(),
                                                 strict=True))


def test_stop_at_evaluation_ends_only_after_an_evaluation(tmp_path):
    res, _ = _run(tmp_path, "epochs", stop_at=StopPoint.EVALUATION, max_minutes=0.0)
    assert res.stopped_early and res.step == 4 and [r["step"] for r in res.history] == [4]


def test_a_resume_file_of_another_configuration_or_version_is_refused(tmp_path):
    _run(tmp_path, "a", max_minutes=0.0)
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 1)
    cfg = LoopConfig(total=12, eval_every=4, schedule=lambda s, t: 0.1, state_path=tmp_path / "a.state.safetensors",
                     identity={"config": {"k": 2}}, resume=True, progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        run_loop(model, torch.optim.Adam(model.parameters()), _Regression(model), cfg)
    import json

    from safetensors.numpy import save_file

    old = tmp_path / "old.state.safetensors"
    save_file({"model/weight": np.zeros((1, 4), np.float32)}, str(old),
              metadata={"pide": json.dumps({"format": "pide-resume/1", "info": {}})})
    cfg = LoopConfig(total=12, eval_every=4, schedule=lambda s, t: 0.1, state_path=old, resume=True, progress=False)
    with pytest.raises(ValueError, match="another version of pide train") as err:
        run_loop(model, torch.optim.Adam(model.parameters()), _Regression(model), cfg)
    assert "\n" not in str(err.value)


def _imports(path: Path, package: str) -> set[str]:
    """Modules of ``package`` that the file imports, at the top or inside functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(package + "."):
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith(package + "."))
    return out


def test_the_training_package_has_no_import_circle():
    graph = {f"training.{p.stem}": _imports(p, "training") for p in (ROOT / "training").glob("*.py")}
    state: dict[str, int] = {}

    def visit(mod, path):
        if state.get(mod) == 1:
            raise AssertionError("import circle: " + " -> ".join(path[path.index(mod):] + [mod]))
        if state.get(mod) == 2:
            return
        state[mod] = 1
        for dep in graph.get(mod, ()):
            visit(dep, path + [mod])
        state[mod] = 2

    for mod in graph:
        visit(mod, [])
    assert {"training.dataset", "training.operator_data", "training.pairs"} <= set(graph)
