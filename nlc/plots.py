"""Figures in the layout of the paper's Fig. 4: V contours, phase portrait, V(x(t)) and ||x(t)||."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["fig4"]


def _settled(t, nrm, ok):
    """The time axis's end: 1.5 times the time the converging trajectories took to reach 5% of
    their largest initial norm (the transient, not the flat tail), or the whole horizon."""
    if not ok.any():
        return t[-1]
    conv = nrm[:, ok]
    below = np.nan_to_num(conv, nan=0.0) <= 0.05 * np.nanmax(conv[0])
    idx = np.argmax(below.all(axis=1)) if below.all(axis=1).any() else len(t) - 1
    return float(min(t[-1], max(1.5 * t[idx], t[min(len(t) - 1, 10)])))


def fig4(system, vnet, ctrl, traj, critical, equilibria, out_dir, exclude_radius: float = 0.1,
         name: str = "fig4.png", title: str | None = None, certified_level: float | None = None,
         estimated_level: float | None = None, plane: tuple[int, int] = (0, 1), region=None) -> list[Path]:
    """Write the Fig. 4 panels for a run; returns the written paths.

    (1) contours of V with its critical points (x), spurious equilibria (o), the certified level
    set ``{V = c}`` (white; the sampled estimate, dashed, when nothing is certified); (2) phase
    portrait of the closed loop with the simulated trajectories, non-converging ones in red, the
    falsifier's excluded ball dashed; (3) V(x(t)) and ||x(t)|| over the transient. One-state
    systems get V and the closed-loop vector field on a line; for ``n >= 3`` panels (1)-(2) are
    the slice of the ``plane`` states ``(i, j)`` through the origin (the other states 0), with the
    trajectories projected onto it. ``region``: ``(x0, converged)``, the summary's uniform samples
    of the box and whether each one's simulated trajectory converged, drawn under the phase
    portrait of a 2-state system: the simulated region of attraction beside the certified set.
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

    fig, ax = plt.subplots(1, 4, figsize=(19, 4.6))
    names = system.state_names or tuple(f"x{k + 1}" for k in range(system.n_states))
    if system.n_states >= 2:
        _plane_panels(fig, ax, system, vnet, ctrl, dtype, states, alive, ok, critical, equilibria, exclude_radius,
                      certified_level, estimated_level, plane, names, region if system.n_states == 2 else None)
    else:
        _line_panels(ax, system, vnet, ctrl, dtype, critical, equilibria, certified_level, names)
    _time_panels(ax, t, v_t, nrm, ok)
    fig.suptitle(title or f"{system.name}: {type(vnet).__name__}")
    fig.tight_layout()
    path = out_dir / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def _plane_panels(fig, ax, system, vnet, ctrl, dtype, states, alive, ok, critical, equilibria, exclude_radius,
                  certified_level, estimated_level, plane, names, region=None):
    """Panels (1) and (2) on the plane of the states ``plane`` through the origin."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    lo, hi = system.domain.lower, system.domain.upper
    i, j = plane
    g = 161
    xs, ys = np.linspace(lo[i], hi[i], g), np.linspace(lo[j], hi[j], g)
    X, Y = np.meshgrid(xs, ys)
    flat = np.zeros((g * g, system.n_states))
    flat[:, i], flat[:, j] = X.ravel(), Y.ravel()
    pts = torch.tensor(flat, dtype=dtype)
    with torch.no_grad():
        V = vnet(pts).double().numpy().reshape(g, g)
        F = system.f(pts, ctrl(pts)).double().numpy()
    cs = ax[0].contourf(X, Y, V, levels=30, cmap="viridis")
    ax[0].contour(X, Y, V, levels=30, colors="k", linewidths=0.3)
    fig.colorbar(cs, ax=ax[0]).set_label("V")
    for p in critical:
        ax[0].plot(p.x[i], p.x[j], "x", color="red", ms=9, mew=2)
    for p in equilibria:
        ax[0].plot(p.x[i], p.x[j], "o", mfc="none", mec="orange", ms=10, mew=2)
    ax[0].plot(0, 0, "*", color="white", ms=10)
    handles = [Line2D([], [], marker="x", color="red", ls="", mew=2, label="critical point of V"),
               Line2D([], [], marker="o", mfc="none", mec="orange", ls="", mew=2, label="spurious equilibrium"),
               Line2D([], [], marker="*", color="white", mec="k", ls="", label="origin")]
    if certified_level is not None:
        ax[0].contour(X, Y, V, levels=[certified_level], colors="white", linewidths=2)
        ax[1].contour(X, Y, V, levels=[certified_level], colors="green", linewidths=1.5)
        handles.append(Line2D([], [], color="white", lw=2, label=f"certified {{V <= {certified_level:.4g}}}"))
    elif estimated_level is not None and estimated_level > 0:
        ax[0].contour(X, Y, V, levels=[estimated_level], colors="white", linewidths=1.5, linestyles="--")
        ax[1].contour(X, Y, V, levels=[estimated_level], colors="green", linewidths=1.2, linestyles="--")
        handles.append(Line2D([], [], color="white", lw=1.5, ls="--",
                              label=f"estimated RoA {{V <= {estimated_level:.4g}}} (not certified)"))
    leg = ax[0].legend(handles=handles, loc="lower left", fontsize=7, framealpha=0.8)
    leg.get_frame().set_facecolor("0.85")
    sliced = "" if system.n_states == 2 else "; slice: other states 0"
    ax[0].set_title("(1) V(x)" + sliced, fontsize=10)
    ax[1].streamplot(X, Y, F[:, i].reshape(g, g), F[:, j].reshape(g, g), color="0.6", density=1.1, linewidth=0.6)
    sampled = []
    if region is not None:  # the simulated region of attraction: uniform samples, by their fate
        r0, conv = region[0].double().numpy(), region[1].numpy().astype(bool)
        ax[1].plot(r0[conv, i], r0[conv, j], "o", color="tab:green", ms=2.5, alpha=0.6)
        ax[1].plot(r0[~conv, i], r0[~conv, j], "x", color="0.45", ms=3, alpha=0.6)
        sampled = [Line2D([], [], marker="o", color="tab:green", ls="", ms=3,
                          label=f"sample that converges ({int(conv.sum())}/{len(conv)})"),
                   Line2D([], [], marker="x", color="0.45", ls="", ms=3, label="sample that does not")]
    s = states.double().numpy()
    for k in range(s.shape[1]):
        m = alive[:, k]
        ax[1].plot(s[m, k, i], s[m, k, j], color="tab:blue" if ok[k] else "red", lw=1.2)
        ax[1].plot(s[0, k, i], s[0, k, j], ".", color="k", ms=4)
    ax[1].add_patch(plt.Circle((0, 0), exclude_radius, fill=False, ls="--", color="k"))
    ax[1].set_xlim(lo[i], hi[i]); ax[1].set_ylim(lo[j], hi[j])
    ax[1].legend(handles=[Line2D([], [], color="tab:blue", label="converges"),
                          Line2D([], [], color="red", label="does not converge"),
                          Line2D([], [], color="k", ls="--", label=f"excluded ball r = {exclude_radius:g}")]
                 + ([Line2D([], [], color="green", label="certified level set")] if certified_level is not None else [])
                 + sampled,
                 loc="lower left", fontsize=7, framealpha=0.8)
    ax[1].set_title(f"(2) phase portrait: {int(ok.sum())}/{len(ok)} converge"
                    + ("" if system.n_states == 2 else " (projected)"), fontsize=10)
    for a in ax[:2]:
        a.set_xlabel(names[i])
        a.set_ylabel(names[j])
        a.set_aspect("equal")


def _line_panels(ax, system, vnet, ctrl, dtype, critical, equilibria, certified_level, names):
    """Panels (1) and (2) of a one-state system: V and the closed loop on a line."""
    lo, hi = system.domain.lower, system.domain.upper
    xs = np.linspace(lo[0], hi[0], 801)
    pts = torch.tensor(xs[:, None], dtype=dtype)
    with torch.no_grad():
        V = vnet(pts).double().numpy()
        F = system.f(pts, ctrl(pts)).double().numpy()[:, 0]
    ax[0].plot(xs, V, label="V")
    for p in critical:
        ax[0].axvline(p.x[0], color="red", ls=":")
    if certified_level is not None:
        ax[0].axhline(certified_level, color="green", label=f"certified level {certified_level:.4g}")
    ax[0].legend(fontsize=7)
    ax[0].set_title("(1) V(x), critical points dotted"); ax[0].set_xlabel(names[0]); ax[0].set_ylabel("V")
    ax[1].plot(xs, F)
    ax[1].axhline(0, color="k", lw=0.5)
    for p in equilibria:
        ax[1].plot(p.x[0], 0, "o", mfc="none", mec="orange", ms=10, mew=2)
    ax[1].set_title("(2) closed loop f(x, u(x)), o spurious equilibria")
    ax[1].set_xlabel(names[0]); ax[1].set_ylabel(f"d{names[0]}/dt")


def _time_panels(ax, t, v_t, nrm, ok):
    """Panel (3): V(x(t)) and ||x(t)|| over the transient."""
    for i in range(v_t.shape[1]):
        c = "tab:blue" if ok[i] else "red"
        ax[2].plot(t, v_t[:, i], color=c, lw=1)
        ax[3].plot(t, nrm[:, i], color=c, lw=1)
    t_end = _settled(t, nrm, ok)
    for a, label in ((ax[2], "V(x(t))"), (ax[3], "||x(t)||")):
        a.set_title(f"(3) {label}"); a.set_xlabel("t"); a.set_ylabel(label)
        a.set_xlim(0, t_end)
    if t_end < t[-1]:
        ax[3].text(0.98, 0.95, f"shown to t = {t_end:.3g} of {t[-1]:.3g}", transform=ax[3].transAxes,
                   ha="right", va="top", fontsize=8)
