"""Function fitting (paper Sec. 4.2, Fig. 3): fit each V back end to four scalar fields by MSE.

    python -m benchmarks.fit_fields --out benchmarks/results/fit            # the paper's setting
    python -m benchmarks.fit_fields --quick --out /tmp/fit                  # seconds

Paper setting: Adam (0.9, 0.999, 1e-8), lr 5e-3 with 400 linear warm-up steps, batch 65536,
10000 steps, uniform samples of (-1, 1)^2. For each fit: test MSE on a 201 x 201 grid, local
minima away from the origin (dense grid, refined by a batched damped Newton descent:
``nlc.analysis.local_minima``; the committed table's runs refined them by L-BFGS-B)
and critical points away from the origin (multi-start Newton on grad V). Writes
``fit_results.csv``, ``fit_table.md`` and ``fig3.png`` (rows: fields; columns: target, then
one panel per network, seed 0).
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from benchmarks import write_csv

VNETS = ["polarnet", "mlp", "lyapunov_net", "quadratic_form", "sos_eth"]


def fit(vnet, target, steps, batch, lr, warmup, seed):
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(vnet.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, foreach=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warmup))
    for _ in range(steps):
        x = torch.rand(batch, 2, generator=gen) * 2 - 1
        loss = ((vnet(x) - target(x)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return vnet


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="benchmarks/results/fit")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch", type=int)
    p.add_argument("--seeds", type=int)
    p.add_argument("--vnets", nargs="+", default=VNETS)
    p.add_argument("--fields", nargs="+", help="a subset of nlc.fields.FIELDS (default: all four)")
    a = p.parse_args(argv)
    import nlc.vnets
    from nlc.fields import FIELDS
    from systems import UnknownNameError
    try:
        for name in a.vnets:
            nlc.vnets.parameters(name)
    except UnknownNameError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fields = {}
    for fname in a.fields or FIELDS:
        if fname not in FIELDS:
            print(f"error: unknown field {fname!r}; available: {', '.join(FIELDS)}", file=sys.stderr)
            return 2
        fields[fname] = FIELDS[fname]
    from nlc.allocator import retain_freed_memory
    retain_freed_memory()
    steps = a.steps or (200 if a.quick else 10_000)
    batch = a.batch or (4096 if a.quick else 65_536)
    seeds = a.seeds or (1 if a.quick else 3)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nlc.analysis import critical_points, local_minima
    from systems import Box

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    box = Box((-1.0, -1.0), (1.0, 1.0))
    grid = box.grid(201)
    rows, panels = [], {}
    t_all = time.perf_counter()
    for fname, target in fields.items():
        with torch.no_grad():
            tgt = target(grid.float())
        for name in a.vnets:
            for seed in range(seeds):
                torch.manual_seed(seed)
                t0 = time.perf_counter()
                v = fit(nlc.vnets.make(name, 2), target, steps, batch, 5e-3, 400 if not a.quick else 20, seed)
                with torch.no_grad():
                    pred = v(grid.float())
                mse = float(((pred - tgt) ** 2).mean())
                mins = local_minima(v, box, points_per_axis=201, exclude_radius=0.05)
                crit = critical_points(v, box, exclude_radius=0.05)
                rows.append({"field": fname, "vnet": name, "seed": seed, "mse": mse, "local_minima": len(mins),
                             "critical_points": len(crit), "fit_time_s": time.perf_counter() - t0})
                print(f"{fname} {name} s{seed}: mse {mse:.2e}, {len(mins)} minima, {len(crit)} critical points "
                      f"away from 0 ({rows[-1]['fit_time_s']:.0f} s)", flush=True)
                if seed == 0:
                    panels[(fname, name)] = (pred.reshape(201, 201).numpy(), mins, crit)
        panels[(fname, "target")] = (tgt.reshape(201, 201).numpy(), [], [])
    write_csv(out / "fit_results.csv", rows)
    agg = defaultdict(list)
    for r in rows:
        agg[(r["field"], r["vnet"])].append(r)
    cmd = "python -m benchmarks.fit_fields " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"Command: `{cmd}` ({steps} steps, batch {batch}, {seeds} seed(s))", "",
             "| field | V back end | MSE (mean) | runs with local minima away from 0 | runs with critical points away from 0 |",
             "| --- | --- | --- | --- | --- |"]
    for (fname, name), g in agg.items():
        n = len(g)
        lines.append(f"| {fname} | {name} | {np.mean([r['mse'] for r in g]):.2e} | "
                     f"{sum(r['local_minima'] > 0 for r in g)}/{n} | {sum(r['critical_points'] > 0 for r in g)}/{n} |")
    (out / "fit_table.md").write_text("\n".join(lines) + "\n")
    cols = ["target", *a.vnets]
    fig, axes = plt.subplots(len(fields), len(cols), figsize=(3.1 * len(cols), 3.0 * len(fields)), squeeze=False)
    xs = np.linspace(-1, 1, 201)
    for i, fname in enumerate(fields):
        for j, name in enumerate(cols):
            ax = axes[i, j]
            Z, mins, crit = panels[(fname, name)]
            ax.contour(xs, xs, Z.T, levels=25, cmap="viridis", linewidths=0.8)
            for p in crit:
                ax.plot(*p.x, "x", color="red", ms=7, mew=2)
            for p in mins:
                ax.plot(*p.x, "o", mfc="none", mec="orange", ms=8, mew=1.5)
            ax.set_aspect("equal")
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(name)
            if j == 0:
                ax.set_ylabel(fname)
    fig.suptitle("Fitting scalar fields (x: critical points away from 0, o: local minima away from 0)")
    fig.tight_layout()
    fig.savefig(out / "fig3.png", dpi=100)
    print(f"wrote {out / 'fit_table.md'}, {out / 'fig3.png'} in {time.perf_counter() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
