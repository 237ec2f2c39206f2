"""The ``pide`` console script.

Each sub-command's command line lives in its own module of this package (the core packages hold no
argparse); this file only maps names to modules so that ``pide simulate`` never pays for importing
torch or zenoh.
A command module provides ``configure(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import math
import os
import sys
import typing

from pide.errors import PideError
from pide_cli.error_lines import error_line, input_options
from pide_cli.local import THREAD_VARS

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("pide_cli.simulate", "run the closed loop in one process (no middleware)"),
    "plant": ("pide_cli.plant", "plant simulator node: publishes x and u on Zenoh"),
    "controller": ("pide_cli.controller", "controller node: answers each state with U(t)"),
    "recorder": ("pide_cli.recorder", "recorder node: logs every pide/** message to MCAP"),
    "fleet": ("pide_cli.fleet", "N plants in one process, each its own realtime run, for one controller --runs"),
    "router": ("pide_cli.router", "a Zenoh router (for a mesh of routers between hosts)"),
    "up": ("pide_cli.up", "start plant, controller and recorder locally and summarise the run"),
    "replay": ("pide_cli.replay", "replay an MCAP run onto the bus or offline through a backend"),
    "report": ("pide_cli.report", "latency, state and control report of an MCAP run"),
    "bench": ("pide_cli.bench", "latency benchmarks"),
    "certs": ("pide_cli.certs", "make a CA and per-role certificates for secure mode (--tls DIR)"),
    "dataset": ("pide_cli.dataset", "generate closed-loop training data under the exact law"),
    "train": ("pide_cli.train", "train a learned backend"),
    "evaluate": ("pide_cli.evaluate", "accuracy and closed-loop evaluation of a learned backend"),
}


#: commands bound by latency, not throughput: each step is one small matrix-vector product,
#: where BLAS worker threads only add wake-up time (measured: controller compute p90 7 ms
#: instead of 54 us at n = 100 on 2 cores). Training keeps its thread pools.
SINGLE_THREADED = {"simulate", "plant", "controller", "recorder", "up", "replay", "report", "bench", "fleet",
                   "router"}


def limit_math_threads(command: str | None) -> None:
    """Pin BLAS/OpenMP pools to one thread for latency-bound commands (``PIDE_KEEP_THREADS=1`` opts out).

    Effective only before numpy is first imported, which is why it runs before the command module loads.
    """
    if command in SINGLE_THREADED and os.environ.get("PIDE_KEEP_THREADS") != "1":
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")


class OneLineParser(argparse.ArgumentParser):
    """A parser whose mistakes are one line, said first, then a one-line hint where the usage is (exit status 2)."""

    def error(self, message: str) -> typing.NoReturn:
        """Print ``<prog>: error: <message>`` and the hint on stderr, exit 2 (argparse prints the usage first)."""
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n  (usage: {self.prog} --help)\n")


class CommandParser(OneLineParser):
    """The top-level parser; ``command_parser`` is the configured sub-command's parser (None if none is)."""

    command_parser: argparse.ArgumentParser | None = None


def build_parser(argv: list[str]) -> CommandParser:
    """Return the top-level parser, configuring only the sub-command named in ``argv``.

    The configured sub-command's parser is ``parser.command_parser`` (None if ``argv`` names none).
    """
    parser = CommandParser(prog="pide", description="Run, compare and benchmark backstepping and "
                                     "neural-operator controllers of the delayed PIDE.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    wanted = next((a for a in argv if not a.startswith("-")), None)
    parser.command_parser = None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            mod = importlib.import_module(module)
            mod.configure(p)
            p.set_defaults(_run=mod.run)
            parser.command_parser = p
    return parser


def _options_of(parser: argparse.ArgumentParser) -> list[str]:
    """Every option string of ``parser`` and its sub-parsers' chosen one."""
    return [o for a in parser._actions for o in a.option_strings]


def _parse(parser: CommandParser, argv: list[str]) -> argparse.Namespace:
    """Parse ``argv``; an unknown option is reported by the sub-command's own parser (its usage, a suggestion)."""
    wanted = next((a for a in argv if not a.startswith("-")), None)
    if wanted is not None and parser.command_parser is None:
        close = difflib.get_close_matches(wanted, COMMANDS, n=1)
        parser.error(f"unknown command {wanted!r}" + (f"; did you mean {close[0]!r}?" if close else "")
                     + f" (commands: {', '.join(COMMANDS)})")
    args, extra = parser.parse_known_args(argv)
    if extra:
        target = parser.command_parser or parser
        known = _options_of(target)
        hints = []
        for e in extra:
            if e.startswith("-"):
                close = difflib.get_close_matches(e.split("=", 1)[0], known, n=1)
                if close:
                    hints.append(f"{e} -> {close[0]}?")
        target.error(f"unrecognized arguments: {' '.join(extra)}" + (f" (did you mean: {', '.join(hints)})"
                                                                    if hints else ""))
    return args


#: seconds, see :func:`main` (env ``PIDE_SWITCH_INTERVAL`` overrides)
SWITCH_INTERVAL_S = 0.0005


def _switch_interval() -> float:
    raw = os.environ.get("PIDE_SWITCH_INTERVAL", "")
    try:
        v = float(raw) if raw else SWITCH_INTERVAL_S
    except ValueError:
        v = -1.0
    if not (v > 0 and math.isfinite(v)):
        print(f"pide: PIDE_SWITCH_INTERVAL={raw!r} is not a positive number of seconds; using {SWITCH_INTERVAL_S}",
              file=sys.stderr)
        v = SWITCH_INTERVAL_S
    return v


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``pide`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    limit_math_threads(next((a for a in argv if not a.startswith("-")), None))
    # the nodes hand work between Zenoh's delivery threads and their own: a thread waiting for the GIL gets
    # it after at most this interval (Python's default 5 ms doubled a fleet's round trip; measured in the README)
    sys.setswitchinterval(_switch_interval())
    parser = build_parser(argv)
    args = _parse(parser, argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`
        return 0
    except ModuleNotFoundError as exc:
        # an optional dependency that is not installed: name the extra that brings it
        if os.environ.get("PIDE_DEBUG") == "1":
            raise
        print(f"pide {args.command}: {missing_module_line(exc.name or str(exc))}", file=sys.stderr)
        return 2
    except (PideError, ValueError, OSError) as exc:
        # bad input (missing file, invalid scenario, checkpoint or option): the message names it
        if os.environ.get("PIDE_DEBUG") == "1":
            raise
        print(f"pide {args.command}: {_one_line(exc, args)}", file=sys.stderr)
        return 2
    except (RecursionError, MemoryError) as exc:
        # an input nested or sized past what the process can hold; every known one is refused earlier by name,
        # so this is a bug to report with the input that caused it, but the user still gets one line
        if os.environ.get("PIDE_DEBUG") == "1":
            raise
        what = "nested too deep" if isinstance(exc, RecursionError) else "too large for this machine's memory"
        inputs = input_options(args)
        print(f"pide {args.command}: an input is {what} ({type(exc).__name__}"
              + (f"; inputs: {', '.join(inputs)}" if inputs else "") + "); stopped. This is a bug of pide: please "
              "report it with the input (PIDE_DEBUG=1 shows where)", file=sys.stderr)
        return 2


#: optional dependency (top-level module) -> the extra of pyproject.toml that installs it
EXTRAS = {"torch": "train", "foxglove": "foxglove", "gymnasium": "gym", "stable_baselines3": "rl", "onnx": "export"}


def missing_module_line(module: str) -> str:
    """One line naming a missing optional module and the ``pip install`` that brings it."""
    top = module.split(".", 1)[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return f"the Python module {top!r} is not installed (pip install -e . installs what pide needs)"
    line = f"this command needs {top}, which is not installed: pip install -e \".[{extra}]\""
    if top == "torch":   # a version pin does not choose the build: without a local CPU wheel pip takes CUDA's
        line += (" (a version pin does not choose the CPU build; for it: pip install --index-url "
                 "https://download.pytorch.org/whl/cpu torch==2.13.0 first)")
    return line


def _one_line(exc: BaseException, args: argparse.Namespace | None = None) -> str:
    """The message of an exception on one line (an OSError as "<path>: <what>"; text that is not UTF-8 names
    the input options, :func:`pide_cli.error_lines.error_line`)."""
    if isinstance(exc, FileNotFoundError) and exc.filename:
        return f"{exc.filename}: no such file"
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror.lower()}" if exc.filename else exc.strerror
    return error_line(exc, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
