"""The README's recipes run as written: three terminals by hand, a fleet, a replay.

Each ``<!-- recipe: NAME -->`` block of README.md is a bash block of ``# terminal N`` comments, each
followed by one ``pide`` command line. The test starts the terminals' commands one after the other (as a
user would, a moment apart), with no endpoint flags: they must find each other through the local meeting
point, which ``PIDE_LOCAL_PORT`` moves to a free port so the test neither needs nor disturbs 7447.
"""

from __future__ import annotations

import json
import re
import shlex
import time
from pathlib import Path

import pytest
from svc_util import finish, ports, spawn

from recorder.mcapfile import read_run

README = Path(__file__).resolve().parents[1] / "README.md"


def recipe(name: str) -> list[list[str]]:
    """The command of each terminal of recipe ``name``, in terminal order, as argv lists without the ``pide``."""
    text = README.read_text()
    m = re.search(rf"<!-- recipe: {re.escape(name)} -->\s*```bash\n(.*?)```", text, re.S)
    assert m is not None, f"README.md has no recipe block {name!r}"
    terminals: dict[int, list[str]] = {}
    current = None
    for line in m.group(1).splitlines():
        line = line.strip()
        if not line:
            continue
        t = re.fullmatch(r"# terminal (\d+)", line)
        if t:
            current = int(t.group(1))
            continue
        assert current is not None and current not in terminals, f"recipe {name}: one command per terminal: {line}"
        argv = shlex.split(line)
        assert argv[0] == "pide", f"recipe {name}: not a pide command: {line}"
        terminals[current] = argv[1:]
    assert sorted(terminals) == list(range(1, len(terminals) + 1)), f"recipe {name}: terminals {sorted(terminals)}"
    return [terminals[i] for i in sorted(terminals)]


def run_recipe(name: str, cwd: Path, env: dict, timeout: float = 120.0) -> list[tuple[int, str]]:
    """Start the recipe's terminals a moment apart in ``cwd``; return each one's (exit code, output)."""
    procs = []
    try:
        for i, argv in enumerate(recipe(name)):
            procs.append(spawn(argv, cwd / f"{name}.terminal{i + 1}.log", env=env, cwd=cwd))
            time.sleep(0.5)
        codes = [finish(p, timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return [(c, (cwd / f"{name}.terminal{i + 1}.log").read_text()) for i, c in enumerate(codes)]


@pytest.fixture
def local(tmp_path):
    (port,) = ports(1)
    return {"PIDE_LOCAL_PORT": str(port)}


@pytest.mark.slow
def test_three_terminals_by_hand_then_a_replay_of_the_recording(tmp_path, local):
    out = run_recipe("by-hand", tmp_path, local)
    assert [c for c, _ in out] == [0, 0, 0], "\n".join(o for _, o in out)
    log = read_run(tmp_path / "runs" / "default.mcap")
    assert log.complete and len(log.states()) == 3201 and len(log.controls()) == 3200
    assert [s.seq for s in log.states()] == list(range(3201))

    out = run_recipe("replay", tmp_path, local)
    assert [c for c, _ in out] == [0, 0], "\n".join(o for _, o in out)
    replay = out[0][1]
    # the live controller answered every replayed state with the U the recording holds, bit for bit
    assert "3200/3200 answered; vs recorded U: 3200 compared, max |dU| = 0, rms = 0" in replay, replay


@pytest.mark.slow
@pytest.mark.realtime
def test_a_fleet_and_one_controller_for_all_its_runs(tmp_path, local):
    out = run_recipe("fleet", tmp_path, local)
    assert [c for c, _ in out] == [0, 0], "\n".join(o for _, o in out)
    argv = recipe("fleet")[1]
    plants = int(argv[argv.index("--plants") + 1])
    fleet = json.loads(out[1][1].strip().splitlines()[-1])
    assert fleet["status"] == "ok" and fleet["plants"] == plants and fleet["runs_ok"] == plants
    assert fleet["runs_with_controller_summary"] == plants and fleet["lost"] == 0
    assert fleet["states"] >= fleet["steps"] > 0

