"""The verifier's throughput: ``python -m benchmarks.verify_throughput RUN_DIR [RUN_DIR ...]``.

For each saved run (``config.json``, ``vnet.pt``, ``controller.pt``) it times one bound of the
decrease condition (``falsifiers.verify.bound_violation``, the relaxation given) on batches of
``B`` boxes of a fixed width (``--width``, relative to the domain, centred at uniform random
points), then certifies the run once (``nlc.certificate.certify``), and prints a markdown table:
milliseconds per bound and boxes per second for every ``B``, and the certificate's boxes,
seconds and boxes per second. The branch and bound bounds the undecided boxes of one depth
together, so its batches are as large as the tree is wide there (``--levels`` prints them).

Run it alone on the machine, one thread (the default here): the times are wall times. To compare
two versions of the code, run it from each checkout back to back, e.g.
``PYTHONPATH=/path/to/other/checkout python -m benchmarks.verify_throughput RUN_DIR``.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time

BATCHES = (64, 256, 1024, 4096)


def bound_rows(system, v64, c64, relaxation: str, width: float, reps: int, batches, device="cpu"):
    """``[(B, seconds per bound, the upper bounds on the CPU)]`` for one bound of the decrease
    condition on ``B`` boxes of relative width ``width`` at seeded random places of the domain,
    with the networks and boxes on ``device`` (``benchmarks.gpu_check`` compares devices)."""
    import torch
    from falsifiers import Condition, Problem, Region
    from falsifiers.verify import bound_violation

    v, c = (v64, c64) if torch.device(device).type == "cpu" else (copy.deepcopy(v64).to(device),
                                                                  copy.deepcopy(c64).to(device))
    problem = Problem(system, v, c, Region(system.domain, 0.0), Condition(margin_rate=0.01))
    lo_d, hi_d = system.domain.tensors(torch.float64)
    gen = torch.Generator().manual_seed(0)
    half = (hi_d - lo_d) * width / 2
    out = []
    with torch.no_grad():
        for b in batches:
            centre = lo_d + (hi_d - lo_d) * torch.rand(b, len(lo_d), generator=gen, dtype=torch.float64)
            lo, hi = (centre - half).to(device), (centre + half).to(device)
            bound_violation(problem, lo[:8], hi[:8], relaxation)  # warm-up (kernels, caches)
            synchronize(device)
            t = time.perf_counter()
            for _ in range(reps):
                upper, _ = bound_violation(problem, lo, hi, relaxation)
            synchronize(device)
            out.append((b, (time.perf_counter() - t) / reps, upper.cpu()))
    return out


def synchronize(device):
    import torch
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _certify(system, vnet, ctrl, relaxation: str, max_boxes: int, levels: bool, fill=None):
    import falsifiers.verify as fv
    from nlc.certificate import certify

    sizes = []
    original = fv.bound_violation

    def counted(problem, lo, hi, *args, **kwargs):
        sizes.append(len(lo))
        return original(problem, lo, hi, *args, **kwargs)

    fv.bound_violation = counted  # the verifier's decide calls it through the module
    try:
        t = time.perf_counter()
        cert = certify(system, vnet, ctrl, max_boxes=max_boxes, relaxation=relaxation,
                       **({} if fill is None else {"fill": fill}))
        wall = time.perf_counter() - t
    finally:
        fv.bound_violation = original
    if levels:
        print(f"batches of the decrease proofs: {sizes}", file=sys.stderr)
    return cert, wall, sizes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--relaxation", default="affine")
    p.add_argument("--width", type=float, default=1 / 32, help="box width relative to the domain (default 1/32)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--batches", type=int, nargs="+", default=list(BATCHES), help=f"batch sizes (default {BATCHES})")
    p.add_argument("--max-boxes", type=int, default=4_000_000)
    p.add_argument("--no-certify", action="store_true", help="time the bounds only")
    p.add_argument("--levels", action="store_true", help="print the batch sizes of the certificate's searches")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--fills", type=int, nargs="+", default=None,
                   help="certify once per fill (the verifier's fuller batches; default its default), in turn, "
                        "--rounds times")
    p.add_argument("--rounds", type=int, default=1, help="with --fills: how many times to go through them")
    a = p.parse_args(argv)
    import torch
    from nlc.rundir import load_run

    torch.set_num_threads(a.threads)
    head = " | ".join(f"B = {b}: ms, boxes/s" for b in a.batches)
    print(f"| run | states | {head} | fill | certificate | boxes | s | boxes/s | bound calls |")
    print("|" + " --- |" * (8 + len(a.batches)))
    for d in a.run_dirs:
        _, system, vnet, ctrl = load_run(d)
        v64, c64 = copy.deepcopy(vnet).double(), copy.deepcopy(ctrl).double()
        rows = bound_rows(system, v64, c64, a.relaxation, a.width, a.reps, a.batches)
        cells = " | ".join(f"{dt * 1e3:.0f}, {b / dt:,.0f}" for b, dt, _ in rows)
        name = d.rstrip('/').split('/')[-1]
        if a.no_certify:
            print(f"| {name} | {system.n_states} | {cells} | - | - | - | - | - | - |")
            continue
        for fill in (a.fills or [None]) * (a.rounds if a.fills else 1):
            cert, wall, sizes = _certify(system, vnet, ctrl, a.relaxation, a.max_boxes, a.levels, fill)
            tail = f"{cert.status} | {cert.boxes:,} | {wall:.1f} | {cert.boxes / wall:,.0f} | {len(sizes)}"
            print(f"| {name} | {system.n_states} | {cells} | {'default' if fill is None else fill} | {tail} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
