"""Checkpoints that cannot run code: safetensors + JSON, verified on load; bad files refused with one line.
The shipped checkpoints load through make_backend, match the exact law on held-out states, refuse another
grid or plant, and the gain operator is exactly linear in the state."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.backends import make_backend
from controller.learned import (
    DEFAULT_CHECKPOINTS,
    FORMAT,
    CheckpointError,
    Envelope,
    load_checkpoint,
    roughness,
    save_checkpoint,
    weights_sha256,
)

SHIPPED = {k: p for k, p in DEFAULT_CHECKPOINTS.items() if p.is_file()}
needs = pytest.mark.skipif(len(SHIPPED) < 5, reason="shipped checkpoints missing")
needs_go = pytest.mark.skipif("gain-operator" not in SHIPPED, reason="shipped gain operator missing")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def ckpt(tmp_path):
    """A copy of the shipped gain-operator checkpoint (real weights) to damage."""
    p = tmp_path / "g.safetensors"
    shutil.copy(DEFAULT_CHECKPOINTS["gain-operator"], p)
    return p


def _header_len(path) -> int:
    return struct.unpack("<Q", path.read_bytes()[:8])[0]


@needs_go
def test_round_trip_and_metadata(tmp_path):
    ck = load_checkpoint(None, "gain-operator")
    assert ck.meta["format"] == FORMAT and ck.kind == "gain-operator" and ck.n == 20
    for key in ("model_args", "grid", "plant", "envelope", "training", "dataset", "code", "metrics", "history",
                "weights_sha256"):
        assert key in ck.meta, key
    assert ck.weights_sha256 == weights_sha256(ck.tensors)
    out = tmp_path / "again.safetensors"
    save_checkpoint(out, ck.tensors, {k: v for k, v in ck.meta.items() if k != "weights_sha256"})
    again = load_checkpoint(out, "gain-operator")
    assert again.weights_sha256 == ck.weights_sha256
    assert all(np.array_equal(again.tensors[k], v) for k, v in ck.tensors.items())


@needs_go
@pytest.mark.parametrize("damage", ["empty", "truncated", "random", "flip-weights", "flip-header",
                                    "tamper-hash", "pickle"])
def test_bad_files_are_refused_with_one_line(ckpt, damage, tmp_path):
    data = bytearray(ckpt.read_bytes())
    if damage == "empty":
        data = bytearray()
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "random":
        data = bytearray(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif damage == "flip-weights":
        pos = 8 + _header_len(ckpt) + 1000          # a byte inside the tensor data
        data[pos] ^= 0x40
    elif damage == "flip-header":
        data[8 + 40] ^= 0x15
    elif damage == "tamper-hash":
        text = data.decode("latin-1")
        h = load_checkpoint(ckpt).weights_sha256
        data = bytearray(text.replace(h, "0" * 64).encode("latin-1"))
    elif damage == "pickle":
        ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt, "gain-operator")
    msg = str(err.value)
    assert "\n" not in msg and str(ckpt) in msg
    if damage in ("flip-weights", "tamper-hash"):
        assert "sha256" in msg


@needs_go
def test_cli_refuses_a_bad_checkpoint_with_exit_2(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 10)
    p = subprocess.run([sys.executable, "-m", "pide_cli.main", "simulate", "--scenario", "paper-d2", "--T", "0.1",
                        "--backend", "gain-operator", "--checkpoint", str(bad)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pide simulate: ") and str(bad) in lines[0]


@needs
def test_onnx_export_is_bound_to_its_checkpoint(tmp_path):
    """An ONNX export with another checkpoint's hash, or with altered weights, is refused."""
    for src in ("deeponet-state", "fno"):
        ck = DEFAULT_CHECKPOINTS[src]
        d = tmp_path / src
        d.mkdir()
        shutil.copy(ck, d / ck.name)
        onnx_bytes = ck.with_suffix(".onnx").read_bytes()
        # the other model's export next to this checkpoint: hash mismatch
        other = DEFAULT_CHECKPOINTS["fno" if src == "deeponet-state" else "deeponet-state"].with_suffix(".onnx")
        shutil.copy(other, (d / ck.name).with_suffix(".onnx"))
        with pytest.raises(CheckpointError, match="other weights"):
            make_backend(src, checkpoint=d / ck.name)
        # the right export with one weight byte changed: the probe outputs differ
        h = load_checkpoint(ck).weights_sha256
        assert h.encode() in onnx_bytes
        b = bytearray(onnx_bytes)
        pos = len(b) // 2
        b[pos] ^= 0x20
        (d / ck.name).with_suffix(".onnx").write_bytes(bytes(b))
        with pytest.raises(CheckpointError):
            make_backend(src, checkpoint=d / ck.name)
        (d / ck.name).with_suffix(".onnx").write_bytes(onnx_bytes)
        make_backend(src, checkpoint=d / ck.name)     # the intact pair is accepted


def test_envelope_and_roughness():
    s = np.linspace(0, 1, 21)
    taus = np.stack([3 + 0.8 * np.cos(6 * np.arccos(s)), 0.6 * np.exp(-2.0 * s), 0.45 * np.exp(-1.0 * s)])
    env = Envelope.of_delays(taus, np.ones((3, 21)), np.ones((3, 21, 21)))
    assert set(env.classes) == {"D1", "D2"} and env.gain_l1_x == 21 and env.gain_l1_u == 441
    assert roughness(taus).max() < 1e-4
    assert env.violation(0.5 * np.exp(-1.5 * s)) is None
    noisy = 0.5 * np.exp(-1.5 * s) + np.random.default_rng(0).normal(0, 0.05, 21)
    assert "roughness" in env.violation(np.clip(noisy, 0.05, None))
    assert "range" in env.violation(0.95 * np.exp(-0.1 * s))
    assert Envelope.from_dict(json.loads(json.dumps(env.to_dict()))) == env


# --------------------------------------------------------------------------- the shipped models
@pytest.fixture(scope="module")
def held_out_states():
    """States of the exact closed loop of the paper examples (never in any training set: the
    training pairs are random draws) at times where the state is far from converged."""
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate

    out = []
    for name, times in (("paper-d1", (0.4, 2.0, 4.0)), ("paper-d2", (0.2, 0.5, 1.0))):
        sc = load_scenario(name, T=4.5)
        exact = make_backend("exact", n=sc.n)
        tr = simulate(sc, exact, keep_u=True)
        for t in times:
            k = int(round(t / sc.control_period))
            out.append((name, sc.tau_samples(), tr.x[k], tr.u[k], exact.control(sc.tau_samples(), tr.x[k], tr.u[k])))
    return out


#: stated accuracy on the six held-out states, |U_hat - U| / |U|: (median, max); measured in docs/LEARNED.md
TOLERANCE = {"deeponet-state": (0.05, 0.30), "fno": (0.10, 0.60), "gain-operator": (0.01, 0.08)}


@needs
@pytest.mark.parametrize("kind", ["deeponet-state", "fno", "gain-operator"])
def test_shipped_checkpoint_matches_the_exact_law(kind, held_out_states):
    b = make_backend(kind)
    errs = [abs(b.control(tau, x, u) - U) / abs(U) for _, tau, x, u, U in held_out_states]
    med, worst = TOLERANCE[kind]
    assert np.median(errs) <= med and max(errs) <= worst, f"{kind}: errors {np.round(errs, 4)}"


@needs
@pytest.mark.parametrize("kind", ["deeponet-state", "fno", "gain-operator"])
def test_checkpoint_for_another_grid_or_plant_is_refused(kind):
    with pytest.raises(CheckpointError, match=r"n=20.*n=40"):
        make_backend(kind, n=40)
    with pytest.raises(CheckpointError, match="f ="):
        make_backend(kind, n=20, f=lambda s, q: 5 * np.cos(2 * np.pi * q) + 5 * np.sin(2 * np.pi * s))
    other = "gain-operator" if kind != "gain-operator" else "deeponet-state"
    with pytest.raises(CheckpointError, match="holds a"):
        make_backend(kind, checkpoint=DEFAULT_CHECKPOINTS[other])
    from pide.scenario import load_scenario

    sc = load_scenario("paper-d2")
    make_backend(kind, n=sc.n, c=sc.problem.c, f=sc.problem.f)


@needs_go
def test_gain_operator_is_exactly_linear_in_the_state():
    b = make_backend("gain-operator")
    rng = np.random.default_rng(0)
    tau = 0.6 * np.exp(-2.0 * np.linspace(0, 1, 21))
    x1, x2 = rng.normal(size=21), rng.normal(size=21)
    u1, u2 = rng.normal(size=(21, 21)), rng.normal(size=(21, 21))
    a, c = 2.5, -0.75
    lhs = b.control(tau, a * x1 + c * x2, a * u1 + c * u2)
    rhs = a * b.control(tau, x1, u1) + c * b.control(tau, x2, u2)
    assert abs(lhs - rhs) <= 1e-12 * (abs(lhs) + 1)
    assert b.control(tau, np.zeros(21), np.zeros((21, 21))) == 0.0


@needs
def test_learned_backends_are_homogeneous():
    """The shipped deeponet / fno scale the state to unit RMS size: U(a z) = a U(z) for a > 0, U(0) = 0."""
    rng = np.random.default_rng(2)
    tau = 0.5 * np.exp(-1.6 * np.linspace(0, 1, 21))
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    for kind in ("deeponet-state", "deeponet-state-noisy", "fno", "fno-noisy"):
        b = make_backend(kind)
        U = b.control(tau, x, u)
        for a in (1e-6, 0.01, 3.0, 250.0):
            assert b.control(tau, a * x, a * u) == pytest.approx(a * U, rel=2e-4, abs=1e-12)
        assert b.control(tau, 0 * x, 0 * u) == 0.0


@needs
def test_noisy_tau_never_gives_nan():
    rng = np.random.default_rng(1)
    tau = 0.5 * np.exp(-1.6 * np.linspace(0, 1, 21))
    x, u = rng.normal(size=21), rng.normal(size=(21, 21))
    for kind in ("deeponet-state", "deeponet-state-noisy", "fno", "fno-noisy", "gain-operator"):
        b = make_backend(kind)
        for _ in range(10):
            assert np.isfinite(b.control(tau + rng.normal(0, 0.2, 21), x, u))


@needs
def test_onnx_matches_the_torch_model():
    rng = np.random.default_rng(7)
    s = np.linspace(0, 1, 21)
    for kind in ("deeponet-state", "fno"):
        fast, eager = make_backend(kind), make_backend(kind, runtime="eager")
        assert fast.runtime == "onnx" and eager.runtime == "eager"
        for tau in (0.5 * np.exp(-1.6 * s), 3 + 0.5 * np.cos(5 * np.arccos(s))):
            x, u = rng.normal(scale=3, size=21), rng.normal(scale=3, size=(21, 21))
            a, b = fast.control(tau, x, u), eager.control(tau, x, u)
            assert abs(a - b) <= 1e-4 * max(1.0, abs(b)), (kind, a, b)


@needs
def test_any_altered_byte_of_an_onnx_export_is_refused(tmp_path):
    """The export ends with the sha256 of all its other bytes: a flip anywhere (weights, graph, metadata) is refused."""
    ck = DEFAULT_CHECKPOINTS["fno"]
    shutil.copy(ck, tmp_path / ck.name)
    good = ck.with_suffix(".onnx").read_bytes()
    onnx_copy = (tmp_path / ck.name).with_suffix(".onnx")
    onnx_copy.write_bytes(good)
    make_backend("fno", checkpoint=tmp_path / ck.name)                     # the intact copy loads
    rng = np.random.default_rng(5)
    for pos in [*rng.integers(0, len(good), 6), 0, len(good) // 2, len(good) - 1]:
        b = bytearray(good)
        b[int(pos)] ^= 0x01                                                # the least significant bit
        onnx_copy.write_bytes(bytes(b))
        with pytest.raises(CheckpointError):
            make_backend("fno", checkpoint=tmp_path / ck.name)
