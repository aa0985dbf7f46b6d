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


def run_cells(todo: list, jobs: int, on_done) -> None:
    """Run ``benchmarks.synthesis.run_cell(cfg, run_dir)`` for each ``(cfg, run_dir)`` of
    ``todo``, in ``jobs`` spawned processes (one torch thread each), calling ``on_done(row)``
    as each cell finishes."""
    from benchmarks.synthesis import run_cell
    if jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            for fut in as_completed([pool.submit(run_cell, cfg, d) for cfg, d in todo]):
                on_done(fut.result())
    else:
        for cfg, d in todo:
            on_done(run_cell(cfg, d))


def log_command(out: Path, command: str) -> list[str]:
    """Append ``command`` to ``out/commands.txt`` unless it is there; return every command."""
    log = out / "commands.txt"
    previous = log.read_text().splitlines() if log.is_file() else []
    if command not in previous:
        previous.append(command)
        out.mkdir(parents=True, exist_ok=True)
        log.write_text("\n".join(previous) + "\n")
    return previous
