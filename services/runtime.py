"""What every pide process reports the same way: its log lines and the versions that shape a run."""

from __future__ import annotations

import logging
import platform
import sys
from importlib import metadata

from services import schema

#: the distributions whose versions a run records (RunMeta.versions, MCAP metadata)
_DISTRIBUTIONS = {"pide": "pide", "numpy": "numpy", "scipy": "scipy", "zenoh": "eclipse-zenoh",
                  "protobuf": "protobuf", "mcap": "mcap", "onnxruntime": "onnxruntime", "torch": "torch"}


def setup_logging(node: str, level: str = "INFO") -> logging.Logger:
    """Logger ``pide.<node>`` writing ``time node level message`` lines to stderr (results go to stdout)."""
    log = logging.getLogger(f"pide.{node}")
    if not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter(f"%(asctime)s {node} %(levelname)s %(message)s"))
        log.addHandler(h)
        log.propagate = False
    log.setLevel(level)
    return log


def versions() -> dict[str, str]:
    """Versions of the pieces that shape a run (installed distributions; absent ones are left out)."""
    out = {"python": platform.python_version(), "schema": str(schema.SCHEMA_VERSION)}
    for name, dist in _DISTRIBUTIONS.items():
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out
