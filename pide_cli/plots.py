"""Figures (matplotlib, Agg backend): the paper's Fig. 4 layout for a closed-loop run."""

from __future__ import annotations

import numpy as np


def plot_closed_loop(traj, scenario, out, title: str | None = None) -> None:
    """Write x(s,t) as a heat map, U(t) and log10 ||x(t)|| to a PNG.

    Parameters
    ----------
    traj : Trajectory
        From :func:`plant_sim.closed_loop.simulate`.
    scenario : Scenario
    out : binary file object
        The PNG file, open for writing (created exclusively by the caller).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = scenario.grid()
    fig = plt.figure(figsize=(11, 7.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, height_ratios=[1.25, 1])
    ax = fig.add_subplot(gs[0, :])
    finite = np.isfinite(traj.x)
    lim = float(np.percentile(np.abs(traj.x[finite]), 99.5)) if finite.any() else 1.0
    lim = min(lim, 1e300) or 1.0
    mesh = ax.pcolormesh(traj.t, s, traj.x.T, shading="auto", cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(mesh, ax=ax, label="x(s, t)")
    ax.set_xlabel("t")
    ax.set_ylabel("s")
    ax.set_title(title or scenario.name)
    ax1 = fig.add_subplot(gs[1, 0])
    ax1.step(traj.t[:-1], traj.U, where="post", lw=1.0)
    ax1.set_xlabel("t")
    ax1.set_ylabel("U(t)")
    ax1.grid(alpha=0.3)
    ax2 = fig.add_subplot(gs[1, 1])
    xn = traj.x_norm()
    ax2.semilogy(traj.t, np.clip(xn, 1e-300, 1e300), lw=1.2)
    ax2.set_xlabel("t")
    ax2.set_ylabel("||x(t)||  (L2 on [0,1])")
    ax2.grid(alpha=0.3, which="both")
    fig.savefig(out, format="png", dpi=110)
    plt.close(fig)
