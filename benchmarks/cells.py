"""The finished cells of a benchmark folder: on disk, and in the bundle that is committed.

A cell is one run directory ``OUT/<group>/<cell>`` (the synthesis grid's group is ``cells``; the
ablation's and the sensitivity study's are their variants). The harness writes every file of a run
there: networks, checkpoints, figures. What the tables read, ``config.json``, ``summary.json`` and
``history.csv``, is also kept as one JSON line per cell in ``OUT/cells.jsonl``. That file is what
the repository carries (the cell folders are ignored by git), so a fresh clone rebuilds every
table, skips every finished cell on a re-run, and downloads one file per grid instead of three per
cell. A cell on disk wins over its line in the bundle; :func:`unpack` writes the lines back out as
folders.
"""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ["BUNDLE", "finished", "grids", "pack", "records", "unpack"]

BUNDLE = "cells.jsonl"


def _read_bundle(out: Path) -> dict[str, dict]:
    path = out / BUNDLE
    if not path.is_file():
        return {}
    records = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            records[rec["cell"]] = rec
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path}, line {number}: not a cell record ({e}); restore the file from git "
                             f"(git checkout -- {path}) or delete it to rebuild it from the cell folders") from e
    return records


def _on_disk(out: Path) -> dict[str, dict]:
    records = {}
    for summ in sorted(out.glob("*/*/summary.json")):
        d = summ.parent
        rec = {"cell": f"{d.parent.name}/{d.name}", "summary": json.loads(summ.read_text())}
        if (d / "config.json").is_file():
            rec["config"] = json.loads((d / "config.json").read_text())
        if (d / "history.csv").is_file():
            rec["history"] = (d / "history.csv").read_text()
        records[rec["cell"]] = rec
    return records


def records(out) -> dict[str, dict]:
    """Every finished cell under ``out``, sorted by name: ``{"<group>/<cell>": record}`` with the
    record's ``summary`` and, where the run wrote them, ``config`` and ``history`` (CSV text)."""
    out = Path(out)
    return dict(sorted({**_read_bundle(out), **_on_disk(out)}.items()))


def finished(out) -> dict[str, dict]:
    """Every finished cell under ``out``: ``{"<group>/<cell>": summary}``, sorted by name."""
    return {k: r["summary"] for k, r in records(out).items()}


def grids(root) -> list[Path]:
    """The benchmark folders below ``root``: those with a bundle or with a finished cell folder."""
    root = Path(root)
    found = {p.parent for p in root.glob(f"**/{BUNDLE}")} | {p.parents[2] for p in root.glob("**/summary.json")
                                                            if len(p.relative_to(root).parts) >= 3}
    return sorted(found)


def pack(out) -> Path | None:
    """Rewrite ``out/cells.jsonl`` from its lines and the finished cell folders (one sorted line a
    cell). Returns its path, or ``None`` when there is no finished cell."""
    out = Path(out)
    recs = records(out)
    if not recs:
        return None
    path = out / BUNDLE
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in recs.values()))
    tmp.replace(path)
    return path


def unpack(out) -> list[Path]:
    """Write every bundled cell that has no folder back out as ``config.json``, ``summary.json``
    and ``history.csv`` (its networks are not in the bundle: re-run the grid's command for them)."""
    out = Path(out)
    made = []
    for cell, rec in sorted(_read_bundle(out).items()):
        d = out / cell
        if (d / "summary.json").is_file():
            continue
        d.mkdir(parents=True, exist_ok=True)
        if "config" in rec:
            (d / "config.json").write_text(json.dumps(rec["config"], indent=2))
        if "history" in rec:
            (d / "history.csv").write_text(rec["history"])
        (d / "summary.json").write_text(json.dumps(rec["summary"], indent=2))
        made.append(d)
    return made
