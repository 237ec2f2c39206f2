"""``pide simulate``: the closed loop in one process, with JSON summary, trajectory file and plot."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from controller.backends import available, make_backend
from controller.backstepping import solve_kernel
from controller.options import backend_options
from pide.delay import DelayProfile
from pide.delay_state import OutletHistory
from pide.errors import InputError, PideError
from pide.jsonable import dumps as json_dumps
from pide.norms import divergence_bound, l2_norm
from pide.paths import create_exclusive, output_file
from pide_cli.backend_args import add_guard_arg, add_tau_noise_arg
from pide_cli.error_lines import error_line
from pide_cli.scenario_args import add_scenario_args, scenario_from_args
from pide_cli.warnings import settle_warnings
from plant_sim import make_plant
from plant_sim.closed_loop import simulate

#: most values of x a simulate run keeps in memory, (T / control_period + 1) (n + 1): 400 MB of float64
MAX_TRAJECTORY_VALUES = 50_000_000


def configure(p: argparse.ArgumentParser) -> None:
    """Add the flags of ``pide simulate``."""
    add_scenario_args(p)
    p.add_argument("--backend", default="exact",
                   help=f"controller backend: {', '.join(available())} (default: %(default)s)")
    p.add_argument("--checkpoint", help="checkpoint of a learned backend (default: the shipped one)")
    p.add_argument("--kernel-n", type=int, help="exact backend: grid on which the kernel is solved (default: n)")
    add_guard_arg(p)
    add_tau_noise_arg(p)
    p.add_argument("--json", action="store_true", help="print one JSON object with the summary on stdout")
    p.add_argument("--json-every", type=float, default=0.1,
                   help="spacing of the times listed in --json output (default: %(default)s)")
    p.add_argument("--out", help="write the trajectory to this .npz file (a directory: a named file in it; "
                                 "default: none)")
    p.add_argument("--plot", help="write the paper's Fig. 4 layout (x(s,t), U(t), log ||x||) to this PNG "
                                  "(a directory: a named file in it; default: none)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out or --plot file (default: refuse, one line)")
    p.add_argument("--progress", action="store_true", help="show a progress bar (default: on a terminal for long runs)")


def run(args) -> int:
    """Run ``pide simulate``; returns the exit status."""
    try:
        sc = scenario_from_args(args)
        values = (sc.steps + 1) * (sc.n + 1)
        if values > MAX_TRAJECTORY_VALUES:
            raise InputError(f"the trajectory would hold {values:,} values of x ({values * 8 / 1e9:.1f} GB) in memory; "
                             f"the limit of pide simulate is {MAX_TRAJECTORY_VALUES:,}: shorten --T or use pide up")
        if not args.json_every > 0:
            raise InputError(f"--json-every must be > 0, got {args.json_every}")
        backend = make_backend(args.backend, **backend_options(args.backend, sc, args.checkpoint, args.kernel_n,
                                                               args.guard, tau_noise=args.tau_noise))
        stem = f"{sc.name}-{sc.scheme}-{args.backend}"
        # created (exclusively, their directories made) before the run, so no simulation time is lost on a bad path
        out_path = output_file(args.out, stem + ".npz", "trajectory file") if args.out else None
        plot_path = output_file(args.plot, stem + ".png", "plot") if args.plot else None
        out_file = create_exclusive(out_path, overwrite=args.overwrite, what="trajectory file") if out_path else None
        try:
            plot_file = create_exclusive(plot_path, overwrite=args.overwrite, what="plot") if plot_path else None
        except PideError:
            _discard(out_file, out_path)
            raise
    except (PideError, ValueError, OSError) as exc:
        print(f"pide simulate: {error_line(exc, args)}", file=sys.stderr)
        return 2
    for warning in settle_warnings(sc, args.backend):
        print(f"pide simulate: warning: {warning}", file=sys.stderr)
    # the kernel solve and the backend's first call (gain build for the exact law) are timed on their own
    profile = DelayProfile.from_samples(sc.tau_samples())
    t0 = time.perf_counter()
    solve_kernel(profile, args.kernel_n or sc.n, c=sc.problem.c, f=sc.problem.f)
    kernel_s = time.perf_counter() - t0
    # timed on a twin of the backend (a guarded one keeps the history of the states it was given), on a zero state
    # of the delay state's form
    twin = make_backend(args.backend, **backend_options(args.backend, sc, args.checkpoint, args.kernel_n,
                                                        tau_noise=args.tau_noise))
    obs0 = make_plant(sc).observe()
    zero_delay = (OutletHistory(np.zeros(obs0.history.length), obs0.history.dt) if obs0.history is not None
                  else np.zeros((sc.n + 1, sc.n + 1)))
    t0 = time.perf_counter()
    try:
        twin.control(sc.tau_samples(), np.zeros(sc.n + 1), zero_delay)
    except ValueError as exc:
        _discard(out_file, out_path)
        _discard(plot_file, plot_path)
        print(f"pide simulate: {error_line(exc, args)}", file=sys.stderr)
        return 2
    first_call_s = time.perf_counter() - t0
    show = args.progress or (sys.stderr.isatty() and sc.steps * sc.substeps() > 20000)
    bound = divergence_bound(float(l2_norm(obs0.x)))
    traj = simulate(sc, backend, progress=show, stop_bound=bound)
    xn = traj.x_norm()
    diverged_at = traj.extra.get("diverged_at")
    stride = max(1, int(round(args.json_every / sc.control_period)))
    idx = np.arange(0, traj.t.size, stride)
    if idx[-1] != traj.t.size - 1:
        idx = np.append(idx, traj.t.size - 1)
    summary = {
        "status": "diverged" if diverged_at is not None else "ok",
        "diverged_at": diverged_at,
        "divergence_bound": bound,
        "scenario": sc.name,
        "domain": sc.domain,
        "scheme": sc.scheme,
        "delay_state": sc.delay_state_kind.value,
        "backend": backend.name,
        "n": sc.n,
        "T": sc.T,
        "control_period": sc.control_period,
        "plant_dt": sc.plant_dt(),
        "steps": int(traj.U.size),
        "t": [round(float(v), 12) for v in traj.t[idx]],
        "x_norm": [float(v) for v in xn[idx]],
        "x_norm_final": _finite_or_none(xn[-1]),
        "x_norm_ratio": _finite_or_none(xn[-1] / xn[0]) if xn[0] > 0 else None,
        "U_max_abs": float(np.abs(traj.U).max()) if traj.U.size else 0.0,
        "kernel_solve_s": kernel_s,
        "first_control_s": first_call_s,
        "control_step_us": float(np.median(traj.control_s) * 1e6) if traj.U.size else 0.0,
        "wall_s": traj.wall_s,
    }
    tel = backend.telemetry()
    if tel.steps_by_law:        # a guarded backend: the share of steps on each law and every switch
        summary["steps_by_law"] = dict(tel.steps_by_law)
        summary["guard_events"] = [{"kind": e.kind, "text": e.text, "t": e.value} for e in backend.drain_events()]
    if out_file is not None:
        with out_file:
            np.savez_compressed(out_file, t=traj.t, x=traj.x, U=traj.U, s=sc.grid(), tau=sc.tau_samples(),
                                scenario=json.dumps(sc.to_dict()), backend=backend.name)
    if plot_file is not None:
        from pide_cli.plots import plot_closed_loop  # matplotlib only when a plot is asked for

        with plot_file:
            plot_closed_loop(traj, sc, plot_file,
                             title=f"{sc.name} ({sc.scheme}, n={sc.n}, backend {backend.name})")
    if args.json:
        print(json_dumps(summary))
    else:
        print(f"{sc.name} [{sc.domain}] scheme={sc.scheme} n={sc.n} backend={backend.name}: "
              f"{summary['steps']} steps in {traj.wall_s:.3f} s, kernel {kernel_s * 1e3:.2f} ms, "
              f"first control (gains) {first_call_s * 1e3:.2f} ms, "
              f"U step {summary['control_step_us']:.1f} us (median)")
        for t_int in range(int(sc.T) + 1):
            k = int(round(t_int / sc.control_period))
            if k < xn.size:
                print(f"  t = {t_int:4d}   ||x|| = {xn[k]:.3e}")
        ratio = summary["x_norm_ratio"]
        print(f"  ||x(T)|| / ||x0|| = {ratio:.3e},  max |U| = {summary['U_max_abs']:.3f}" if ratio is not None
              else f"  max |U| = {summary['U_max_abs']:.3f}")
        if "steps_by_law" in summary:
            total = sum(summary["steps_by_law"].values()) or 1
            print("  guard: " + ", ".join(f"{law} {100 * k / total:.1f} % of the steps"
                                          for law, k in summary["steps_by_law"].items())
                  + f", {len(summary['guard_events'])} switch(es)")
            for e in summary["guard_events"][:10]:
                print(f"    [{e['kind']}] {e['text']}")
        if out_path:
            print(f"  trajectory: {out_path}")
        if plot_path:
            print(f"  plot: {plot_path}")
    if diverged_at is not None:
        print(f"pide simulate: the loop diverged: ||x|| left the bound {bound:.3g} (1e3 x max(||x0||, 1)) at t = "
              f"{diverged_at:.6g}; stopped there", file=sys.stderr)
        return 1
    return 0


def _finite_or_none(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _discard(fh, path) -> None:
    """Close and remove an output created for a run that did not happen (it is still empty)."""
    if fh is None:
        return
    fh.close()
    try:
        if path.exists() and path.stat().st_size == 0:
            path.unlink()
    except OSError:
        pass
