"""Benchmark scripts (``python -m benchmarks.<name>``); results and the commands that made them are in README.md."""
from __future__ import annotations

import csv
from pathlib import Path


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the same keys, in order) to ``path`` as CSV with a header."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def log_command(out: Path, command: str) -> list[str]:
    """Append ``command`` to ``out/commands.txt`` unless it is there; return every command."""
    log = out / "commands.txt"
    previous = log.read_text().splitlines() if log.is_file() else []
    if command not in previous:
        previous.append(command)
        out.mkdir(parents=True, exist_ok=True)
        log.write_text("\n".join(previous) + "\n")
    return previous
