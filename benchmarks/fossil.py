"""FOSSIL 2.0's four Lyapunov problems on FOSSIL's balls: ``python -m benchmarks.fossil``.

FOSSIL's benchmark scripts pose ``non_poly_0`` on the ball of radius 1, ``poly_2`` and
``non_poly_2`` on balls of radius 3 and the controlled ``ctrllyap0`` on the ball of radius 10
(each minus a small ball around the origin). Here each is a system of the project on the
smallest box that contains its ball (``systems/literature.py``): ``nonpoly0``, ``poly_cubic``
with ``domain=[3, 3]``, ``nonpoly2`` with ``domain=[3, 3, 3]`` and ``ctrllyap0``. Every run is
``nlc.run`` with its defaults (``cegis``, the auto controller) for each V family and seed, in
this process, without the summary's analysis and figures (FOSSIL's times have neither), and is
timed from the config to the verdict, with the stages of ``benchmarks.perf``.

Prints one markdown row per problem and V family (certified runs, median seconds, median
iterations and verifier boxes, median seconds per stage) and writes every run to
``OUT/fossil_runs.csv``. Run it alone on the machine, or with ``OMP_NUM_THREADS=1``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from benchmarks import write_csv
from benchmarks.perf import STAGES, time_stages

#: problem -> (system, its params): FOSSIL's ball of radius r as the box (-r, r)^n
PROBLEMS = {
    "nonpoly0": ("nonpoly0", {}),
    "poly2": ("poly_cubic", {"domain": [3.0, 3.0]}),
    "nonpoly2": ("nonpoly2", {"domain": [3.0, 3.0, 3.0]}),
    "ctrllyap0": ("ctrllyap0", {}),
}
LOOP_STAGES = STAGES[:5]  # the loop's stages; the summary's are off
TIMED = [label for label, _, _ in LOOP_STAGES]


def run(problem: str, vnet: str, seed: int, out: Path, totals) -> dict:
    import nlc
    import nlc.loop
    system, params = PROBLEMS[problem]
    cfg = nlc.RunConfig.from_dict({"system": {"name": system, "params": params}, "vnet": {"name": vnet},
                                   "seed": seed, "analysis": False, "figures": False, "out": str(out)})
    totals.clear()
    t = time.perf_counter()
    s = nlc.loop.synthesise(cfg, progress=False).summary
    seconds = time.perf_counter() - t
    return {"problem": problem, "system": system, "vnet": vnet, "seed": seed, "status": s["status"],
            "iterations": s["iterations"], "verifier_boxes": s.get("verifier_boxes"), "seconds": round(seconds, 2),
            **{label.strip(): round(totals[label], 2) for label in TIMED}}


def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.fossil", description=__doc__.split("\n\n")[0])
    p.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    p.add_argument("--vnets", nargs="+", default=["quadratic", "polarnet"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--out", default=None, help="where fossil_runs.csv goes (and the run directories)")
    args = p.parse_args(argv)
    import torch

    import nlc.vnets
    unknown = [v for v in args.vnets if v not in nlc.vnets.names()]
    if unknown:
        print(f"unknown V family {unknown[0]!r}; available: {', '.join(nlc.vnets.names())}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="nlc-fossil-"))
    out.mkdir(parents=True, exist_ok=True)
    totals = defaultdict(float)
    time_stages(LOOP_STAGES, totals)
    rows = []
    for problem in args.problems:
        for vnet in args.vnets:
            for seed in args.seeds:
                rows.append(run(problem, vnet, seed, out / "runs", totals))
                r = rows[-1]
                print(f"{problem} {vnet} seed {seed}: {r['status']}, {r['iterations']} iteration(s), "
                      f"{r['seconds']} s", file=sys.stderr)
    write_csv(out / "fossil_runs.csv", rows)
    print(f"`python -m benchmarks.fossil` (torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"seeds {' '.join(map(str, args.seeds))}); every run in {out / 'fossil_runs.csv'}\n")
    stages = [label.strip() for label in TIMED]
    print("| problem | V | certified | seconds (median, min-max) | iterations | verifier boxes | "
          + " | ".join(stages) + " |")
    print("| --- " * (6 + len(stages)) + "|")
    for problem in args.problems:
        for vnet in args.vnets:
            rs = [r for r in rows if r["problem"] == problem and r["vnet"] == vnet]
            secs = [r["seconds"] for r in rs]
            boxes = _median([r["verifier_boxes"] for r in rs])
            cells = [f"{sum(r['status'] == 'certified' for r in rs)}/{len(rs)}",
                     f"{_median(secs):.1f} ({min(secs):.1f}-{max(secs):.1f})",
                     f"{_median([r['iterations'] for r in rs]):g}",
                     "-" if boxes is None else f"{boxes:,.0f}"]
            cells += [f"{_median([r[s] for r in rs]):.1f}" for s in stages]
            print(f"| `{problem}` | `{vnet}` | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
