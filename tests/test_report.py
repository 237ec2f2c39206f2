"""``pide report``: strict JSON, plots that survive extreme finite values, per-run plot names that never replace
another run's, and applied - shadow U. Real recordings written by McapLog, real PNG files read back."""

from __future__ import annotations

import json
import math
import struct

import msg_util as msgs
import numpy as np
import pytest

from pide_cli.main import main
from recorder import report
from recorder.mcapfile import read_run

#: the extreme states overflow inside the decoders' finiteness sums (then checked value by value): expected here
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

RUN = "rep"
STEPS = 40


def _strict(text: str):
    """json.loads that refuses NaN and Infinity (what a strict JSON parser does)."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def _report(capsys, *argv) -> tuple[int, str, list[str]]:
    code = main(["report", *argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return code, cap.out, [ln for ln in cap.err.splitlines() if ln.strip()]


@pytest.fixture
def extreme(tmp_path):
    """A run whose values are finite but extreme (x = ±1e308, U = 1e308), with NaN and inf shadow and applied U."""
    p = tmp_path / f"{RUN}.mcap"
    s = np.linspace(0, 1, 21)
    msgs.record_run(p, RUN, steps=STEPS, shadow="zero",
                    x_of=lambda k: np.where(s < 0.5, 1e308, -1e308) if k % 3 == 0 else np.cos(s) * 10.0 ** (k % 300),
                    u_of=lambda k: math.nan if k == 5 else (1e308 if k % 2 else -1e308),
                    shadow_of=lambda k: math.inf if k == 7 else 0.0)
    return p


def test_json_is_strict_null_for_non_finite(extreme, capsys):
    code, out, err = _report(capsys, str(extreme), "--json")
    assert code == 0 and err == []
    rep = _strict(out)
    assert rep["run"] == RUN and rep["states"] == STEPS + 1
    applied = rep["backends"]["applied:exact"]
    assert applied == {"count": STEPS, "non_finite": 1, "U_max_abs": 1e308}
    assert rep["backends"]["shadow:zero"]["non_finite"] == 1
    # |1e308 - (-inf...)|: the differences that overflow to inf are not numbers either
    assert rep["applied_minus_shadow"]["zero"]["count"] == STEPS
    assert report.finite_or_none({"a": [1.0, math.nan, {"b": -math.inf}], "c": np.float64(math.inf)}) == \
        {"a": [1.0, None, {"b": None}], "c": None}


@pytest.mark.slow
def test_plots_survive_1e308_and_say_what_was_clipped(extreme, tmp_path, capsys):
    out = tmp_path / "plots"
    code, _, err = _report(capsys, str(extreme), "--plot", str(out), "--json")
    assert code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{RUN}.U.png", f"{RUN}.latency.png", f"{RUN}.x_norm.png"]
    assert any(f"{RUN}.U.png" in e and "clipped" in e for e in err), err
    assert any(f"{RUN}.U.png" in e and "non-finite" in e for e in err), err
    # U.png has the second panel (applied - shadow): taller than the single-panel plots
    (wu, hu), (wx, hx) = _png_size(out / f"{RUN}.U.png"), _png_size(out / f"{RUN}.x_norm.png")
    assert wu == wx and hu > 1.4 * hx


@pytest.mark.slow
def test_plots_get_per_run_names_and_never_replace_a_plot(tmp_path, capsys):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    msgs.record_run(a, "run-a", steps=STEPS)
    msgs.record_run(b, "fleet/p1", steps=STEPS)
    out = tmp_path / "plots"
    assert _report(capsys, str(a), "--plot", str(out))[0] == 0
    assert _report(capsys, str(b), "--plot", str(out))[0] == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{r}.{k}.png" for r in ("run-a", "fleet.p1") for k in report.PLOTS)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = _report(capsys, str(a), "--plot", str(out))
    assert code == 2 and len(err) == 1 and "run-a.latency.png" in err[0] and "--overwrite" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    code, stdout, _ = _report(capsys, str(a), "--plot", str(out), "--overwrite")
    assert code == 0 and f"plot: {out / 'run-a.U.png'}" in stdout


def test_titles_carry_the_run_id(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = tmp_path / "t.mcap"
    msgs.record_run(p, "titled", steps=10, shadow="zero")
    log = read_run(p)
    seen = []
    orig = plt.Figure.savefig

    def spy(fig, *a, **kw):   # the real savefig, after noting the titles the figure carries
        seen.append([ax.get_title() for ax in fig.axes])
        return orig(fig, *a, **kw)

    plt.Figure.savefig = spy
    try:
        report.plot(log, tmp_path / "out")
    finally:
        plt.Figure.savefig = orig
    assert [t[0] for t in seen] == ["titled: round trip", "titled: ||x(t)||", "titled: U(t)"]


def test_applied_minus_shadow_pairs_the_same_seqs(tmp_path, capsys):
    p = tmp_path / "d.mcap"
    msgs.record_run(p, RUN, steps=STEPS, shadow="zero", u_of=lambda k: 0.1 * k, shadow_of=lambda k: 0.04 * k)
    log = read_run(p)
    t, d = report.applied_minus_shadow(log.controls(), log.controls("zero"))
    np.testing.assert_allclose(d, 0.06 * np.arange(STEPS), rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, 0.005 * np.arange(STEPS))
    # a seq one of them did not answer is left out, not paired with a neighbour
    t2, d2 = report.applied_minus_shadow(log.controls()[::2], log.controls("zero"))
    np.testing.assert_allclose(d2, 0.06 * np.arange(0, STEPS, 2), atol=1e-12)
    code, out, _ = _report(capsys, str(p), "--json")
    rep = _strict(out)
    assert rep["applied_minus_shadow"]["zero"]["count"] == STEPS
    assert rep["applied_minus_shadow"]["zero"]["max_abs"] == pytest.approx(0.06 * (STEPS - 1))
    code, text, _ = _report(capsys, str(p))
    assert "applied - zero" in text
