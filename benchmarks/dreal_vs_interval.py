"""The same claim proved by dReal and by the interval/affine verifier, per saved run.

``python -m benchmarks.dreal_vs_interval RUN_DIR [RUN_DIR ...] [--timeout S] [--out FILE.jsonl]``

For each run directory (``nlc.run``'s output), :func:`nlc.certify` runs twice with one
level (``level_steps=1``: the top level, just below the sound lower bound of V on the domain
boundary), so both answer the same question, ``V' < 0`` on ``{V <= c}`` outside the local
ellipsoid: once with the default branch and bound, once with dReal for that annulus
(``annulus_verifier``, delta 1e-3, killed after ``--timeout`` seconds). Both include the same
premises, local certificate and boundary bound; the annulus is where they differ. One JSON line
per run and a Markdown table on stdout. Run it alone or with one thread per process (the
default here), and dReal needs its ibex library (README, "dReal").
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _row(run: Path, timeout: float) -> dict:
    import falsifiers
    from nlc.certificate import certify
    from nlc.rundir import load_run
    cfg, system, vnet, ctrl = load_run(run)
    out = {"run": str(run), "system": system.name, "vnet": cfg.vnet.name}
    for name, annulus in (("interval", None), ("dreal", falsifiers.make("dreal", timeout=timeout))):
        t0 = time.perf_counter()
        cert = certify(system, vnet, ctrl, level_steps=1, annulus_verifier=annulus)
        out[name] = {"status": cert.status, "level": cert.level, "boxes": cert.boxes,
                     "seconds": round(time.perf_counter() - t0, 2), "reason": cert.reason[:200]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.dreal_vs_interval", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds for dReal's query (default 120)")
    p.add_argument("--out", help="write the JSON lines here too")
    a = p.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from falsifiers.dreal import import_dreal
    import_dreal()  # says what to install, before any work
    out = open(a.out, "w") if a.out else None
    print("| system | V | interval/affine: outcome, level, boxes, s | dReal: outcome, s |")
    print("|---|---|---|---|")
    for run in a.runs:
        row = _row(Path(run), a.timeout)
        i, d = row["interval"], row["dreal"]
        level = "" if i["level"] is None else f"{i['level']:.4g}"
        print(f"| `{row['system']}` | {row['vnet']} | {i['status']}, {level}, {i['boxes']:,}, {i['seconds']} "
              f"| {d['status']}, {d['seconds']} |", flush=True)
        if out:
            out.write(json.dumps(row) + "\n")
            out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
