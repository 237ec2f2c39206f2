"""Export a ``deeponet`` or ``fno`` checkpoint to ONNX, for the backends' ONNX Runtime path.

    python -m pide_cli.onnx_export controller/checkpoints/deeponet.safetensors   # writes deeponet.onnx beside it

The graph is the checkpoint's network — the DeepONet in its folded form
(:meth:`controller.nets.DeepONet.folded`), the FNO as it is — with input ``inp`` of shape
(B, 3, n+1, n+1) float32 (dynamic B; the layout of :mod:`controller.input_layout`) and output ``U``
of shape (B,). The checkpoint's verified
weights sha256 is stored in the ONNX metadata (``pide_checkpoint_weights_sha256``), so a backend
uses the export only with the checkpoint it was made from, and the file ends with one more metadata
entry (``pide_onnx_sha256``) holding the sha256 of every byte before it, so any altered byte of the
export is refused; the backend also checks the graph against the checkpoint's recorded probe outputs.
Needs torch and the ``onnx`` package (extras ``train`` and ``export``); running the result needs only
``onnxruntime``.
"""

from __future__ import annotations

import io
import sys
import warnings
from pathlib import Path

from controller.backends.onnx_operator import ONNX_HASH_KEY, file_hash_trailer, onnx_path_for
from controller.input_layout import INPUT_NAME, OUTPUT_NAME, input_shape
from pide.errors import InputError
from pide.paths import create_exclusive

__all__ = ["export"]


def export(checkpoint, out=None, overwrite: bool = False) -> Path:
    """Export the network of a ``deeponet`` / ``fno`` checkpoint to ONNX.

    Parameters
    ----------
    checkpoint : str or Path
        The ``.safetensors`` checkpoint (verified on load).
    out : str or Path, optional
        The ``.onnx`` file to write; default :func:`controller.backends.onnx_operator.onnx_path_for`.
    overwrite : bool
        Replace an existing file (otherwise it is refused before anything is computed).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    controller.learned.CheckpointError
        An unusable checkpoint, or a model kind without an ONNX export (the gain operator).
    pide.errors.InputError
        The output exists (without ``overwrite``), or cannot be created.
    """
    from controller.learned import CheckpointError, load_checkpoint

    ck = load_checkpoint(checkpoint)
    out = Path(out) if out is not None else onnx_path_for(ck.path)
    if out.exists() and not overwrite:
        raise InputError(f"{out}: the ONNX export exists; not replaced (choose another --out, or --overwrite to "
                         "replace it)")
    import numpy as np
    import onnx
    import torch

    from controller.nets import build_model

    if ck.kind not in ("deeponet", "fno"):
        raise CheckpointError(f"{ck.path}: a {ck.kind!r} model has no ONNX export (it runs in NumPy)")
    net = build_model(ck.kind, ck.meta["model_args"])
    want = net.state_dict()
    net.load_state_dict({k: torch.from_numpy(np.array(ck.tensors[k])).reshape(want[k].shape) for k in want})
    net.eval()
    model = net.folded().eval() if ck.kind == "deeponet" else net
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(input_shape(ck.n, 2)),), buf, input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
                          dynamo=False, opset_version=17)
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key, entry.value = ONNX_HASH_KEY, ck.weights_sha256
    body = proto.SerializeToString()
    # the last field of the file: the sha256 of every byte before it (a repeated field may come last)
    with create_exclusive(out, overwrite=overwrite, what="ONNX export") as fh:
        fh.write(body + file_hash_trailer(body))
    return out


if __name__ == "__main__":   # the command line is pide_cli's (the core parses none); older hints name this module
    print("onnx_export: run python -m pide_cli.onnx_export CHECKPOINT [--out FILE] [--overwrite]", file=sys.stderr)
    sys.exit(2)
