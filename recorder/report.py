"""``pide report RUN.mcap [--plot DIR]``: latency table and histogram, ||x(t)||, U(t) per backend,
deadline misses and events of a recorded run.

Latencies come from the recorded messages themselves:

- round trip (plant's clock): ``State.last_rtt_ns`` of each state (the previous step's
  round trip) and the plant's own HdrHistogram in its end-of-run summary;
- plant -> controller: ``Control.state_recv_mono_ns - Control.state_send_mono_ns``;
- controller compute: ``Control.compute_ns``;
- to the recorder: MCAP ``log_time - publish_time`` per channel.

Monotonic stamps of different processes are comparable on one host (CLOCK_MONOTONIC).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pide.errors import PideError
from pide.paths import output_dir
from recorder.mcapfile import read_run


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide report``."""
    parser.add_argument("mcap", help="recorded run (.mcap)")
    parser.add_argument("--plot", metavar="DIR", help="write latency.png, x_norm.png and U.png into DIR (default: none)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object on stdout")


def _pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max()),
            "mean": float(a.mean())}


def build_report(log) -> dict:
    """Everything the report prints, from a :class:`recorder.mcapfile.RunLog`."""
    states = log.states()
    controls = log.controls()
    summ = log.summaries()
    plant = summ.get("plant")
    rtt = [s.last_rtt_ns / 1e3 for s in states if s.last_rtt_ns > 0]
    p2c = [(c.state_recv_mono_ns - c.state_send_mono_ns) / 1e3 for c in controls
           if c.state_recv_mono_ns and c.state_send_mono_ns]
    compute = [c.compute_ns / 1e3 for c in controls if c.gain_solve_ns == 0]
    to_rec: dict[str, list[float]] = {}
    for r in log.records:
        if r.topic.startswith("/"):  # a derived view (recorder --foxglove): made by the recorder, no sender
            continue
        to_rec.setdefault(r.topic, []).append((r.log_time - r.publish_time) / 1e3)
    rep = {
        "mcap": log.path, "file_complete": log.complete, "states": len(states), "controls": len(controls),
        "latency_us": {
            "round_trip (State.last_rtt_ns)": _pct(rtt),
            "round_trip (plant histogram)": plant.stats.get("rtt_us", {}) if plant else {},
            "plant->controller": _pct(p2c),
            "controller compute": _pct(compute),
            **{f"to recorder {k}": _pct(v) for k, v in sorted(to_rec.items())
               if k.endswith(("/state", "/control")) or "/shadow/" in k},
        },
        "deadline_misses": plant.deadline_misses if plant else None,
        "fallbacks": plant.fallbacks if plant else None,
        "final_x_norm": plant.final_x_norm if plant else None,
        "status": plant.status.value if plant else None,
        "reason": plant.reason if plant else "",
        "events": [{"node": e.node, "level": e.level.value, "kind": e.kind, "seq": e.seq, "text": e.text}
                   for e in log.events()],
        "backends": {},
    }
    for name, cs in [("applied:" + (controls[0].backend if controls else "?"), controls)] + \
            [(f"shadow:{b}", log.controls(b)) for b in log.shadow_backends()]:
        u = np.array([c.u for c in cs])
        rep["backends"][name] = {"count": int(u.size), "U_max_abs": float(np.abs(u).max()) if u.size else None}
    rep["file_error"] = log.error
    rep["bad_samples"] = log.bad
    return rep


def plot(log, outdir: str | Path) -> list[str]:
    """Write latency.png, x_norm.png and U.png; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = output_dir(outdir, "plot directory")
    states = log.states()
    controls = log.controls()
    paths = []
    rtt = np.array([s.last_rtt_ns / 1e3 for s in states if s.last_rtt_ns > 0])
    fig, ax = plt.subplots(figsize=(6, 4))
    if rtt.size:
        ax.hist(rtt, bins=np.logspace(np.log10(max(rtt.min(), 1)), np.log10(rtt.max() + 1), 60))
        ax.set_xscale("log")
        for q in (50, 99):
            ax.axvline(np.percentile(rtt, q), color="k", ls="--", lw=0.8)
            ax.text(np.percentile(rtt, q), ax.get_ylim()[1] * 0.9, f" p{q}", fontsize=8)
    ax.set_xlabel("round trip plant -> controller -> plant [us]")
    ax.set_ylabel("steps")
    ax.set_title(Path(log.path).name, fontsize=9)
    fig.tight_layout()
    paths.append(str(out / "latency.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.array([s.t for s in states])
    xn = np.array([np.sqrt(np.mean(s.x**2)) for s in states])
    ax.semilogy(t, np.maximum(xn, 1e-300))
    ax.set_xlabel("t")
    ax.set_ylabel("RMS of x on the grid")
    ax.set_title("||x(t)||", fontsize=9)
    fig.tight_layout()
    paths.append(str(out / "x_norm.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    if controls:
        ax.plot([c.t for c in controls], [c.u for c in controls], label=f"{controls[0].backend} (applied)")
    for b in log.shadow_backends():
        cs = log.controls(b)
        ax.plot([c.t for c in cs], [c.u for c in cs], "--", label=f"{b} (shadow)")
    ax.set_xlabel("t")
    ax.set_ylabel("U(t)")
    ax.legend()
    fig.tight_layout()
    paths.append(str(out / "U.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def sig(v, digits: int = 4) -> str:
    """A number to ``digits`` significant digits (``-`` for None, ``nan``)."""
    if v is None:
        return "-"
    v = float(v)
    if not np.isfinite(v):
        return str(v)
    return f"{v:.{digits}g}"


def table(headers: list[str], rows: list[list[str]]) -> str:
    """Text table whose columns fit their widest cell (first column left-aligned, the others right)."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(headers), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])


def format_report(rep: dict) -> str:
    """The printed report: header, latency table, outcome, backends, events, skipped samples."""
    out = [f"{rep['mcap']}: {rep['states']} states, {rep['controls']} controls, status {rep['status'] or '-'}"
           + (f" ({rep['reason']})" if rep.get("reason") else "")]
    if not rep["file_complete"]:
        out.append(f"  file incomplete: {rep['file_error']}; the report covers what was readable")
    rows = [[name, str(d["count"]), *(sig(d[k]) for k in ("p50", "p90", "p99", "p99.9", "max"))]
            for name, d in rep["latency_us"].items() if d.get("count")]
    if rows:
        out.append(table(["latency [us]", "count", "p50", "p90", "p99", "p99.9", "max"], rows))
    out.append(f"deadline misses {sig(rep['deadline_misses'])}, fallbacks {sig(rep['fallbacks'])}, "
               f"final ||x|| {sig(rep['final_x_norm'])}")
    brows = [[b, str(d["count"]), sig(d["U_max_abs"])] for b, d in rep["backends"].items() if d["count"]]
    if brows:
        out.append(table(["backend", "values", "max |U|"], brows))
    for e in rep["events"][:30]:
        out.append(f"event {e['node']} {e['level']} {e['kind']} seq {e['seq']}: {e['text']}")
    if len(rep["events"]) > 30:
        out.append(f"... {len(rep['events']) - 30} more events")
    for topic, b in sorted(rep.get("bad_samples", {}).items()):
        reasons = ", ".join(f"{r} x{c}" for r, c in sorted(b["reasons"].items()))
        out.append(f"skipped {b['count']} sample(s) on {topic} that do not decode ({reasons}); first: {b['first']}")
    for p in rep.get("plots", []):
        out.append(f"plot: {p}")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide report``: exit 0 with a report, 2 when the file is unreadable or holds nothing."""
    try:
        log = read_run(args.mcap)
    except (PideError, OSError) as exc:
        print(f"pide report: {exc}", file=sys.stderr)
        return 2
    rep = build_report(log)
    if not log.records:
        why = log.error or "it holds no messages"
        print(f"pide report: {args.mcap}: nothing could be read: {why}", file=sys.stderr)
        return 2
    if args.plot:
        try:
            rep["plots"] = plot(log, args.plot)
        except PideError as exc:
            print(f"pide report: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(rep, sort_keys=True))
    else:
        print(format_report(rep))
    return 0
