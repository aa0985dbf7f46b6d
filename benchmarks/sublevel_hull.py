"""PolarNet's sublevel sets as images of a ball: ``python -m benchmarks.sublevel_hull RUN_DIR [RUN_DIR ...]``.

For each saved PolarNet run (``config.json``, ``vnet.pt``, ``controller.pt``) and each level
``c = m / k`` (``m`` the least V among 200,000 samples of the domain's boundary, the top level
``nlc.certificate.certify`` starts from; ``k`` from ``--fractions``), it prints one markdown row:

- what ``nlc.certificate.SublevelHull`` says of ``{V <= c}`` inside the domain (proved,
  refuted, or undecided within ``--cells`` cells), its cells and seconds, and the volume of the
  proved hull as a fraction of the domain box (the box the search for ``V' < 0`` then runs on);
- with ``--faces``, the same level by branch and bound on the domain's faces (the older route,
  ``BoundaryProof`` without the hull, ``--cells`` boxes);
- the fraction of 300,000 states sampled in ``{V <= c}`` (``Psi^{-1}`` of uniform points of the
  ball ``||z||^2 <= c``, ``|x| > 1e-3``) where the torch ``V' = grad V . f(x, u(x)) >= 0``, and
  the smallest ``|x|`` among them: where it is not 0, no sound verifier can certify that level.

One torch thread; the seconds are wall time.
"""
from __future__ import annotations

import argparse
import math
import sys
import time


def _violations(system, v64, c64, c: float, n_samples: int, gen):
    import torch
    from nlc.analysis import lie_derivative
    n = system.n_states
    z = torch.randn(n_samples, n, generator=gen, dtype=torch.float64)
    z = z / z.norm(dim=-1, keepdim=True) * math.sqrt(c) * torch.rand(n_samples, 1, generator=gen,
                                                                     dtype=torch.float64).pow(1 / n)
    with torch.no_grad():
        x = v64.psi_inverse(z)
    x = x[x.norm(dim=-1) > 1e-3]
    _, vdot, _ = lie_derivative(v64, system, c64, x)
    bad = vdot.detach() >= 0
    return float(bad.double().mean()), (float(x[bad].norm(dim=-1).min()) if bool(bad.any()) else None)


def rows(run_dir: str, fractions, cells: int, faces: bool, n_samples: int):
    import torch
    import nlc.certificate as nc
    from falsifiers import Condition, Problem, Region
    from nlc.rundir import load_run
    _, system, vnet, ctrl = load_run(run_dir)
    v64, c64 = vnet.double(), ctrl.double()
    if not getattr(v64, "norm_of_flow", False):
        raise SystemExit(f"{run_dir}: V is not the norm of a flow (a PolarNet of 2 or more states)")
    m = nc.sampled_boundary_minimum(system, v64)
    hull = nc.SublevelHull(v64, system.domain)
    gen = torch.Generator().manual_seed(0)
    out = []
    for k in fractions:
        c = m / k
        t = time.perf_counter()
        ok, used, _, _ = hull.inside(c, cells)
        secs = time.perf_counter() - t
        volume = None
        if ok:
            lo, hi = hull.hull(c)
            volume = float((hi - lo).prod()) / system.domain.volume()
        face = None
        if faces:
            b = nc.BoundaryProof(Problem(system, v64, c64, Region(system.domain, 0.0), Condition()), "affine")
            t = time.perf_counter()
            f_ok, f_used, _, _ = b.above(c, cells)
            face = (f_ok, f_used, time.perf_counter() - t)
        frac, near = _violations(system, v64, c64, c, n_samples, gen)
        out.append((k, c, ok, used, secs, volume, face, frac, near))
    return m, out


def _verdict(ok):
    return {True: "proved", False: "refuted", None: "undecided"}[ok]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.sublevel_hull", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run directories of PolarNet runs")
    p.add_argument("--fractions", type=float, nargs="+", default=[32, 8, 2, 1 / 0.995],
                   help="levels m / k for these k (default: 32 8 2 1/0.995)")
    p.add_argument("--cells", type=int, default=100_000, help="cells (or face boxes) per level")
    p.add_argument("--faces", action="store_true", help="also try each level on the domain's faces")
    p.add_argument("--samples", type=int, default=300_000, help="states sampled in each sublevel set")
    args = p.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    face_cols = " faces | faces' boxes | faces' s |" if args.faces else ""
    print(f"| run | m | level | hull | cells | s | hull / box |{face_cols} sampled V' >= 0 | least such abs(x) |")
    print("|" + " --- |" * (12 if args.faces else 9))
    for run in args.runs:
        m, out = rows(run, args.fractions, args.cells, args.faces, args.samples)
        name = run.rstrip("/").split("/")[-1]
        for k, c, ok, used, secs, volume, face, frac, near in out:
            vol = "-" if volume is None else f"{volume:.2e}"
            fc = "" if face is None else f" {_verdict(face[0])} | {face[1]:,} | {face[2]:.1f} |"
            nr = "-" if near is None else f"{near:.3f}"
            print(f"| {name} | {m:.4g} | m/{k:.3g} = {c:.4g} | {_verdict(ok)} | {used:,} | {secs:.1f} | {vol} |{fc} "
                  f"{frac:.1e} | {nr} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
