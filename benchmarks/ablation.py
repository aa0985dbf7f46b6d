"""Ablation of the cegis trainer's defaults: which levers make the default loop certify.

    python -m benchmarks.ablation --out benchmarks/results/ablation --jobs 2
    python -m benchmarks.ablation --variants lower_bound_0.1+lqr_start --seeds 10 ...   # a combination

Each variant is one change from the defaults (``default`` is none); ``A+B`` combines variants,
and a config ``key=value`` (``loss.decay_rate=0.3``) is a variant of its own.
Every (variant, system, seed) cell is one ``benchmarks.synthesis.run_cell`` run with PolarNet
(``--vnet``) in ``OUT/<variant>/<cell>``; finished cells (on disk or in ``OUT/cells.jsonl``, see
``benchmarks.cells``) are skipped on a re-run. ``table.md``
lists, per variant and system, the certified seeds, the statuses, the median certified area and
the median wall time, and per variant the total over the systems.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from pathlib import Path

from benchmarks import cells, log_command
from benchmarks.synthesis import run_and_tabulate

SYSTEMS = ["paper_eq12", "paper_appendix", "scalar_fig1", "inverted_pendulum", "van_der_pol", "path_following"]

#: one change each from the cegis defaults (nested config keys)
VARIANTS = {
    "default": {},
    "lower_bound_0": {"loss": {"lower_bound_rate": 0.0}},  # the default until this ablation
    "lower_bound_0.1": {"loss": {"lower_bound_rate": 0.1}},  # the default since
    "decay_0.1": {"loss": {"decay_rate": 0.1}},  # the default since the third round
    "decay_0": {"loss": {"decay_rate": 0.0}},  # the default until then
    "margin_0.01": {"loss": {"margin": 0.01}},
    "lqr_start": {"controller": {"name": "lqr_mlp", "params": {}}},
    "mlp_start": {"controller": {"name": "mlp", "params": {}}},  # what controller auto was before the ablation
    "data_16k": {"loop": {"n_initial": 16384}},
    "falsifier_4x": {"falsifier": {"name": "pgd", "params": {"n_starts": 16384}}},
}


def _merge(base: dict, extra: dict) -> dict:
    out = json.loads(json.dumps(base))
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in ("controller", "falsifier"):
            out[k] = _merge(out[k], v)
        else:
            out[k] = json.loads(json.dumps(v))
    return out


def overrides(variant: str) -> dict:
    """The config changes of ``variant`` (``A+B``: both; an unknown name raises ``KeyError``)."""
    out: dict = {}
    for part in variant.split("+"):
        if "=" in part:  # a lever by its config key: loss.decay_rate=0.3
            key, _, value = part.partition("=")
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                pass
            change: dict = {}
            node = change
            *parents, leaf = key.split(".")
            for k in parents:
                node = node.setdefault(k, {})
            node[leaf] = value
            out = _merge(out, change)
        elif part in VARIANTS:
            out = _merge(out, VARIANTS[part])
        else:
            raise KeyError(f"unknown variant {part!r}; choose from {', '.join(VARIANTS)}, or give a config "
                           "key=value such as loss.decay_rate=0.3 (combine with '+')")
    return out


def config(system: str, vnet: str, seed: int, variant: str) -> dict:
    from benchmarks.synthesis import cell_config
    cfg = _merge(cell_config(system, vnet, "cegis", seed), overrides(variant))
    cfg["figures"] = False
    return cfg


def table(out: Path, command: str) -> str:
    rows: dict = {}
    cells.pack(out)
    for key, summary in cells.finished(out).items():
        variant, cell = key.split("/")
        rows.setdefault(variant, {}).setdefault(cell.split("__")[0], []).append(summary)
    lines = ["Commands (one after the other; each runs the cells not yet finished):", "",
             *[f"    {c}" for c in log_command(out, command)], "",
             "| variant | system | seeds | certified | statuses | median certified area | median wall time s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    order = {v: i for i, v in enumerate(VARIANTS)}
    for variant in sorted(rows, key=lambda v: (order.get(v.split("+")[0], 99), v)):
        total = seeds = 0
        for system in sorted(rows[variant], key=lambda s: SYSTEMS.index(s) if s in SYSTEMS else 99):
            ss = rows[variant][system]
            cert = [s for s in ss if s.get("certified")]
            counts: dict = {}
            for s in ss:
                counts[s.get("status", "?")] = counts.get(s.get("status", "?"), 0) + 1
            area = [s["certified_area_fraction"] for s in cert if s.get("certified_area_fraction") is not None]
            wall = [s["wall_time_s"] for s in ss if s.get("wall_time_s") is not None]
            lines.append(f"| {variant} | `{system}` | {len(ss)} | {len(cert)} | "
                         f"{', '.join(f'{k} {v}' for k, v in sorted(counts.items()))} | "
                         f"{f'{statistics.median(area):.3f}' if area else '-'} | "
                         f"{f'{statistics.median(wall):.0f}' if wall else '-'} |")
            total, seeds = total + len(cert), seeds + len(ss)
        lines.append(f"| **{variant}** | all | {seeds} | **{total}** | | | |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/results/ablation")
    p.add_argument("--systems", nargs="+", default=SYSTEMS)
    p.add_argument("--vnet", default="polarnet")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), help=f"from {', '.join(VARIANTS)}; A+B combines")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    p.add_argument("--jobs", type=int, default=1, help="local worker processes (one torch thread each)")
    a = p.parse_args(argv)
    import systems
    from nlc.config import ConfigError, RunConfig
    todo = []
    already = cells.finished(a.out)
    try:
        for variant in a.variants:
            for system in a.systems:
                systems.make(system)
                for seed in range(a.seeds):
                    cfg = config(system, a.vnet, seed, variant)
                    RunConfig.from_dict(cfg)  # a lever out of range fails here, before any cell runs
                    d = Path(a.out) / variant / f"{system}__cegis__{a.vnet}__s{seed}"
                    if f"{variant}/{d.name}" not in already:
                        if d.exists():
                            shutil.rmtree(d)  # an unfinished cell starts over
                        todo.append((cfg, str(d)))
    except (KeyError, ConfigError, systems.UnknownNameError, systems.ParameterError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    command = "python -m benchmarks.ablation " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"{len(todo)} cells to run", flush=True)
    run_and_tabulate(todo, a.jobs, lambda row: print(f"{row['system']} s{row['seed']}: {row['status']} "
                                                     f"({row['cell_wall_time_s']:.0f} s)", flush=True),
                     out, lambda: table(out, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
