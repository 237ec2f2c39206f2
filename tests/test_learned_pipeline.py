"""Dataset -> training -> evaluation on tiny data sets (fast, CPU)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from training.dataset import generate_gains, generate_trajectories, load_meta, load_split, split_pairs


@pytest.fixture(scope="module")
def traj_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("traj") / "ds"
    generate_trajectories(out, d1=4, d2=3, seed=3, T=3.0, progress=False)
    return out


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains") / "ds"
    generate_gains(out, d1=20, d2=40, seed=4, noisy_frac=0.2, progress=False)
    return out


def test_split_is_by_pair_and_stratified():
    sp = split_pairs(50, 10, seed=0)
    assert len(sp) == 60
    for cls, count in ((1, 50), (2, 10)):
        names = [sp[(cls, k)] for k in range(count)]
        assert names.count("val") >= 1 and names.count("test") >= 1
    assert sp == split_pairs(50, 10, seed=0)
    assert sp != split_pairs(50, 10, seed=1)


def test_trajectory_round_trip_and_split_by_trajectory(traj_dir):
    meta = load_meta(traj_dir)
    assert meta["kind"] == "trajectories" and meta["grid"]["n"] == 20
    seen: dict[int, str] = {}
    total = 0
    for split in ("train", "val", "test"):
        d = load_split(traj_dir, split, verify=True)
        n_traj = d["tau"].shape[0]
        assert d["x"].shape == (d["U"].size, 21) and d["u"].shape == (d["U"].size, 21, 21)
        assert d["x"].dtype == np.float32 and d["u"].dtype == np.float32
        assert set(np.unique(d["traj"])) == set(range(n_traj))
        for j, pid in enumerate(d["pair"]):
            assert pid not in seen, f"pair {pid} in two splits"
            seen[int(pid)] = split
            rec = meta["pairs"][pid]
            assert rec["split"] == split
            assert np.sum(d["traj"] == j) == rec["samples"]
        # u's last column is x(1) (u(s, 1, t) = x(1, t)) after t = 0 (where u(., ., 0) = 0)
        later = d["t"] > 0
        np.testing.assert_allclose(d["u"][later][:, :, -1], np.repeat(d["x"][later][:, -1:], 21, axis=1),
                                   atol=1e-5)
        total += d["U"].size
        assert meta["counts"][split]["samples"] == d["U"].size
    assert sorted(seen) == list(range(7))
    assert total == sum(p["samples"] for p in meta["pairs"])
    for p in meta["pairs"]:
        assert p["params"]["domain"] == f"D{p['class']}"
        if p["class"] == 2:       # the exact law is stabilising (the open loop grows, c = 20)
            assert p["final_norm"] < 0.5 * p["x0_norm"]


def test_trajectory_data_is_reproducible_from_the_seed(traj_dir, tmp_path):
    again = generate_trajectories(tmp_path / "again", d1=4, d2=3, seed=3, T=3.0, progress=False)
    assert again["hash"] == load_meta(traj_dir)["hash"]
    other = generate_trajectories(tmp_path / "other", d1=4, d2=3, seed=5, T=3.0, progress=False)
    assert other["hash"] != again["hash"]
    with pytest.raises(FileExistsError):
        generate_trajectories(tmp_path / "again", d1=1, d2=1, seed=3, T=3.0, progress=False)


def test_gains_data_matches_the_exact_law(gains_dir):
    from controller.gains import build_gains
    from pide.delay import DelayProfile

    meta = load_meta(gains_dir)
    assert meta["kind"] == "gains"
    d = load_split(gains_dir, "train")
    assert d["tau"].shape[1] == 21 and d["W_u"].shape[1:] == (21, 21)
    assert d["noisy"].any() and (~d["noisy"]).any()
    i = int(np.nonzero(~d["noisy"])[0][0])
    g = build_gains(DelayProfile.from_samples(d["tau"][i].astype(float)), 20)
    np.testing.assert_allclose(d["w_x"][i], g.w_x, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(d["W_u"][i], g.W_u, rtol=1e-4, atol=1e-6)


def _losses(ck):
    return [h["train_loss"] for h in ck["history"]]


def test_tiny_training_lowers_the_loss_and_resumes(traj_dir, gains_dir, tmp_path):
    from training.train import train

    ck2 = train("deeponet", traj_dir, tmp_path / "d.pt", overrides={"epochs": 4, "batch_size": 128,
                                                                    "samples_per_epoch": 2000}, progress=False)
    assert _losses(ck2)[-1] < _losses(ck2)[0]
    assert ck2["metrics"]["parameters"] == 684_546
    for key in ("state_dict", "model_args", "normalization", "grid", "plant", "training", "dataset", "code",
                "metrics"):
        assert key in ck2
    assert ck2["dataset"]["hash"] == load_meta(traj_dir)["hash"]
    g = train("gain-operator", gains_dir, tmp_path / "g.pt", overrides={"epochs": 15}, progress=False)
    assert _losses(g)[-1] < 0.5 * _losses(g)[0]
    with pytest.raises(ValueError, match="gains data set"):
        train("gain-operator", traj_dir, tmp_path / "x.pt", overrides={"epochs": 1}, progress=False)


def test_resume_continues_the_same_run(gains_dir, tmp_path):
    from training.train import train

    full = train("gain-operator", gains_dir, tmp_path / "a.pt", overrides={"epochs": 4}, progress=False)
    # the same run stopped after 2 epochs (time limit 0) and resumed
    part = train("gain-operator", gains_dir, tmp_path / "b.pt", overrides={"epochs": 4}, progress=False,
                 max_minutes=0.0)
    assert part["metrics"]["stopped_early"] and part["metrics"]["epochs_run"] == 1
    res = train("gain-operator", gains_dir, tmp_path / "b.pt", overrides={"epochs": 4}, progress=False,
                resume=True)
    assert res["metrics"]["epochs_run"] == 4
    np.testing.assert_allclose(_losses(res), _losses(full), rtol=1e-5)


def test_evaluation_produces_the_table(traj_dir, gains_dir, tmp_path):
    from training.evaluate import evaluate
    from training.train import train

    d = tmp_path / "d.pt"
    g = tmp_path / "g.pt"
    train("deeponet", traj_dir, d, overrides={"epochs": 1, "batch_size": 256, "samples_per_epoch": 1000},
          progress=False)
    train("gain-operator", gains_dir, g, overrides={"epochs": 3}, progress=False)
    torch.set_num_threads(1)
    res = evaluate([d, g], data_dir=traj_dir, T=2.0, pairs=1, plots=tmp_path / "plots", progress=False)
    assert set(res["models"]) == {"deeponet", "gain-operator"}
    for kind, r in res["models"].items():
        h = r["held_out"]
        assert h["trajectories"] >= 1 and np.isfinite(h["traj_median"])
        cases = {(lp["case"], lp["noisy"]) for lp in r["loops"]}
        assert ("paper-d1", False) in cases and ("paper-d2", True) in cases
        assert any(c.startswith("test D") for c, _ in cases)
        assert "targets" in r["summary"]
    assert "| deeponet |" in res["table"] and "| gain-operator |" in res["table"]
    assert all(p.endswith(".png") for p in res["plots"]) and len(res["plots"]) == 2
    json.dumps(res)                                    # JSON-able
