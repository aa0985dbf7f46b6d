"""Figures in the layout of the paper's Fig. 4: V contours, phase portrait, V(x(t)) and ||x(t)||."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["fig4"]


def fig4(system, vnet, ctrl, traj, critical, equilibria, out_dir, exclude_radius: float = 0.1,
         name: str = "fig4.png", title: str | None = None, certified_level: float | None = None) -> list[Path]:
    """Write the Fig. 4 panels for a run; returns the written paths.

    (1) contours of V with its critical points (x) and spurious equilibria (o) marked;
    (2) phase portrait of the closed loop with the simulated trajectories, non-converging ones
    in red; (3) V(x(t)) and ||x(t)|| for the trajectories. One-state systems get V and the
    closed-loop vector field on a line instead of contours.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    dtype = next(vnet.parameters()).dtype
    states = traj.states.to(dtype)
    steps = traj.states.shape[0]
    t = traj.t.numpy()
    ok = traj.converged.numpy()
    with torch.no_grad():
        v_t = vnet(states.reshape(-1, system.n_states)).reshape(steps, -1).double().numpy()
    nrm = states.norm(dim=-1).double().numpy()
    alive = np.arange(steps)[:, None] < traj.exit_step.numpy()[None, :]
    v_t = np.where(alive, v_t, np.nan)
    nrm = np.where(alive, nrm, np.nan)

    fig, ax = plt.subplots(1, 4, figsize=(19, 4.4))
    lo, hi = system.domain.lower, system.domain.upper
    if system.n_states == 2:
        g = 161
        xs, ys = np.linspace(lo[0], hi[0], g), np.linspace(lo[1], hi[1], g)
        X, Y = np.meshgrid(xs, ys)
        pts = torch.tensor(np.stack([X.ravel(), Y.ravel()], -1), dtype=dtype)
        with torch.no_grad():
            V = vnet(pts).double().numpy().reshape(g, g)
            F = system.f(pts, ctrl(pts)).double().numpy()
        cs = ax[0].contourf(X, Y, V, levels=30, cmap="viridis")
        ax[0].contour(X, Y, V, levels=30, colors="k", linewidths=0.3)
        fig.colorbar(cs, ax=ax[0])
        for p in critical:
            ax[0].plot(*p.x, "x", color="red", ms=9, mew=2)
        for p in equilibria:
            ax[0].plot(*p.x, "o", mfc="none", mec="orange", ms=10, mew=2)
        ax[0].plot(0, 0, "*", color="white", ms=10)
        if certified_level is not None:
            ax[0].contour(X, Y, V, levels=[certified_level], colors="white", linewidths=2)
            ax[1].contour(X, Y, V, levels=[certified_level], colors="green", linewidths=1.5, linestyles="--")
        ax[0].set_title("(1) V(x): x critical points, o spurious equilibria"
                        + ("\nwhite: certified {V <= c}" if certified_level is not None else ""), fontsize=10)
        ax[1].streamplot(X, Y, F[:, 0].reshape(g, g), F[:, 1].reshape(g, g), color="0.6", density=1.1, linewidth=0.6)
        s = states.double().numpy()
        for i in range(s.shape[1]):
            m = alive[:, i]
            ax[1].plot(s[m, i, 0], s[m, i, 1], color="tab:blue" if ok[i] else "red", lw=1.2)
            ax[1].plot(s[0, i, 0], s[0, i, 1], ".", color="k", ms=4)
        ax[1].add_patch(plt.Circle((0, 0), exclude_radius, fill=False, ls="--", color="k"))
        ax[1].set_xlim(lo[0], hi[0]); ax[1].set_ylim(lo[1], hi[1])
        ax[1].set_title(f"(2) phase portrait: {int(ok.sum())}/{len(ok)} converge (red: do not)")
        for a in ax[:2]:
            a.set_xlabel(system.state_names[0] if system.state_names else "x1")
            a.set_ylabel(system.state_names[1] if system.state_names else "x2")
            a.set_aspect("equal")
    else:
        xs = np.linspace(lo[0], hi[0], 801) if system.n_states == 1 else None
        if xs is not None:
            pts = torch.tensor(xs[:, None], dtype=dtype)
            with torch.no_grad():
                V = vnet(pts).double().numpy()
                F = system.f(pts, ctrl(pts)).double().numpy()[:, 0]
            ax[0].plot(xs, V)
            for p in critical:
                ax[0].axvline(p.x[0], color="red", ls=":")
            ax[0].set_title("(1) V(x), critical points dotted")
            ax[1].plot(xs, F)
            ax[1].axhline(0, color="k", lw=0.5)
            for p in equilibria:
                ax[1].plot(p.x[0], 0, "o", mfc="none", mec="orange", ms=10, mew=2)
            ax[1].set_title("(2) closed loop f(x, u(x)), o spurious equilibria")
        else:
            ax[0].axis("off"); ax[1].axis("off")
            ax[0].text(0.5, 0.5, f"{system.n_states} states: no contour panel", ha="center")
    for i in range(v_t.shape[1]):
        c = "tab:blue" if ok[i] else "red"
        ax[2].plot(t, v_t[:, i], color=c, lw=1)
        ax[3].plot(t, nrm[:, i], color=c, lw=1)
    ax[2].set_title("(3) V(x(t))"); ax[2].set_xlabel("t")
    ax[3].set_title("(3) ||x(t)||"); ax[3].set_xlabel("t")
    fig.suptitle(title or f"{system.name}: {type(vnet).__name__}")
    fig.tight_layout()
    path = out_dir / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
