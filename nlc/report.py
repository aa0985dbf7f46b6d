"""What a finished run reports: spurious equilibria, critical points of V, trajectories, the
stall signature and the estimated region of attraction (``summary.json``'s analysis part)."""
from __future__ import annotations

import datetime
import math
import os
import platform
import subprocess
from pathlib import Path

import numpy as np
import torch

import systems
from . import analysis

__all__ = ["SIM_TIME", "provenance", "summarise", "detect", "initial_states", "stall_signature", "at_counterexamples"]

SIM_TIME = 50.0  # seconds of simulated closed loop for the converged fraction (slow decays need it)
#: uniform samples of the whole box simulated with the 36, in the same batch, whose converged
#: fraction estimates the true region of attraction (+/- 3% at one standard deviation; their cost
#: is measured in benchmarks/README.md, "Where the card's time goes")
ROA_SAMPLES = 256


def at_counterexamples(system, vnet, ctrl, pts):
    if not len(pts):
        return None, None
    _, g = vnet.value_and_grad(pts)
    with torch.no_grad():
        fx = system.f(pts, ctrl(pts))
    return float(g.norm(dim=-1).mean()), float(fx.norm(dim=-1).mean())


def stall_signature(history: list, window: int = 5) -> dict:
    """Counterexamples in every one of the last ``window`` rounds while the loss gradient has
    collapsed (< 5% of its largest value), or a zero loss while counterexamples persist."""
    if not history:
        return {"stalled": False, "persisting_rounds": 0, "grad_ratio": None}
    tail = history[-window:]
    persisting = all(h["n_counterexamples"] > 0 for h in tail) and len(tail) == window
    gmax = max(h["grad_norm_v_mean"] + h["grad_norm_u_mean"] for h in history) or 1.0
    ratio = (tail[-1]["grad_norm_v_mean"] + tail[-1]["grad_norm_u_mean"]) / gmax
    zero_loss = tail[-1]["final_loss"] == 0.0
    k = 0
    for h in reversed(history):
        if h["n_counterexamples"] == 0:
            break
        k += 1
    return {"stalled": bool(persisting and (ratio < 0.05 or zero_loss)), "persisting_rounds": k,
            "grad_ratio": ratio, "zero_loss_with_counterexamples": bool(persisting and zero_loss)}


def initial_states(system, per_axis: int = 6, fraction: float = 0.8) -> torch.Tensor:
    """The paper's 36 initial states: a 6 x 6 grid of ``[-0.8, 0.8]^2`` (scaled to the domain);
    36 points on a line for n = 1; 36 seeded uniform points of the scaled box for n >= 3."""
    lo, hi = system.domain.tensors()
    box = systems.Box(tuple((fraction * lo).tolist()), tuple((fraction * hi).tolist()))
    if system.n_states == 2:
        return box.grid(per_axis)
    if system.n_states == 1:
        return box.grid(per_axis * per_axis)
    return box.sample(per_axis * per_axis, torch.Generator().manual_seed(0))


def detect(config, system, vnet, ctrl):
    """``(spurious equilibria of the closed loop, critical points of V away from 0)`` of a trained
    run, as every summary reports them (critical points only for n <= 2)."""
    eqs = analysis.closed_loop_equilibria(system, ctrl, exclude_radius=1e-3, starts_per_axis=15)
    crit = analysis.critical_points(vnet, system.domain, exclude_radius=config.loop.exclude_radius / 2,
                                    starts_per_axis=15) if system.n_states <= 2 else []
    return eqs, crit


#: the summary's keys that its analysis fills (``None`` each with ``--no-analysis``)
ANALYSIS_KEYS = ("spurious_equilibria", "critical_points", "converged_fraction", "n_trajectories", "roa_level_estimate",
                 "roa_area_fraction_estimate", "simulated_roa_fraction", "simulated_roa_samples")


def equilibrium_dicts(vnet, eqs) -> list[dict]:
    """The summary's entries of the closed loop's other equilibria, each with ``V`` there: a
    sublevel set of V that holds one cannot be certified, so the least of them caps the
    certified level (path tracking's saddles at ``theta = +-pi``, benchmarks/README.md)."""
    p = next(vnet.parameters())
    with torch.no_grad():
        return [e.as_dict() | {"V": float(vnet(torch.tensor([e.x], dtype=p.dtype, device=p.device))[0])}
                for e in eqs]


def summarise(config, system, vnet, ctrl, history, status, wall, run_path, stall, certified_level=None) -> dict:
    summary = {
        "status": status, "iterations": len(history), "wall_time_s": wall,
        "final_loss": history[-1]["final_loss"] if history else None,
        "counterexamples_per_iteration": [h.get("n_counterexamples") for h in history],
        "trainer": config.trainer.name,
        "stall_signature": stall,
        "vnet_structurally_positive_definite": vnet.positive_definite,
        "vnet_structurally_single_critical_point": vnet.single_critical_point,
        "seed": config.seed,
        "domain_volume": system.domain.volume(),
    }
    if not config.analysis:  # --no-analysis: the same keys, nothing computed
        summary.update(dict.fromkeys(ANALYSIS_KEYS))
        return summary
    eqs, crit = detect(config, system, vnet, ctrl)
    dtype = next(vnet.parameters()).dtype
    x0 = initial_states(system).to(dtype)
    roa_x0 = system.domain.sample(ROA_SAMPLES, torch.Generator().manual_seed(config.seed + 13), dtype=dtype)
    both = analysis.simulate(system, ctrl, torch.cat([x0, roa_x0]), t_final=SIM_TIME, dt=0.01)
    traj, roa = both.take(slice(0, len(x0))), both.take(slice(len(x0), None))
    level, area = analysis.estimate_roa_level(vnet, system, ctrl, n_samples=50_000,
                                              exclude_radius=config.loop.exclude_radius)
    summary.update({
        "spurious_equilibria": equilibrium_dicts(vnet, eqs),
        "critical_points": [p.as_dict() for p in crit],
        "converged_fraction": traj.converged_fraction,
        "n_trajectories": int(len(x0)),
        "roa_level_estimate": level if math.isfinite(level) else None,
        "roa_area_fraction_estimate": area,
        # the region's size: the fraction of uniform samples of the box whose simulated
        # trajectories converge (an estimate of the true region of attraction, not a proof)
        "simulated_roa_fraction": roa.converged_fraction,
        "simulated_roa_samples": ROA_SAMPLES,
    })
    if config.figures:
        from .plots import fig4
        summary["figures"] = [str(p.name) for p in fig4(system, vnet, ctrl, traj, crit, eqs, run_path,
                                                      exclude_radius=config.loop.exclude_radius,
                                                      certified_level=certified_level,
                                                      estimated_level=summary["roa_level_estimate"],
                                                      plane=tuple(config.figure_slice),
                                                      region=(roa_x0, roa.converged))]
    return summary


def _git(*args) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance(config, started: float) -> dict:
    """Where and with what a run was made: ``summary.json``'s ``provenance``."""
    from . import __version__
    commit = _git("rev-parse", "HEAD")
    stamp = lambda t: datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="seconds")
    return {
        "commit": commit,
        "dirty": None if commit is None else bool(_git("status", "--porcelain", "--untracked-files=no")),
        "nlc": __version__, "torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version(),
        "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "device": config.device,
        "dtype": config.dtype, "imports": list(config.imports),
        "started_at": stamp(started), "finished_at": stamp(datetime.datetime.now().timestamp()),
    }
