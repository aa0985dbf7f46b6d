"""Where the card's time goes: ``python -m benchmarks.perf [--seed S] [--system NAME] [--vnet NAME]``.

Runs ``python -m nlc.run --system paper_eq12 --vnet polarnet --falsifier pgd`` (the README's
first run, its defaults) in this process with a timer around each stage, and prints a markdown
table: the imports (in a fresh interpreter), pre-training, training (and of it the risk and the
gradient clipping), the falsifier, the
verifier (and its branch and bound), the summary's analysis (equilibria and critical points, the
simulation, the figure) and the whole run. Run it alone on the machine, or with
``OMP_NUM_THREADS=1``: the seconds are wall time.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections import defaultdict

STAGES = [  # (label, module, attribute): each timed where it is called from
    ("pre-training V", "nlc.loop", "pretrain_v"),
    ("training steps", "nlc.loop._Cegis", "train"),
    ("falsifier (with its final checks)", "nlc.loop._Cegis", "falsify"),
    ("verifier (premises, local certificate, search)", "nlc.loop", "_certify"),
    ("  of it: the branch and bound", "falsifiers.verify", "branch_and_bound"),
    ("summary: equilibria and critical points", "nlc.report", "detect"),
    ("summary: simulation", "nlc.analysis", "simulate"),
    ("summary: figure", "nlc.plots", "fig4"),
]

#: the training steps' parts that have a function of their own (this script's table only; the
#: backward pass and Adam's update are the rest of the steps)
TRAINING_PARTS = [
    ("  of it: the risk (V, V' and the loss)", "nlc.loop", "lyapunov_risk"),
    ("  of it: gradient norms and clipping", "nlc.loop", "clip_grad_norm"),
]


def time_stages(stages, totals) -> None:
    """Wrap each ``(label, module, attribute)`` of ``stages`` (``"pkg.mod._Class"`` for a
    method) with a timer that adds its wall time to ``totals[label]``; for the rest of the
    process (benchmarks.perf and benchmarks.fossil time one run each, or reset ``totals``)."""
    import importlib
    for label, module, attr in stages:
        mod_name, _, cls = module.partition("._")
        owner = importlib.import_module(mod_name)
        _wrap(getattr(owner, "_" + cls) if cls else owner, attr, label, totals)


def _wrap(owner, name, label, totals):
    fn = getattr(owner, name)

    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - t

    setattr(owner, name, timed)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.perf", description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--system", default="paper_eq12")
    p.add_argument("--vnet", default="polarnet")
    p.add_argument("--out", default="/tmp/nlc-perf")
    args = p.parse_args(argv)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import nlc.loop, nlc.report, nlc.plots"], check=True)
    imports = time.perf_counter() - t
    import torch

    import nlc.loop
    totals = defaultdict(float)
    time_stages(STAGES + TRAINING_PARTS, totals)
    cfg = nlc.RunConfig.from_dict({"system": {"name": args.system}, "vnet": {"name": args.vnet},
                                   "falsifier": {"name": "pgd"}, "seed": args.seed, "out": args.out})
    t = time.perf_counter()
    res = nlc.loop.synthesise(cfg, progress=False)
    run = time.perf_counter() - t
    s = res.summary
    print(f"`python -m benchmarks.perf --system {args.system} --vnet {args.vnet} --seed {args.seed}` "
          f"(torch {torch.__version__}, {torch.get_num_threads()} thread(s)): {s['status']} after "
          f"{s['iterations']} iterations, {s.get('verifier_boxes')} boxes\n")
    print("| stage | seconds |\n| --- | --- |")
    print(f"| imports (a fresh interpreter) | {imports:.1f} |")
    for label, _, _ in STAGES:
        print(f"| {label} | {totals[label]:.1f} |")
        if label == "training steps":
            for part, _, _ in TRAINING_PARTS:
                print(f"| {part} | {totals[part]:.1f} |")
    print(f"| the run (synthesise) | {run:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
