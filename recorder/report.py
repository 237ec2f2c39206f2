"""``pide report RUN.mcap [--plot DIR]``: latency table and histogram, ||x(t)||, U(t) per backend,
deadline misses and events of a recorded run.

Latencies come from the recorded messages themselves:

- round trip (plant's clock): ``State.last_rtt_ns`` of each state (the previous step's
  round trip) and the plant's own HdrHistogram in its end-of-run summary;
- plant -> controller: ``Control.state_recv_mono_ns - Control.state_send_mono_ns``;
- controller compute: ``Control.compute_ns``;
- to the recorder: MCAP ``log_time - publish_time`` per channel.

Monotonic stamps of different processes are comparable on one host (CLOCK_MONOTONIC).

What it promises about its output: ``--json`` is strict JSON (a non-finite number is ``null``;
``allow_nan=False`` proves it); the plots ``<run>.latency.png``, ``<run>.x_norm.png`` and
``<run>.U.png`` carry the run id in their names and titles, are created exclusively (an existing
one is refused, unless ``--overwrite``), and survive any finite value: what matplotlib cannot
draw (beyond ±:data:`PLOT_LIMIT`) is clipped, and the figure and stderr say how many values.
With a shadow backend recorded, ``U.png`` has a second panel: applied − shadow U per state.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from pide.errors import InputError, PideError
from pide.norms import l2_norm
from pide.paths import create_exclusive, output_dir
from recorder.compare import control_difference
from recorder.mcapfile import read_run
from services import keys
from services.enums import NodeName

#: values plotted are clipped to [-PLOT_LIMIT, PLOT_LIMIT] (and log axes to [1/PLOT_LIMIT, PLOT_LIMIT]): matplotlib's
#: autoscaling and tick placement overflow on spans near the float64 maximum (1.8e308)
PLOT_LIMIT = 1e300
#: the plots ``pide report --plot`` writes, in order: name -> what it shows
PLOTS = {"latency": "round trip histogram", "x_norm": "||x(t)||", "U": "U(t) per backend, applied - shadow"}


def finite_or_none(obj):
    """``obj`` with every non-finite float (also in nested dicts, lists and tuples) replaced by None.

    The report's numbers come from messages other processes wrote; JSON has no NaN or infinity.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def _pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"count": 0}
    with np.errstate(over="ignore", invalid="ignore"):
        return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
                "p99": float(np.percentile(a, 99)), "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max()),
                "mean": float(np.mean(a))}


def norm_of(x: np.ndarray) -> float:
    """The L2 norm on [0, 1] of grid samples without overflow for finite values near 1e308 (may be inf past it)."""
    x = np.asarray(x, dtype=float)
    scale = float(np.max(np.abs(x))) if x.size else 0.0
    if not math.isfinite(scale) or scale == 0.0:
        return scale
    with np.errstate(over="ignore"):
        return float(scale * l2_norm(x / scale))


def _kind(key: str) -> str | None:
    """The kind of a pide key (:func:`services.keys.parse`), None for a topic that is not one."""
    try:
        return keys.parse(key)[1]
    except ValueError:
        return None


def run_id(log) -> str:
    """The run id of a recording (its RunMeta, else the ``pide.run`` metadata, else the file name)."""
    meta = log.meta()
    if meta is not None:
        return meta.run_id
    return log.metadata.get("pide.run", {}).get("run_id") or Path(log.path).stem


def applied_minus_shadow(controls, shadow) -> tuple[np.ndarray, np.ndarray]:
    """``(t, U_applied - U_shadow)`` for every seq both answered, in seq order (shape (k,) each)."""
    applied = {c.seq: c for c in controls}
    pairs = [(applied[s.seq].t, applied[s.seq].u - s.u) for s in shadow if s.seq in applied]
    if not pairs:
        return np.zeros(0), np.zeros(0)
    t, d = np.array(pairs, dtype=float).T
    return t, d


def build_report(log) -> dict:
    """Everything the report prints, from a :class:`recorder.mcapfile.RunLog` (non-finite numbers are None)."""
    states = log.states()
    controls = log.controls()
    summ = log.summaries()
    plant = summ.get(NodeName.PLANT)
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
        "mcap": log.path, "run": run_id(log), "file_complete": log.complete, "states": len(states),
        "controls": len(controls),
        "latency_us": {
            "round_trip (State.last_rtt_ns)": _pct(rtt),
            "round_trip (plant histogram)": plant.stats.get("rtt_us", {}) if plant else {},
            "plant->controller": _pct(p2c),
            "controller compute": _pct(compute),
            **{f"to recorder {k}": _pct(v) for k, v in sorted(to_rec.items())
               if _kind(k) in ("state", "control", "shadow")},
        },
        "deadline_misses": plant.deadline_misses if plant else None,
        "fallbacks": plant.fallbacks if plant else None,
        "final_x_norm": plant.final_x_norm if plant else None,
        "status": plant.status.value if plant else None,
        "reason": plant.reason if plant else "",
        "events": [{"node": e.node, "level": e.level.value, "kind": e.kind, "seq": e.seq, "text": e.text}
                   for e in log.events()],
        "backends": {},
        "applied_minus_shadow": {},
    }
    for name, cs in [("applied:" + (controls[0].backend if controls else "?"), controls)] + \
            [(f"shadow:{b}", log.controls(b)) for b in log.shadow_backends()]:
        u = np.array([c.u for c in cs], dtype=float)
        fin = u[np.isfinite(u)]
        rep["backends"][name] = {"count": int(u.size), "non_finite": int(u.size - fin.size),
                                 "U_max_abs": float(np.abs(fin).max()) if fin.size else None}
    applied = {c.seq: c.u for c in controls}
    for b in log.shadow_backends():
        diff = control_difference(applied, {c.seq: c.u for c in log.controls(b)})
        rep["applied_minus_shadow"][b] = {"count": diff["compared"], "max_abs": diff["max_abs_diff"],
                                          "rms": diff["rms_diff"]}
    rep["file_error"] = log.error
    rep["damaged_chunks"] = [{"index": c.index, "offset": c.offset, "messages": c.messages, "error": c.error}
                             for c in log.damaged_chunks]
    rep["chunks"] = log.chunks
    rep["bad_samples"] = log.bad
    return finite_or_none(rep)


class _Clip:
    """Values made drawable for one figure, counting what was clipped or left out."""

    def __init__(self):
        self.clipped = 0
        self.skipped = 0

    def linear(self, v) -> np.ndarray:
        """Finite values clipped to ±PLOT_LIMIT; non-finite ones as NaN (not drawn)."""
        a = np.asarray(v, dtype=float)
        fin = np.isfinite(a)
        self.skipped += int(a.size - fin.sum())
        self.clipped += int((np.abs(a[fin]) > PLOT_LIMIT).sum())
        return np.where(fin, np.clip(a, -PLOT_LIMIT, PLOT_LIMIT), np.nan)

    def positive(self, v) -> np.ndarray:
        """For a log axis: finite values clipped to [1/PLOT_LIMIT, PLOT_LIMIT] (0 shows at the bottom)."""
        a = np.asarray(v, dtype=float)
        fin = np.isfinite(a)
        self.skipped += int(a.size - fin.sum())
        self.clipped += int((a[fin] > PLOT_LIMIT).sum())
        return np.where(fin, np.clip(a, 1.0 / PLOT_LIMIT, PLOT_LIMIT), np.nan)

    def note(self) -> str:
        parts = []
        if self.clipped:
            parts.append(f"{self.clipped} value(s) beyond ±{PLOT_LIMIT:.0e} clipped")
        if self.skipped:
            parts.append(f"{self.skipped} non-finite value(s) not drawn")
        return "; ".join(parts)


def plot_paths(log, outdir: str | Path) -> dict[str, Path]:
    """plot name -> ``DIR/<run>.<name>.png`` (a ``/`` in the run id becomes ``.``); DIR is created."""
    out = output_dir(outdir, "plot directory")
    stem = keys.file_stem(run_id(log))
    return {name: out / f"{stem}.{name}.png" for name in PLOTS}


def _latency(ax, clip: _Clip, states, run: str) -> None:
    rtt = clip.positive([s.last_rtt_ns / 1e3 for s in states if s.last_rtt_ns > 0])
    rtt = rtt[np.isfinite(rtt)]
    if rtt.size:
        lo, hi = max(float(rtt.min()), 1.0), float(rtt.max()) + 1.0
        ax.hist(rtt, bins=np.logspace(np.log10(lo), np.log10(max(hi, lo * 1.01)), 60))
        ax.set_xscale("log")
        for q in (50, 99):
            ax.axvline(np.percentile(rtt, q), color="k", ls="--", lw=0.8)
            ax.text(np.percentile(rtt, q), ax.get_ylim()[1] * 0.9, f" p{q}", fontsize=8)
    ax.set_xlabel("round trip plant -> controller -> plant [us]")
    ax.set_ylabel("steps")
    ax.set_title(f"{run}: round trip", fontsize=9)


def _x_norm(ax, clip: _Clip, states, run: str) -> None:
    t = clip.linear([s.t for s in states])
    xn = clip.positive([norm_of(s.x) for s in states])
    ax.semilogy(t, xn)
    ax.set_xlabel("t")
    ax.set_ylabel("||x(t)|| (L2 on [0, 1])")
    ax.set_title(f"{run}: ||x(t)||", fontsize=9)


def _controls(axes, clip: _Clip, log, controls, run: str) -> None:
    ax = axes[0]
    if controls:
        ax.plot(clip.linear([c.t for c in controls]), clip.linear([c.u for c in controls]),
                label=f"{controls[0].backend} (applied)")
    for b in log.shadow_backends():
        cs = log.controls(b)
        ax.plot(clip.linear([c.t for c in cs]), clip.linear([c.u for c in cs]), "--", label=f"{b} (shadow)")
    ax.set_ylabel("U(t)")
    ax.set_title(f"{run}: U(t)", fontsize=9)
    if ax.lines:
        ax.legend(fontsize=8)
    if len(axes) > 1:
        for b in log.shadow_backends():
            t, d = applied_minus_shadow(controls, log.controls(b))
            axes[1].plot(clip.linear(t), clip.linear(d), label=f"applied - {b}")
        axes[1].axhline(0.0, color="k", lw=0.5)
        axes[1].set_ylabel("U applied - U shadow")
        if axes[1].lines:
            axes[1].legend(fontsize=8)
    axes[-1].set_xlabel("t")


def plot(log, outdir: str | Path, *, overwrite: bool = False, notes: list[str] | None = None) -> list[str]:
    """Write the :data:`PLOTS` of a run as ``DIR/<run>.<name>.png``; return their paths.

    Parameters
    ----------
    log : RunLog
    outdir : str or Path
    overwrite : bool
        Replace this run's plots if they exist (by default an existing one is refused before any is written).
    notes : list of str, optional
        Gets one line per plot whose values were clipped or left out, or that could not be drawn.

    Raises
    ------
    pide.errors.InputError
        A plot of this run exists (without ``overwrite``), or DIR cannot be used.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = plot_paths(log, outdir)
    if not overwrite:
        taken = [p for p in paths.values() if p.exists()]
        if taken:
            raise InputError(f"{taken[0]}: a plot of this run exists; nothing written (use --overwrite to replace "
                            f"{'it' if len(taken) == 1 else 'them'})")
    notes = notes if notes is not None else []
    run = run_id(log)
    states, controls = log.states(), log.controls()
    shadows = bool(log.shadow_backends())
    written = []
    for name, path in paths.items():
        clip = _Clip()
        rows = 2 if name == "U" and shadows else 1
        fig, grid = plt.subplots(rows, 1, figsize=(6, 4 if rows == 1 else 6), sharex=True, squeeze=False)
        axes = list(grid[:, 0])
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)
                if name == "latency":
                    _latency(axes[0], clip, states, run)
                elif name == "x_norm":
                    _x_norm(axes[0], clip, states, run)
                else:
                    _controls(axes, clip, log, controls, run)
                if clip.note():
                    fig.text(0.01, 0.005, clip.note(), fontsize=7, color="firebrick", va="bottom")
                fig.tight_layout()
                with create_exclusive(path, overwrite=overwrite, what="plot") as f:
                    try:
                        fig.savefig(f, format="png", dpi=110)
                    except Exception:
                        f.close()
                        path.unlink(missing_ok=True)   # no half-written plot
                        raise
        except PideError:
            raise
        except Exception as exc:  # noqa: BLE001 - a figure matplotlib cannot draw: the others still are
            notes.append(f"plot {path.name} not written: matplotlib could not draw it "
                         f"({type(exc).__name__}: {str(exc)[:120]})")
            continue
        finally:
            plt.close(fig)
        if clip.note():
            notes.append(f"plot {path.name}: {clip.note()}")
        written.append(str(path))
    return written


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
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    return "\n".join([line(headers), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])


def format_report(rep: dict) -> str:
    """The printed report: header, latency table, outcome, backends, events, skipped samples."""
    out = [f"{rep['mcap']}: run {rep.get('run', '-')}, {rep['states']} states, {rep['controls']} controls, "
           f"status {rep['status'] or '-'}" + (f" ({rep['reason']})" if rep.get("reason") else "")]
    if not rep["file_complete"]:
        out.append(f"  file incomplete: {rep['file_error']}; the report covers what was readable")
    rows = [[name, str(d["count"]), *(sig(d.get(k)) for k in ("p50", "p90", "p99", "p99.9", "max"))]
            for name, d in rep["latency_us"].items() if isinstance(d, dict) and d.get("count")]
    if rows:
        out.append(table(["latency [us]", "count", "p50", "p90", "p99", "p99.9", "max"], rows))
    out.append(f"deadline misses {sig(rep['deadline_misses'])}, fallbacks {sig(rep['fallbacks'])}, "
               f"final ||x|| {sig(rep['final_x_norm'])}")
    brows = [[b, str(d["count"]), sig(d["U_max_abs"])] for b, d in rep["backends"].items() if d["count"]]
    if brows:
        out.append(table(["backend", "values", "max |U|"], brows))
    drows = [[f"applied - {b}", str(d["count"]), sig(d["max_abs"]), sig(d["rms"])]
             for b, d in rep.get("applied_minus_shadow", {}).items() if d["count"]]
    if drows:
        out.append(table(["difference", "seqs", "max |dU|", "rms dU"], drows))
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


def print_report(mcap: str, *, plot_dir: str | None = None, overwrite: bool = False, as_json: bool = False) -> int:
    """``pide report``: print the report of a recording (and write its plots into ``plot_dir``).

    Parameters
    ----------
    mcap : str
        The recorded run.
    plot_dir : str, optional
        Directory for the plots :data:`PLOTS` (default: none).
    overwrite : bool
        Replace plots of this run already in ``plot_dir``.
    as_json : bool
        Print the report as one JSON object instead of the text.

    Returns
    -------
    int
        The exit status: 0 with a report, 2 when the file is unreadable or holds nothing.
    """
    try:
        log = read_run(mcap)
    except (PideError, OSError) as exc:
        print(f"pide report: {exc}", file=sys.stderr)
        return 2
    rep = build_report(log)
    if not log.records:
        why = log.error or "it holds no messages"
        print(f"pide report: {mcap}: nothing could be read: {why}", file=sys.stderr)
        return 2
    if plot_dir:
        notes: list[str] = []
        try:
            rep["plots"] = plot(log, plot_dir, overwrite=overwrite, notes=notes)
        except PideError as exc:
            print(f"pide report: {exc}", file=sys.stderr)
            return 2
        rep["plot_notes"] = notes
        for line in notes:
            print(f"pide report: {line}", file=sys.stderr)
    if as_json:
        print(json.dumps(rep, sort_keys=True, allow_nan=False))
    else:
        print(format_report(rep))
    return 0
