"""How tight one bound of ``V'`` is: ``python -m benchmarks.bound_tightness RUN_DIR [RUN_DIR ...]``.

For each saved run it places ``--boxes`` boxes of half-width ``--half-width`` at distance
``--radius`` from the origin (seeded random directions), in the coordinates the certificate
splits (``--coordinates``: ``auto`` is whitened from 4 states on, as ``nlc.certificate``), bounds
``V'`` on them with the relaxation given, evaluates ``V' = grad V . F`` in torch at
``--samples`` uniform points of each box, and prints a markdown row: the upper bound's excess
over the sampled maximum of ``V'`` in units of the sampled range (median over the boxes; 0 is
the best any bound can do), how many boxes the bound proves ``V' < 0`` on (and on how many the
sampled maximum is negative), and whether every sample lies below its box's bound (``yes``;
``NO`` would be a soundness bug). With ``--value`` it bounds ``V`` instead (the relaxation's
``value``) and prints the enclosure's width in units of the sampled range of V (median over the
boxes; 1 is the best any bound can do) and whether every sample lies in it. The figures do not
depend on the machine.
"""
from __future__ import annotations

import argparse
import copy
import sys


def tightness(run_dir: str, radius: float, half_width: float, boxes: int, samples: int,
              coordinates: str, relaxation: str, value: bool = False) -> dict:
    """The figures of one run (see the module docstring)."""
    import torch
    from falsifiers import Condition, Problem, Region
    from falsifiers.coords import Coordinates
    from falsifiers.verify import bound_value, bound_violation
    from nlc.certificate import local_certificate, resolve_coordinates, whitening_form
    from nlc.rundir import load_run

    _, system, v, u = load_run(run_dir)
    v, u = copy.deepcopy(v).double(), copy.deepcopy(u).double()
    n = system.n_states
    whitened = resolve_coordinates(coordinates, n) == "whitened"
    transform = None
    if whitened:
        transform = Coordinates.whitening(whitening_form(v, local_certificate(system, u), n), system.domain)
    problem = Problem(system, v, u, Region(system.domain, 0.0, transform=transform), Condition())
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(boxes, n, generator=gen, dtype=torch.float64)
    centre = radius * d / d.norm(dim=1, keepdim=True)
    lo, hi = centre - half_width, centre + half_width
    t = torch.rand(boxes, samples, n, generator=gen, dtype=torch.float64)
    z = lo[:, None] + (hi - lo)[:, None] * t
    x = z.reshape(-1, n) if transform is None else transform.points(z.reshape(-1, n))
    name = run_dir.rstrip("/").split("/")[-1]
    if value:
        with torch.no_grad():
            vals = v(x).reshape(boxes, samples)
            enc = bound_value(problem, lo, hi, relaxation)
        ratio = (enc.hi - enc.lo) / (vals.max(1).values - vals.min(1).values)
        inside = bool(((vals >= enc.lo[:, None]) & (vals <= enc.hi[:, None])).all())
        return {"run": name, "width": float(ratio.median()), "encloses": inside, "whitened": whitened}
    x = x.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(v(x).sum(), x)
    with torch.no_grad():
        true = (grad * system.f(x, u(x))).sum(-1).reshape(boxes, samples)
        upper, _ = bound_violation(problem, lo, hi, relaxation)
    top = true.max(1).values
    excess = (upper - top) / (top - true.min(1).values)
    return {"run": name, "excess": float(excess.median()),
            "proved": int((upper < 0).sum()), "negative": int((true.max(1).values < 0).sum()),
            "encloses": bool((true <= upper[:, None] + 1e-12).all()), "whitened": whitened}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bound_tightness",
                                description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--radius", type=float, default=0.3)
    p.add_argument("--half-width", type=float, default=0.01)
    p.add_argument("--boxes", type=int, default=32)
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--coordinates", choices=["auto", "state", "whitened"], default="auto")
    p.add_argument("--relaxation", default="affine")
    p.add_argument("--value", action="store_true", help="bound V instead of V' (its enclosure's width)")
    args = p.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from nlc_registry import ParameterError
    from nlc.rundir import RunDirError
    if args.value:
        print("| run | relaxation | coordinates | radius | half-width | width of V's enclosure (median, sampled ranges) "
              "| samples in the enclosure |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
    else:
        print("| run | coordinates | radius | half-width | excess of the bound (median, sampled ranges) | proved V' < 0 "
              "| sampled max < 0 | samples in the bound |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for d in args.run_dirs:
        try:
            r = tightness(d, args.radius, args.half_width, args.boxes, args.samples, args.coordinates,
                          args.relaxation, args.value)
        except (ParameterError, RunDirError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except OSError as e:
            print(f"error: {d}: {e}", file=sys.stderr)
            return 3
        coords = "whitened" if r["whitened"] else "state"
        if args.value:
            print(f"| {r['run']} | {args.relaxation} | {coords} | {args.radius:g} | {args.half_width:g} "
                  f"| {r['width']:.2f} | {'yes' if r['encloses'] else 'NO'} |")
            continue
        print(f"| {r['run']} | {coords} | {args.radius:g} | {args.half_width:g} "
              f"| {r['excess']:.2f} | {r['proved']}/{args.boxes} | {r['negative']}/{args.boxes} "
              f"| {'yes' if r['encloses'] else 'NO'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
