"""Each thing has one room: every Zenoh key is spelled in services/keys.py, the run id -> file name rule once,
the core without argparse, and the node modules in parts small enough to read in one sitting."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pide", "services", "controller", "plant_sim", "recorder", "pide_cli", "training")
#: the scripts beside the packages that find a run's files
SCRIPTS = (".ci/check_mcap.py", "deploy/netns/multihost.py")

#: a key chunk that only a pide key has (the kind words and the private key spaces of services/keys.py)
_KEY_WORD = re.compile(r"(^|/)(alive|end|meta|state|control|shadow|event|_replica|_serves|_rejected|\*\*)(/|$)")
#: strings that look like keys and are not: a gymnasium id, and the MCAP topics of the recorder's derived views
NOT_KEYS = {"pide/DelayPIDE-v0"}
VIEW_TOPICS = "/pide/view/"


def _sources(where=PACKAGES):
    for pkg in where:
        path = ROOT / pkg
        for f in sorted([path] if path.suffix == ".py" else path.rglob("*.py")):
            if "foxglove/pide_pb2" not in f.as_posix() and not f.name.endswith("_pb2.py"):
                yield f, ast.parse(f.read_text(), filename=str(f))


def _docstrings(tree) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def key_literals(tree) -> list[tuple[int, str]]:
    """(line, text) of every string (or f-string part) of ``tree`` that spells a piece of a pide key."""
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Constant) and isinstance(node.value, str)) or id(node) in skip:
            continue
        s = node.value
        if not s or any(c.isspace() for c in s) or "<" in s or s in NOT_KEYS or s.startswith(VIEW_TOPICS):
            continue
        if s.startswith(("pide/", "/pide/")) or ("/" in s and _KEY_WORD.search(s)):
            found.append((node.lineno, s))
    return found


def test_no_key_is_spelled_outside_services_keys():
    """A key (or a piece of one: ``/alive/``, ``/end/*``, ``pide/...``) written anywhere but services/keys.py
    fails here; the router, the recorder's rejected channel and the controller's claims use keys.py."""
    found = [f"{f.relative_to(ROOT)}:{line}: {s!r}" for f, tree in _sources()
             if f != ROOT / "services" / "keys.py" for line, s in key_literals(tree)]
    assert not found, found


def test_the_key_check_finds_a_hand_spelled_key():
    tree = ast.parse('SUB = f"{prefix}/alive/**"\nEND = "pide/" + run + "/end/*"\nOK = "a/b"\n'
                     'def f():\n    """pide/<run>/state in a docstring is prose."""\n')
    assert sorted(s for _, s in key_literals(tree)) == ["/alive/**", "/end/*", "pide/"]


def _stem_rules(tree) -> list[int]:
    """Lines of ``<x>.replace("/", ".")``: the run id -> file stem rule written by hand."""
    return [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
            and n.func.attr == "replace" and [getattr(a, "value", None) for a in n.args] == ["/", "."]]


def test_the_run_id_to_file_name_rule_is_written_once():
    found = [f"{f.relative_to(ROOT)}:{line}" for f, tree in _sources(PACKAGES + SCRIPTS)
             if f != ROOT / "services" / "keys.py" for line in _stem_rules(tree)]
    assert not found, f"run id -> file stem spelled outside services.keys.file_stem: {found}"


def test_the_keys_the_router_and_the_claims_use_round_trip():
    from services import keys

    assert keys.end_all("fleet/p1") == "pide/fleet/p1/end/*"
    assert keys.alive_all("r") == "pide/r/alive/*/*"
    assert keys.parse_alive(keys.alive("fleet/p1", "plant", "42-ab")) == ("fleet/p1", "plant", "42-ab")
    assert keys.claim("fleet/p1", "42-ab") == "pide/_replica/_serves/fleet/p1/42-ab"
    assert keys.claim("r") == "pide/_replica/_serves/r/*"
    assert keys.parse_claim("pide/_replica/_serves/fleet/p1/42-ab") == ("fleet/p1", "42-ab")
    assert keys.parse_replica(keys.replica("g", "b1")) == ("g", "b1")
    assert keys.rejected("r") == "pide/r/_rejected"
    assert keys.file_stem("fleet/p003") == "fleet.p003" and keys.file_stem("up-1") == "up-1"
    import pytest

    for bad in ("pide/_replica/g/b1", "pide/r/alive/plant/1", "pide/_replica/_serves/r/*"):
        with pytest.raises(ValueError, match="claim"):
            keys.parse_claim(bad)
    for bad in ("pide/_replica/g", "pide/_replica/_serves/r/1", "pide/x/_replica/g/b"):
        with pytest.raises(ValueError, match="replica"):
            keys.parse_replica(bad)


#: the node modules and their parts: each class readable in one sitting, each function on a screen or two
NODE_MODULES = ("services/node.py", "services/liveliness.py", "services/cert_watch.py",
                "controller/node.py", "controller/intake.py", "controller/responder.py", "controller/backend_pool.py",
                "controller/express.py", "controller/rounds.py", "plant_sim/node.py", "plant_sim/pacing.py",
                "plant_sim/lockstep_lane.py", "recorder/node.py", "recorder/intake.py")
MAX_CLASS_LINES, MAX_FUNCTION_LINES = 250, 80


def too_long(tree) -> list[str]:
    """The classes over :data:`MAX_CLASS_LINES` and functions over :data:`MAX_FUNCTION_LINES` lines of ``tree``."""
    out = []
    for node in ast.walk(tree):
        lines = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
        if isinstance(node, ast.ClassDef) and lines > MAX_CLASS_LINES:
            out.append(f"class {node.name}: {lines} lines")
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and lines > MAX_FUNCTION_LINES:
            out.append(f"def {node.name}: {lines} lines")
    return out


def test_the_node_modules_are_small_parts():
    found = [f"{f.relative_to(ROOT)}: {what}" for f, tree in _sources(NODE_MODULES) for what in too_long(tree)]
    assert not found, found


def test_the_size_check_counts_a_class_and_a_function_whole():
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    tree = ast.parse(f"class Big:\n    def long(self):\n{body}\n" + "    def more(self):\n        pass\n" * 100)
    assert too_long(tree) == [f"class Big: {MAX_FUNCTION_LINES + 2 + 200} lines",
                              f"def long: {MAX_FUNCTION_LINES + 1} lines"]
    assert too_long(ast.parse("def short():\n    return 1\n")) == []


def test_the_core_and_the_wire_layer_parse_no_command_line():
    """argparse belongs to the commands (pide_cli): the problem definition imports it nowhere, and the plant's
    verb lives in pide_cli/plant.py."""
    found = []
    for f, tree in _sources(("pide",)):
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            found += [f"{f.relative_to(ROOT)}:{node.lineno}" for n in names if n.split(".")[0] == "argparse"]
    assert not found, found
    plant = (ROOT / "plant_sim" / "node.py").read_text()
    assert "argparse" not in plant and "add_argument" not in plant
