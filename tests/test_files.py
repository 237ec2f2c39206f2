"""Files that keep what they got: exclusive create, a second writer refused, range-checked record fields, disk
full and I/O errors reported with the path and what was kept, inputs that are not regular files named as what
they are. Real files, a real tmpfs (when root) and a real file-size limit."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import msg_util as msgs
import pytest

from pide.errors import InputError, RecordingError
from pide.paths import create_exclusive, create_unique, input_file, output_file, unique_path
from pide_cli.main import main
from recorder.mcapfile import FieldRangeError, McapLog, read_run
from services import keys

ROOT = Path(__file__).resolve().parents[1]
RUN = "files"


def _one_line(capsys, *argv) -> tuple[int, str]:
    code = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return code, lines[0]


# ----------------------------------------------------------------------------- exclusive create
def test_create_exclusive_refuses_an_existing_file_and_leaves_it_byte_for_byte(tmp_path):
    p = tmp_path / "out.bin"
    with create_exclusive(p, what="recording") as f:
        f.write(b"first run")
    with pytest.raises(InputError) as exc:
        create_exclusive(p, what="recording")
    assert str(p) in str(exc.value) and "exists" in str(exc.value) and "--overwrite" in str(exc.value)
    assert "\n" not in str(exc.value)
    assert p.read_bytes() == b"first run"
    with create_exclusive(p, overwrite=True, what="recording") as f:
        f.write(b"second")
    assert p.read_bytes() == b"second"


def test_overwrite_is_refused_while_another_writer_holds_the_file(tmp_path):
    p = tmp_path / "live.bin"
    writer = create_exclusive(p)
    writer.write(b"being written")
    writer.flush()
    try:
        with pytest.raises(InputError, match="another process is writing"):
            create_exclusive(p, overwrite=True)
        assert p.read_bytes() == b"being written"
    finally:
        writer.close()
    create_exclusive(p, overwrite=True).close()   # the writer is gone: replacing is allowed
    assert p.read_bytes() == b""


def test_an_empty_file_is_taken_over_but_never_one_with_data(tmp_path):
    p = tmp_path / "checked.mcap"
    p.write_bytes(b"")
    McapLog(p).finish()              # what `pide recorder` does after creating its --out to check it
    assert read_run(p).complete
    before = p.read_bytes()
    with pytest.raises(InputError, match="exists"):
        McapLog(p)
    assert p.read_bytes() == before


def test_unique_and_create_unique_number_the_runs(tmp_path):
    assert unique_path(tmp_path, "r1", ".mcap") == tmp_path / "r1.mcap"
    got = []
    for _ in range(3):
        path, f = create_unique(tmp_path, "r1", ".mcap")
        f.write(path.name.encode())
        f.close()
        got.append(path.name)
    assert got == ["r1.mcap", "r1-2.mcap", "r1-3.mcap"]
    assert [(tmp_path / g).read_bytes() for g in got] == [g.encode() for g in got]
    assert unique_path(tmp_path, "r1", ".mcap") == tmp_path / "r1-4.mcap"


def test_a_second_recording_on_the_same_file_is_refused_and_the_first_is_intact(tmp_path):
    p = tmp_path / f"{RUN}.mcap"
    first = msgs.record_run(p, RUN, steps=50, finish=False)
    with pytest.raises(InputError) as exc:
        McapLog(p)
    with pytest.raises(InputError, match="another process is writing"):
        McapLog(p, overwrite=True)
    first.finish()
    assert str(p) in str(exc.value)
    log = read_run(p)
    assert log.complete and [s.seq for s in log.states()] == list(range(51))


# ----------------------------------------------------------------------------- record fields
@pytest.mark.parametrize("field, kwargs", [
    ("log_time", {"log_time": -1}),
    ("publish_time", {"publish_time": -5}),
    ("publish_time", {"publish_time": 1 << 64}),
    ("log_time", {"log_time": float("nan")}),
    ("log_time", {"log_time": 1.5}),
    ("sequence", {"sequence": 0.5}),
])
def test_out_of_range_times_are_a_value_error_naming_the_field_and_nothing_is_written(tmp_path, field, kwargs):
    p = tmp_path / "f.mcap"
    log = McapLog(p)
    args = {"log_time": 10, "publish_time": 5, "sequence": 1, **kwargs}
    with pytest.raises(FieldRangeError) as exc:
        log.write(keys.state(RUN), "pide.v1.State", msgs.state(RUN, 1, [0.0] * 21), **args)
    assert isinstance(exc.value, ValueError) and exc.value.field == field and field in str(exc.value)
    log.write(keys.state(RUN), "pide.v1.State", msgs.state(RUN, 2, [0.0] * 21), log_time=(1 << 64) - 1,
              publish_time=0, sequence=(1 << 64) - 1)
    log.finish()
    recs = read_run(p).records
    # only the valid message, its sequence mod 2^32 and both extreme times kept exactly
    assert [(r.log_time, r.publish_time, r.sequence) for r in recs] == [((1 << 64) - 1, 0, 0xFFFFFFFF)]
    assert log.messages_written == 1 and log.counts == {keys.state(RUN): 1}


# ----------------------------------------------------------------------------- disk full, I/O errors
def _fill_until_failure(log: McapLog, run: str, limit: int = 100_000) -> RecordingError:
    import numpy as np

    rng = np.random.default_rng(1)
    for k in range(limit):
        data = msgs.state(run, k, rng.normal(size=21))   # random: compresses badly, fills the disk fast
        try:
            log.write(keys.state(run), "pide.v1.State", data, log_time=msgs.WALL0 + k, publish_time=msgs.WALL0 + k,
                      sequence=k)
            if k % 7 == 0:
                log.sync_closed_chunks()
        except RecordingError as exc:
            return exc
    raise AssertionError(f"no write failed in {limit} messages")


@contextlib.contextmanager
def _tmpfs(where: Path, size: str):
    where.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (the I/O error case below runs without)")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                       text=True, timeout=30)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()[:200]}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def test_disk_full_names_the_path_and_what_the_file_keeps_and_the_reader_reads_exactly_that(tmp_path):
    with _tmpfs(tmp_path / "small", "192k") as d:
        p = d / f"{RUN}.mcap"
        log = McapLog(p, chunk_size=4096)
        err = _fill_until_failure(log, RUN)
        text = str(err)
        assert isinstance(err, OSError) and err.errno == 28 and err.filename == str(p)
        assert text.startswith(f"{p}: ") and "No space left on device" in text and "\n" not in text
        # the same error again for any later write; finish() only closes
        with pytest.raises(RecordingError):
            log.write(keys.state(RUN), "pide.v1.State", msgs.state(RUN, 0, [0.0] * 21), 1, 1, 0)
        log.finish()
        kept = int(text.split(" complete chunk(s) with ")[1].split()[0])
        size = int(text.split("the file keeps ")[1].split()[0])
        assert size == p.stat().st_size and 0 < kept < log.messages_written
        back = read_run(p)
        assert not back.complete and [r.sequence for r in back.records] == list(range(kept))


_FSIZE_CHILD = textwrap.dedent("""
    import resource, signal, sys
    sys.path.insert(0, {tests!r}); sys.path.insert(0, {root!r})
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # the write then fails with EFBIG instead of killing us
    resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))
    import msg_util as msgs, test_files
    from recorder.mcapfile import McapLog
    log = McapLog({path!r}, chunk_size=4096)
    err = test_files._fill_until_failure(log, "files")
    log.finish()
    print(repr((err.errno, str(err), log.messages_written)))
""")


def test_an_io_error_while_writing_is_one_recording_error_with_the_path_and_what_was_kept(tmp_path):
    p = tmp_path / "limited.mcap"
    code = _FSIZE_CHILD.format(tests=str(ROOT / "tests"), root=str(ROOT), path=str(p))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    errno_, text, written = eval(r.stdout.strip())   # noqa: S307 - our own child's repr of a tuple
    assert errno_ == 27 and text.startswith(f"{p}: ") and "File too large" in text
    kept = int(text.split(" complete chunk(s) with ")[1].split()[0])
    back = read_run(p)
    assert 0 < kept < written and [r.sequence for r in back.records] == list(range(kept))


# ----------------------------------------------------------------------------- inputs and outputs that are not files
def test_inputs_that_are_not_regular_files_are_named_as_what_they_are(tmp_path, capsys):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    for path, words in (("/dev/urandom", "is a character device"), (str(fifo), "is a FIFO"),
                        (str(tmp_path), "is a directory")):
        with pytest.raises(InputError) as exc:
            read_run(path)
        assert words in str(exc.value) and "no such" not in str(exc.value)
        code, line = _one_line(capsys, "report", path)
        assert code == 2 and words in line and path in line
        with pytest.raises(InputError, match=words):
            input_file(path)
    with pytest.raises(InputError, match="no such file"):
        input_file(tmp_path / "missing.mcap")


def test_outputs_that_are_not_regular_files_are_refused_before_anything_is_written(tmp_path):
    fifo = tmp_path / "out.mcap"
    os.mkfifo(fifo)
    for path, words in (("/dev/full", "character device"), (str(fifo), "FIFO")):
        with pytest.raises(InputError, match=words):
            McapLog(path)
        with pytest.raises(InputError, match=words):
            McapLog(path, overwrite=True)     # not even with overwrite: it is not a file
        with pytest.raises(InputError, match=words):
            output_file(path, "x.npz")
    assert fifo.exists() and not fifo.is_file()


# ----------------------------------------------------------------------------- the training side's outputs
def test_training_side_outputs_are_refused_when_they_exist_before_any_work(tmp_path, capsys):
    """`pide train --out`, `pide evaluate --out` and the ONNX export refuse an existing file in one line, exit 2,
    the file left byte for byte; `--overwrite` (train: also `--resume`) is the way to replace it."""
    ck = tmp_path / "dn.safetensors"
    ck.write_bytes(b"an earlier checkpoint")
    code, line = _one_line(capsys, "train", "--model", "deeponet-state", "--data", str(tmp_path / "no-data"),
                           "--out", str(ck), "--quiet")
    assert code == 2 and str(ck) in line and "exists" in line and "--overwrite" in line
    res = tmp_path / "eval.json"
    res.write_text('{"earlier": 1}')
    code, line = _one_line(capsys, "evaluate", "--data", str(tmp_path / "no-data"), "--out", str(res), "--quiet")
    assert code == 2 and str(res) in line and "exists" in line
    # with --overwrite the refusal is the next problem (no data set), not the file
    code, line = _one_line(capsys, "evaluate", "--data", str(tmp_path / "no-data"), "--out", str(res), "--quiet",
                           "--overwrite")
    assert code == 2 and "no-data" in line
    assert ck.read_bytes() == b"an earlier checkpoint" and res.read_text() == '{"earlier": 1}'


def test_the_onnx_export_refuses_an_existing_file(tmp_path, capsys):
    from controller.backends.onnx_operator import onnx_path_for
    from controller.learned import DEFAULT_CHECKPOINTS
    from pide_cli.onnx_export import main as export_main

    ck = tmp_path / DEFAULT_CHECKPOINTS["deeponet-state"].name
    ck.write_bytes(DEFAULT_CHECKPOINTS["deeponet-state"].read_bytes())
    out = onnx_path_for(ck)
    out.write_bytes(b"kept")
    assert export_main([str(ck)]) == 2                         # refused before torch / onnx are needed
    err = capsys.readouterr().err
    assert str(out) in err and "exists" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == b"kept"


def test_the_onnx_export_replaces_a_file_only_with_overwrite(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("torch")
    from controller.backends.onnx_operator import onnx_path_for
    from controller.learned import DEFAULT_CHECKPOINTS
    from pide_cli.onnx_export import main as export_main

    ck = tmp_path / DEFAULT_CHECKPOINTS["deeponet-state"].name
    ck.write_bytes(DEFAULT_CHECKPOINTS["deeponet-state"].read_bytes())
    out = onnx_path_for(ck)
    out.write_bytes(b"kept")
    assert export_main([str(ck), "--overwrite"]) == 0
    assert out.read_bytes() == DEFAULT_CHECKPOINTS["deeponet-state"].with_suffix(".onnx").read_bytes()
