"""The ``deeponet`` and ``fno`` backends (and their noisy-delay versions): a learned ``(tau, x, u) -> U``
run through ONNX Runtime, without torch.

The network is the checkpoint's, exported to ONNX beside it (``NAME.onnx`` for ``NAME.safetensors``,
made by ``python -m pide_cli.onnx_export CHECKPOINT``, extra ``export``): the DeepONet in its
exactly equivalent folded form (:meth:`controller.nets.DeepONet.folded`), the FNO as it is, both
with a dynamic batch axis. The export is used only if

- the file's last metadata entry holds the sha256 of every byte before it (any altered byte is refused),
- the checkpoint's weights hash recorded in the ONNX metadata equals the verified hash of the
  checkpoint (:mod:`controller.learned`), and
- the ONNX graph reproduces the checkpoint's recorded outputs on its fixed probe inputs
  (:func:`controller.learned.probe_inputs`) to 1e-4, so a graph whose weights were altered is refused too;

otherwise the backend is refused with a :class:`~controller.learned.CheckpointError`. Torch
runtimes of the same checkpoint (``runtime="eager"`` or ``"torchscript"``) live in
:mod:`controller.backends.torch_runtime`, which this module reaches only by name, so the
inference path never imports torch.

The state's entry (a grid ``u`` or an outlet history), the delay rule
(:func:`controller.delay_rules.sanitize_tau`: positive floor, class projection) and the network
input (:mod:`controller.input_layout`) are those of every learned operator
(:class:`controller.backends.learned_base.OperatorBackend`); this module only runs the graph.
"""

from __future__ import annotations

import hashlib
import importlib
from pathlib import Path

import numpy as np

from controller.backends.learned_base import OperatorBackend
from controller.input_layout import INPUT_NAME
from controller.learned import CheckpointError, probe_inputs, read_checkpoint_bytes

__all__ = ["ONNX_HASH_KEY", "ONNX_FILE_HASH_KEY", "TORCH_RUNTIMES", "file_hash_trailer", "check_file_hash",
           "onnx_path_for", "open_onnx", "OnnxOperatorBackend", "make_factory"]

#: ONNX metadata key holding the checkpoint's weights sha256
ONNX_HASH_KEY = "pide_checkpoint_weights_sha256"
#: ONNX metadata key of the file's last field: the sha256 (hex) of every byte of the file before that field
ONNX_FILE_HASH_KEY = "pide_onnx_sha256"
#: ModelProto.metadata_props is field 14, length-delimited: tag (14 << 3) | 2
_METADATA_TAG = bytes([14 << 3 | 2])


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _string_field(number: int, text: str) -> bytes:
    raw = text.encode()
    return bytes([number << 3 | 2]) + _varint(len(raw)) + raw


def file_hash_trailer(body: bytes) -> bytes:
    """The serialized metadata entry ``pide_onnx_sha256 = sha256(body)`` to append to an ONNX file ``body``.

    A ModelProto parser merges a repeated field's entries wherever they are, so the appended bytes are
    one more ``metadata_props`` entry; its value covers every byte before it.
    """
    entry = _string_field(1, ONNX_FILE_HASH_KEY) + _string_field(2, hashlib.sha256(body).hexdigest())
    return _METADATA_TAG + _varint(len(entry)) + entry


def check_file_hash(path: Path, recorded: str | None, data: bytes | None = None) -> None:
    """Raise :class:`CheckpointError` unless the file at ``path`` (its bytes ``data`` when read already) ends with
    the trailer of its own bytes."""
    if data is None:
        data = read_checkpoint_bytes(path, "ONNX export")
    if not recorded:
        raise CheckpointError(f"{path}: no {ONNX_FILE_HASH_KEY} entry; export it again "
                              f"(python -m pide_cli.onnx_export)")
    size = len(file_hash_trailer(b""))            # fixed: the key and a 64-digit hex value
    body = data[:-size]
    if len(data) <= size or data[-size:] != file_hash_trailer(body) or hashlib.sha256(body).hexdigest() != recorded:
        raise CheckpointError(f"{path}: sha256 of the file does not match its recorded {ONNX_FILE_HASH_KEY} "
                              f"(file altered); export it again")


#: runtimes that need torch, by "module:factory" (never imported on the ONNX path)
TORCH_RUNTIMES = {"eager": "controller.backends.torch_runtime:make_eager",
                  "torchscript": "controller.backends.torch_runtime:make_torchscript"}


def onnx_path_for(checkpoint) -> Path:
    """Where the ONNX export of ``checkpoint`` lives: same folder and stem, suffix ``.onnx``."""
    return Path(checkpoint).with_suffix(".onnx")


def open_onnx(ck, path=None, threads: int = 1):
    """An ONNX Runtime session of the export of checkpoint ``ck``, verified (module docstring).

    Raises
    ------
    CheckpointError
        Missing, unreadable or mismatched export, or onnxruntime not installed.
    """
    path = onnx_path_for(ck.path) if path is None else Path(path)
    try:
        import onnxruntime as ort
    except ImportError:
        raise CheckpointError("onnxruntime is not installed (pip install onnxruntime)") from None
    if not path.exists():
        raise CheckpointError(f"{path}: no ONNX export of {ck.path} (python -m pide_cli.onnx_export {ck.path})")
    data = read_checkpoint_bytes(path, "ONNX export")   # read once: the bytes checked are the bytes loaded
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - any load failure means an unusable file
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path}: unreadable ONNX export ({msg[:200]})") from None
    meta = sess.get_modelmeta().custom_metadata_map
    check_file_hash(path, meta.get(ONNX_FILE_HASH_KEY), data)
    recorded = meta.get(ONNX_HASH_KEY)
    if recorded != ck.weights_sha256:
        raise CheckpointError(f"{path} was exported from other weights (recorded hash "
                              f"{str(recorded)[:16]}…, checkpoint {ck.weights_sha256[:16]}…); export it again")
    probes = ck.meta.get("probes")
    if not probes:
        raise CheckpointError(f"{ck.path}: no probe outputs recorded; cannot check the ONNX export")
    inp = probe_inputs(ck.n, int(probes["count"]), int(probes["seed"]))
    got = sess.run(None, {INPUT_NAME: inp})[0].astype(float)
    want = np.asarray(probes["U"], dtype=float)
    err = np.abs(got - want).max()
    if not np.isfinite(err) or err > 1e-4 * max(1.0, np.abs(want).max()):
        raise CheckpointError(f"{path}: outputs differ from the checkpoint's recorded probes by {err:.3g} "
                              f"(graph modified or exported from another model)")
    return sess


class OnnxOperatorBackend(OperatorBackend):
    """A learned operator ``(tau, x, u) -> U`` through ONNX Runtime; see the module docstring.

    Parameters
    ----------
    name : str
        Backend name (``"deeponet"``, ``"fno"``, ``"deeponet-noisy"``, ``"fno-noisy"``); picks the
        model kind and the shipped default checkpoint.
    checkpoint : str or Path, optional
        A checkpoint of that model kind; default the shipped one of ``name``.
    n : int, optional
        Grid intervals of the scenario; a checkpoint for another grid is refused.
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    threads : int
        ONNX Runtime intra-op threads (1: latency-bound single steps).
    """

    def __init__(self, name: str, checkpoint=None, n: int | None = None, c=None, f=None, threads: int = 1):
        super().__init__(name, "onnx", checkpoint=checkpoint, n=n, c=c, f=f)
        self._sess = open_onnx(self.checkpoint, threads=threads)
        self._feed = {INPUT_NAME: self._one.array}

    def _run_one(self, inp: np.ndarray) -> np.ndarray:
        return self._sess.run(None, self._feed)[0]         # the feed holds ``inp``, the reused buffer

    def _run_batch(self, inp: np.ndarray) -> np.ndarray:
        return self._sess.run(None, {INPUT_NAME: inp})[0]


def make_factory(name: str):
    """The registry factory of backend ``name``.

    Returns
    -------
    callable
        ``make(checkpoint=None, n=None, c=None, f=None, runtime="onnx", threads=1)``: an
        :class:`OnnxOperatorBackend`, or a torch runtime (``runtime="eager"`` / ``"torchscript"``).
    """

    def make(checkpoint=None, n: int | None = None, c=None, f=None, runtime: str = "onnx", threads: int = 1):
        if runtime == "onnx":
            return OnnxOperatorBackend(name, checkpoint=checkpoint, n=n, c=c, f=f, threads=threads)
        if runtime not in TORCH_RUNTIMES:
            raise ValueError(f"{name}: runtime must be one of onnx, {', '.join(TORCH_RUNTIMES)}; got {runtime!r}")
        module, factory = TORCH_RUNTIMES[runtime].split(":")
        return getattr(importlib.import_module(module), factory)(name, checkpoint=checkpoint, n=n, c=c, f=f)

    make.__doc__ = f"Registry factory of ``{name}`` (see :class:`OnnxOperatorBackend`)."
    return make
