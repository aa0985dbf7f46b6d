"""The verifier on a GPU against the CPU: ``python -m benchmarks.gpu_check``.

A short prepared check (a few minutes) for a machine with a CUDA device. For the committed
card run and the committed cart-pole example it prints, per device:

- one bound of ``V' + 0.01 |x|^2`` (the default linear relaxation) on ``B`` boxes of a fixed
  width at random places of the domain: milliseconds and boxes per second, and the largest
  difference between the devices' upper bounds (relative to their size; both are sound, they
  may differ in the last bits because the devices sum in different orders);
- the certificate (``nlc.certificate.certify(..., device=...)``, the default budget unless
  ``--max-boxes``): status, level, boxes, seconds.

Run it alone, with ``OMP_NUM_THREADS=1`` for a one-thread CPU column. ``--devices cpu`` runs
the CPU side only (what the test suite does on a machine without a GPU). Exit 3 with a message
where a device asked for is not available.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
RUNS = {
    "card": RESULTS / "grid" / "paper_eq12" / "cells" / "paper_eq12__cegis__polarnet__s0",
    "cartpole": RESULTS / "examples" / "cartpole__cegis__polarnet__s0",
}
WIDTH = {"card": 1 / 32, "cartpole": 0.02}


def _difference(u, f) -> float:
    """The largest ``|u - f| / |f|`` over the bounds both devices found finite (``inf`` where
    only one of them did)."""
    import torch
    both = torch.isfinite(u) & torch.isfinite(f)
    if bool((torch.isfinite(u) != torch.isfinite(f)).any()):
        return float("inf")
    if not bool(both.any()):
        return 0.0
    return float(((u[both] - f[both]).abs() / f[both].abs().clamp(min=1e-300)).max())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", nargs="+", default=["cpu", "cuda"], help="devices to compare (default cpu cuda)")
    p.add_argument("--runs", nargs="+", choices=sorted(RUNS), default=sorted(RUNS))
    p.add_argument("--batches", type=int, nargs="+", default=[1024, 8192, 65536])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--max-boxes", type=int, default=None,
                   help="the certificate's budget (default the verifier's, as nlc.verify: the cart-pole example's "
                        "top level needs about 200,000 of the half it gets)")
    p.add_argument("--no-certify", action="store_true", help="time the bounds only")
    p.add_argument("--fills", type=int, nargs="+", default=None,
                   help="certify once per fill (IntervalVerifier's; default the verifier's): a bound on a GPU "
                        "costs little per box, so fuller batches may pay more there")
    a = p.parse_args(argv)
    import torch
    from falsifiers import search_device
    from nlc.certificate import certify
    from nlc.rundir import load_run
    from nlc_registry import ParameterError
    from .verify_throughput import bound_rows, synchronize

    try:
        devices = [search_device(d) for d in a.devices]
    except ParameterError as e:
        print(f"gpu_check: {e}", file=sys.stderr)
        return 3
    print(f"torch {torch.__version__}; CPU threads {torch.get_num_threads()}; "
          + "; ".join(f"{d}: {torch.cuda.get_device_name(d)}" for d in devices if d.type == "cuda"))
    head = " | ".join(f"B = {b}: ms, boxes/s" for b in a.batches)
    print(f"| run | device | {head} | largest relative difference of the bounds from {devices[0]} |"
          " certificate | level | boxes | s |")
    print("|" + " --- |" * (7 + len(a.batches)))
    for name in a.runs:
        _, system, vnet, ctrl = load_run(RUNS[name])
        v64, c64 = copy.deepcopy(vnet).double(), copy.deepcopy(ctrl).double()
        first = None
        for device in devices:
            rows = bound_rows(system, v64, c64, "affine", WIDTH[name], a.reps, a.batches, device)
            cells = " | ".join(f"{dt * 1e3:.1f}, {b / dt:,.0f}" for b, dt, _ in rows)
            if first is None:
                first, diff = rows, "-"
            else:
                diff = f"{max(_difference(u, f) for (_, _, u), (_, _, f) in zip(rows, first)):.1e}"
            if a.no_certify:
                print(f"| {name} | {device} | {cells} | {diff} | - | - | - | - |", flush=True)
                continue
            for fill in a.fills or [None]:
                synchronize(device)
                t = time.perf_counter()
                budget = {} if a.max_boxes is None else {"max_boxes": a.max_boxes}
                if fill is not None:
                    budget["fill"] = fill
                cert = certify(system, vnet, ctrl, device=device, **budget)
                synchronize(device)
                level = "-" if cert.level is None else f"{cert.level:.6g}"
                tail = f"{cert.status} | {level} | {cert.boxes:,} | {time.perf_counter() - t:.1f}"
                label = device if fill is None else f"{device}, fill {fill}"
                print(f"| {name} | {label} | {cells} | {diff} | {tail} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
