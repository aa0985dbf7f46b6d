"""Run directories: atomic writes, the history CSV, new folders, and loading a finished run."""
from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import torch

from .components import build, saved_controller
from .config import RunConfig

__all__ = ["FORMAT_VERSION", "RUN_FILES", "load_run", "atomic_save", "atomic_write_text", "write_history",
           "new_run_dir"]

FORMAT_VERSION = 1


RUN_FILES = ("config.json", "vnet.pt", "controller.pt")


def load_run(run_dir) -> tuple:
    """``(config, system, vnet, controller)`` of a finished run directory, on the CPU.

    Raises ``FileNotFoundError`` naming the first of :data:`RUN_FILES` that is missing."""
    d = Path(run_dir)
    for f in RUN_FILES:
        if not (d / f).is_file():
            raise FileNotFoundError(f"{d} is not a finished run directory (no {f}); run python -m nlc.run first")
    config = saved_controller(RunConfig.from_dict(json.loads((d / "config.json").read_text()))).replace(device="cpu")
    system, vnet, ctrl, _ = build(config)
    vnet.load_state_dict(torch.load(d / "vnet.pt", map_location="cpu"))
    ctrl.load_state_dict(torch.load(d / "controller.pt", map_location="cpu"))
    return config, system, vnet, ctrl


def atomic_save(obj, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def new_run_dir(config: RunConfig) -> Path:
    base = Path(config.out)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{config.system.name}-{config.vnet.name}-{config.falsifier.name}-s{config.seed}-{stamp}"
    d = base / name
    k = 1
    while d.exists():
        d = base / f"{name}-{k}"
        k += 1
    d.mkdir(parents=True)
    return d


#: significant digits of the history's floats: the history is for plots and tables, and 7 digits
#: halve the committed benchmark histories without changing a printed number
HISTORY_DIGITS = 7


def _compact(value):
    return f"{value:.{HISTORY_DIGITS}g}" if isinstance(value, float) else value


def write_history(history: list, path: Path):
    if not history:
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        keys = list(dict.fromkeys(k for h in history for k in h))  # later rows may add verifier columns
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows({k: _compact(v) for k, v in row.items()} for row in history)
    os.replace(tmp, path)
