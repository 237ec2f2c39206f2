"""Quiet, counted output: what a user reads is one number per thing, one line per mistake, said first.

A fleet's per-run fallbacks are counts in its summary (the events stay on the bus); ``pide train`` without
torch names the extra to install; the recorder's line and ``pide up``'s summary give one message count (and
name what else the file holds); Ctrl-C on ``pide up`` is ``stopped``; an option mistake prints its one line
first; ``replay --answer-timeout nan`` is refused; a RecursionError or MemoryError reaching the command
boundary is one line with exit status 2.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from svc_util import ep, peer, ports, wait_until

from pide_cli import main as cli
from pide_cli.local import single_threaded_env
from services import schema


def _pide(*argv: str, timeout: float = 120.0, env: dict | None = None, cwd: Path | None = None):
    e = single_threaded_env()
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "pide_cli", *argv], capture_output=True, text=True, timeout=timeout,
                          env=e, cwd=cwd)


@pytest.mark.slow
@pytest.mark.realtime
def test_a_fleet_counts_its_fallbacks_in_the_summary_and_keeps_the_events_on_the_bus():
    """10 plants nobody serves: each falls back to U = 0 once. Not one line each on stderr, but a count in the
    JSON summary, and every event still on pide/lq/p<i>/event/plant."""
    p_fleet, p_obs = ports(2)
    obs = peer(listen=[ep(p_obs)])
    seen: list[str] = []
    sub = obs.declare_subscriber("pide/lq/*/event/plant", zenoh.handlers.Callback(
        lambda s: seen.append(schema.decode_event(s.payload.to_bytes()).kind), indirect=False))
    try:
        proc = subprocess.Popen([sys.executable, "-m", "pide_cli", "fleet", "--plants", "10", "--rate", "200",
                                 "--T", "0.25", "--prefix", "lq", "--wait-timeout", "0", "--miss-budget", "100",
                                 "--listen", ep(p_fleet), "--connect", ep(p_obs)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=single_threaded_env())
        out, err = proc.communicate(timeout=120)
    finally:
        sub.undeclare()
        obs.close()
    s = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0 and s["status"] == "ok" and s["plants"] == 10, err
    assert s["events"]["fallback_zero"] == 10
    assert "[fallback_zero]" not in err and "[fallback_hold]" not in err and "[recovered]" not in err, err
    assert len(err.strip().splitlines()) <= 5, err
    assert "events of the runs (each on pide/<run>/event/plant, not logged one by one): fallback_zero x10" in err
    assert seen.count("fallback_zero") == 10, seen


def test_pide_train_without_torch_names_the_extra_in_one_line(tmp_path):
    fake = tmp_path / "site" / "torch"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n")
    p = _pide("train", "--model", "deeponet", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m.ckpt"),
              env={"PYTHONPATH": str(fake.parent)}, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith('pide train: this command needs torch, which is not installed: pip install -e ".[train]"')
    assert "--index-url https://download.pytorch.org/whl/cpu torch==2.13.0" in line


@pytest.mark.slow
def test_the_recorder_and_pide_up_say_one_message_count(tmp_path):
    p = _pide("up", "--T", "0.05", "--out", str(tmp_path), "--run", "cnt", "--json", timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["published"] == s["recorded"] == 2 * 10 + 2 and s["lost"] == 0     # meta + 11 states + 10 controls
    assert s["messages_in_file"] == s["recorded"] + 2                          # + end/plant, end/controller
    log = (tmp_path / "cnt.recorder.log").read_text()
    assert (f"recorded {s['recorded']} of the {s['published']} messages the nodes published, lost 0, rejected 0; "
            f"the file holds {s['messages_in_file']} (+2 not counted by their senders: the end-of-run summaries)"
            in log), log


def _sigint_as(disposition):
    """``preexec_fn``: the child starts with SIGINT's disposition set to ``disposition``."""
    return lambda: signal.signal(signal.SIGINT, disposition)


@pytest.mark.slow
@pytest.mark.parametrize("inherited", [signal.SIG_DFL, signal.SIG_IGN], ids=["default", "ignored"])
def test_ctrl_c_on_pide_up_is_stopped_not_failed(tmp_path, inherited):
    """Ctrl-C (SIGINT) stops the run, also when ``pide up`` was started with SIGINT ignored, as a job started with
    ``&`` from a script or under ``nohup`` is (where Python installs no handler of its own)."""
    proc = subprocess.Popen([sys.executable, "-m", "pide_cli", "up", "--T", "300", "--out", str(tmp_path),
                             "--run", "cc"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=single_threaded_env(), preexec_fn=_sigint_as(inherited))
    try:
        wait_until(lambda: (tmp_path / "cc.plant.log").exists()
                   and "mode=lockstep" in (tmp_path / "cc.plant.log").read_text(), 90, "the run to start")
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err   # not a clean run, but not a failure either: the line says stopped
    assert "status=stopped" in out.splitlines()[0], out
    last = err.strip().splitlines()[-1]
    assert last.startswith("pide up: run stopped (signal; the plant ended stopped after "), err
    assert "failed" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("argv, first", [
    (["plant", "--modee", "x"], "pide plant: error: unrecognized arguments: --modee x (did you mean: --modee -> "
                                "--mode?)"),
    (["up", "--T"], "pide up: error: argument --T: expected one argument"),
    (["up", "--mode", "fast"], "pide up: error: argument --mode: invalid choice: 'fast'"),
    (["simulat"], "pide: error: unknown command 'simulat'; did you mean 'simulate'?"),
])
@pytest.mark.slow
def test_an_option_mistake_prints_its_one_line_first_then_a_short_hint(argv, first):
    p = _pide(*argv, timeout=60)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines[0].startswith(first), p.stderr
    assert len(lines) == 2 and lines[1].strip().startswith("(usage: pide") and "usage: pide" not in lines[0]


@pytest.mark.parametrize("flag", ["--answer-timeout", "--wait-timeout"])
@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
@pytest.mark.slow
def test_replay_refuses_a_timeout_that_is_not_a_finite_number_of_seconds(tmp_path, flag, value):
    p = _pide("replay", str(tmp_path / "absent.mcap"), flag, value, timeout=60)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line == f"pide replay: {flag} must be a finite number of seconds >= 0, got {float(value)}"


@pytest.mark.parametrize("exc, what", [(RecursionError, "nested too deep"),
                                       (MemoryError, "too large for this machine's memory")])
def test_a_recursion_or_memory_error_at_the_command_boundary_is_one_line_exit_2(monkeypatch, capsys, exc, what):
    from pide_cli import simulate

    def boom(_args):
        raise exc()

    monkeypatch.setattr(simulate, "run", boom)
    monkeypatch.delenv("PIDE_DEBUG", raising=False)
    assert cli.main(["simulate", "--scenario", "x.toml"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"pide simulate: an input is {what} ({exc.__name__}; inputs: --scenario x.toml)")


@pytest.mark.slow
def test_a_scenario_nested_100000_deep_is_one_line_naming_it(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    p = _pide("simulate", "--scenario", str(deep), timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith("pide simulate: ") and "deep.toml" in line, line


def test_missing_module_line_names_each_extra():
    assert cli.missing_module_line("gymnasium.spaces") == ('this command needs gymnasium, which is not installed: '
                                                           'pip install -e ".[gym]"')
    assert "foxglove" in cli.missing_module_line("foxglove") and '".[foxglove]"' in cli.missing_module_line("foxglove")
    assert cli.missing_module_line("zzz").startswith("the Python module 'zzz' is not installed")


def _processes_of_run(run: str) -> list:
    import psutil

    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info.get("cmdline") or []
        if "pide_cli" in cmd and run in cmd:
            found.append(p)
    return found


@pytest.mark.slow
def test_pide_up_with_a_stale_node_log_starts_nothing_and_says_so_in_one_line(tmp_path):
    """Issue 25 item 6: a stale <run>.controller.log used to stop pide up (exit 2) after the recorder had started,
    and leave it running."""
    (tmp_path / "stale.controller.log").write_text("an earlier run\n")
    p = _pide("up", "--T", "0.05", "--out", str(tmp_path), "--run", "stale", timeout=120)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line == (f"pide up: {tmp_path / 'stale.controller.log'}: the controller's log of this run exists; not "
                    f"replaced (pick another --run or --out, or remove it)")
    assert _processes_of_run("stale") == [] and not (tmp_path / "stale.recorder.log").exists()
    assert (tmp_path / "stale.controller.log").read_text() == "an earlier run\n"


def test_start_nodes_stops_the_nodes_it_started_when_a_later_one_cannot_start(tmp_path):
    from pide_cli import up

    sleeper = [sys.executable, "-c", "import time; time.sleep(120)"]
    logs = {n: tmp_path / f"r.{n}.log" for n in up.NODES}
    logs["plant"].write_text("made in the meantime\n")        # the third node's log appears after the check
    procs: dict = {}
    with pytest.raises(FileExistsError):
        up.start_nodes({n: sleeper for n in up.NODES}, logs, {n: n for n in up.NODES}, procs)
    assert sorted(procs) == ["controller", "recorder"]
    assert all(p.poll() is not None for p in procs.values()), "a started node was left running"


@pytest.mark.parametrize("cmd", [["simulate"], ["plant", "--wait-for", ""], ["up"]])
@pytest.mark.slow
def test_a_scenario_that_is_not_utf8_is_one_line_naming_the_file(tmp_path, cmd):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe name = 1\n")
    p = _pide(*cmd, "--scenario", str(bad), *(["--out", str(tmp_path)] if cmd == ["up"] else []), timeout=60)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line == (f"pide {cmd[0]}: --scenario {bad}: not UTF-8 text (utf-8 cannot decode byte 0xff at position "
                    f"0: invalid start byte)")
