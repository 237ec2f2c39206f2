"""The one line a command prints for a bad input: the message on one line, and for a text that is not UTF-8 the
input options it may have come from."""

from __future__ import annotations

import argparse

__all__ = ["INPUT_OPTIONS", "input_options", "error_line"]


#: the options that name an input file or text (the line of an error that cannot name its file itself names them)
INPUT_OPTIONS = ("scenario", "mcap", "data", "checkpoint", "shadow_checkpoint", "zenoh_config", "tls_acl")


def input_options(args: argparse.Namespace) -> list[str]:
    """``--opt value`` of each input option given in ``args`` (parsed options; :data:`INPUT_OPTIONS`)."""
    return [f"--{k.replace('_', '-')} {v}" for k, v in sorted(vars(args).items())
            if k in INPUT_OPTIONS and v not in (None, "")]


def error_line(exc: BaseException, args: argparse.Namespace | None = None) -> str:
    """The one line of a bad-input error; a text that is not UTF-8 names the input it came from."""
    if isinstance(exc, UnicodeDecodeError):
        inputs = input_options(args) if args is not None else []
        where = " or ".join(inputs) if inputs else "an input"
        return (f"{where}: not UTF-8 text ({exc.encoding} cannot decode byte 0x{exc.object[exc.start]:02x} "
                f"at position {exc.start}: {exc.reason})")
    return " ".join(str(exc).split()) or type(exc).__name__
