"""``python -m pide_cli.onnx_export CHECKPOINT [--out FILE] [--overwrite]``: the command line of
:func:`controller.onnx_export.export` (a ``deeponet`` or ``fno`` checkpoint to ONNX)."""

from __future__ import annotations

import argparse
import sys

from controller import onnx_export

__all__ = ["main"]


def main(argv=None) -> int:
    """``python -m pide_cli.onnx_export CHECKPOINT [--out FILE]``; exit status 0, or 2 with one line on stderr."""
    ap = argparse.ArgumentParser(description=(onnx_export.__doc__ or "").splitlines()[0])
    ap.add_argument("checkpoint", help="a deeponet or fno checkpoint (.safetensors)")
    ap.add_argument("--out", help="output .onnx (default: beside the checkpoint)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing output (default: refuse it)")
    args = ap.parse_args(argv)
    try:
        path = onnx_export.export(args.checkpoint, args.out, overwrite=args.overwrite)
    except ImportError as exc:
        print(f"onnx_export: {exc}; install the extras: pip install -e '.[train,export]'", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"onnx_export: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
