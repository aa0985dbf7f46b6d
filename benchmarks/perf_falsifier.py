"""PGD throughput: V' evaluations per second on paper_eq12 with polarnet (CPU unless --device).

    python -m benchmarks.perf_falsifier [--starts 16384] [--steps 50] [--device cpu] [--dtype float32]
"""
from __future__ import annotations

import argparse
import time

import torch

import falsifiers
import nlc.controllers
import nlc.vnets
import systems


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=16384)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--glibc-default", action="store_true",
                   help="leave glibc's malloc thresholds alone (nlc.run raises them; see nlc/allocator.py)")
    p.add_argument("--reverse-mode", action="store_true",
                   help="PGD's gradient by a reverse pass through V' instead of PolarNet's forward-mode jets")
    a = p.parse_args(argv)
    from nlc.allocator import retain_freed_memory
    retained = False if a.glibc_default else retain_freed_memory()
    dtype = getattr(torch, a.dtype)
    torch.manual_seed(0)
    sys = systems.make("paper_eq12")
    v = nlc.vnets.make("polarnet", 2).to(a.device, dtype)
    if a.reverse_mode:
        v.cheap_hessian = False  # Problem.violation_and_grad then takes the reverse pass
    u = nlc.controllers.make("lqr_mlp", sys).to(a.device, dtype)
    prob = falsifiers.Problem(sys, v, u, falsifiers.Region(sys.domain, 0.1), falsifiers.Condition(margin=0.01))
    pgd = falsifiers.make("pgd", n_starts=a.starts, steps=a.steps)
    pgd(prob)  # warm-up
    rates = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        res = pgd(prob)
        dt = time.perf_counter() - t0
        rates.append(res.stats["evaluations"] / dt)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {a.device}, {a.dtype}, "
          f"starts {a.starts}, steps {a.steps}, gradient {'reverse mode' if a.reverse_mode else 'forward jets'}, "
          f"freed memory retained: {retained}")
    print(f"PGD V' evaluations per second: median {sorted(rates)[len(rates) // 2]:.3g} "
          f"(runs: {', '.join(f'{r:.3g}' for r in rates)}); status {res.status}, {len(res.points)} counterexamples")


if __name__ == "__main__":
    main()
