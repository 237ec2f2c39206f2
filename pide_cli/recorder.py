"""``pide recorder``: the recorder node's command line (options, their translation into
:class:`~recorder.node.RecorderOptions`, the node's start).

The node itself is :class:`recorder.node.Recorder`; :func:`recorder.node.prepare_recording` checks the options
and creates the output before the session opens.
"""

from __future__ import annotations

import argparse

from pide_cli.node_command import run_node_command
from pide_cli.rt_args import add_rt_args
from pide_cli.session_args import add_session_args
from recorder.node import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_END_GRACE_S,
    DEFAULT_FLUSH_INTERVAL_S,
    DEFAULT_NICE,
    ROLE,
    PreparedRecording,
    RecorderOptions,
    RecorderSettings,
    make_recorder,
    prepare_recording,
)
from services.enums import NodeName

__all__ = ["configure", "options_from_args", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the recorder's options."""
    parser.add_argument("--out", default="runs/",
                        help="output directory (file <run>.mcap, or <run>-2.mcap, ... if that exists) or a .mcap "
                             "path that must not exist (default: %(default)s)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out FILE.mcap (default: refuse)")
    parser.add_argument("--run", default="default", help="run id to record (default: %(default)s)")
    parser.add_argument("--join", action="store_true",
                        help="record the run even if another recorder already does (default: refuse)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="finish the file when the run ends (the plant's end plus the other nodes' summaries, "
                             "or the plant gone) (default: record until stopped)")
    parser.add_argument("--end-grace", type=float, default=DEFAULT_END_GRACE_S,
                        help="seconds to wait after the plant's end for the other nodes' summaries "
                             "(default: %(default)s)")
    parser.add_argument("--flush-interval", type=float, default=DEFAULT_FLUSH_INTERVAL_S,
                        help="close the current chunk at least this often [s]: bounds the loss on SIGKILL "
                             "(default: %(default)s)")
    parser.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE,
                        help="uncompressed chunk size [bytes] (default: %(default)s)")
    parser.add_argument("--max-duration", type=float, default=0.0,
                        help="stop after this many seconds, 0: no limit (default: %(default)s)")
    parser.add_argument("--nice", type=int, default=DEFAULT_NICE,
                        help="lower the recorder's CPU priority by this much (os.nice), so that on a small machine "
                             "the plant-controller loop gets the CPU first; it queues and loses nothing, 0: off "
                             "(default: %(default)s)")
    parser.add_argument("--idle", action="store_true",
                        help="run at Linux's SCHED_IDLE (no privilege needed): only on CPU time the loop leaves, so "
                             "a realtime loop on a small machine is never preempted by the recorder; what waits is "
                             "queued (64 MiB) and what that bound drops is counted as lost (pide up --mode realtime "
                             "sets it; default: off)")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the run live to Foxglove over WebSocket on PORT (8765 when given without a port; "
                             "0: any free port), with derived channels, also written to the MCAP (docs/FOXGLOVE.md; "
                             "default: off)")
    parser.add_argument("--foxglove-host", default="127.0.0.1",
                        help="address the live view binds (default: %(default)s)")
    parser.add_argument("--foxglove-insecure-view", action="store_true",
                        help="with --tls: serve the live view anyway, on loopback only, to clients without a "
                             "certificate (the Foxglove WebSocket takes no token; default: --foxglove with --tls "
                             "is refused)")
    add_session_args(parser)
    add_rt_args(parser)


def options_from_args(args: argparse.Namespace) -> RecorderOptions:
    """The recorder's options from its parsed ones (checked by :func:`recorder.node.prepare_recording`)."""
    return RecorderOptions(run=args.run, out=args.out, overwrite=args.overwrite, join=args.join,
                           chunk_size=args.chunk_size, nice=args.nice, idle=args.idle, foxglove_port=args.foxglove,
                           foxglove_host=args.foxglove_host, foxglove_insecure_view=args.foxglove_insecure_view,
                           secure=bool(args.tls),
                           settings=RecorderSettings(args.exit_on_end, args.end_grace, args.flush_interval,
                                                     args.max_duration))


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide recorder``."""
    opts = options_from_args(args)
    prepared: list[PreparedRecording] = []

    def prepare(_args: argparse.Namespace) -> PreparedRecording:
        recording = prepare_recording(opts)
        prepared.append(recording)
        return recording

    code = run_node_command(NodeName.RECORDER, args, prepare,
                            lambda session, _args, recording, bus: make_recorder(session, opts, recording, bus),
                            role=ROLE)
    if code == 2 and prepared:
        prepared[0].discard()    # the session did not open: leave no empty file behind
    return code
