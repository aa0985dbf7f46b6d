"""Where each cell of a grid ended: ``python -m benchmarks.verdicts OUT`` (a Markdown table).

One row per finished cell (``benchmarks.cells``): the final status, the iterations run, the
first falsifier-clean iteration, the verifier's status with where it stopped (the first words
of its reason), its boxes and seconds, the seconds of the loop's rounds (training and the
falsifier, without pre-training and the summary), and the certified level and fraction of the
domain. It reads the committed bundle, so a fresh clone can print it for any grid.
"""
from __future__ import annotations

import argparse
import csv
import io
import sys

from benchmarks import cells

COLUMNS = ["cell", "status", "iterations", "first clean", "verifier", "verifier stopped at", "boxes",
           "verifier s", "training + falsifier s", "level", "domain fraction"]


def _stop(reason: str | None) -> str:
    if not reason:
        return "-"
    for key, short in (("lower bound on the domain boundary", "boundary bound"),  # the verifier before 2026-12-17
                       ("on the domain boundary not proved", "boundary (budget)" if "boxes" in reason else "boundary"),
                       ("a point of the domain boundary has", "boundary refuted"),
                       ("a state outside the domain has", "boundary refuted"),  # PolarNet's sublevel hull
                       ("not positive on the domain boundary", "boundary bound"),
                       ("sublevel annulus", "decrease (budget)" if "max_boxes" in reason else "decrease"),
                       ("not Hurwitz", "linearisation not Hurwitz"), ("premise", "premise")):
        if key in reason:
            return short
    return reason.split(";")[0][:40]


def rows(out) -> list[dict]:
    table = []
    for key, rec in cells.records(out).items():
        s = rec["summary"]
        hist = list(csv.DictReader(io.StringIO(rec.get("history") or "")))
        clean = [int(h["iteration"]) + 1 for h in hist if h.get("n_counterexamples") == "0"]
        verify_s = sum(float(h["verifier_time_s"]) for h in hist if h.get("verifier_time_s"))
        loop_s = sum(float(h["wall_time_s"]) for h in hist if h.get("wall_time_s"))  # the rounds' own time
        cert = s.get("certificate") or {}
        table.append({"cell": key.split("/")[-1], "status": s.get("status"), "iterations": len(hist),
                      "first clean": clean[0] if clean else "-", "verifier": cert.get("status", "-"),
                      "verifier stopped at": _stop(cert.get("reason")) if cert and not cert.get("certified") else "-",
                      "boxes": cert.get("boxes", "-"), "verifier s": round(verify_s),
                      "training + falsifier s": round(loop_s),
                      "level": "-" if s.get("certified_level") is None else f"{s['certified_level']:.4g}",
                      "domain fraction": "-" if s.get("certified_area_fraction") is None
                      else f"{s['certified_area_fraction']:.4f}"})
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.verdicts", description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="a grid's folder (with cells.jsonl or cell folders)")
    a = p.parse_args(argv)
    table = rows(a.out)
    if not table:
        print(f"error: {a.out} has no finished cells; give the --out of a grid that has run", file=sys.stderr)
        return 2
    print("| " + " | ".join(COLUMNS) + " |")
    print("| " + " | ".join("---" for _ in COLUMNS) + " |")
    for r in table:
        print("| " + " | ".join(str(r[c]) for c in COLUMNS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
