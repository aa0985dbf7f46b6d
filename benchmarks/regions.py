"""The certified regions of a grid's cells, one markdown row per cell, from its ``cells.jsonl``.

    python -m benchmarks.regions benchmarks/results/zubov/pendulum_small_torque [--reference 1380]

Each row: the cell, its status, the certified volume in the box's units and as a fraction of
the box, the simulated fraction of the box that converges (the summary's uniform samples), the
conservatism (certified / simulated), the verifier's boxes and the run's wall time. With
``--reference V`` (a volume from elsewhere, in the same units) the last line counts the cells
whose certified volume reaches it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rows(folder: Path) -> list[dict]:
    """The summaries of ``folder/cells.jsonl``, ordered by cell name."""
    path = Path(folder) / "cells.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: give a folder that benchmarks.synthesis wrote (its --out)")
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [entry["summary"] | {"cell": entry["cell"]} for entry in sorted(lines, key=lambda e: e["cell"])]


def table(summaries: list[dict], reference: float | None = None) -> str:
    out = ["| cell | status | certified volume | of the box | simulated converging | certified / simulated "
           "| verifier boxes | wall time s |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    reached = 0
    for s in summaries:
        vol, frac, sim = s.get("certified_volume"), s.get("certified_area_fraction"), s.get("simulated_roa_fraction")
        boxes = (s.get("certificate") or {}).get("boxes")
        ratio = f"{frac / sim:.2f}" if frac is not None and sim else "-"
        reached += vol is not None and reference is not None and vol >= reference
        out.append(f"| {Path(s['cell']).name} | {s['status']} | {'-' if vol is None else f'{vol:.4g}'} | "
                   f"{'-' if frac is None else f'{frac:.3f}'} | {'-' if sim is None else f'{sim:.3f}'} | {ratio} | "
                   f"{'-' if boxes is None else f'{boxes:,}'} | {s['wall_time_s']:.0f} |")
    if reference is not None:
        out.append(f"\n{reached} of {len(summaries)} cells certify a volume >= {reference:g}.")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.regions", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+")
    p.add_argument("--reference", type=float, help="a certified volume to compare with (same units)")
    a = p.parse_args(argv)
    try:
        summaries = [s for f in a.folders for s in rows(Path(f))]
    except (FileNotFoundError, json.JSONDecodeError, KeyError) as e:
        print(f"benchmarks.regions: {e}", file=sys.stderr)
        return 2
    print(table(summaries, a.reference))
    return 0


if __name__ == "__main__":
    sys.exit(main())
