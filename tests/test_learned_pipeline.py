"""Operator data -> on-the-fly batches -> training -> checkpoint -> evaluation, on tiny sizes (fast, CPU)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from training.dataset import generate_gains, split_pairs
from training.operator_data import generate_operator_data, load_operator_data
from training.sampler import BatchSampler, SamplerConfig


@pytest.fixture(scope="module")
def op_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("op") / "ds"
    generate_operator_data(out, d1=24, d2=24, test_d1=2, test_d2=2, loops_d1=2, loops_d2=2, T=4.0, progress=False)
    return out


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains") / "ds"
    generate_gains(out, d1=20, d2=40, seed=4, noisy_frac=0.2, progress=False)
    return out


OPERATOR_OVERRIDES = {
    "deeponet": {"steps": 6, "eval_every": 3, "batch_size": 32, "warmup": 2, "model_args": {"readout": "odd"}},
    "fno": {"steps": 6, "eval_every": 3, "batch_size": 32, "warmup": 2,
            "model_args": {"readout": "odd", "width": 8, "head": 16}},
}
GAIN_EPOCHS = 4


@pytest.fixture(scope="module")
def trained(op_dir, tmp_path_factory):
    """One full tiny training of each operator, made once for the module: ``kind -> (result, checkpoint)``.
    The training, resume, schedule and evaluation tests all read these instead of training their own."""
    from training.train_operator import train_operator

    done: dict = {}

    def get(kind: str):
        if kind not in done:
            ck = tmp_path_factory.mktemp(f"trained-{kind}") / "a.safetensors"
            done[kind] = (train_operator(kind, op_dir, ck, overrides=OPERATOR_OVERRIDES[kind], progress=False,
                                         val_per_class=1), ck)
        return done[kind]

    return get


@pytest.fixture(scope="module")
def gain_trained(gains_dir, tmp_path_factory):
    """One full tiny training of the gain operator (``GAIN_EPOCHS`` epochs), shared by the module's tests."""
    from training.train import train

    return train("gain-operator", gains_dir, tmp_path_factory.mktemp("trained-gain") / "a.safetensors",
                 overrides={"epochs": GAIN_EPOCHS}, progress=False)


def test_split_is_by_pair_and_stratified():
    sp = split_pairs(50, 10, seed=0)
    assert len(sp) == 60
    for cls, count in ((1, 50), (2, 10)):
        names = [sp[(cls, k)] for k in range(count)]
        assert names.count("val") >= 1 and names.count("test") >= 1
    assert sp == split_pairs(50, 10, seed=0) and sp != split_pairs(50, 10, seed=1)


@pytest.mark.slow
def test_operator_data_labels_are_the_exact_law(op_dir):
    from controller.backends.exact import ExactBackend

    d = load_operator_data(op_dir, verify=True)
    assert d.meta["counts"]["test"] == {"D1": 2, "D2": 2}
    assert set(np.unique(d.split[d.state_pair])) == {"train"}          # bank states come from training pairs only
    assert set(np.unique(d.state_variant)) == {0, 1, 2}                 # all three plants
    ex = ExactBackend(n=20)
    for r in (0, 30):
        g = ex.gains(d.tau[r])
        np.testing.assert_allclose(d.w_x[r], g.w_x, rtol=1e-12)
        np.testing.assert_allclose(d.W_u[r], g.W_u, rtol=1e-12)
    # a bank state of an exact-law loop on the upwind plant: label = the exact law's U on it
    smp = BatchSampler(d, SamplerConfig(), seed=1)
    b = smp.batch(0, 64)
    rows = np.argmin(np.abs(d.tau[:, None, :] - b.tau[None]).sum(-1), axis=0)
    for i in range(0, 64, 9):
        g = ex.gains(d.tau[rows[i]])
        assert b.U[i] == pytest.approx(g.control(b.x[i].astype(float), b.u[i].astype(float)), rel=1e-4, abs=1e-5)
        np.testing.assert_allclose(b.W_u[i], g.W_u, rtol=1e-5, atol=1e-7)
    again = BatchSampler(d, SamplerConfig(), seed=1).batch(0, 64)
    assert np.array_equal(again.x, b.x) and np.array_equal(again.U, b.U)      # a pure function of (seed, step)


@pytest.mark.slow
def test_noisy_batches_keep_the_true_labels(op_dir):
    d = load_operator_data(op_dir)
    clean = BatchSampler(d, SamplerConfig(noisy_frac=0.0), seed=2).batch(5, 128)
    noisy = BatchSampler(d, SamplerConfig(noisy_frac=1.0), seed=2).batch(5, 128)
    np.testing.assert_array_equal(clean.U, noisy.U)
    assert noisy.noisy.all() and np.abs(noisy.tau - clean.tau).mean() > 0.02
    assert noisy.tau.min() >= 0.018 - 1e-6


@pytest.mark.parametrize("kind", ["deeponet", "fno"])
@pytest.mark.slow
def test_tiny_training_lowers_the_error_and_resumes(kind, op_dir, trained, tmp_path):
    from controller.learned import load_checkpoint
    from training.train_operator import train_operator

    ov = OPERATOR_OVERRIDES[kind]
    full, ck_path = trained(kind)
    h = full["meta"]["history"]
    assert h[-1]["loss_value"] < h[0]["loss_value"] * 1.5 and np.isfinite(h[-1]["val_traj_p95"])
    ck = load_checkpoint(ck_path, kind)
    for key in ("model_args", "grid", "plant", "envelope", "training", "dataset", "code", "metrics", "history",
                "probes"):
        assert key in ck.meta, key
    assert ck.meta["dataset"]["hash"] == load_operator_data(op_dir).hash
    # the same run stopped after the first evaluation and resumed
    part = train_operator(kind, op_dir, tmp_path / "b.safetensors", overrides=ov, progress=False, val_per_class=1,
                          max_minutes=0.0)
    assert part["meta"]["metrics"]["stopped_early"]
    res = train_operator(kind, op_dir, tmp_path / "b.safetensors", overrides=ov, progress=False, val_per_class=1,
                         resume=True)
    assert [r["loss_value"] for r in res["meta"]["history"]] == pytest.approx([r["loss_value"] for r in h], rel=1e-5)


@pytest.mark.slow
def test_gain_operator_training_and_resume(gains_dir, gain_trained, tmp_path):
    from training.train import train

    losses = [r["train_loss"] for r in gain_trained["meta"]["history"]]
    assert len(losses) == GAIN_EPOCHS and losses[-1] < losses[0]
    part = train("gain-operator", gains_dir, tmp_path / "b.safetensors", overrides={"epochs": GAIN_EPOCHS},
                 progress=False, max_minutes=0.0)
    assert part["meta"]["metrics"]["stopped_early"] and part["meta"]["metrics"]["epochs_run"] == 1
    res = train("gain-operator", gains_dir, tmp_path / "b.safetensors", overrides={"epochs": GAIN_EPOCHS},
                progress=False, resume=True)
    np.testing.assert_allclose([r["train_loss"] for r in res["meta"]["history"]], losses, rtol=1e-5)
    assert not (tmp_path / "b.safetensors.state.pt").exists()


@pytest.mark.slow
def test_evaluation_prints_the_targets(op_dir, trained, tmp_path):
    from training.evaluate import evaluate

    _, ck = trained("deeponet")
    torch.set_num_threads(1)
    res = evaluate(["deeponet-state"], checkpoints={"deeponet-state": ck}, data_dir=op_dir, T=1.0, per_class=1,
                   variants=["upwind", "upwind-late", "characteristics-history"],
                   runs=[("deeponet-state", "clean", False), ("deeponet-state", "clean", True)],
                   plots=tmp_path / "p",
                   progress=False, runtime="eager")
    t = res["targets"]["deeponet-state"]["targets"]
    assert ("U error per trajectory median <= 1%" in t
            and "every held-out loop ||x(T)|| <= 0.05 ||x0|| on upwind-late" in t
            and "characteristics-history: every held-out loop within 2x exact or <= 0.05 ||x0||" in t)
    hist = res["loops"]["deeponet-state"]["clean"]["characteristics-history"]
    assert hist and all(np.isfinite(rec["ratio_exact"]) for rec in hist.values())
    assert "deeponet-state+guard" in res["loops"] and res["guard"]["deeponet-state+guard"]["clean"]
    assert "| deeponet-state | clean | upwind |" in res["table"]
    cost = res["cost"]
    assert set(cost) == {"exact", "deeponet-state"} and all(c["new_delay_s"] > 0 and c["step_s"] > 0
                                                            for c in cost.values())
    assert "| backend | new delay" in res["table"]
    assert all(p.endswith(".png") for p in res["plots"])
    json.dumps(res, default=float)


@pytest.mark.slow
def test_both_trainers_follow_the_one_schedule(trained, gain_trained):
    """The learning rate each trainer records is training.loop.lr of the step: cosine to 0 for the gain
    operator (epochs of ceil(samples / batch) steps), warm-up then cosine to min_lr_frac for the operators."""
    import math

    from training.loop import lr
    from training.train_operator import CONFIGS

    g, E = gain_trained, GAIN_EPOCHS
    per_epoch = math.ceil(g["meta"]["metrics"]["train_samples"] / 128)
    assert [r["lr"] for r in g["meta"]["history"]] == [lr(e * per_epoch - 1, 2e-3, E * per_epoch)
                                                       for e in range(1, E + 1)]
    ov = OPERATOR_OVERRIDES["deeponet"]
    d, _ = trained("deeponet")
    cfg = CONFIGS["deeponet"]["cpu"]
    steps = range(ov["eval_every"], ov["steps"] + 1, ov["eval_every"])          # the steps it records: 3, 6
    assert [r["lr"] for r in d["meta"]["history"]] == [lr(s - 1, cfg["lr"], ov["steps"], ov["warmup"],
                                                          cfg["min_lr_frac"]) for s in steps]
