"""Export a DeepONet checkpoint to ONNX, for the ``deeponet`` backend's ONNX Runtime path.

    python -m controller.onnx_export controller/checkpoints/deeponet.pt     # writes deeponet.onnx beside it

The exported graph is the checkpoint's folded network (:meth:`controller.nets.DeepONet.folded`,
input ``inp`` of shape (1, 3, n+1, n+1) float32, output ``U`` of shape (1,)). The sha256 of the
checkpoint file is stored in the ONNX metadata (``pide_checkpoint_sha256``), so the backend uses
the ONNX file only with the checkpoint it was made from. Needs the ``onnx`` package (extra
``export``); running the result needs only ``onnxruntime``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import sys
import warnings
from pathlib import Path

METADATA_KEY = "pide_checkpoint_sha256"


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def onnx_path_for(checkpoint) -> Path:
    """Where the ONNX export of ``checkpoint`` lives: same folder and stem, suffix ``.onnx``."""
    return Path(checkpoint).with_suffix(".onnx")


def export(checkpoint, out=None) -> Path:
    """Export the folded DeepONet of ``checkpoint`` to ``out`` (default :func:`onnx_path_for`); return the path."""
    import onnx
    import torch

    from controller.learned import build_from_checkpoint, load_checkpoint

    ck = load_checkpoint(checkpoint, "deeponet")
    net = build_from_checkpoint(ck)
    model = net.folded().eval()
    n1 = net.n + 1
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros((1, 3, n1, n1)),), buf, input_names=["inp"], output_names=["U"],
                          dynamo=False, opset_version=17)
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, file_sha256(checkpoint)
    out = Path(out) if out is not None else onnx_path_for(checkpoint)
    onnx.save(proto, str(out))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="a deeponet checkpoint (.pt)")
    ap.add_argument("--out", help="output .onnx (default: beside the checkpoint)")
    args = ap.parse_args(argv)
    try:
        path = export(args.checkpoint, args.out)
    except ImportError as exc:
        print(f"onnx_export: {exc}; install the extra: pip install -e '.[export]'", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
