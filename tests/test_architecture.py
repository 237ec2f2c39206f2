"""The import contracts of pyproject.toml hold (import-linter), and --json output is clean to pipe."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    r = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "4 kept, 0 broken" in r.stdout


@pytest.mark.parametrize("argv", [
    ["simulate", "--T", "0.5", "--json"],      # (bench latency --json: tests/test_services_bench.py)
])
def test_json_output_is_one_object_on_stdout_with_the_logs_on_stderr(argv):
    r = subprocess.run([sys.executable, "-m", "pide_cli", *argv], capture_output=True, text=True, timeout=180,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    json.loads(r.stdout)


PACKAGES = ("pide", "services", "plant_sim", "controller", "recorder", "training", "pide_cli")


def _modules() -> set[str]:
    """Every module file of the packages (generated protobuf code and docstring-only ``__init__`` files aside)."""
    import ast

    out = set()
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            rel = f.relative_to(ROOT).as_posix()
            if rel.endswith("_pb2.py"):
                continue
            if f.name == "__init__.py":
                body = ast.parse(f.read_text()).body
                if all(isinstance(s, ast.Expr) and isinstance(getattr(s, "value", None), ast.Constant) or
                       isinstance(s, ast.ImportFrom) and s.module == "__future__" for s in body):
                    continue
            out.add(rel)
    return out


def test_no_package_imports_the_test_kit():
    """pide_testkit (what the tests and the benchmarks share) is not part of the service: no module of the
    packages names it (the Docker image, which copies the packages only, leaves it out)."""
    users = sorted(f.relative_to(ROOT).as_posix() for pkg in PACKAGES for f in (ROOT / pkg).rglob("*.py")
                   if "pide_testkit" in f.read_text())
    assert not users, users


def test_no_benchmark_imports_a_test_file():
    """The benchmarks share helpers with the tests through pide_testkit, never by importing tests/ modules."""
    import ast

    test_modules = {f.stem for f in (ROOT / "tests").glob("*.py")}
    found = []
    for f in sorted((ROOT / "benchmarks").glob("*.py")):
        text = f.read_text()
        for node in ast.walk(ast.parse(text)):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            found += [f"{f.name}: import {n}" for n in names if n.split(".")[0] in test_modules | {"tests"}]
        if '"tests"' in text:
            found.append(f"{f.name}: puts tests/ on sys.path")
    assert not found, found


def test_the_architecture_map_lists_every_module_and_nothing_that_is_gone():
    """docs/ARCHITECTURE.md is checked: a module added without its line there, or a line for a module that is
    gone, fails here."""
    import re

    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    listed = set(re.findall(r"^\| `([a-z_/]+(?:/[a-z_]+)*\.py)` \|", text, flags=re.M))
    modules = _modules()
    assert not sorted(modules - listed), f"modules missing from docs/ARCHITECTURE.md: {sorted(modules - listed)}"
    gone = sorted(listed - modules)
    assert not gone, f"docs/ARCHITECTURE.md lists modules that do not exist: {gone}"


def test_ruff_check_passes_on_the_whole_repository():
    """``ruff check .`` at the root: the packages, tests/, benchmarks/, deploy/ and .ci/ (the rules and what is
    excluded: [tool.ruff] in pyproject.toml)."""
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]


def test_mypy_passes_on_the_service_packages():
    """The files and settings are [tool.mypy] of pyproject.toml. The cache lives in the system's temporary
    directory, one per checkout: a cold run takes ~25 s on 2 cores, a warm one ~1 s."""
    import hashlib
    import tempfile

    cache = Path(tempfile.gettempdir()) / f"pide-mypy-cache-{hashlib.sha1(str(ROOT).encode()).hexdigest()[:12]}"
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(cache)], cwd=ROOT, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
