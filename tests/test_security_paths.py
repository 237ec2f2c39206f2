"""Issue 25 item 5: every input file through one check (a regular file of bounded size: never a FIFO, a device or a
directory), every output through ``create_exclusive`` with ``O_NOFOLLOW`` on its final component, an existing empty
file included (a symbolic link to an empty file elsewhere was written through)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from pide import paths
from pide.errors import InputError
from pide.paths import create_exclusive


def pide(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=timeout)


def _one_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


@pytest.mark.parametrize("take_empty", [True, False])
def test_an_output_that_is_a_link_to_an_empty_file_is_refused_not_written_through(tmp_path, take_empty):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = elsewhere / "victim"
    target.write_bytes(b"")
    link = tmp_path / "L.mcap"
    link.symlink_to(target)
    with pytest.raises(InputError, match="is a symbolic link .*never written through a link"):
        create_exclusive(link, what="recording", take_empty=take_empty)
    assert target.read_bytes() == b"" and link.is_symlink()


def test_the_recorder_refuses_an_out_that_links_to_an_empty_file(tmp_path):
    target = tmp_path / "victim"
    target.write_bytes(b"")
    link = tmp_path / "L.mcap"
    link.symlink_to(target)
    line = _one_line(pide("recorder", "--run", "r1", "--out", str(link), "--listen", "tcp/127.0.0.1:0"))
    assert "symbolic link" in line
    assert target.stat().st_size == 0 and link.is_symlink()


def test_an_empty_regular_file_is_still_taken_over(tmp_path):
    """(What ``take_empty`` is for: an empty file made by an earlier check of the path is no data to keep.)"""
    p = tmp_path / "r.mcap"
    p.write_bytes(b"")
    with create_exclusive(p, what="recording", take_empty=True) as f:
        f.write(b"data")
    assert p.read_bytes() == b"data"


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "directory", "too large"])
def test_every_input_read_whole_is_a_bounded_regular_file(tmp_path, kind):
    p = tmp_path / "in"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dev-zero":
        p.symlink_to("/dev/zero")
    elif kind == "directory":
        p.mkdir()
    else:
        p.write_bytes(b"x" * 1001)
    t0 = time.perf_counter()
    with pytest.raises(InputError) as exc:
        paths.read_input(p, "input", 1000)
    assert time.perf_counter() - t0 < 1.0 and "\n" not in str(exc.value)
    assert {"fifo": "is a FIFO", "dev-zero": "is a character device", "directory": "is a directory",
            "too large": "1,001 bytes; the limit is 1,000"}[kind] in str(exc.value)


@pytest.mark.parametrize("kind", ["fifo", "dev-zero"])
@pytest.mark.slow
def test_a_scenario_that_is_a_fifo_or_dev_zero_is_one_line_and_never_blocks(tmp_path, kind):
    p = tmp_path / "s.toml"
    if kind == "fifo":
        os.mkfifo(p)
    else:
        p.symlink_to("/dev/zero")
    t0 = time.perf_counter()
    line = _one_line(pide("simulate", "--scenario", str(p), timeout=20))
    assert ("is a FIFO" if kind == "fifo" else "is a character device") in line
    assert time.perf_counter() - t0 < 15.0


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "too large"])
@pytest.mark.parametrize("which", ["checkpoint", "onnx"])
def test_a_checkpoint_or_its_onnx_export_is_read_as_a_bounded_regular_file(tmp_path, kind, which):
    """What a learned backend loads goes through the same check: a FIFO never blocks, /dev/zero is not read,
    a file over MAX_CHECKPOINT_BYTES is refused by its size (a sparse file: nothing is allocated)."""
    from controller import learned

    ck = learned.load_checkpoint(path=learned.DEFAULT_CHECKPOINTS["deeponet-state"])
    target = tmp_path / ("m.safetensors" if which == "checkpoint" else "m.onnx")
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "dev-zero":
        target.symlink_to("/dev/zero")
    else:
        with open(target, "wb") as f:
            f.truncate(learned.MAX_CHECKPOINT_BYTES + 1)
    t0 = time.perf_counter()
    with pytest.raises(learned.CheckpointError) as exc:
        if which == "checkpoint":
            learned.load_checkpoint(path=target)
        else:
            pytest.importorskip("onnxruntime")
            from controller.backends.onnx_operator import open_onnx

            open_onnx(ck, target)
    assert time.perf_counter() - t0 < 1.0 and "\n" not in str(exc.value)
    assert {"fifo": "is a FIFO", "dev-zero": "is a character device",
            "too large": "MAX_CHECKPOINT_BYTES"}[kind] in str(exc.value), str(exc.value)
