"""Re-verify the certified cells of the committed grids with the current verifier.

``python -m benchmarks.reverify --weights-from COMMIT [--out FILE.jsonl]``: every finished cell
(``benchmarks.cells``) whose summary says ``certified`` is certified again from its networks, read
from the cell's folder where they are on disk, else from ``COMMIT`` (the tree no longer carries
them; ``707819b`` is the last commit that did). One JSON line per cell: the old and new status, level and boxes.
A cell that was certified and is not any more is printed as such: the check this script exists
for is that a fixed verifier does not silently keep a false certificate, and does not lose a
true one without saying so. Run it with one thread per process (the default here).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _networks(cell: Path, config: dict, commit: str | None, into: Path) -> bool:
    into.mkdir(parents=True, exist_ok=True)
    (into / "config.json").write_text(json.dumps(config))
    for name in ("vnet.pt", "controller.pt"):
        if (cell / name).is_file():
            (into / name).write_bytes((cell / name).read_bytes())
            continue
        if commit is None:
            return False
        got = subprocess.run(["git", "show", f"{commit}:{cell.as_posix()}/{name}"], capture_output=True)
        if got.returncode:
            return False
        (into / name).write_bytes(got.stdout)
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reverify", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights-from", metavar="COMMIT", help="read the cells' networks from this commit")
    p.add_argument("--results", default="benchmarks/results", help="folder of the grids (default benchmarks/results)")
    p.add_argument("--out", help="write the JSON lines here too")
    p.add_argument("--match", metavar="TEXT", help="only the cells whose path contains TEXT (ablation/default/)")
    a = p.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    from nlc.certificate import certify
    from nlc.rundir import load_run

    from benchmarks import cells
    found = [(grid / key, rec) for grid in cells.grids(a.results) for key, rec in cells.records(grid).items()]
    out = open(a.out, "w") if a.out else None
    lost = 0
    with tempfile.TemporaryDirectory() as tmp:
        for cell, rec in found:
            old = rec["summary"]
            if old.get("status") != "certified" or "config" not in rec or (a.match and a.match not in str(cell)):
                continue
            d = Path(tmp) / cell.name
            if not _networks(cell, rec["config"], a.weights_from, d):
                print(f"{cell.name}: no networks (pass --weights-from COMMIT)", file=sys.stderr)
                continue
            _, system, vnet, ctrl = load_run(d)
            t = time.perf_counter()
            cert = certify(system, vnet, ctrl)
            line = {"cell": str(cell), "old_status": "certified", "status": cert.status,
                   "old_level": old.get("certified_level"), "level": cert.level,
                   "old_boxes": old.get("verifier_boxes"), "boxes": cert.boxes,
                   "seconds": round(time.perf_counter() - t, 2), "reason": cert.reason}
            lost += not cert.certified
            print(json.dumps(line), flush=True)
            if out:
                out.write(json.dumps(line) + "\n")
                out.flush()
    if lost:
        print(f"{lost} cell(s) no longer certified", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
