"""Controller synthesis benchmark: systems x V back ends x trainers x seeds, with comparison tables.

    python -m benchmarks.synthesis --quick --out benchmarks/results/quick          # minutes
    python -m benchmarks.synthesis --out benchmarks/results/full --jobs 2          # the full grid
    python -m benchmarks.synthesis --stress --out benchmarks/results/stress        # multi-minimum start
    python -m benchmarks.synthesis --scheduler tcp://HOST:8786 ...                # a Dask cluster

Every cell is one ``nlc.loop.synthesise`` run in ``OUT/cells/<cell>``; a finished cell (on disk
or in ``OUT/cells.jsonl``, see ``benchmarks.cells``) is skipped on a re-run, and the bundle,
``results.csv`` and one markdown table per system are rewritten as each cell finishes. Cells run in a local process pool (``--jobs``) or
on a Dask distributed cluster (``--scheduler``), one torch thread per cell.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import traceback
from collections import defaultdict
from pathlib import Path

from benchmarks import cells, log_command, write_csv

SYSTEMS_FULL = ["paper_eq12", "paper_appendix", "scalar_fig1", "inverted_pendulum", "van_der_pol", "path_following"]
VNETS_FULL = ["polarnet", "mlp", "lyapunov_net", "quadratic_form", "sos_eth"]
TRAINERS_FULL = ["cegis", "wei2023", "wei2025"]

# per-trainer settings from the recipes (see nlc.trainers); cegis uses the framework defaults
RECIPE = {
    "cegis": {},
    "wei2023": {"controller": {"name": "lqr_mlp", "params": {}}},
    "wei2025": {"controller": {"name": "mlp", "params": {"hidden": [16, 16], "bias": False}}},
    # the first stage's V is of order 1: no margin in a large box's absolute units, and the
    # controller the first stage labelled with is kept (docs/guide.md, "Trainers")
    "zubov": {"loss": {"margin_rate": 0.0}, "loop": {"lr_u": 0.0}},
}
QUICK = {
    "cegis": {"loop": {"iterations": 4, "steps_per_iteration": 50, "n_initial": 1024, "pretrain_steps": 100},
              "falsifier": {"name": "pgd", "params": {"n_starts": 512, "steps": 20}}},
    "wei2023": {"trainer": {"name": "wei2023", "params": {"outer": 4, "inner": 20, "pretrain_steps": 200}},
                "falsifier": {"name": "pgd", "params": {"n_starts": 512, "steps": 20}}},
    "wei2025": {"trainer": {"name": "wei2025", "params": {"epochs": 4, "warmup_epochs": 1}},
                "falsifier": {"name": "pgd", "params": {"n_starts": 512, "steps": 20}}},
    "zubov": {"trainer": {"name": "zubov", "params": {"rounds": 2, "steps": 50, "samples": 256, "border_samples": 64}},
              "loop": {"iterations": 4, "steps_per_iteration": 50, "n_initial": 1024, "lr_u": 0.0},
              "falsifier": {"name": "pgd", "params": {"n_starts": 512, "steps": 20}}},
}


def cell_config(system, vnet, trainer, seed, quick=False, stress=None, verify_time=None,
                verify_max_boxes=1_000_000, settings=()) -> dict:
    """One cell's config; ``settings``: ``KEY=VALUE`` items (``--set``) applied last, to every cell."""
    from nlc.config import apply_setting
    cfg = {"system": system, "vnet": vnet, "seed": seed, "trainer": {"name": trainer, "params": {}},
           "verify_time_limit": verify_time, "verify_max_boxes": verify_max_boxes}
    for part in (RECIPE[trainer], QUICK[trainer] if quick else {}):
        for k, v in part.items():
            cfg[k] = json.loads(json.dumps(v))
    if stress:
        cfg.setdefault("loop", {})
        cfg["loop"].update({"pretrain_target": f"field:{stress}", "pretrain_steps": 300 if quick else 2000})
    for item in settings:
        apply_setting(cfg, item)
    return cfg


def cell_id(system, vnet, trainer, seed) -> str:
    return f"{system}__{trainer}__{vnet}__s{seed}"


def run_cell(cfg: dict, run_dir: str) -> dict:
    """One cell in its own process: returns the row of results.csv."""
    import torch
    torch.set_num_threads(1)
    from nlc.allocator import retain_freed_memory
    from nlc.loop import TrainingDiverged, synthesise

    retain_freed_memory()

    t0 = time.perf_counter()
    row = {"system": cfg["system"], "vnet": cfg["vnet"], "trainer": cfg["trainer"]["name"], "seed": cfg["seed"]}
    try:
        res = synthesise(cfg, run_dir=run_dir, progress=False)
        s = res.summary
    except TrainingDiverged as e:
        s = {"status": "diverged", "error": str(e)}
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        (Path(run_dir) / "summary.json").write_text(json.dumps(s))
    except Exception as e:  # a broken cell is recorded, the grid goes on
        s = {"status": "error", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        (Path(run_dir) / "summary.json").write_text(json.dumps(s))
    row.update(_row(s))
    row["cell_wall_time_s"] = time.perf_counter() - t0
    return row


def run_cells(todo: list, jobs: int, on_done) -> None:
    """Run ``benchmarks.synthesis.run_cell(cfg, run_dir)`` for each ``(cfg, run_dir)`` of
    ``todo``, in ``jobs`` spawned processes (one torch thread each), calling ``on_done(row)``
    as each cell finishes."""
    if jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            for fut in as_completed([pool.submit(run_cell, cfg, d) for cfg, d in todo]):
                on_done(fut.result())
    else:
        for cfg, d in todo:
            on_done(run_cell(cfg, d))


def run_and_tabulate(todo: list, jobs: int, report, out: Path, table) -> None:
    """``run_cells``, then ``out/table.md`` written from ``table()`` and printed with the time."""
    t0 = time.perf_counter()
    run_cells(todo, jobs, report)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table())
    print((out / "table.md").read_text())
    print(f"{len(todo)} cells in {time.perf_counter() - t0:.0f} s")


def _coord(v: float) -> str:
    return f"{round(v, 3) + 0.0:.3f}"  # + 0.0: a root at -1e-9 prints as 0.000, not -0.000


def _row(s: dict) -> dict:
    stall = s.get("stall_signature") or {}
    return {
        "status": s.get("status"),
        "n_spurious_equilibria": len(s.get("spurious_equilibria") or []),
        "spurious_equilibria": ";".join(f"({_coord(p['x'][0])},{_coord(p['x'][-1])}){p['kind'][0]}"
                                        for p in s.get("spurious_equilibria") or []),
        "n_critical_points": len(s.get("critical_points") or []),
        "stall_signature": bool(stall.get("stalled")),
        "zero_loss_with_counterexamples": bool(stall.get("zero_loss_with_counterexamples")),
        "converged_fraction": s.get("converged_fraction"),
        "certified_level": s.get("certified_level"),
        "certified_area_fraction": s.get("certified_area_fraction"),
        "final_counterexamples": (s.get("counterexamples_per_iteration") or [None])[-1],
        "wall_time_s": s.get("wall_time_s"),
    }


def _load_rows(out: Path) -> list[dict]:
    rows = []
    for cell, summary in cells.finished(out).items():
        group, name = cell.split("/")
        if group != "cells":
            continue
        system, trainer, vnet, seed = name.split("__")
        row = {"system": system, "vnet": vnet, "trainer": trainer, "seed": int(seed[1:])}
        row.update(_row(summary))
        rows.append(row)
    return rows


def write_tables(out: Path, command: str) -> list[Path]:
    cells.pack(out)
    rows = _load_rows(out)
    if not rows:
        return []
    commands = log_command(out, command)
    made_by = (f"Command: `{commands[0]}`" if len(commands) == 1 else
               "Commands, one after the other (each runs the cells not yet finished): "
               + ", then ".join(f"`{c}`" for c in commands))
    write_csv(out / "results.csv", rows)
    by_system = defaultdict(list)
    for r in rows:
        by_system[r["system"]].append(r)
    paths = []
    for system, rs in by_system.items():
        groups = defaultdict(list)
        for r in rs:
            groups[(r["vnet"], r["trainer"])].append(r)
        lines = [f"# {system}", "", made_by, "",
                 "| V back end | trainer | certified | falsifier clean | stalled | counterexamples, not stalled | diverged/error | spurious equilibria | V critical points away from 0 | stall signature | trajectories converging (mean) | certified area (mean) | wall time s (mean) |",
                 "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for (vnet, trainer), g in sorted(groups.items()):
            n = len(g)
            k = lambda pred: f"{sum(1 for r in g if pred(r))}/{n}"
            mean = lambda key: (sum(r[key] for r in g if r[key] is not None) / max(1, sum(1 for r in g if r[key] is not None))
                                if any(r[key] is not None for r in g) else None)
            conv, area, wall = mean("converged_fraction"), mean("certified_area_fraction"), mean("wall_time_s")
            eq_where = next((r["spurious_equilibria"] for r in g if r["spurious_equilibria"]), "")
            lines.append(
                f"| {vnet} | {trainer} | {k(lambda r: r['status'] == 'certified')} | "
                f"{k(lambda r: r['status'] in ('certified', 'falsifier_clean', 'unknown'))} | "
                f"{k(lambda r: r['status'] == 'stalled')} | {k(lambda r: r['status'] in ('budget_exhausted', 'counterexamples'))} | "
                f"{k(lambda r: r['status'] in ('diverged', 'error'))} | "
                f"{k(lambda r: r['n_spurious_equilibria'] > 0)} {eq_where} | {k(lambda r: r['n_critical_points'] > 0)} | "
                f"{k(lambda r: r['stall_signature'])} | {'-' if conv is None else f'{conv:.2f}'} | "
                f"{'-' if area is None else f'{area:.3f}'} | {'-' if wall is None else f'{wall:.0f}'} |")
        lines += ["", "Falsifier clean counts certified and unknown-verifier runs too (no counterexample found); "
                  "with stalled, counterexamples-not-stalled and diverged/error it partitions the runs. "
                  "Spurious equilibria: runs with a root of f(x, u(x)) other than 0 (one run's locations, s = stable, u = unstable)."]
        p = out / f"table_{system}.md"
        p.write_text("\n".join(lines) + "\n")
        paths.append(p)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    for summ in (out / "cells").glob("*__s0/fig4.png"):
        shutil.copy(summ, figs / f"{summ.parent.name}.png")
    return paths


def reanalyse(out: Path) -> list[str]:
    """Re-run the equilibrium and critical-point detectors (``nlc.loop.detect``) on the saved V
    and controller of every finished cell under ``out``, rewriting those two entries of its
    summary (a cell that ran before a detector fix then counts like the others). Returns one
    line per cell whose counts changed; figures are left as they were drawn."""
    from nlc.report import detect, equilibrium_dicts
    from nlc.rundir import RUN_FILES, atomic_write_text, load_run

    changed = []
    for summ in sorted((out / "cells").glob("*/summary.json")):
        d = summ.parent
        if not all((d / f).is_file() for f in RUN_FILES):
            continue  # a diverged or broken cell has no networks to analyse
        s = json.loads(summ.read_text())
        cfg, system, vnet, ctrl = load_run(d)
        eqs, crit = detect(cfg, system, vnet, ctrl)
        before = (len(s.get("spurious_equilibria") or []), len(s.get("critical_points") or []))
        s["spurious_equilibria"] = equilibrium_dicts(vnet, eqs)
        s["critical_points"] = [p.as_dict() for p in crit]
        if (len(eqs), len(crit)) != before:
            changed.append(f"{d.name}: equilibria {before[0]} -> {len(eqs)}, critical points {before[1]} -> {len(crit)}")
        atomic_write_text(json.dumps(s, indent=2), summ)
    cells.pack(out)
    return changed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="benchmarks/results/full")
    p.add_argument("--quick", action="store_true", help="a small grid with small budgets (the test suite runs it)")
    p.add_argument("--systems", nargs="+")
    p.add_argument("--vnets", nargs="+")
    p.add_argument("--trainers", nargs="+")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (full: 5, quick: 1)")
    p.add_argument("--stress", nargs="?", const="c_nine_minima", default=None,
                   help="start every V from a fit to this multi-minimum field (default c_nine_minima)")
    p.add_argument("--jobs", type=int, default=1, help="local worker processes")
    p.add_argument("--scheduler", help="address of a Dask distributed scheduler (needs dask[distributed])")
    p.add_argument("--verify-max-boxes", type=int, default=1_000_000,
                   help="the verifier's budget in boxes (deterministic; default 1,000,000)")
    p.add_argument("--verify-time", type=float, default=None,
                   help="an extra wall-clock limit for the verifier in seconds (default: none, so a cell's "
                        "verdict does not depend on the machine's load)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting for every cell, as nlc.run --set (repeatable): "
                        "--set loop.region=sublevel --set controller.params.keep_linearization=true")
    p.add_argument("--reanalyse", action="store_true",
                   help="re-run the equilibrium and critical-point detectors on the finished cells of --out "
                        "(after a detector fix), then exit; re-run the grid command to rewrite its tables")
    a = p.parse_args(argv)
    if a.reanalyse:
        out = Path(a.out)
        if not (out / "cells").is_dir():
            print(f"error: {out} has no cells/ folder; give the --out of a grid that has run", file=sys.stderr)
            return 2
        for line in reanalyse(out):
            print(line)
        return 0
    systems_ = a.systems or (["paper_eq12", "scalar_fig1"] if a.quick else SYSTEMS_FULL)
    vnets_ = a.vnets or (["polarnet", "quadratic_form"] if a.quick else VNETS_FULL)
    trainers_ = a.trainers or (["cegis", "wei2025"] if a.quick else TRAINERS_FULL)
    seeds = range(a.seeds if a.seeds is not None else (1 if a.quick else 5))
    import nlc.vnets
    import systems
    from nlc.trainers import check_name as check_trainer
    try:
        for s in systems_:
            systems.make(s)
        for v in vnets_:
            nlc.vnets.parameters(v)
        for t in trainers_:
            check_trainer(t)
    except systems.UnknownNameError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from nlc.config import ConfigError, RunConfig
    try:  # a bad --set is refused before any cell runs
        for s in systems_:
            for v in vnets_:
                for t in trainers_:
                    RunConfig.from_dict(cell_config(s, v, t, 0, a.quick, a.stress, a.verify_time,
                                                    a.verify_max_boxes, a.set))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.stress and any(systems.make(s).n_states != 2 for s in systems_):
        print("error: --stress fits 2-D fields: choose 2-state systems with --systems", file=sys.stderr)
        return 2
    out = Path(a.out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    command = "python -m benchmarks.synthesis " + " ".join(argv if argv is not None else sys.argv[1:])
    todo = []
    already = cells.finished(out)
    # seeds outermost: a grid stopped early has every row at a similar number of seeds
    for seed in seeds:
        for s in systems_:
            for t in trainers_:
                for v in vnets_:
                    d = out / "cells" / cell_id(s, v, t, seed)
                    if f"cells/{d.name}" in already:
                        continue
                    if d.exists():
                        shutil.rmtree(d)  # an unfinished cell starts over
                    todo.append((cell_config(s, v, t, seed, a.quick, a.stress, a.verify_time, a.verify_max_boxes, a.set),
                                 str(d)))
    print(f"{len(todo)} cells to run ({sum(1 for c in already if c.startswith('cells/'))} already finished)")
    t0 = time.perf_counter()
    done = 0

    def report(row):
        nonlocal done
        done += 1
        print(f"[{done}/{len(todo)}] {row['system']} {row['trainer']} {row['vnet']} s{row['seed']}: {row['status']} "
              f"({row['cell_wall_time_s']:.0f} s)", flush=True)
        write_tables(out, command)

    if a.scheduler:
        try:
            from dask.distributed import Client, as_completed
        except ImportError:
            print("error: --scheduler needs dask: pip install 'dask[distributed]'", file=sys.stderr)
            return 2
        with Client(a.scheduler) as client:
            futures = [client.submit(run_cell, cfg, d, pure=False) for cfg, d in todo]
            for fut in as_completed(futures):
                report(fut.result())
    elif a.jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed as done_first
        with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(run_cell, cfg, d) for cfg, d in todo]
            for fut in done_first(futures):
                report(fut.result())
    else:
        for cfg, d in todo:
            report(run_cell(cfg, d))
    tables = write_tables(out, command)
    print(f"finished in {time.perf_counter() - t0:.0f} s; tables: {', '.join(str(t) for t in tables)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
