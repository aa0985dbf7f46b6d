"""The paper's Sec. 4.3 experiment (``wei2023`` on ``paper_eq12``) at Wei et al.'s released
settings, and its sensitivity to the settings that are not stated in the paper.

``python -m benchmarks.wei2023_sensitivity --out benchmarks/results/wei2023 --jobs 2``

Runs every (variant, V back end, seed) cell with ``benchmarks.synthesis.run_cell`` (one torch
thread each) and writes ``table.md``: per variant and V, how many seeds were certified, had no
spurious closed-loop equilibrium, and converged from every sampled start, and the median
certified level. Variants (each one change from ``released``):

- ``released``: the trainer's defaults (level multiplier 5, SGD lr 5e-6, LQR on the equation's
  own linearisation, ``x2' = pi/2 x1 + 10 u1 - 0.1 u2``);
- ``stated_lqr``: LQR on the paper's stated linearisation (``... - 0.5 u2``);
- ``multiplier_2``: training set ``{V <= 2 c}``;
- ``lr_5e-5``: ten times the learning rate.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from benchmarks import cells, log_command
from benchmarks.synthesis import run_and_tabulate

STATED = [[[0.0, 1.0], [1.5707963267948966, 0.0]], [[0.0, 0.0], [10.0, -0.5]]]
VARIANTS = {
    "released": ({}, {}),
    "stated_lqr": ({}, {"linearization": STATED}),
    "multiplier_2": ({"level_multiplier": 2.0}, {}),
    "lr_5e-5": ({"lr": 5e-5}, {}),
}


def _config(system, vnet, seed, variant):
    from benchmarks.synthesis import cell_config
    cfg = cell_config(system, vnet, "wei2023", seed)
    trainer, ctrl = VARIANTS[variant]
    cfg["trainer"]["params"].update(trainer)
    cfg["controller"]["params"].update(ctrl)
    cfg["figures"] = False
    return cfg


def _table(out: Path, command: str) -> str:
    rows = {}
    cells.pack(out)
    for key, s in cells.finished(out).items():
        variant, cell = key.split("/")
        vnet = cell.split("__")[2]
        rows.setdefault((variant, vnet), []).append(s)
    previous = log_command(out, command)
    lines = ["Commands (one after the other; each runs the cells not yet finished):", "",
             *[f"    {c}" for c in previous], "",
             "| variant | V | seeds | certified | no spurious equilibrium | all starts converge | median certified level | statuses |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (variant, vnet), ss in sorted(rows.items(), key=lambda kv: (list(VARIANTS).index(kv[0][0]), kv[0][1])):
        cert = [s for s in ss if s.get("certified")]
        levels = [s["certificate"]["level"] for s in cert]
        no_spur = sum(1 for s in ss if s.get("spurious_equilibria") == [])
        conv = sum(1 for s in ss if s.get("converged_fraction") == 1.0)
        counts = {}
        for s in ss:
            counts[s.get("status", "?")] = counts.get(s.get("status", "?"), 0) + 1
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        med = f"{statistics.median(levels):.4g}" if levels else "-"
        lines.append(f"| {variant} | `{vnet}` | {len(ss)} | {len(cert)} | {no_spur} | {conv} | {med} | {statuses} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.wei2023_sensitivity", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/results/wei2023")
    p.add_argument("--system", default="paper_eq12")
    p.add_argument("--vnets", nargs="+", default=["polarnet", "sos_eth"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--jobs", type=int, default=1)
    a = p.parse_args(argv)
    out = Path(a.out)
    command = "python -m benchmarks.wei2023_sensitivity " + " ".join(argv if argv is not None else sys.argv[1:])
    todo = []
    already = cells.finished(out)
    for variant in a.variants:
        for vnet in a.vnets:
            for seed in range(a.seeds):
                d = out / variant / f"{a.system}__wei2023__{vnet}__s{seed}"
                if f"{variant}/{d.name}" not in already:
                    todo.append((_config(a.system, vnet, seed, variant), str(d)))
    run_and_tabulate(todo, a.jobs, lambda row: print(f"{row['system']} {row['vnet']} s{row['seed']}: {row['status']}",
                                                     flush=True), out, lambda: _table(out, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
