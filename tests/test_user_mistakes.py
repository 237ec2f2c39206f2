"""Every user mistake found when trying the commands as a new user would: one line naming what was
wrong, exit status 2, never a traceback, and nothing already done is lost."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pide.scenario import ScenarioError, load_scenario
from pide_cli.main import main

TOML = """name = "mistake"
[functions]
c = "20*(1-s)"
f = "5*cos(2*pi*s) + 5*sin(2*pi*q)"
tau = "{tau}"
x0 = "5*cos(4*arccos(s-0.2))"
[grid]
n = {n}
[time]
T = 1.0
control_period = 0.005
"""


def _run(capsys, *argv) -> tuple[int, str]:
    """``pide ARGV`` in this process; returns (exit status, stderr) and checks it is one line, no traceback."""
    code = main(list(argv))
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    if code == 2:
        assert len(lines) == 1, err
    return code, err.strip()


def _scenario(tmp_path, tau="0.5*exp(-1.6*s)", n="20"):
    p = tmp_path / "s.toml"
    p.write_text(TOML.format(tau=tau, n=n))
    return str(p)


@pytest.mark.parametrize("tau, fragment", [
    ("1/0*s + 1", "not finite"),
    ("9**9**9", "not finite"),
    ("10.0**400", "not finite"),
    ("s" + " + s" * 400, "levels deep"),
    ("-" * 100 + "s", "levels deep"),
    ("clip(s,1,2,3,4)", "clip() takes 3 argument(s), got 5"),
    ("__import__('os').getcwd()", "is not allowed"),
    ("(lambda: s)()", "'lambda' is not allowed"),
])
def test_bad_expressions_name_the_field_and_the_scenario(capsys, tmp_path, tau, fragment):
    code, err = _run(capsys, "simulate", "--scenario", _scenario(tmp_path, tau=tau))
    assert code == 2 and fragment in err and "'mistake'" in err and "tau" in err, err


def test_a_1_mb_expression_is_refused_quoting_at_most_80_characters(capsys, tmp_path):
    code, err = _run(capsys, "simulate", "--scenario", _scenario(tmp_path, tau="0.5" + " + 0*s" * 170_000))
    assert code == 2 and "longer than the limit" in err and "tau" in err and "'mistake'" in err
    assert len(err) < 300 and "(1020003 characters)" in err


@pytest.mark.parametrize("argv, fragment", [
    (["--n", "100000"], "grid.n must be between 4 and 1000, got 100000"),
    (["--T", "1e12"], "the limit is 10,000,000 per run"),
])
def test_sizes_are_refused_up_front_with_the_limit(capsys, argv, fragment):
    code, err = _run(capsys, "simulate", *argv)
    assert code == 2 and fragment in err


def test_a_fractional_grid_size_is_refused_not_truncated(capsys, tmp_path):
    code, err = _run(capsys, "simulate", "--scenario", _scenario(tmp_path, n="20.7"))
    assert code == 2 and "grid.n must be a whole number, got 20.7" in err


def test_cfl_and_divisibility_are_reported_together_with_an_admissible_step():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-d2", n=40, dt=0.0051)
    msg = str(exc.value)
    assert "divide control_period" in msg and "breaks CFL" in msg
    dt = float(msg.rsplit("dt = ", 1)[1].split()[0])
    # the suggestion itself is admissible: it divides the control period and meets CFL
    sc = load_scenario("paper-d2", n=40, dt=dt)
    assert sc.substeps() * dt == pytest.approx(sc.control_period)


def test_paths(capsys, tmp_path):
    (tmp_path / "runs").mkdir()
    code, err = _run(capsys, "report", str(tmp_path / "runs"))
    assert code == 2 and "is a directory, not an MCAP file" in err
    code, err = _run(capsys, "report", str(tmp_path / "missing.mcap"))
    assert code == 2 and err.endswith("missing.mcap: no such file")
    code, err = _run(capsys, "replay", str(tmp_path / "missing.mcap"), "--offline")
    assert code == 2 and err.endswith("missing.mcap: no such file")
    readme = tmp_path / "README.md"
    readme.write_text("x")
    code, err = _run(capsys, "simulate", "--T", "0.1", "--plot", str(readme / "x"))
    assert code == 2 and "is a file, not a directory" in err
    code, err = _run(capsys, "simulate", "--T", "0.1", "--plot", str(tmp_path / "runs"))
    assert code == 0 and (tmp_path / "runs" / "paper-d2-upwind-exact.png").is_file()


def test_an_option_the_backend_does_not_take_is_refused(capsys):
    code, err = _run(capsys, "simulate", "--backend", "exact", "--checkpoint", "x.pt")
    assert code == 2 and "--checkpoint does not apply to the exact backend" in err
    code, err = _run(capsys, "simulate", "--backend", "zero", "--kernel-n", "40")
    assert code == 2 and "--kernel-n does not apply to the zero backend" in err


@pytest.mark.slow
def test_up_with_a_learned_backend_on_another_grid_exits_2_once(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pide_cli", "up", "--backend", "gain-operator", "--n", "7",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "n=7" in r.stderr, r.stderr
    assert not list(tmp_path.iterdir())     # nothing was started


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    r = subprocess.run([sys.executable, "-m", "pide_cli", "up", "--T", "2.5", "--out", str(d), "--run", "m",
                        "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return (d / "m.mcap").read_bytes()


@pytest.mark.parametrize("cut", ["last byte", "half", "magic only"])
@pytest.mark.slow
def test_report_and_replay_read_what_a_truncated_file_holds(capsys, tmp_path, recording, cut):
    f = tmp_path / "t.mcap"
    f.write_bytes({"last byte": recording[:-1], "half": recording[: len(recording) // 2],
                   "magic only": recording[:8]}[cut])
    code, err = _run(capsys, "report", str(f))
    out = capsys.readouterr().out
    if cut == "magic only":
        assert code == 2 and "nothing could be read" in err
        return
    report = main(["report", str(f), "--json"])
    import json

    rep = json.loads(capsys.readouterr().out)
    assert code == 0 and report == 0 and not rep["file_complete"] and rep["states"] > 0
    assert "None" not in out
    code, err = _run(capsys, "replay", str(f), "--offline", "--backend", "exact")
    assert code == 0 and "replayed what was readable" in err


def test_report_on_an_empty_file_and_on_garbage_that_starts_with_the_magic(capsys, tmp_path):
    empty = tmp_path / "e.mcap"
    empty.write_bytes(b"")
    code, err = _run(capsys, "report", str(empty))
    assert code == 2 and "the file is empty" in err
    junk = tmp_path / "j.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 40)
    code, err = _run(capsys, "report", str(junk))
    assert code == 2 and "nothing could be read" in err
    code, err = _run(capsys, "replay", str(junk), "--offline")
    assert code == 2 and "nothing to replay" in err


@pytest.mark.slow
def test_replay_on_the_bus_says_at_once_what_it_waits_for(tmp_path, recording):
    f = tmp_path / "m.mcap"
    f.write_bytes(recording)
    p = subprocess.Popen([sys.executable, "-m", "pide_cli", "replay", str(f), "--wait-timeout", "1",
                          "--listen", "tcp/127.0.0.1:0"], stderr=subprocess.PIPE, text=True)
    first = p.stderr.readline()
    if "Zenoh session" in first:          # the node's one log line of where it is comes first
        first = p.stderr.readline()
    rest = p.communicate(timeout=60)[1]
    assert "waiting up to 1.0 s for controller" in first and "pide controller --run m-replay" in first
    assert p.returncode == 1 and "not alive" in rest and "Traceback" not in rest   # the run failed: timeout
