"""Simulate states sampled in every certified cell's certified set: do they converge?

    python -m benchmarks.simulate_certified benchmarks/results/torque_limited [--samples 300] [--t-final 60]

For each finished cell (``benchmarks.cells``) under the folders given whose summary says
``certified`` and whose networks are on disk: ``--samples`` states drawn uniformly from the
domain and kept where ``V <= level`` (the certified level); where that finds too few (a 6-state
set can be 1e-8 of the box) and V is a PolarNet, ``Psi^{-1}`` of uniform points of the ball
``|z|^2 <= level`` instead (``{V <= level}`` is that image), each kept with probability
``|det D Psi^{-1}|`` over the largest drawn, so that they are uniform in the set too (the
``sampled`` column says which way). They are simulated with the cell's controller
(``nlc.analysis.simulate``, RK4, saturated as the system says). One markdown row per cell: how
many converged to within ``--tol`` of the origin by ``--t-final`` s, and how many left the
domain (none may: the certified set is forward invariant). A certificate promises convergence,
not a rate, so a row short of all converged wants a longer ``--t-final`` before it says anything.

``--run RUN_DIR LEVEL`` (repeatable) does the same for a run directory and a level certified
outside its summary, e.g. by ``python -m nlc.verify RUN_DIR --max-boxes ...`` afterwards; the
folders are then optional.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.simulate_certified", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="*", help="benchmark folders (each grid's OUT)")
    p.add_argument("--run", nargs=2, action="append", default=[], metavar=("RUN_DIR", "LEVEL"),
                   help="a run directory and a level certified for it outside its summary (repeatable)")
    p.add_argument("--samples", type=int, default=300, help="states simulated per cell (default 300)")
    p.add_argument("--t-final", type=float, default=60.0)
    p.add_argument("--dt", type=float, default=0.005)
    p.add_argument("--tol", type=float, default=1e-3, help="converged: ||x(T)|| <= tol (default 1e-3)")
    a = p.parse_args(argv)
    if not a.folders and not a.run:
        p.error("give benchmark folders, --run RUN_DIR LEVEL, or both")
    import torch
    torch.set_num_threads(1)
    from nlc.analysis import simulate
    from nlc.rundir import RUN_FILES, load_run

    from benchmarks import cells
    has_networks = lambda d: all((Path(d) / f).is_file() for f in RUN_FILES)
    runs, jobs = [], []  # (row label, run directory, level): the folders' cells, then the runs
    for d, level in a.run:  # checked first: bad input fails before any row
        try:
            level = float(level)
        except ValueError:
            p.error(f"--run {d} {level}: the level must be a number")
        if not has_networks(d):
            p.error(f"--run {d}: not a run directory with its networks ({', '.join(RUN_FILES)})")
        runs.append((f"`{Path(d).name}`", Path(d), level))
    for folder in a.folders:
        for grid in cells.grids(folder):
            for key, summary in cells.finished(grid).items():
                if summary.get("certified") and has_networks(grid / key):
                    jobs.append((f"`{Path(key).name}` ({grid.name}/{Path(key).parent.name})", grid / key,
                                 summary["certified_level"]))
    jobs += runs
    print(f"| cell | certified level | states | sampled | converged by {a.t_final:g} s | left the domain |")
    print("| --- | --- | --- | --- | --- | --- |")
    short = 0
    for label, d, level in jobs:
        _, system, vnet, ctrl = load_run(d)
        vnet, ctrl = vnet.double(), ctrl.double()
        x, gen = [], torch.Generator().manual_seed(0)
        for _ in range(200):  # until enough states of the certified set are drawn
            z = system.domain.sample(100_000, gen).double()
            with torch.no_grad():
                x.append(z[vnet(z) <= level])
            if sum(len(c) for c in x) >= a.samples:
                break
        x, how = torch.cat(x)[:a.samples], "uniform"
        if len(x) < a.samples and getattr(vnet, "norm_of_flow", False):
            x, how = _flow_states(system, vnet, level, a.samples, gen), "flow"
        tr = simulate(system, ctrl, x, t_final=a.t_final, dt=a.dt, converge_tol=a.tol)
        n_conv, n_left = int(tr.converged.sum()), int(tr.left.sum())
        short += n_conv < len(x)
        print(f"| {label} | {level:.4g} | {len(x)} | {how} | {n_conv} | {n_left} |", flush=True)
    if short:
        print(f"{short} cell(s) with states not converged by {a.t_final:g} s: re-run those with a longer --t-final",
              file=sys.stderr)
    return 0


def _flow_states(system, vnet, level: float, samples: int, gen):
    """``samples`` states of ``{V <= level}`` as ``Psi^{-1}`` of uniform points of the ball
    ``|z| <= sqrt(level)``, each kept with probability ``|det D Psi^{-1}(z)|`` over the largest
    drawn (the map's density: the kept states are uniform in the set, up to that largest
    determinant standing for the supremum) and where it lies in the domain with ``V <= level``
    in float64."""
    import torch
    n, k = system.n_states, 8 * samples
    z = torch.randn(k, n, generator=gen, dtype=torch.float64)
    radius = level ** 0.5 * torch.rand(k, 1, generator=gen, dtype=torch.float64).pow(1.0 / n)
    u = torch.rand(k, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        x, logdet = vnet.psi_inverse_logdet(z / z.norm(dim=-1, keepdim=True) * radius)
        keep = (torch.log(u) <= logdet - logdet.max()) & system.domain.contains(x) & (vnet(x) <= level)
    return x[keep][:samples]


if __name__ == "__main__":
    sys.exit(main())
